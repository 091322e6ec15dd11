# kalm_perception (kalm_perception/node.py): detection service kalm/detect_keypoints, markers
# kalm/perception/markers, annotated image kalm/perception/annotated. kalm_distill (kalm_perception/distill_node.py):
# action kalm/distill. Every parameter is declared with a description: `ros2 param describe /kalm_perception <name>`.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/kalm_perception:
  ros__parameters:
    skill_dir: ""                     # skill written by `kalm distill` (empty: detection answers "no skill loaded")
    color_topic: "camera/camera/color/image_raw"
    depth_topic: "camera/camera/aligned_depth_to_color/image_raw"
    camera_info_topic: "camera/camera/color/camera_info"
    # camera_pose: [x, y, z, qx, qy, qz, qw]  # optical frame in base_frame, for a fixed camera whose pose no
    #                                        # bridge publishes on camera_pose_topic (unset: wait for the topic)
    base_frame: "base"                # robot base frame: of the keypoint positions
    camera_frame: "camera_color_optical_frame"  # its pose: base_frame -> it on tf_static, else camera_pose_topic
    sync_slop: 0.05                   # s between colour and depth stamps
    frame_wait: 10.0                  # s a detection waits for the camera's first frames and its pose
    camera_subscription: true         # false: read no camera; every request carries its frame (send_frames)
    vlm: "offline"                    # or openai:<model>: ask the VLM where the task object is in each view
    base_url: ""                      # OpenAI-compatible endpoint (empty: $OPENAI_BASE_URL); key in $OPENAI_API_KEY
    yaw_margin: 45.0                  # deg the object may turn beyond its yaws in the demos (negative: any yaw)
    position_margin: 0.15             # m it may stand beyond where it stood in the demos (negative: anywhere)
/**/kalm_distill:
  ros__parameters:
    skills_root: "skills"             # output when a goal gives a skill_name but no output_dir
    base_url: ""                      # OpenAI-compatible endpoint for vlm "openai:<model>" (key: $OPENAI_API_KEY)
