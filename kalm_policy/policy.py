"""Run-time policies: keypoints of a new scene -> N candidate execution trajectories in the world, best first.

`DiffusionPolicy` samples the trained Diffuser (DDIM, `sampling_steps` steps); `ReplayPolicy` is the no-learning
floor (the demos' execution trajectories carried over by the keypoint frame, nearest keypoint layout first).
Both take keypoints in the world (robot base) frame and return poses in that frame.
Candidate score: agreement with the other candidates, exp(-mean distance to them / 2 cm), in (0, 1]; an outlier
sample (a trajectory few other samples agree with) scores low and is tried last.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

import kalm_policy
from kalm_policy.config import CHECKPOINT_FORMAT, PolicyConfig, PolicyError
from kalm_policy.dataset import SkillDataset, decode_poses, fit_frame, keypoint_input, transform_poses

AGREEMENT_SCALE = 0.02  # metres


@dataclass
class Candidates:
    poses: np.ndarray  # (N, H, 4, 4) world
    gripper: np.ndarray  # (N, H) in [0 closed, 1 open]
    scores: np.ndarray  # (N,) best first
    frame: np.ndarray  # (4, 4) world_from_keypoint_frame used for this scene


def check_keypoints(positions: np.ndarray, features: np.ndarray | None, found: np.ndarray | None,
                    keypoint_count: int, feature_dim: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated (positions (K, 3), features (K, F), found (K,)) or a PolicyError naming the problem."""
    positions = np.asarray(positions, dtype=float)
    if positions.ndim != 2 or positions.shape[1] != 3:
        raise PolicyError(f"keypoint positions must be (K, 3), got {positions.shape}")
    if len(positions) != keypoint_count:
        raise PolicyError(f"the policy was trained on {keypoint_count} keypoints, got {len(positions)}: keypoints "
                          "must be the skill's distilled set, in its order (mark missing ones found=False)")
    found = np.ones(keypoint_count, bool) if found is None else np.asarray(found, dtype=bool).reshape(-1)
    if found.shape != (keypoint_count,):
        raise PolicyError(f"found must have {keypoint_count} flags, got {found.size}")
    if not found.any():
        raise PolicyError("no keypoint is marked found: nothing to condition on")
    bad = np.flatnonzero(found & ~np.all(np.isfinite(positions), axis=1))
    if bad.size:
        raise PolicyError(f"keypoint {int(bad[0])} is marked found but its position is NaN/inf ({positions[bad[0]]})")
    if features is None or feature_dim == 0:
        features = np.zeros((keypoint_count, feature_dim), np.float32)
    features = np.asarray(features, dtype=np.float32).reshape(keypoint_count, -1)
    if features.shape[1] != feature_dim:
        raise PolicyError(f"the policy was trained on {feature_dim}-D keypoint features, got {features.shape[1]}-D")
    if not np.all(np.isfinite(features[found])):
        raise PolicyError("keypoint features contain NaN or inf")
    return np.where(found[:, None], positions, 0.0), features, found


def agreement_scores(poses: np.ndarray) -> np.ndarray:
    """exp(-mean xyz distance to the other candidates / AGREEMENT_SCALE); 1 for a single candidate."""
    if len(poses) == 1:
        return np.ones(1)
    xyz = poses[:, :, :3, 3]
    distances = np.linalg.norm(xyz[:, None] - xyz[None], axis=-1).mean(-1)
    return np.exp(-distances.sum(1) / (len(poses) - 1) / AGREEMENT_SCALE)


def _ranked(poses: np.ndarray, gripper: np.ndarray, scores: np.ndarray, frame: np.ndarray) -> Candidates:
    order = np.argsort(-scores, kind="stable")
    return Candidates(poses[order], gripper[order], scores[order], frame)


class DiffusionPolicy:
    """A trained keypoint-conditioned Diffuser with its normaliser, reference layout and config."""

    def __init__(self, model, config: PolicyConfig, normaliser, reference: np.ndarray, feature_dim: int,
                 metadata: dict[str, Any] | None = None):
        from kalm_policy.diffusion import make_schedulers

        self.model = model.eval()
        self.config = config
        self.normaliser = normaliser
        self.reference = np.asarray(reference, dtype=float)
        self.feature_dim = feature_dim
        self.metadata = dict(metadata or {})
        _, self.scheduler = make_schedulers(config.diffusion_steps)

    @property
    def keypoint_count(self) -> int:
        return len(self.reference)

    def sample(self, positions: np.ndarray, features: np.ndarray | None = None, found: np.ndarray | None = None,
               count: int = 16, seed: int | None = None, steps: int | None = None) -> Candidates:
        import torch

        from kalm_policy.diffusion import sample

        if count < 1:
            raise PolicyError(f"count must be >= 1, got {count}")
        positions, features, found = check_keypoints(positions, features, found, self.keypoint_count,
                                                     self.feature_dim)
        frame = fit_frame(positions, found, self.reference, self.config.frame_mode)
        conditioning = torch.as_tensor(keypoint_input(positions, features, found, frame)[None], dtype=torch.float32)
        generator = torch.Generator().manual_seed(int(seed) if seed is not None and seed >= 0
                                                  else int(np.random.SeedSequence().entropy % 2**63))
        normalised = sample(self.model, self.scheduler, self.normaliser.keypoints_in(conditioning), count,
                            self.config.horizon, 10, steps or self.config.sampling_steps, generator)
        local = self.normaliser.trajectory_out(normalised).numpy().astype(float)
        try:
            poses, gripper = decode_poses(local)
        except ValueError as exc:
            raise PolicyError(str(exc)) from None
        poses = transform_poses(frame, poses)
        return _ranked(poses, gripper, agreement_scores(poses), frame)

    # --- checkpoint ------------------------------------------------------------------------------------------
    def save(self, path: Path) -> None:
        import torch

        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save({"format": CHECKPOINT_FORMAT, "code_version": kalm_policy.__version__,
                    "config": self.config.to_dict(), "normaliser": self.normaliser.to_dict(),
                    "reference": self.reference.tolist(), "feature_dim": self.feature_dim,
                    "metadata": self.metadata, "model": self.model.state_dict()}, path)

    @classmethod
    def load(cls, path: Path, expected: PolicyConfig | None = None) -> DiffusionPolicy:
        """Load a checkpoint; with `expected`, refuse one trained under a different architecture config."""
        import torch

        from kalm_policy.diffusion import Normaliser
        from kalm_policy.model import KeypointUNet

        path = Path(path)
        if path.is_dir():
            path = checkpoint_path(path)
        if not path.is_file():
            raise PolicyError(f"no policy checkpoint at {path}: train one with `kalm train {path.parent.parent}`")
        try:
            payload = torch.load(path, map_location="cpu", weights_only=False)
        except Exception as exc:  # torch raises many types for a damaged file
            raise PolicyError(f"{path}: not a readable policy checkpoint ({type(exc).__name__}: {exc})") from None
        if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
            found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
            raise PolicyError(f"{path}: checkpoint format {found!r}, this code reads format {CHECKPOINT_FORMAT} "
                              f"(kalm_policy {kalm_policy.__version__}): retrain with `kalm train`")
        config = PolicyConfig.from_dict(payload["config"], f"{path} config")
        if expected is not None and (differences := config.architecture_differences(expected)):
            raise PolicyError(f"{path} was trained with another config (checkpoint vs expected: "
                              f"{'; '.join(differences)}): retrain with `kalm train` or change the config")
        reference = np.asarray(payload["reference"], dtype=float)
        model = KeypointUNet(model_shape(config, len(reference), int(payload["feature_dim"])))
        try:
            model.load_state_dict(payload["model"])
        except RuntimeError as exc:
            raise PolicyError(f"{path}: weights do not fit the config stored with them ({exc})") from None
        return cls(model, config, Normaliser.from_dict(payload["normaliser"]), reference,
                   int(payload["feature_dim"]), payload.get("metadata", {}) | {"code_version": payload["code_version"]})


def model_shape(config: PolicyConfig, keypoint_count: int, feature_dim: int):
    from kalm_policy.model import UNetShape

    return UNetShape(horizon=config.horizon, keypoints=keypoint_count, keypoint_channels=3 + feature_dim + 1,
                     widths=tuple(config.widths), condition_dim=config.condition_dim,
                     keypoint_hidden=config.keypoint_hidden)


def checkpoint_path(skill_dir: Path) -> Path:
    return Path(skill_dir) / "policy" / "checkpoint.pt"


class ReplayPolicy:
    """The honest floor: no learning. Each demo's execution trajectory, expressed in its keypoint frame, is
    carried into the new scene's keypoint frame; the demos whose keypoint layout (in their frames) is nearest
    the new one come first."""

    def __init__(self, dataset: SkillDataset, config: PolicyConfig):
        self.config = config
        self.reference = dataset.reference
        self.trajectories, self.keypoints = dataset.arrays()
        self.feature_dim = dataset.feature_dim

    @property
    def keypoint_count(self) -> int:
        return len(self.reference)

    def sample(self, positions: np.ndarray, features: np.ndarray | None = None, found: np.ndarray | None = None,
               count: int = 16, seed: int | None = None, steps: int | None = None) -> Candidates:
        del seed, steps  # deterministic
        positions, features, found = check_keypoints(positions, features, found, self.keypoint_count,
                                                     self.feature_dim)
        frame = fit_frame(positions, found, self.reference, self.config.frame_mode)
        query = keypoint_input(positions, features, found, frame)
        both = found[None, :] & (self.keypoints[:, :, -1] > 0.5)
        distances = np.sqrt((((self.keypoints[:, :, :3] - query[None, :, :3]) ** 2).sum(-1) * both).sum(1)
                            / np.maximum(both.sum(1), 1))
        nearest = np.argsort(distances, kind="stable")[:count]
        poses, gripper = decode_poses(self.trajectories[nearest].astype(float))
        return Candidates(transform_poses(frame, poses), gripper, np.exp(-distances[nearest] / AGREEMENT_SCALE), frame)
