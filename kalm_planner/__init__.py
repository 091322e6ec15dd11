"""kalm_planner: Franka model, IK, collision world, RRT-Connect approach planning and candidate feasibility.

The core modules (description, ik, collision, planning, timing, safety, feasibility) use numpy, Pinocchio, coal,
OMPL and toppra only; `safety.py` is the one definition of what the bridges accept (kalm_cell.safety uses it);
`node.py` adapts them to ROS 2.
"""
