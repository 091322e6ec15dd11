"""kalm_envs: the environments policies are benchmarked in, as task records (not inside a policy).

metaworld/ (Meta-World v3 worlds under the KALM paper's protocol: tasks.py, world.py, camera.py). An environment
imports only `kalm_msgs_py`, `kalm_runtime` and its own libraries; the benchmarks that join an environment with a
policy live on the top floor (kalm_cell).
"""
