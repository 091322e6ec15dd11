"""A bridge added the way docs/architecture.md says ("Adding a robot bridge"): one module on the shared base.

It moves nothing: it answers each trajectory from its gripper values, so the test can drive every end of a goal.
gripper [-1] raises inside run_trajectory, [-2] returns a failure without a reason, [-3] "moves" for up to 30 s,
stopping as the base's `stop_requested` says (cancel, lost lease, shutdown), anything else succeeds.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node

from kalm_cell.bridge_common import Outcome, TrajectoryBridge
from kalm_msgs_py.joints import data_to_joint_state
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node


class ThrowawayBridge(TrajectoryBridge, Node):
    def __init__(self) -> None:
        super().__init__("throwaway_bridge")
        self.label = str(declare(self, "label", "none", "text echoed in every success message"))
        self.last: np.ndarray | None = None
        self.serve_trajectories(graph_names.EXECUTE_TRAJECTORY)

    def run_trajectory(self, goal_handle, trajectory, gripper) -> Outcome:
        if gripper.size and gripper[0] == -1:
            raise RuntimeError("fault injected by the test")
        if gripper.size and gripper[0] == -2:
            return Outcome("aborted", "")
        if gripper.size and gripper[0] == -3:
            return self._move_until_stopped(goal_handle)
        self.last = trajectory.positions[-1]
        return Outcome("succeeded", f"executed by {self.label}", len(trajectory.times))

    def _move_until_stopped(self, goal_handle) -> Outcome:
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline:
            if (stop := self.stop_requested(goal_handle)) is not None:
                return Outcome(stop.status, f"{stop.reason}: stopped")  # a real bridge stops its arm here
            time.sleep(0.01)
        return Outcome("succeeded", "moved for 30 s")

    def final_joint_state(self):
        return None if self.last is None else data_to_joint_state([f"j{i}" for i in range(len(self.last))],
                                                                  self.last)


def main() -> int:
    return run_node(ThrowawayBridge)


if __name__ == "__main__":
    raise SystemExit(main())
