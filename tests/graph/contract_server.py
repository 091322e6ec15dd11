"""A stand-in server process for the kalm_msgs contract tests (run as `python -m tests.graph.contract_server`).

Serves /kalm/sample_trajectories (candidates = straight lines descending onto the keypoint centroid, so the
client can check the payload) and /kalm/distill (four stages of feedback, honours cancel).
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from kalm_msgs.action import Distill
from kalm_msgs.srv import SampleTrajectories
from kalm_msgs_py.kalm_types import TrajectoryCandidate, candidates_to_msg, msg_to_keypoint_set
from kalm_runtime.node_runtime import run_node

STAGES = ("load_demos", "propose", "verify", "write")


class ContractServer(Node):
    def __init__(self) -> None:
        super().__init__("contract_server")
        group = ReentrantCallbackGroup()
        self.create_service(SampleTrajectories, "/kalm/sample_trajectories", self._sample, callback_group=group)
        self._distill = ActionServer(self, Distill, "/kalm/distill", execute_callback=self._run_distill,
                                     cancel_callback=lambda _: CancelResponse.ACCEPT, callback_group=group)

    def _sample(self, request: SampleTrajectories.Request, response: SampleTrajectories.Response):
        keypoints = msg_to_keypoint_set(request.keypoints)
        centroid = keypoints.positions().mean(axis=0)
        candidates = []
        for i in range(request.num_samples or 4):
            poses = np.tile(np.eye(4), (48, 1, 1))
            poses[:, :3, 3] = centroid + np.linspace([0, 0, 0.3 + 0.01 * i], [0, 0, 0], 48)
            candidates.append(TrajectoryCandidate(poses, np.linspace(1, 0, 48), score=1.0 - 0.1 * i,
                                                  frame_id=keypoints.frame_id))
        response.candidates = candidates_to_msg(candidates, keypoints.frame_id)
        response.success = True
        response.message = f"{len(candidates)} candidates for skill '{keypoints.skill}'"
        return response

    def _run_distill(self, goal_handle):
        result = Distill.Result()
        for index, stage in enumerate(STAGES):
            if goal_handle.is_cancel_requested:
                goal_handle.canceled()
                result.message = f"cancelled during {stage}"
                return result
            goal_handle.publish_feedback(Distill.Feedback(stage=stage, progress=(index + 1) / len(STAGES),
                                                          detail=f"{len(goal_handle.request.demo_paths)} demos"))
            time.sleep(0.3)
        goal_handle.succeed()
        result.success = True
        result.skill_dir = f"skills/{goal_handle.request.skill_name}"
        result.num_keypoints = 8
        return result


def main() -> int:
    return run_node(ContractServer)


if __name__ == "__main__":
    raise SystemExit(main())
