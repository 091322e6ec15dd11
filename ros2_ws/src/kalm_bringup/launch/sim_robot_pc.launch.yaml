# The simulated robot PC of a two-host cell: the MuJoCo sim bridge and the executive; compute_box.launch.yaml runs
# the rest on the other host (tests/graph/test_two_hosts.py, benchmarks/two_hosts.py).
#   kalm launch kalm_bringup sim_robot_pc.launch.yaml task:=drawer-open
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: task, default: "drawer-open", description: "drawer-open, drawer-close, button-side, button-top, lever-pull"}
- arg: {name: seed, default: "0", description: "scene seed at start-up"}
- arg: {name: camera_rate, default: "30.0", description: "Hz (simulation time) of the scene camera's RGBD frames"}
- arg: {name: detect_timeout, default: "30.0", description: "s the executive waits for keypoint detection"}
- arg: {name: send_frames, default: "true", description: "true = only the frame each detection uses crosses the link (the compute box's perception: camera_subscription false); false = the camera stream does"}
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
    - {name: camera_rate, value: "$(var camera_rate)"}
    on_exit: shutdown
- include:
    file: "$(find-pkg-share kalm_bringup)/launch/executive.launch.yaml"
    arg:
    - {name: namespace, value: "$(var namespace)"}
    - {name: base_frame, value: "base"}
    - {name: detect_timeout, value: "$(var detect_timeout)"}
    - {name: send_frames, value: "$(var send_frames)"}
    - {name: watch_object, value: "$(var watch_object)"}
