# The distillation action server alone: kalm launch kalm_bringup distill.launch.yaml
# then call kalm/distill (un-namespaced: /kalm/distill) (kalm_msgs/action/Distill) with the task text and the demo bags.
launch:
- arg: {name: namespace, default: "", description: "cell namespace: every node and name of the cell under it; empty = none"}
- arg: {name: skills_root, default: "skills", description: "where skills go when a goal gives no output_dir"}
- node:
    pkg: kalm_bringup
    exec: kalm_distill
    name: kalm_distill
    namespace: "$(var namespace)"
    param:
    - {from: "$(find-pkg-share kalm_bringup)/config/perception.yaml"}
    - {name: skills_root, value: "$(var skills_root)"}
    on_exit: shutdown
