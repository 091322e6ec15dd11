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


def xyz_quaternion_to_matrix(values: Any, field: str = "pose") -> np.ndarray:
    """4x4 pose of `x y z qx qy qz qw` (a parameter or a command-line option; the quaternion is normalised)."""
    values = np.asarray(values, dtype=float).ravel()
    if values.shape != (7,) or not np.all(np.isfinite(values)) or np.linalg.norm(values[3:]) < 1e-6:
        raise MessageFormatError(field, f"expected x y z qx qy qz qw (7 finite numbers, a non-zero quaternion), "
                                        f"got {values.tolist()}")
    matrix = np.eye(4)
    matrix[:3, :3] = Rotation.from_quat(values[3:] / np.linalg.norm(values[3:])).as_matrix()
    matrix[:3, 3] = values[:3]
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


def check_rigid_many(matrices: np.ndarray, field: str = "matrices") -> np.ndarray:
    """check_rigid for an (N, 4, 4) stack at once; the error names the first bad one as field[i]."""
    matrices = np.asarray(matrices, dtype=float)
    if matrices.ndim != 3 or matrices.shape[1:] != (4, 4):
        raise MessageFormatError(field, f"expected (N, 4, 4) matrices, got shape {matrices.shape}")
    rotations = matrices[:, :3, :3]
    with np.errstate(invalid="ignore"):
        bad = (~np.isfinite(matrices).all(axis=(1, 2))
               | (np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2)) > RIGID_TOLERANCE)
               | (np.linalg.det(np.nan_to_num(rotations)) < 0)
               | (np.abs(matrices[:, 3] - [0, 0, 0, 1]).max(axis=1) > RIGID_TOLERANCE))
    if bad.any():
        first = int(np.argmax(bad))
        check_rigid(matrices[first], f"{field}[{first}]")  # raises with the precise reason
    return matrices


def matrix_to_pose(matrix: np.ndarray, field: str = "matrix") -> Any:
    from geometry_msgs.msg import Point, Pose, Quaternion

    matrix = check_rigid(matrix, field)
    x, y, z, w = Rotation.from_matrix(matrix[:3, :3]).as_quat()
    t = matrix[:3, 3]
    return Pose(position=Point(x=float(t[0]), y=float(t[1]), z=float(t[2])),
                orientation=Quaternion(x=float(x), y=float(y), z=float(z), w=float(w)))


def poses_to_matrices(poses: Any, field: str = "poses") -> np.ndarray:
    """(N, 4, 4) from a sequence of Pose messages, converted at once (a skill trajectory has hundreds)."""
    if not len(poses):
        return np.zeros((0, 4, 4))
    values = np.array([(p.position.x, p.position.y, p.position.z, p.orientation.x, p.orientation.y,
                        p.orientation.z, p.orientation.w) for p in poses], dtype=float)
    norms = np.linalg.norm(values[:, 3:], axis=1)
    bad = ~np.isfinite(values).all(axis=1) | (np.abs(norms - 1.0) > 1e-3)
    if bad.any():
        first = int(np.argmax(bad))
        pose_to_matrix(poses[first], f"{field}[{first}]")  # raises with the precise reason
    matrices = np.tile(np.eye(4), (len(values), 1, 1))
    matrices[:, :3, :3] = Rotation.from_quat(values[:, 3:] / norms[:, None]).as_matrix()
    matrices[:, :3, 3] = values[:, :3]
    return matrices


def matrices_to_poses(matrices: np.ndarray, field: str = "matrices") -> list[Any]:
    """Pose messages of an (N, 4, 4) stack, checked and converted at once."""
    from geometry_msgs.msg import Point, Pose, Quaternion

    matrices = check_rigid_many(matrices, field)
    if not len(matrices):
        return []
    quaternions = Rotation.from_matrix(matrices[:, :3, :3]).as_quat().tolist()
    return [Pose(position=Point(x=t[0], y=t[1], z=t[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))
            for t, q in zip(matrices[:, :3, 3].tolist(), quaternions, strict=True)]


def pose_array_to_matrices(msg: Any) -> np.ndarray:
    return poses_to_matrices(msg.poses, "pose_array.poses")


def matrices_to_pose_array(matrices: np.ndarray, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    from geometry_msgs.msg import PoseArray

    return PoseArray(header=make_header(frame_id, stamp), poses=matrices_to_poses(matrices))


def path_to_matrices(msg: Any) -> np.ndarray:
    return poses_to_matrices([s.pose for s in msg.poses], "path.poses")


def matrices_to_path(matrices: np.ndarray, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    from geometry_msgs.msg import PoseStamped
    from nav_msgs.msg import Path

    header = make_header(frame_id, stamp)
    stamped = [PoseStamped(header=header, pose=pose) for pose in matrices_to_poses(matrices)]
    return Path(header=header, poses=stamped)
