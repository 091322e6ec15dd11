"""kalm_runtime: the ground floor every KALM package stands on.

Compute settings (threads, BLAS, `parallel_map`), the node runtime (`run_node`, spin thread, shutdown order),
QoS profiles, the graph's default names, the action client and idempotent service call, and error types. It
imports nothing of ours but `kalm_msgs_py`; the cores (`kalm_perception`, `kalm_policy`, `kalm_planner`) and the
cell (`kalm_cell`) import it.
"""
