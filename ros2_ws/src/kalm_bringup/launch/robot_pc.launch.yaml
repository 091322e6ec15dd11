# The robot PC of a two-PC cell (docs/robot.md, "Two PCs"): the Franka bridge and the executive, beside franka_ros2
# and realsense2_camera; perception, policy and planner run on the compute box (compute_box.launch.yaml).
#   ros2 launch kalm_bringup robot_pc.launch.yaml             (dry run)
#   ros2 launch kalm_bringup robot_pc.launch.yaml armed:=true (moves the arm)
# The executive and the bridge share this PC: a lost link to the compute box ends the trial naming the node that
# left, and never leaves a motion without its commander.
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: armed, default: "false", description: "true = send trajectories to the arm"}
- arg: {name: camera_calibration_file, default: "", description: "hand-eye calibration YAML"}
- arg: {name: base_frame, default: "base", description: "robot base frame: every pose on the graph"}
- arg: {name: detect_timeout, default: "30.0", description: "s the executive waits for keypoint detection"}
- arg: {name: send_frames, default: "true", description: "true = only the frame each detection uses crosses the link (the compute box's perception: camera_subscription false); false = the camera stream does"}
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
    file: "$(find-pkg-share kalm_bringup)/launch/executive.launch.yaml"
    arg:
    - {name: namespace, value: "$(var namespace)"}
    - {name: base_frame, value: "$(var base_frame)"}
    - {name: detect_timeout, value: "$(var detect_timeout)"}
    - {name: send_frames, value: "$(var send_frames)"}
    - {name: watch_object, value: "$(var watch_object)"}
