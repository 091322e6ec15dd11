# Simulator ground truth about the current task (evaluation only, never used by the policy).
std_msgs/Header header
string task
int64 seed
bool success                    # the task's success check holds now
float64 progress                # task-specific articulation progress in [0, 1]
