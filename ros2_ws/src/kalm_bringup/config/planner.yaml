# kalm_planner (kalm_planner/node.py): check-feasibility service kalm/check_feasibility.
# Every parameter is declared with a description: `ros2 param describe /kalm_planner <name>`.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/kalm_planner:
  ros__parameters:
    robot_variant: "fr3"              # joint limits: "fr3" or "panda"
    joint_names: [""]                 # [""] = the variant's names (fr3_joint1..7)
    base_frame: "base"                # robot base frame (the sim cell's world)
    planning_time_limit: 0.2          # s of RRT-Connect per candidate (a request's 0 means this)
    request_time_limit: 1.0           # s for all candidates of one request
    approach_padding: 0.01            # m clearance of the approach from table, boxes and depth scene
    keypoint_margin: 0.08             # m around each keypoint excluded from the approach's scene check
    robot_margin: 0.05                # m around the robot's own body removed from the depth scene
    scene_resolution: 0.02            # m octree leaf
    pixel_stride: 2                   # depth pixels: every 2nd row and column
    velocity_scale: 0.5               # fraction of the joint velocity limits used
    acceleration_scale: 0.5           # fraction of the joint acceleration limits used
    workspace_lower: [-0.3, -0.8, 0.005]
    workspace_upper: [1.0, 0.8, 1.2]
    table_center: [0.45, 0.0, -0.02]  # the sim cell's table, top at z = 0
    table_size: [1.3, 1.6, 0.04]
    obstacle_boxes: [0.0]             # [0.0] = none; else cx cy cz sx sy sz per box
