# The executive alone, for a robot PC whose perception, policy and planner run elsewhere (robot_pc.launch.yaml,
# sim_robot_pc.launch.yaml; not meant to be launched alone).
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: base_frame, default: "base", description: "robot base frame: every pose on the graph"}
- arg: {name: detect_timeout, default: "30.0", description: "s the executive waits for keypoint detection"}
- arg: {name: send_frames, default: "false", description: "true = the executive sends the frame to detect in with each request (perception reads no camera)"}
- arg: {name: watch_object, default: "false", description: "true = the executive watches the object until the tool touches it (the approach, the execution before contact) and re-plans when it moved"}
- node:
    pkg: kalm_bringup
    exec: kalm_executive
    name: kalm_executive
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/executive.yaml"}
    - {name: base_frame, value: "$(var base_frame)"}
    - {name: detect_timeout, value: "$(var detect_timeout)"}
    - {name: send_frames, value: "$(var send_frames)"}
    - {name: watch_object, value: "$(var watch_object)"}
    on_exit: shutdown
