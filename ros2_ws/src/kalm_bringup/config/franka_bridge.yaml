# kalm_franka_bridge (kalm_cell/franka/bridge_node.py): ExecuteTrajectory on a real Franka via franka_ros2.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/franka_bridge:
  ros__parameters:
    armed: false                   # dry run until started with armed:=true
    robot_variant: "fr3"
    arm_controller_action: "fr3_arm_controller/follow_joint_trajectory"
    gripper_prefix: "fr3_gripper"
    joint_states_topic: "joint_states"
    max_joint_state_age: 0.5       # s: older joint states block motion
    max_tool_speed: 1.0            # m/s
    velocity_fraction: 0.9         # of the FR3 joint velocity limits
    grasp_force: 30.0              # N
    camera_calibration_file: ""    # hand-eye calibration YAML (docs/robot.md)
    base_frame: "base"             # robot base frame
    client_lease: 1.0              # s without a heartbeat from a goal's client before its controller goal is cancelled
    heartbeat_wait: 5.0            # s a goal waits for its client's first heartbeat (then aborted, unmoved)
