"""kalm_planner: Franka model, IK, collision world, RRT-Connect approach planning and candidate feasibility.

The core modules (description, ik, collision, planning, timing, feasibility) use numpy, Pinocchio, coal and OMPL
only; `node.py` adapts them to ROS 2.
"""
