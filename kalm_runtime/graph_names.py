"""Default names of the graph's topics, services and actions (every node's parameters default to these).

Camera and arm names follow realsense2_camera (align_depth.enable:=true) and franka_ros2 on Jazzy, so a real
cell's drivers plug in without remapping.
"""

# cell bridges (simulated or real)
JOINT_STATES = "/joint_states"
COLOR_IMAGE = "/camera/camera/color/image_raw"
COLOR_CAMERA_INFO = "/camera/camera/color/camera_info"
ALIGNED_DEPTH = "/camera/camera/aligned_depth_to_color/image_raw"
CAMERA_POSE = "/camera/camera/pose"  # geometry_msgs/PoseStamped: colour optical frame in the robot base frame
EXECUTE_TRAJECTORY = "/kalm/execute_trajectory"  # kalm_msgs/action/ExecuteTrajectory
TOOL_POSE = "/franka_robot_state_broadcaster/current_pose"  # geometry_msgs/PoseStamped of the tool (franka_ros2)

# method nodes
DETECT_KEYPOINTS = "/kalm/detect_keypoints"  # kalm_msgs/srv/DetectKeypoints
SAMPLE_TRAJECTORIES = "/kalm/sample_trajectories"  # kalm_msgs/srv/SampleTrajectories
CHECK_FEASIBILITY = "/kalm/check_feasibility"  # kalm_msgs/srv/CheckFeasibility
DISTILL = "/kalm/distill"  # kalm_msgs/action/Distill
RUN_SKILL = "/kalm/run_skill"  # kalm_msgs/action/RunSkill

# simulator only (evaluation, never used by the method)
SIM_RESET = "/kalm/sim/reset"  # kalm_msgs/srv/ResetCell
SIM_TASK_STATE = "/kalm/sim/task_state"  # kalm_msgs/msg/TaskState

# franka_ros2 (the real cell's controllers)
FRANKA_ARM_CONTROLLER = "/fr3_arm_controller/follow_joint_trajectory"  # control_msgs/action/FollowJointTrajectory
FRANKA_GRIPPER_PREFIX = "/fr3_gripper"  # + /move, /grasp, /homing (franka_msgs/action/*)
