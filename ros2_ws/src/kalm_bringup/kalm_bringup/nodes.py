"""The graph's node executables: ROS name -> `module:function` of the thin node adapter.

setup.py turns this table into console scripts (installed under lib/kalm_bringup/, where `ros2 run` and
`kalm launch` look); add a line here when a package gains a node.
"""

NODES: dict[str, str] = {
    "kalm_heartbeat": "kalm_cell.heartbeat_node:main",
}
