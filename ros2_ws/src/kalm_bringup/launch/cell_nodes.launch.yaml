# The method's nodes, shared by the simulated and the real cell: perception, policy, planner, executive.
# Included by sim_cell.launch.yaml and robot_cell.launch.yaml (not meant to be launched alone).
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: skill_dir, description: "skill directory (kalm distill + kalm train)"}
- arg: {name: base_frame, default: "base", description: "robot base frame: every pose on the graph"}
- arg: {name: detect_timeout, default: "30.0", description: "s the executive waits for keypoint detection"}
- arg: {name: watch_object, default: "false", description: "true = the executive watches the object until the tool touches it (the approach, the execution before contact) and re-plans when it moved"}
- node:
    pkg: kalm_bringup
    exec: kalm_perception
    name: kalm_perception
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/perception.yaml"}
    - {name: skill_dir, value: "$(var skill_dir)"}
    - {name: base_frame, value: "$(var base_frame)"}
    on_exit: shutdown
- node:
    pkg: kalm_bringup
    exec: kalm_policy
    name: kalm_policy
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/policy.yaml"}
    - {name: skill_dir, value: "$(var skill_dir)"}
    - {name: base_frame, value: "$(var base_frame)"}
    on_exit: shutdown
- node:
    pkg: kalm_bringup
    exec: kalm_planner
    name: kalm_planner
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/planner.yaml"}
    - {name: base_frame, value: "$(var base_frame)"}
    on_exit: shutdown
- node:
    pkg: kalm_bringup
    exec: kalm_executive
    name: kalm_executive
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/executive.yaml"}
    - {name: base_frame, value: "$(var base_frame)"}
    - {name: detect_timeout, value: "$(var detect_timeout)"}
    - {name: watch_object, value: "$(var watch_object)"}
    on_exit: shutdown
