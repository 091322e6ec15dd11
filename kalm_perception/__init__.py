"""kalm_perception: keypoint distillation (proposal + verification) and detection for KALM.

Pure cores (no rclpy, no message packages): `geometry` (RGBD frames, back-projection, clouds), `features`
(dense 2-D descriptors, FPFH, per-image cache), `correspondence` (the paper's per-pixel phi with the local group
check), `registration` (object-level yaw-only registration for wide baselines, a module per stage; entry points in
`registration.search`), `reference` (the reference object fused from the demos), `matching` (the wide-baseline
phi built on registration), `proposal` and `segmentation` (offline and foundation-model backends), `distill`
(Algorithm 1), `skill` (skill directory), `detect` (run-time detection), `demos` (rosbag2 input), `pipeline`
(demos on disk -> skill).
ROS adapters: `node` (/kalm/detect_keypoints) and `distill_node` (/kalm/distill).
"""
