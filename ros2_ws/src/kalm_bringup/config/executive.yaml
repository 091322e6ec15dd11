# kalm_executive (kalm_cell/executive/node.py): kalm/run_skill, the only node that commands motion.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/kalm_executive:
  ros__parameters:
    candidates: 16                 # trajectories sampled per trial
    min_keypoints: 3               # found keypoints needed to run
    detect_timeout: 5.0            # s per stage
    sample_timeout: 5.0
    feasibility_timeout: 10.0
    motion_margin: 10.0            # s beyond a trajectory's own duration before motion is stopped
    planning_time_limit: 0.0       # s per candidate; 0 = the planner's default
    service_wait: 15.0             # s to wait for the other nodes' services to appear (apart from the stage limits)
    watch_object: false            # true: detect again until the tool touches the object, re-plan when it moved
    watch_period: 0.3              # s between those re-detections
    watch_contact: 0.05            # m from the tool to a keypoint where the execution stops being watched
    tool_pose_topic: "franka_robot_state_broadcaster/current_pose"  # the tool pose (base frame), read while watching
    tool_pose_frame: ""            # its frame if not base_frame but coincident with it (franka_ros2: the URDF root)
    watch_move: 0.02               # m the keypoints may move, and
    watch_turn: 5.0                # deg they may turn, before the trial re-plans
    max_replans: 2                 # then the trial gives up, naming why
    watch_timeout: 2.0             # s for one re-detection (a slower answer is ignored)
    watch_verify_period: 0.1       # s between placement checks (perception's verify_keypoints, depth only); 0: none
    watch_verify_timeout: 0.5      # s for one placement check
    watch_verify_confirm: 3        # "moved" checks in a row that re-plan the approach without a re-detection
    send_frames: false             # true: read the camera here and send the frame to detect in with the request
    # with send_frames, the camera as perception reads it (perception.yaml's keys: color_topic, depth_topic,
    # camera_info_topic, camera_frame, camera_pose, sync_slop, frame_wait, image_reliability)
    color_topic: "camera/camera/color/image_raw"
    depth_topic: "camera/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: "camera/camera/color/camera_info"
    camera_frame: "camera_color_optical_frame"
