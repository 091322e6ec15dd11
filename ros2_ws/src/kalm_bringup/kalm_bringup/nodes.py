"""The graph's node executables: ROS name -> `module:function` of the thin node adapter.

setup.py turns this table into console scripts (installed under lib/kalm_bringup/, where `ros2 run` and
`kalm launch` look); add a line here when a package gains a node.
"""

NODES: dict[str, str] = {
    "kalm_franka_bridge": "kalm_cell.franka.bridge_node:main",
    "kalm_executive": "kalm_cell.executive.node:main",
    "kalm_sim_bridge": "kalm_cell.sim.bridge_node:main",
    "kalm_planner": "kalm_planner.node:main",
    "kalm_perception": "kalm_perception.node:main",
    "kalm_distill": "kalm_perception.distill_node:main",
    "kalm_policy": "kalm_policy.node:main",
}
