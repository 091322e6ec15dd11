# kalm_sim_bridge (kalm_cell/sim/bridge_node.py): the MuJoCo Franka cell on the real cell's topics.
# Every parameter is declared with a description: `ros2 param describe /sim_bridge <name>`.
# Keys match the node in any namespace (`/**/NAME`): a launch `namespace:=cell_a` moves the whole cell.
/**/sim_bridge:
  ros__parameters:
    task: "drawer-open"            # drawer-open, drawer-close, button-side, button-top, lever-pull
    seed: 0                        # scene seed at start-up (reset with kalm/sim/reset)
    robot_variant: "fr3"           # joint limits (and default joint names): "fr3" or "panda"
    joint_names: [""]              # [""] = the variant's names (fr3_joint1..7)
    real_time: true                # false = as fast as possible (stamps and /clock stay in simulation time)
    control_period: 0.01           # s of simulation per tick: /joint_states at 100 Hz
    camera_rate: 30.0              # Hz (simulation time) of 640x480 RGBD frames
    state_rate: 10.0               # Hz of kalm/sim/task_state, object pose and oracle keypoints
    wrist_camera: false            # also render wrist_camera/camera/... (costs a second render per frame)
    randomize_object: true         # object translation + yaw on the table per seed
    randomize_camera: true         # scene camera elevation [0, pi/2], azimuth [-pi/2, pi/2], distance [1.5, 2] m
    randomize_lighting: false
    depth_noise: false
    base_frame: "base"             # frame of every pose: the robot base (= the sim world)
    camera_frame: "camera_color_optical_frame"
    action_name: "kalm/execute_trajectory"
    client_lease: 0.3              # s without a heartbeat from a goal's client before the arm is brought to rest
    heartbeat_wait: 5.0            # s a goal waits for its client's first heartbeat (then aborted, unmoved)
