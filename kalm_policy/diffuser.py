"""The keypoint-conditioned Diffuser at run time: DDIM sampling (`sampling_steps` steps) of the trained network,
keypoints in the world (robot base) frame in, candidate poses in that frame out, ranked by agreement
(kalm_policy/base.py)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kalm_policy.base import Candidates, TrainResult, TrajectoryPolicy, agreement_scores, check_keypoints
from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.dataset import DemoRecord, decode_poses, fit_frame, keypoint_input, transform_poses


def _ranked(poses: np.ndarray, gripper: np.ndarray, scores: np.ndarray, frame: np.ndarray) -> Candidates:
    order = np.argsort(-scores, kind="stable")
    return Candidates(poses[order], gripper[order], scores[order], frame)


class DiffusionPolicy(TrajectoryPolicy):
    """A trained keypoint-conditioned Diffuser with its normaliser, reference layout and config."""

    name = "diffuser"

    def __init__(self, model, config: PolicyConfig, normaliser, reference: np.ndarray, feature_dim: int,
                 metadata: dict[str, Any] | None = None):
        from kalm_policy.diffusion import make_schedulers

        self.model = model.eval()
        self.config = config
        self.normaliser = normaliser
        self.reference = np.asarray(reference, dtype=float)
        self.feature_dim = feature_dim
        self.metadata = dict(metadata or {})
        self.device = next(model.parameters()).device
        _, self.scheduler = make_schedulers(config.diffusion_steps)

    def to_device(self, device: str | None = None) -> DiffusionPolicy:
        from kalm_runtime.compute import torch_device

        self.device = torch_device(device)
        self.model.to(self.device)
        return self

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
        conditioning = self.normaliser.keypoints_in(conditioning).to(self.device)
        generator = torch.Generator().manual_seed(int(seed) if seed is not None and seed >= 0
                                                  else int(np.random.SeedSequence().entropy % 2**63))
        normalised = sample(self.model, self.scheduler, conditioning, count, self.config.horizon, 10,
                            steps or self.config.sampling_steps, generator)
        local = self.normaliser.trajectory_out(normalised.cpu()).numpy().astype(float)
        try:
            poses, gripper = decode_poses(local)
        except ValueError as exc:
            raise PolicyError(str(exc)) from None
        poses = transform_poses(frame, poses)
        return _ranked(poses, gripper, agreement_scores(poses), frame)

    @classmethod
    def train(cls, demos: Sequence[DemoRecord], config: PolicyConfig, seed: int = 0, progress: bool = True,
              metadata: dict[str, Any] | None = None, device: str | None = None) -> TrainResult:
        from kalm_policy.train import train_policy

        return train_policy(demos, config, seed=seed, progress=progress, metadata=metadata, device=device)

    # --- checkpoint ------------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {"normaliser": self.normaliser.to_dict(), "reference": self.reference.tolist(),
                "feature_dim": self.feature_dim, "model": self.model.state_dict()}

    @classmethod
    def from_state(cls, state: dict[str, Any], config: PolicyConfig, metadata: dict[str, Any],
                   path: Path) -> DiffusionPolicy:
        from kalm_policy.diffusion import Normaliser
        from kalm_policy.model import KeypointUNet

        reference = np.asarray(state["reference"], dtype=float)
        model = KeypointUNet(model_shape(config, len(reference), int(state["feature_dim"])))
        try:
            model.load_state_dict(state["model"])
        except RuntimeError as exc:
            raise PolicyError(f"{path}: weights do not fit the config stored with them ({exc})") from None
        return cls(model, config, Normaliser.from_dict(state["normaliser"]), reference, int(state["feature_dim"]),
                   metadata)


def model_shape(config: PolicyConfig, keypoint_count: int, feature_dim: int):
    from kalm_policy.model import UNetShape

    return UNetShape(horizon=config.horizon, keypoints=keypoint_count, keypoint_channels=3 + feature_dim + 1,
                     widths=tuple(config.widths), condition_dim=config.condition_dim,
                     keypoint_hidden=config.keypoint_hidden)
