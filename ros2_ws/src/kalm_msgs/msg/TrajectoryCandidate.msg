# One sampled end-effector trajectory (the execution segment of a skill).
std_msgs/Header header          # frame_id = frame the poses are expressed in (usually the robot base/world)
geometry_msgs/Pose[] poses      # tool-frame poses, one per waypoint
float32[] gripper               # gripper opening per waypoint in [0 closed, 1 open]
float32 score                   # sampler score, higher is better
