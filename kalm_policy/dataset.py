"""Demos -> training samples for the keypoint-conditioned Diffuser (pure numpy + scipy).

A demo is an end-effector trajectory (T poses 4x4 + gripper in [0 closed, 1 open]) with the skill's keypoints as
matched in its initial scene (K positions, optional K features, found flags). A sample is
 - the execution segment (from the first pose within `split_distance` of the closest keypoint, or an explicit
   index), resampled to H = 48 poses (positions by cubic spline, rotations by geodesic SO(3) interpolation),
   encoded as 10-D poses (xyz, 6-D rotation = first two columns of R, gripper);
 - the keypoints, in the same frame as the trajectory.
Frames (`frame_mode`): "world" (no change: the ablation), "centroid" (translation to the keypoint centroid, the
paper's keypoint-centric frame) or "local" (centroid plus the keypoints' yaw about gravity, fitted to the skill's
reference layout: invariant to the object's rotation on the table as well as its position).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

HORIZON = 48
POSE_DIM = 10
FRAME_MODES = ("world", "centroid", "local")


@dataclass
class DemoRecord:
    """One demonstration in the world (robot base) frame."""

    ee_poses: np.ndarray  # (T, 4, 4)
    gripper: np.ndarray  # (T,) in [0 closed, 1 open]
    keypoints: np.ndarray  # (K, 3)
    features: np.ndarray | None = None  # (K, F)
    found: np.ndarray | None = None  # (K,) bool; all found when None
    split_index: int | None = None  # explicit start of the execution segment
    name: str = "demo"

    def __post_init__(self) -> None:
        self.ee_poses = np.asarray(self.ee_poses, dtype=float)
        self.gripper = np.asarray(self.gripper, dtype=float).reshape(-1)
        self.keypoints = np.asarray(self.keypoints, dtype=float)
        count = len(self.keypoints)
        self.features = (np.zeros((count, 0), np.float32) if self.features is None
                         else np.asarray(self.features, dtype=np.float32).reshape(count, -1))
        self.found = np.ones(count, bool) if self.found is None else np.asarray(self.found, dtype=bool)
        validate_demo(self)
        self.keypoints = np.where(self.found[:, None], self.keypoints, 0.0)  # positions of missing ones mean nothing


def validate_demo(demo: DemoRecord) -> None:
    """Clear errors for malformed demos (shapes, NaN, non-rigid poses)."""
    where = f"demo '{demo.name}'"
    if demo.ee_poses.ndim != 3 or demo.ee_poses.shape[1:] != (4, 4) or len(demo.ee_poses) < 2:
        raise ValueError(f"{where}: ee_poses must be (T >= 2, 4, 4), got {demo.ee_poses.shape}")
    if demo.gripper.shape != (len(demo.ee_poses),):
        raise ValueError(f"{where}: gripper has {demo.gripper.size} values for {len(demo.ee_poses)} poses")
    if demo.keypoints.ndim != 2 or demo.keypoints.shape[1] != 3 or len(demo.keypoints) == 0:
        raise ValueError(f"{where}: keypoints must be (K >= 1, 3), got {demo.keypoints.shape}")
    if demo.found.shape != (len(demo.keypoints),) or not demo.found.any():
        raise ValueError(f"{where}: found must be (K,) with at least one keypoint found")
    for label, values in (("ee_poses", demo.ee_poses), ("gripper", demo.gripper), ("features", demo.features),
                          ("keypoints", demo.keypoints[demo.found])):
        if not np.all(np.isfinite(values)):
            bad = np.argwhere(~np.isfinite(values))[0].tolist()
            raise ValueError(f"{where}: {label} contains NaN or inf (first at index {bad})")
    rotations = demo.ee_poses[:, :3, :3]
    orthonormal = np.abs(rotations @ rotations.transpose(0, 2, 1) - np.eye(3)).max(axis=(1, 2))
    if orthonormal.max() > 1e-4:
        raise ValueError(f"{where}: ee_poses[{int(orthonormal.argmax())}] rotation is not orthonormal")


# --- segmentation and resampling ---------------------------------------------------------------------------
def execution_start(positions: np.ndarray, keypoints: np.ndarray, split_distance: float) -> int:
    """Index of the first position within `split_distance` (m) of its closest keypoint."""
    distances = np.linalg.norm(positions[:, None, :] - keypoints[None, :, :], axis=2).min(axis=1)
    near = np.flatnonzero(distances <= split_distance)
    if near.size == 0:
        raise ValueError(f"the trajectory never comes within {split_distance} m of a keypoint (closest: "
                         f"{distances.min():.3f} m): raise split_distance or give an explicit split index")
    return int(near[0])


def execution_segment(demo: DemoRecord, split_distance: float, min_length: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The execution part of a demo: poses (S, 4, 4) and gripper (S,)."""
    if demo.split_index is not None:
        start = int(demo.split_index)
        if not 0 <= start < len(demo.ee_poses):
            raise ValueError(f"demo '{demo.name}': split index {start} outside 0..{len(demo.ee_poses) - 1}")
    else:
        start = execution_start(demo.ee_poses[:, :3, 3], demo.keypoints[demo.found], split_distance)
    start = min(start, len(demo.ee_poses) - min_length)
    if start < 0:
        raise ValueError(f"demo '{demo.name}': {len(demo.ee_poses)} poses, need at least {min_length}")
    return demo.ee_poses[start:], demo.gripper[start:]


def resample(poses: np.ndarray, gripper: np.ndarray, horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    """Uniform-in-time resampling to `horizon` poses; both endpoints are kept exactly."""
    times = np.arange(len(poses), dtype=float)
    query = np.linspace(0.0, times[-1], horizon)
    query[-1] = times[-1]
    out = np.tile(np.eye(4), (horizon, 1, 1))
    out[:, :3, 3] = CubicSpline(times, poses[:, :3, 3], axis=0)(query)
    out[:, :3, :3] = Slerp(times, Rotation.from_matrix(poses[:, :3, :3]))(query).as_matrix()
    return out, np.interp(query, times, gripper)


# --- 10-D pose encoding ----------------------------------------------------------------------------------------
def rotation_to_6d(rotations: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 6): the first two columns (Zhou et al. 2019)."""
    return np.concatenate([rotations[..., :, 0], rotations[..., :, 1]], axis=-1)


def rotation_from_6d(six: np.ndarray) -> np.ndarray:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt; exact inverse of rotation_to_6d on rotations."""
    a, b = six[..., :3], six[..., 3:]
    x = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b - np.sum(x * b, axis=-1, keepdims=True) * x
    y = b / np.linalg.norm(b, axis=-1, keepdims=True)
    return np.stack([x, y, np.cross(x, y)], axis=-1)


def encode_poses(poses: np.ndarray, gripper: np.ndarray) -> np.ndarray:
    """(H, 4, 4) + (H,) -> (H, 10)."""
    return np.concatenate([poses[..., :3, 3], rotation_to_6d(poses[..., :3, :3]), gripper[..., None]], axis=-1)


def decode_poses(encoded: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., H, 10) -> poses (..., H, 4, 4), gripper (..., H) clipped to [0, 1]."""
    if not np.all(np.isfinite(encoded)):
        raise ValueError("decoded trajectory contains NaN or inf (the model diverged or its input was NaN)")
    poses = np.zeros(encoded.shape[:-1] + (4, 4))
    poses[..., :3, :3] = rotation_from_6d(encoded[..., 3:9])
    poses[..., :3, 3] = encoded[..., :3]
    poses[..., 3, 3] = 1.0
    return poses, np.clip(encoded[..., 9], 0.0, 1.0)


# --- keypoint-centric frames -----------------------------------------------------------------------------------
def yaw_matrix(yaw: float) -> np.ndarray:
    return Rotation.from_euler("z", yaw).as_matrix()


def fit_frame(keypoints: np.ndarray, found: np.ndarray, reference: np.ndarray, mode: str) -> np.ndarray:
    """The world_from_frame transform (4x4) of a keypoint set.

    `reference` is the skill's keypoint layout in its own frame (centroid at the origin). The frame is the
    rigid motion (translation, plus yaw about world z for "local") that best maps the reference onto the found
    keypoints (least squares, closed form), so a missing keypoint moves the frame far less than it would move
    a plain centroid. "centroid" with every keypoint found is exactly the keypoint centroid.
    """
    if mode not in FRAME_MODES:
        raise ValueError(f"frame mode '{mode}' is not one of {FRAME_MODES}")
    frame = np.eye(4)
    if mode == "world":
        return frame
    points, layout = keypoints[found], reference[found]
    yaw = 0.0
    if mode == "local":
        p, q = points[:, :2] - points[:, :2].mean(0), layout[:, :2] - layout[:, :2].mean(0)
        yaw = float(np.arctan2(np.sum(q[:, 0] * p[:, 1] - q[:, 1] * p[:, 0]), np.sum(q * p)))
    frame[:3, :3] = yaw_matrix(yaw)
    frame[:3, 3] = points.mean(0) - frame[:3, :3] @ layout.mean(0)
    return frame


def fit_reference(keypoint_sets: Sequence[np.ndarray], found_sets: Sequence[np.ndarray], mode: str,
                  iterations: int = 5) -> np.ndarray:
    """The skill's mean keypoint layout in its own frame (generalised Procrustes over the demos)."""
    sets = [np.asarray(k, dtype=float) for k in keypoint_sets]
    founds = [np.asarray(f, dtype=bool) for f in found_sets]
    all_found = np.logical_and.reduce(founds)
    if not all_found.any():
        raise ValueError("no keypoint is found in every demo: cannot fit the skill's reference layout")
    start = int(np.argmax([f.sum() for f in founds]))
    reference = sets[start] - sets[start][founds[start]].mean(0)
    fit_mode = "centroid" if mode == "world" else mode
    for _ in range(iterations):
        aligned = [transform_points(np.linalg.inv(fit_frame(k, f, reference, fit_mode)), k)
                   for k, f in zip(sets, founds, strict=True)]
        weights = np.array(founds, dtype=float)[:, :, None]
        reference = np.where(weights.sum(0) > 0, (np.array(aligned) * weights).sum(0) / np.maximum(weights.sum(0), 1),
                             reference)
        reference = reference - reference[all_found].mean(0)
    return reference


def transform_points(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    return points @ transform[:3, :3].T + transform[:3, 3]


def transform_poses(transform: np.ndarray, poses: np.ndarray) -> np.ndarray:
    return np.einsum("ij,...jk->...ik", transform, poses)


# --- samples and augmentation ----------------------------------------------------------------------------------
@dataclass
class Sample:
    """One demo in its keypoint frame: trajectory (H, 10) and keypoints (K, 3 + F + 1: xyz, features, found)."""

    trajectory: np.ndarray
    keypoints: np.ndarray
    frame: np.ndarray  # world_from_frame


@dataclass(frozen=True)
class Augmentation:
    yaw_range: float = np.radians(45.0)  # radians: random yaw of trajectory and keypoints about the frame z
    noise_fraction: float = 0.5  # share of keypoints that get position / feature noise
    position_noise: float = 0.01  # metres (std)
    feature_noise: float = 0.2  # std
    dropout: float = 0.1  # probability that a keypoint is marked not found (at least one stays)


@dataclass
class SkillDataset:
    """Execution trajectories and keypoints of a skill's demos, in the chosen frame, ready to augment."""

    samples: list[Sample]
    reference: np.ndarray  # (K, 3) keypoint layout in the skill frame
    frame_mode: str
    names: list[str] = field(default_factory=list)

    @property
    def keypoint_count(self) -> int:
        return len(self.reference)

    @property
    def feature_dim(self) -> int:
        return self.samples[0].keypoints.shape[1] - 4

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        return (np.stack([s.trajectory for s in self.samples]).astype(np.float32),
                np.stack([s.keypoints for s in self.samples]).astype(np.float32))


def keypoint_input(keypoints: np.ndarray, features: np.ndarray, found: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """(K, 3 + F + 1) model input: positions in the frame (zeros where not found), features, found flag."""
    local = transform_points(np.linalg.inv(frame), np.where(found[:, None], keypoints, 0.0))
    local[~found] = 0.0
    feats = np.where(found[:, None], features, 0.0)
    return np.concatenate([local, feats, found[:, None].astype(float)], axis=1)


def build_dataset(demos: Sequence[DemoRecord], frame_mode: str = "local", split_distance: float = 0.15,
                  horizon: int = HORIZON) -> SkillDataset:
    if not demos:
        raise ValueError("no demos given")
    counts = {len(d.keypoints) for d in demos}
    feature_dims = {d.features.shape[1] for d in demos}
    if len(counts) != 1 or len(feature_dims) != 1:
        raise ValueError(f"demos disagree on keypoint count {sorted(counts)} or feature size {sorted(feature_dims)}")
    reference = fit_reference([d.keypoints for d in demos], [d.found for d in demos], frame_mode)
    samples = []
    for demo in demos:
        frame = fit_frame(demo.keypoints, demo.found, reference, frame_mode)
        poses, gripper = resample(*execution_segment(demo, split_distance), horizon)
        local = transform_poses(np.linalg.inv(frame), poses)
        samples.append(Sample(encode_poses(local, gripper), keypoint_input(demo.keypoints, demo.features,
                                                                           demo.found, frame), frame))
    return SkillDataset(samples, reference, frame_mode, [d.name for d in demos])


def augment_batch(trajectories: np.ndarray, keypoints: np.ndarray, rng: np.random.Generator,
                  config: Augmentation) -> tuple[np.ndarray, np.ndarray]:
    """Augmented copies of a batch of samples, (B, H, 10) and (B, K, C) as in Sample: a random yaw of trajectory
    and keypoints about the keypoint centroid, then keypoint position / feature noise and dropout (the trajectory
    is left alone there: the model learns to tolerate detection errors). At least one keypoint stays found."""
    trajectories, keypoints = trajectories.copy(), keypoints.copy()
    batch, count = keypoints.shape[:2]
    yaw = rng.uniform(-config.yaw_range, config.yaw_range, batch)
    rotation = np.zeros((batch, 3, 3))
    rotation[:, 0, 0], rotation[:, 0, 1], rotation[:, 1, 0], rotation[:, 1, 1] = (np.cos(yaw), -np.sin(yaw),
                                                                                 np.sin(yaw), np.cos(yaw))
    rotation[:, 2, 2] = 1.0
    found = keypoints[..., -1] > 0.5
    centre = (keypoints[..., :3] * found[..., None]).sum(1) / found.sum(1, keepdims=True)
    rotate = lambda v: np.einsum("bij,bnj->bni", rotation, v)  # noqa: E731
    trajectories[..., :3] = rotate(trajectories[..., :3] - centre[:, None]) + centre[:, None]
    trajectories[..., 3:6] = rotate(trajectories[..., 3:6])
    trajectories[..., 6:9] = rotate(trajectories[..., 6:9])
    keypoints[..., :3] = np.where(found[..., None], rotate(keypoints[..., :3] - centre[:, None]) + centre[:, None],
                                  0.0)
    noisy = found & (rng.random((batch, count)) < config.noise_fraction)
    keypoints[..., :3] += noisy[..., None] * rng.normal(0.0, config.position_noise, (batch, count, 3))
    keypoints[..., 3:-1] += noisy[..., None] * rng.normal(0.0, config.feature_noise, keypoints[..., 3:-1].shape)
    drop = found & (rng.random((batch, count)) < config.dropout)
    keep = rng.random((batch, count)) * found  # the found keypoint with the largest draw always stays
    drop[np.arange(batch), keep.argmax(1)] = False
    keypoints[drop] = 0.0
    return trajectories, keypoints
