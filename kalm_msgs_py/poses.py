"""geometry_msgs Pose / PoseArray / nav_msgs Path <-> 4x4 homogeneous matrices."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.stamps import make_header

RIGID_TOLERANCE = 1e-6


def pose_to_matrix(pose: Any, field: str = "pose") -> np.ndarray:
    p, q = pose.position, pose.orientation
    quaternion = np.array([q.x, q.y, q.z, q.w], dtype=float)
    translation = np.array([p.x, p.y, p.z], dtype=float)
    if not (np.all(np.isfinite(quaternion)) and np.all(np.isfinite(translation))):
        raise MessageFormatError(field, "contains NaN or inf")
    norm = np.linalg.norm(quaternion)
    if abs(norm - 1.0) > 1e-3:
        raise MessageFormatError(f"{field}.orientation", f"quaternion norm {norm:.6f} is not 1")
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(quaternion / norm).as_matrix()
    matrix[:3, 3] = translation
    return matrix


def check_rigid(matrix: np.ndarray, field: str = "matrix") -> np.ndarray:
    matrix = np.asarray(matrix, dtype=float)
    if matrix.shape != (4, 4):
        raise MessageFormatError(field, f"expected a 4x4 matrix, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise MessageFormatError(field, "contains NaN or inf")
    rotation = matrix[:3, :3]
    if (np.abs(rotation @ rotation.T - np.eye(3)).max() > RIGID_TOLERANCE or np.linalg.det(rotation) < 0
            or np.abs(matrix[3] - [0, 0, 0, 1]).max() > RIGID_TOLERANCE):
        raise MessageFormatError(field, "is not a rigid transform (rotation not orthonormal or last row not 0001)")
    return matrix


def matrix_to_pose(matrix: np.ndarray, field: str = "matrix") -> Any:
    from geometry_msgs.msg import Point, Pose, Quaternion

    matrix = check_rigid(matrix, field)
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    t = matrix[:3, 3]
    return Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def poses_to_matrices(poses: Any, field: str = "poses") -> np.ndarray:
    return np.stack([pose_to_matrix(p, f"{field}[{i}]") for i, p in enumerate(poses)]) if len(poses) else \
        np.zeros((0, 4, 4))


def pose_array_to_matrices(msg: Any) -> np.ndarray:
    return poses_to_matrices(msg.poses, "pose_array.poses")


def matrices_to_pose_array(matrices: np.ndarray, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    from geometry_msgs.msg import PoseArray

    return PoseArray(header=make_header(frame_id, stamp),
                     poses=[matrix_to_pose(m, f"matrices[{i}]") for i, m in enumerate(np.asarray(matrices))])


def path_to_matrices(msg: Any) -> np.ndarray:
    return poses_to_matrices([s.pose for s in msg.poses], "path.poses")


def matrices_to_path(matrices: np.ndarray, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    header = make_header(frame_id, stamp)
    stamped = [PoseStamped(header=header, pose=matrix_to_pose(m, f"matrices[{i}]"))
               for i, m in enumerate(np.asarray(matrices))]
    return Path(header=header, poses=stamped)
