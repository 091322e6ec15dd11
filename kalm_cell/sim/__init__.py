"""The MuJoCo Franka cell: five tasks, seeded randomisation, scripted experts, and the sim bridge's core.

Modules (cores unless marked): franka (the planner's URDF converted for MuJoCo), tasks (objects, placement,
success checks), scene (model assembly), randomization (everything random, drawn by seed), camera (intrinsics,
extrinsics, one-pass RGBD rendering), limits (the shared safety layer as the cell's trajectory check), cell
(SimCell: reset, step, execute, render), experts (scripted experts in the object frame, planner IK), bridge
(SimBridge: the stepping loop and its outputs), bridge_node (the ROS 2 node, thin adapter).
"""
