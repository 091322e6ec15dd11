# The simulated Franka cell and the whole KALM graph:
#   kalm launch kalm_bringup sim_cell.launch.yaml skill_dir:=skills/drawer-open task:=drawer-open
#   ros2 launch kalm_bringup sim_cell.launch.yaml skill_dir:=... (robot PC with apt ROS)
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: skill_dir, description: "skill directory (kalm distill + kalm train)"}
- arg: {name: task, default: "drawer-open", description: "drawer-open, drawer-close, button-side, button-top, lever-pull"}
- arg: {name: seed, default: "0", description: "scene seed at start-up"}
- arg: {name: real_time, default: "true", description: "false = simulate as fast as possible"}
- arg: {name: camera_distance, default: "[1.5, 2.0]", description: "scene camera distance range [min, max] in m"}
- arg: {name: camera_rate, default: "30.0", description: "Hz (simulation time) of the scene camera's RGBD frames"}
- arg: {name: detect_timeout, default: "30.0", description: "s the executive waits for keypoint detection"}
- arg: {name: watch_object, default: "false", description: "true = the executive watches the object until the tool touches it (the approach, the execution before contact) and re-plans when it moved"}
- node:
    pkg: kalm_bringup
    exec: kalm_sim_bridge
    name: sim_bridge
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/sim_bridge.yaml"}
    - {name: task, value: "$(var task)"}
    - {name: seed, value: "$(var seed)"}
    - {name: real_time, value: "$(var real_time)"}
    - {name: camera_distance, value: "$(var camera_distance)"}
    - {name: camera_rate, value: "$(var camera_rate)"}
    on_exit: shutdown
- include:
    file: "$(find-pkg-share kalm_bringup)/launch/cell_nodes.launch.yaml"
    arg:
    - {name: namespace, value: "$(var namespace)"}
    - {name: skill_dir, value: "$(var skill_dir)"}
    - {name: base_frame, value: "base"}
    - {name: detect_timeout, value: "$(var detect_timeout)"}
    - {name: watch_object, value: "$(var watch_object)"}
