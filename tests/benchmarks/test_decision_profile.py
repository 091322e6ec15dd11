"""The decision profile's pieces: finding node processes, reading collapsed stacks, the stage table."""

from __future__ import annotations

import os
import subprocess
import sys
from collections import Counter

from benchmarks.decision_profile import hot_functions, node_processes, read_stacks, stage_table, thread_cpu


def test_node_processes_are_found_below_their_ancestor_by_their_node_remap():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)", "--ros-args", "-r",
                              "__node:=profiled"])
    try:
        assert node_processes(os.getpid()).get("profiled") == child.pid
        assert "profiled" not in node_processes(child.pid + 10**6)  # not below an unrelated process
    finally:
        child.kill()
        child.wait()


def test_thread_cpu_reads_every_thread_of_a_process():
    threads = thread_cpu(os.getpid())
    assert os.getpid() in threads and all(seconds >= 0 for _, seconds in threads.values())
    assert thread_cpu(2**22 + 1) == {}  # no such process: nothing, not an error


def test_collapsed_stacks_give_self_and_inclusive_time_of_our_code(tmp_path):
    path = tmp_path / "node.txt"
    path.write_text("main (/k/kalm_perception/node.py:10);detect (/k/kalm_perception/detect.py:5);fit (/icp.py:3) 30\n"
                    "main (/k/kalm_perception/node.py:11);_wait (/r/rclpy/executors.py:9) 10\n"
                    "main (/k/kalm_perception/node.py:10);detect (/k/kalm_perception/detect.py:6);fit (/icp.py:4) 5\n")
    stacks = read_stacks(path)
    assert sum(stacks.values()) == 45 and read_stacks(tmp_path / "missing.txt") == Counter()
    own, inclusive = hot_functions(stacks, top=5)
    assert own[0] == ("fit (icp.py)", 35) and ("_wait (executors.py)", 10) in own
    assert inclusive[0] == ("main (node.py)", 45) and ("detect (detect.py)", 35) in inclusive
    assert all("executors.py" not in name and "icp.py" not in name for name, _ in inclusive)  # ours only


def test_the_stage_table_has_medians_and_leaves_out_stages_a_trial_never_reached():
    trials = [{"stage_times": [0.2, 0.3, 0.1, 5.0]}, {"stage_times": [0.4, 0.1, 0.1, 4.0]},
              {"stage_times": [0.3, 0.0, 0.0, 0.0]}]  # failed after detection
    rows = stage_table(trials)
    assert "| detect | 0.300 | 0.380 | 3 |" in rows and "| sample | 0.200 | 0.280 | 2 |" in rows
    assert "| decision (detect + sample + feasibility) | 0.600 | 0.600 | 2 |" in rows
