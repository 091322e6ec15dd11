# The compute box of a two-PC cell (docs/robot.md, "Two PCs"): perception, policy, planner and distillation, on the
# GPU PC; the robot PC runs robot_pc.launch.yaml (or sim_robot_pc.launch.yaml) in the same namespace and domain.
#   ros2 launch kalm_bringup compute_box.launch.yaml skill_dir:=skills/drawer-open
# Both PCs set ROS_DOMAIN_ID alike and open discovery beyond localhost (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET).
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: skill_dir, description: "skill directory (kalm distill + kalm train), as this PC sees it"}
- arg: {name: skills_root, default: "skills", description: "where distilled skills go when a goal gives no output_dir"}
- arg: {name: base_frame, default: "base", description: "robot base frame: every pose on the graph"}
- arg: {name: camera_subscription, default: "false", description: "false = perception reads no camera: the robot PC's executive sends each frame to detect in (its send_frames:=true); true = perception reads the camera stream across the link"}
- node:
    pkg: kalm_bringup
    exec: kalm_perception
    name: kalm_perception
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/perception.yaml"}
    - {name: skill_dir, value: "$(var skill_dir)"}
    - {name: base_frame, value: "$(var base_frame)"}
    - {name: camera_subscription, value: "$(var camera_subscription)"}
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
- include:
    file: "$(find-pkg-share kalm_bringup)/launch/distill.launch.yaml"
    arg:
    - {name: namespace, value: "$(var namespace)"}
    - {name: skills_root, value: "$(var skills_root)"}
