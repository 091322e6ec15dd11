# The real Franka cell: franka_ros2 and realsense2_camera run beside this (docs/robot.md).
#   ros2 launch kalm_bringup robot_cell.launch.yaml skill_dir:=skills/drawer-open            (dry run)
#   ros2 launch kalm_bringup robot_cell.launch.yaml skill_dir:=skills/drawer-open armed:=true (moves the arm)
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: skill_dir, description: "skill directory (kalm distill + kalm train)"}
- arg: {name: armed, default: "false", description: "true = send trajectories to the arm"}
- arg: {name: camera_calibration_file, default: "", description: "hand-eye calibration YAML"}
- arg: {name: watch_object, default: "false", description: "true = the executive watches the object until the tool touches it (the approach, the execution before contact) and re-plans when it moved"}
- node:
    pkg: kalm_bringup
    exec: kalm_franka_bridge
    name: franka_bridge
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/franka_bridge.yaml"}
    - {name: armed, value: "$(var armed)"}
    - {name: camera_calibration_file, value: "$(var camera_calibration_file)"}
    on_exit: shutdown
- include:
    file: "$(find-pkg-share kalm_bringup)/launch/cell_nodes.launch.yaml"
    arg:
    - {name: namespace, value: "$(var namespace)"}
    - {name: skill_dir, value: "$(var skill_dir)"}
    - {name: base_frame, value: "base"}
    - {name: detect_timeout, value: "30.0"}
    - {name: watch_object, value: "$(var watch_object)"}
