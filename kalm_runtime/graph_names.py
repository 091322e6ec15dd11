"""Default names of the graph's topics, services and actions (every node's parameters default to these).

All are relative: they resolve in the namespace of the node that uses them, so a cell launched un-namespaced has
the absolute names `/joint_states`, `/kalm/detect_keypoints`, ..., and a cell launched with `namespace:=cell_a`
has `/cell_a/joint_states`, `/cell_a/kalm/detect_keypoints`, ... Every node of one cell shares the cell's
namespace. Camera and arm names follow realsense2_camera (align_depth.enable:=true) and franka_ros2 on Jazzy, so
a real cell's drivers plug in without remapping (in a namespaced cell: started in the same namespace).
"""

# cell bridges (simulated or real)
CAMERA_PREFIX = "camera/camera"  # realsense2_camera's topics: + /color/..., /aligned_depth_to_color/...
JOINT_STATES = "joint_states"
COLOR_IMAGE = "camera/camera/color/image_raw"
COLOR_CAMERA_INFO = "camera/camera/color/camera_info"
ALIGNED_DEPTH = "camera/camera/aligned_depth_to_color/image_raw"
ALIGNED_DEPTH_CAMERA_INFO = "camera/camera/aligned_depth_to_color/camera_info"
CAMERA_POSE = "camera/camera/pose"  # geometry_msgs/PoseStamped: colour optical frame in the robot base frame
TF_STATIC = "tf_static"  # tf2_msgs/TFMessage (static-TF QoS): BASE_FRAME -> the camera frames below, the same pose
# the camera frames as realsense2_camera names them (camera_name "camera"; REP 103 optical axes: kalm_msgs_py.frames)
CAMERA_LINK_FRAME = "camera_link"
CAMERA_COLOR_OPTICAL_FRAME = "camera_color_optical_frame"  # the frame of CAMERA_POSE, the colour and aligned depth
CAMERA_DEPTH_OPTICAL_FRAME = "camera_depth_optical_frame"
WRIST_CAMERA_PREFIX = "wrist_camera/camera"  # the sim bridge's optional wrist camera (same layout, + /pose)
EXECUTE_TRAJECTORY = "kalm/execute_trajectory"  # kalm_msgs/action/ExecuteTrajectory
TOOL_POSE = "franka_robot_state_broadcaster/current_pose"  # geometry_msgs/PoseStamped of the tool (franka_ros2)
CLOCK = "clock"  # rosgraph_msgs/Clock (the sim bridge: simulation time)

# method nodes
DETECT_KEYPOINTS = "kalm/detect_keypoints"  # kalm_msgs/srv/DetectKeypoints
VERIFY_KEYPOINTS = "kalm/verify_keypoints"  # kalm_msgs/srv/VerifyKeypoints: is the object still there?
SAMPLE_TRAJECTORIES = "kalm/sample_trajectories"  # kalm_msgs/srv/SampleTrajectories
CHECK_FEASIBILITY = "kalm/check_feasibility"  # kalm_msgs/srv/CheckFeasibility
DISTILL = "kalm/distill"  # kalm_msgs/action/Distill
RUN_SKILL = "kalm/run_skill"  # kalm_msgs/action/RunSkill

# what RViz shows (visualization_msgs/MarkerArray, sensor_msgs/Image; latched)
PERCEPTION_MARKERS = "kalm/perception/markers"  # detected keypoints
PERCEPTION_ANNOTATED = "kalm/perception/annotated"  # the colour image the keypoints were found in, annotated
PLANNER_MARKERS = "kalm/planner/markers"  # the chosen approach and execution tool paths
EXECUTIVE_MARKERS = "kalm/executive/markers"  # keypoints, candidates, the chosen one

# simulator only (evaluation, never used by the method)
SIM_RESET = "kalm/sim/reset"  # kalm_msgs/srv/ResetCell
SIM_PERTURB = "kalm/sim/perturb_object"  # kalm_msgs/srv/PerturbObject: nudge the object during a trial
SIM_TASK_STATE = "kalm/sim/task_state"  # kalm_msgs/msg/TaskState
SIM_OBJECT_POSE = "kalm/sim/object_pose"  # geometry_msgs/PoseStamped
SIM_KEYPOINTS = "kalm/sim/keypoints"  # kalm_msgs/msg/KeypointSet: the object's oracle keypoints

# franka_ros2 (the real cell's controllers)
FRANKA_ARM_CONTROLLER = "fr3_arm_controller/follow_joint_trajectory"  # control_msgs/action/FollowJointTrajectory
FRANKA_GRIPPER_PREFIX = "franka_gripper"  # the franka_gripper node: + /move, /grasp, /homing (franka_msgs/action/*)
FRANKA_ERROR_RECOVERY = "action_server/error_recovery"  # franka_msgs/action/ErrorRecovery (franka_hardware)

# the robot base frame: every pose on the graph is in it (every node's `base_frame` parameter defaults to it)
BASE_FRAME = "base"
