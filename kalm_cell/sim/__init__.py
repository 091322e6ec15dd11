"""The MuJoCo Franka cell: its registered tasks, seeded randomisation, scripted experts, and the sim bridge's core.

Modules (cores unless marked): franka (the planner's URDF converted for MuJoCo), tasks (the task registry:
objects, placement, success checks, each task's expert), scene (model assembly), randomization (everything random,
drawn by seed), camera (intrinsics, extrinsics, one-pass RGBD rendering), limits (the shared safety layer as the
cell's trajectory check), cell (SimCell: reset, step, execute, render), experts (planning a task's expert waypoints
with the planner's IK), expert_scripts (each task's waypoints in the object frame), bridge (SimBridge: the stepping
loop and its outputs), bridge_node (the ROS 2 node, thin adapter).
"""
