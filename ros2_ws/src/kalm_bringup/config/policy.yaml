# kalm_policy (kalm_policy/node.py): sample-trajectories service kalm/sample_trajectories for one skill.
# Every parameter is declared with a description: `ros2 param describe /kalm_policy <name>`.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/kalm_policy:
  ros__parameters:
    skill_dir: ""                         # skill directory trained with `kalm train` (policy/checkpoint.pt)
    skill: ""                             # "" = SKILL_DIR/skill.json name (else the dir name); other skills refused
    base_frame: "base"                    # robot base frame: of the request keypoints and the returned candidates
    num_samples: 16                       # candidates when a request asks for 0
    max_samples: 64                       # refuse larger requests
    sampling_steps: 0                     # DDIM steps; 0 = the checkpoint's config (8)
    service: "kalm/sample_trajectories"
