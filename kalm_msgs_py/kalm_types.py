"""kalm_msgs types <-> dataclasses with numpy fields (what the cores use)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.poses import matrices_to_poses, poses_to_matrices
from kalm_msgs_py.stamps import make_header, time_to_seconds


@dataclass
class Keypoint:
    id: int
    position: np.ndarray  # (3,) metres
    feature: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # (F,)
    score: float = 1.0
    pixel: tuple[int, int] = (-1, -1)  # (u, v); (-1, -1) unknown
    found: bool = True


@dataclass
class KeypointSet:
    skill: str
    keypoints: list[Keypoint]
    frame_id: str = "base"
    camera_frame: str = ""
    stamp: float = 0.0

    def positions(self) -> np.ndarray:
        return np.array([k.position for k in self.keypoints], dtype=float).reshape(-1, 3)

    def features(self) -> np.ndarray:
        return np.array([k.feature for k in self.keypoints], dtype=np.float32).reshape(len(self.keypoints), -1)


@dataclass
class TrajectoryCandidate:
    poses: np.ndarray  # (H, 4, 4) tool poses
    gripper: np.ndarray  # (H,) in [0 closed, 1 open]
    score: float = 0.0
    frame_id: str = "base"


def keypoint_to_msg(keypoint: Keypoint) -> Any:
    from geometry_msgs.msg import Point

    from kalm_msgs.msg import Keypoint as KeypointMsg

    position = np.asarray(keypoint.position, dtype=float)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise MessageFormatError(f"keypoints[{keypoint.id}].position", f"must be 3 finite values, got {position}")
    return KeypointMsg(id=int(keypoint.id), position=Point(x=position[0], y=position[1], z=position[2]),
                       feature=np.asarray(keypoint.feature, dtype=np.float32).ravel().tolist(),
                       score=float(keypoint.score), pixel_u=int(keypoint.pixel[0]), pixel_v=int(keypoint.pixel[1]),
                       found=bool(keypoint.found))


def msg_to_keypoint(msg: Any, field_name: str = "keypoint") -> Keypoint:
    position = np.array([msg.position.x, msg.position.y, msg.position.z], dtype=float)
    if msg.found and not np.all(np.isfinite(position)):
        raise MessageFormatError(f"{field_name}.position", "contains NaN or inf")
    return Keypoint(id=int(msg.id), position=position, feature=np.asarray(msg.feature, dtype=np.float32),
                    score=float(msg.score), pixel=(int(msg.pixel_u), int(msg.pixel_v)), found=bool(msg.found))


def keypoint_set_to_msg(keypoints: KeypointSet) -> Any:
    from kalm_msgs.msg import KeypointSet as KeypointSetMsg

    return KeypointSetMsg(header=make_header(keypoints.frame_id, keypoints.stamp), skill=keypoints.skill,
                          camera_frame=keypoints.camera_frame,
                          keypoints=[keypoint_to_msg(k) for k in keypoints.keypoints])


def msg_to_keypoint_set(msg: Any) -> KeypointSet:
    return KeypointSet(skill=str(msg.skill), frame_id=str(msg.header.frame_id), camera_frame=str(msg.camera_frame),
                       stamp=time_to_seconds(msg.header.stamp),
                       keypoints=[msg_to_keypoint(k, f"keypoints[{i}]") for i, k in enumerate(msg.keypoints)])


def candidate_to_msg(candidate: TrajectoryCandidate, stamp: float | Any = 0.0) -> Any:
    from kalm_msgs.msg import TrajectoryCandidate as CandidateMsg

    poses = np.asarray(candidate.poses, dtype=float)
    gripper = np.asarray(candidate.gripper, dtype=float).ravel()
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise MessageFormatError("candidate.poses", f"expected (H, 4, 4), got {poses.shape}")
    if gripper.shape != (poses.shape[0],):
        raise MessageFormatError("candidate.gripper", f"{gripper.size} values for {poses.shape[0]} poses")
    return CandidateMsg(header=make_header(candidate.frame_id, stamp), score=float(candidate.score),
                        poses=matrices_to_poses(poses, "candidate.poses"),
                        gripper=gripper.astype(np.float32).tolist())


def msg_to_candidate(msg: Any, field_name: str = "candidate") -> TrajectoryCandidate:
    poses = poses_to_matrices(msg.poses, f"{field_name}.poses")
    gripper = np.asarray(msg.gripper, dtype=float)
    if gripper.shape != (poses.shape[0],):
        raise MessageFormatError(f"{field_name}.gripper", f"{gripper.size} values for {poses.shape[0]} poses")
    return TrajectoryCandidate(poses=poses, gripper=gripper, score=float(msg.score),
                               frame_id=str(msg.header.frame_id))


def candidates_to_msg(candidates: list[TrajectoryCandidate], frame_id: str = "base",
                      stamp: float | Any = 0.0) -> Any:
    from kalm_msgs.msg import TrajectoryCandidateList

    return TrajectoryCandidateList(header=make_header(frame_id, stamp),
                                   candidates=[candidate_to_msg(c, stamp) for c in candidates])


def msg_to_candidates(msg: Any) -> list[TrajectoryCandidate]:
    return [msg_to_candidate(c, f"candidates[{i}]") for i, c in enumerate(msg.candidates)]
