# Simulator ground truth about the current task (evaluation only, never used by the policy).
std_msgs/Header header
string task
int64 seed
bool success                    # the task's success check has held at some time since the reset
float64 progress                # task-specific articulation progress in [0, 1]
float64 quantity                # the task's measure now: drawer opening (m), button depth (m), lever angle (rad)
string summary                  # the success condition against that measure and by how much it is missed, e.g.
                                # "drawer opening 0.040 m; success needs >= 0.130 m (...): 0.090 m short; ..."
