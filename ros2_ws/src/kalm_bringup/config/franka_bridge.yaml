# kalm_franka_bridge (kalm_cell/franka/bridge_node.py): ExecuteTrajectory on a real Franka via franka_ros2.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/franka_bridge:
  ros__parameters:
    armed: false                   # dry run until started with armed:=true
    robot_variant: "fr3"
    arm_controller_action: "fr3_arm_controller/follow_joint_trajectory"
    gripper_prefix: "franka_gripper"  # franka_ros2's franka_gripper node: + /move, /grasp, /homing
    # After an aborted arm goal (a reflex: franka_hardware deactivates itself and its controllers) call
    # franka_ros2's ErrorRecovery. true is safe: the recovery only clears the robot's error, it never moves the
    # arm; the aborted goal is never resumed; and (franka_ros2 v3.3.0+) the arm moves again only once its
    # controllers are re-activated (docs/robot.md). Until a recovery succeeds (retried at each new goal) every
    # goal is refused unmoved. false: after an abort every goal is refused until the bridge is restarted.
    error_recovery: true
    error_recovery_action: "action_server/error_recovery"  # franka_msgs/action/ErrorRecovery (franka_hardware)
    joint_states_topic: "joint_states"
    max_joint_state_age: 0.5       # s: older joint states block motion
    max_tool_speed: 1.0            # m/s
    velocity_fraction: 0.9         # of the FR3 joint velocity limits
    grasp_force: 30.0              # N
    camera_calibration_file: ""    # hand-eye calibration YAML (docs/robot.md)
    camera_tf: "driver"            # calibration on tf_static: base -> camera_link from the driver's tree; tree; off
    camera_frame: "camera_color_optical_frame"  # the calibrated frame (realsense2_camera's name)
    base_frame: "base"             # robot base frame
    client_lease: 0.3              # s without a heartbeat from a goal's client before its controller goal is cancelled
    heartbeat_wait: 5.0            # s a goal waits for its client's first heartbeat (then aborted, unmoved)
