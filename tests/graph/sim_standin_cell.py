"""A sim cell whose perception and policy are stand-ins (tests.kalm_cell.executive.standins: four keypoints around
(0.5, 0, 0.2), straight descents onto them, well clear of the drawer), with the MuJoCo sim bridge (drawer-open), the
real planner and executive, every node its own process; and the `CellClient` that `kalm run` uses, in the graph's
domain. Shared by the trial-reason and re-plan graph tests."""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterator
from pathlib import Path

from tests.processes import node_command, running_graph

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "ros2_ws" / "src" / "kalm_bringup" / "config"
STANDINS = [sys.executable, "-m", "tests.kalm_cell.executive.standins"]
SERVICES = ["/kalm/detect_keypoints", "/kalm/sample_trajectories", "/kalm/check_feasibility", "/kalm/sim/reset",
            "/kalm/sim/perturb_object", "/kalm/execute_trajectory/_action/send_goal",
            "/kalm/run_skill/_action/send_goal"]


def commands(seed: int, perception: tuple[str, ...] = (), executive: tuple[str, ...] = (),
             planner: tuple[str, ...] = ()) -> dict[str, list]:
    """The graph's commands; `perception` / `executive` / `planner`: more `-p NAME:=VALUE` arguments for those."""
    return {
        # real time (a sim run flat out takes a core), few camera frames: nothing here reads them
        "sim_bridge": node_command("kalm_sim_bridge", "--params-file", CONFIG / "sim_bridge.yaml",
                                   "-p", "task:=drawer-open", "-p", f"seed:={seed}", "-p", "camera_rate:=1.0"),
        "perception": [*STANDINS, "perception", "--ros-args", *perception],
        "policy": [*STANDINS, "policy"],
        "planner": node_command("kalm_planner", "--params-file", CONFIG / "planner.yaml",
                                "-p", "request_time_limit:=5.0", *planner),
        "executive": node_command("kalm_executive", "--params-file", CONFIG / "executive.yaml",
                                  "-p", "candidates:=4", "-p", "feasibility_timeout:=30.0", *executive),
    }


@contextlib.contextmanager
def sim_standin_cell(domain: int, client_name: str, seed: int, perception: tuple[str, ...] = (),
                     executive: tuple[str, ...] = (), planner: tuple[str, ...] = ()) -> Iterator[tuple[object, dict]]:
    """(CellClient, processes) of the running graph; everything stopped (and checked) on exit."""
    from kalm_cell.cell_client import CellClient

    previous = os.environ.get("ROS_DOMAIN_ID")
    os.environ["ROS_DOMAIN_ID"] = str(domain)  # the client's context reads it
    try:
        with running_graph(domain, commands(seed, perception, executive, planner), SERVICES, timeout=120.0,
                           stop_timeout=20.0) as processes, CellClient(client_name) as client:
            client.wait_for_graph(timeout=60.0)
            yield client, processes
    finally:
        os.environ["ROS_DOMAIN_ID"] = previous or ""
