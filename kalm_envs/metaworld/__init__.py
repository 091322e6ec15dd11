"""Meta-World v3 worlds under the KALM paper's protocol (random object pose and camera, oracle keypoints,
rotation-aware scripted experts, mocap execution of end-effector trajectories). Needs mujoco + metaworld."""
