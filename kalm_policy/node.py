"""kalm_policy: serves kalm/sample_trajectories (kalm_msgs/srv/SampleTrajectories) for a loaded skill.

Loads SKILL_DIR/policy/checkpoint.pt at start (weights only; a missing, unsafe or incompatible checkpoint, or one
trained for another keypoint set than SKILL_DIR/keypoints.npz, stops the node with one line saying why). A
request's keypoints are matched to the skill's by id (ids missing from the request, or sent with found = false, are
treated as not detected); they must be in `base_frame`, found ones near the cell's workspace box (`workspace_lower`
/ `workspace_upper`, as the planner's), and the candidates come back in it, best first. Bad requests are answered
with success = false and a message naming the problem.
"""

from __future__ import annotations

import json
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np
from rclpy.node import Node

from kalm_msgs.srv import SampleTrajectories
from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.kalm_types import KeypointSet, TrajectoryCandidate, candidates_to_msg, msg_to_keypoint_set
from kalm_planner.workspace import workspace_parameters
from kalm_policy.config import PolicyError
from kalm_policy.registry import load_policy
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node


def keypoint_arrays(keypoints: KeypointSet, count: int, feature_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions (K, 3), features (K, F) and found (K,) indexed by keypoint id."""
    positions = np.full((count, 3), np.nan)
    features = np.zeros((count, feature_dim), np.float32)
    found = np.zeros(count, bool)
    for keypoint in keypoints.keypoints:
        if not 0 <= keypoint.id < count:
            raise PolicyError(f"keypoint id {keypoint.id} is outside the skill's ids 0..{count - 1}")
        if found[keypoint.id]:
            raise PolicyError(f"keypoint id {keypoint.id} appears twice")
        if keypoint.found:
            positions[keypoint.id], found[keypoint.id] = keypoint.position, True
            if feature_dim:
                if keypoint.feature.size != feature_dim:
                    raise PolicyError(f"keypoint {keypoint.id}: feature has {keypoint.feature.size} values, the "
                                      f"policy was trained on {feature_dim}")
                features[keypoint.id] = keypoint.feature
    return positions, features, found


def skill_name(skill_dir: Path) -> str:
    """The name distillation gave the skill (SKILL_DIR/skill.json), else the directory's name."""
    try:
        name = json.loads((skill_dir / "skill.json").read_text()).get("name")
    except (OSError, ValueError, AttributeError):
        name = None
    return str(name) if name else skill_dir.resolve().name


class PolicyNode(Node):
    def __init__(self, **kwargs) -> None:
        super().__init__("kalm_policy", **kwargs)
        p = partial(declare, self)
        skill_dir = p("skill_dir", "", "skill directory with policy/checkpoint.pt (`kalm train`)")
        skill = p("skill", "", "skill name requests must carry ('' = skill.json's name, else the skill directory's "
                               "name)")
        self.frame = p("base_frame", graph_names.BASE_FRAME,
                       "robot base frame: frame of request keypoints and of the candidates")
        self.workspace = workspace_parameters(p)  # the planner's box: found keypoints beyond it are refused
        p("num_samples", 16, "candidates per request when the request says 0", dynamic=True)
        p("max_samples", 64, "refuse requests for more candidates than this", dynamic=True)
        p("sampling_steps", 0, "DDIM steps (0 = the checkpoint's config)", dynamic=True)
        device = p("device", "auto", "torch device for sampling: auto (CUDA when present), cpu, cuda or cuda:N")
        service = p("service", graph_names.SAMPLE_TRAJECTORIES, "service name to serve")
        if not skill_dir:
            raise PolicyError("parameter 'skill_dir' is empty: give the skill directory trained with `kalm train`")
        self.policy = load_policy(Path(skill_dir))
        try:
            self.policy.to_device(device)
        except ValueError as exc:
            raise PolicyError(f"parameter 'device': {exc}") from None
        self.skill = skill or skill_name(Path(skill_dir))
        self.create_service(SampleTrajectories, service, self._sample)
        self.get_logger().info(f"skill '{self.skill}': {self.policy.keypoint_count} keypoints, frame "
                               f"{self.policy.config.frame_mode}, {self.policy.config.sampling_steps} DDIM steps on "
                               f"{self.policy.device}")

    def _sample(self, request: SampleTrajectories.Request, response: SampleTrajectories.Response):
        started = time.perf_counter()
        try:
            candidates = self._candidates(request)
        except (PolicyError, MessageFormatError) as exc:
            response.success, response.message = False, str(exc)
            return response
        sampled = time.perf_counter()
        response.candidates = candidates_to_msg(candidates, self.frame, request.keypoints.header.stamp)
        response.sampling_time = time.perf_counter() - started
        response.success = True
        encode = response.sampling_time - (sampled - started)
        response.message = (f"{len(candidates)} candidates for skill '{self.skill}' "
                            f"(ms: sample {(sampled - started) * 1e3:.0f}, encode {encode * 1e3:.0f})")
        self.get_logger().info(response.message)
        return response

    def _candidates(self, request: SampleTrajectories.Request) -> list[TrajectoryCandidate]:
        keypoints = msg_to_keypoint_set(request.keypoints)
        if keypoints.skill and keypoints.skill != self.skill:
            raise PolicyError(f"request is for skill '{keypoints.skill}', this node serves '{self.skill}'")
        if keypoints.frame_id != self.frame:
            raise PolicyError(f"keypoints are in frame '{keypoints.frame_id}', expected '{self.frame}' (base_frame)")
        count = int(request.num_samples) or int(self.get_parameter("num_samples").value)
        if count > int(self.get_parameter("max_samples").value):
            raise PolicyError(f"num_samples {count} exceeds max_samples {self.get_parameter('max_samples').value}")
        positions, features, found = keypoint_arrays(keypoints, self.policy.keypoint_count, self.policy.feature_dim)
        outside = self.workspace.keypoint_outside(positions, found)  # index = keypoint id
        if outside:
            raise PolicyError(f"keypoints: {outside}")
        steps = int(self.get_parameter("sampling_steps").value) or None
        sampled = self.policy.sample(positions, features, found, count=count,
                                     seed=int(request.seed) if request.seed >= 0 else None, steps=steps)
        return [TrajectoryCandidate(poses, gripper, float(score), self.frame)
                for poses, gripper, score in zip(sampled.poses, sampled.gripper, sampled.scores, strict=True)]


def main() -> int:
    try:
        return run_node(PolicyNode)
    except PolicyError as exc:  # no checkpoint, incompatible checkpoint, empty skill_dir: one line, no traceback
        print(f"kalm_policy: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
