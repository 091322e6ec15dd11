"""Stand-in perception and policy nodes for executive tests (`python -m tests.kalm_cell.executive.standins ROLE`).

perception: serves kalm/detect_keypoints with four fixed keypoints of skill `test-skill` around (0.5, 0, 0.2) in
`base`;
`~/bad_scene` (SetBool) makes its answers carry a depth frame whose size disagrees with its camera_info; with
`require_frame:=true` it refuses a request that carries no frame (`use_latest`), as a perception node that reads no
camera does. With `follow_object:=true` the keypoints move rigidly with the sim object (kalm/sim/object_pose, as
first seen); `~/occluded` (SetBool): after the next answer, every answer finds only 2 of the 4 (an arm in the way).
policy: serves kalm/sample_trajectories with straight descents onto the keypoint centroid, tool pointing down;
`~/reachable` (SetBool) switches to candidates 3 m away that no Franka can reach.
Both take a parameter `delay` (s before each answer, default 0), so a test can catch a trial inside their stage;
the wait ends when the node stops.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import CameraInfo, Image
from std_srvs.srv import SetBool

from kalm_msgs.srv import DetectKeypoints, SampleTrajectories
from kalm_msgs_py.kalm_types import (
    Keypoint,
    KeypointSet,
    TrajectoryCandidate,
    candidates_to_msg,
    keypoint_set_to_msg,
    msg_to_keypoint_set,
)
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node

SKILL = "test-skill"
CENTRE = np.array([0.5, 0.0, 0.2])
TOOL_DOWN = np.diag([1.0, -1.0, -1.0])


class Delayed(Node):
    """A node whose answers wait `delay` s (reentrant callbacks: its switches answer meanwhile)."""

    def __init__(self, name: str) -> None:
        super().__init__(name)
        self.delay = declare(self, "delay", 0.0, "s before each answer")
        self.group = ReentrantCallbackGroup()
        self._stopping = threading.Event()

    def wait(self) -> None:
        self._stopping.wait(self.delay)

    def destroy_node(self) -> None:
        self._stopping.set()
        super().destroy_node()


class StandInPerception(Delayed):
    def __init__(self) -> None:
        super().__init__("standin_perception")
        self.bad_scene = False
        self.require_frame = declare(self, "require_frame", False, "refuse requests that carry no frame")
        self.create_service(DetectKeypoints, graph_names.DETECT_KEYPOINTS, self._detect, callback_group=self.group)
        self.create_service(SetBool, "~/bad_scene", self._set_bad_scene, callback_group=self.group)
        self.create_service(SetBool, "~/occluded", self._set_occluded, callback_group=self.group)
        self.occluded_after: int | None = None  # answers still whole before the occlusion starts
        self._object: np.ndarray | None = None  # the sim object's pose now
        self._object_first: np.ndarray | None = None
        if declare(self, "follow_object", False, "keypoints move with the sim object (kalm/sim/object_pose)"):
            from geometry_msgs.msg import PoseStamped

            from kalm_msgs_py.poses import pose_to_matrix

            def on_pose(msg) -> None:
                self._object = pose_to_matrix(msg.pose)
                if self._object_first is None:
                    self._object_first = self._object

            self.create_subscription(PoseStamped, graph_names.SIM_OBJECT_POSE, on_pose, 10, callback_group=self.group)

    def _set_occluded(self, request, response):
        self.occluded_after = 1 if request.data else None
        response.success = True
        return response

    def _positions(self) -> np.ndarray:
        offsets = np.array([[0.03, 0, 0], [-0.03, 0, 0], [0, 0.03, 0], [0, -0.03, 0]])
        points = CENTRE + offsets
        if self._object is None or self._object_first is None:
            return points
        moved = self._object @ np.linalg.inv(self._object_first)
        return points @ moved[:3, :3].T + moved[:3, 3]

    def _set_bad_scene(self, request, response):
        self.bad_scene = request.data
        response.success = True
        return response

    def _detect(self, request, response):
        self.wait()
        if self.require_frame and (request.use_latest or not len(request.color.data) or not len(request.depth.data)):
            response.success, response.message = False, "no frame in the request (this node reads no camera)"
            return response
        found = [True] * 4
        if self.occluded_after is not None:
            if self.occluded_after == 0:
                found = [True, True, False, False]
            self.occluded_after = max(0, self.occluded_after - 1)
        keypoints = KeypointSet(SKILL, [Keypoint(i, p, score=0.9, found=f)
                                        for i, (p, f) in enumerate(zip(self._positions(), found, strict=True))],
                                frame_id=graph_names.BASE_FRAME)
        response.keypoints = keypoint_set_to_msg(keypoints)
        if self.bad_scene:
            response.depth = Image(height=6, width=8, encoding="32FC1", step=32, data=bytes(6 * 32))
            response.camera_info = CameraInfo(width=640, height=480, k=[500.0, 0, 320, 0, 500, 240, 0, 0, 1])
        response.success = True
        return response


class StandInPolicy(Delayed):
    def __init__(self) -> None:
        super().__init__("standin_policy")
        self.reachable = True
        self.create_service(SampleTrajectories, graph_names.SAMPLE_TRAJECTORIES, self._sample,
                            callback_group=self.group)
        self.create_service(SetBool, "~/reachable", self._set_reachable, callback_group=self.group)

    def _set_reachable(self, request, response):
        self.reachable = request.data
        response.success = True
        return response

    def _sample(self, request, response):
        self.wait()
        keypoints = msg_to_keypoint_set(request.keypoints)
        centre = keypoints.positions().mean(axis=0) + (0 if self.reachable else np.array([3.0, 0, 0]))
        candidates = []
        for i in range(request.num_samples or 4):
            poses = np.tile(np.eye(4), (48, 1, 1))
            poses[:, :3, :3] = TOOL_DOWN
            poses[:, :3, 3] = centre + np.linspace([0, 0.01 * i, 0.15], [0, 0.01 * i, 0.02], 48)
            candidates.append(TrajectoryCandidate(poses, np.linspace(1, 0, 48), 1.0 - 0.01 * i, keypoints.frame_id))
        response.candidates = candidates_to_msg(candidates, keypoints.frame_id)
        response.success = True
        return response


def main() -> int:
    role = sys.argv[1]
    node_class = {"perception": StandInPerception, "policy": StandInPolicy}[role]
    return run_node(node_class, args=[sys.argv[0], *sys.argv[2:]])


if __name__ == "__main__":
    raise SystemExit(main())
