"""The honest floor: no learning. Each demo's execution trajectory, expressed in its keypoint frame, is carried
into the new scene's keypoint frame; the demos whose keypoint layout (in their frames) is nearest the new one come
first, scored exp(-layout distance / 2 cm)."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from kalm_policy.base import AGREEMENT_SCALE, Candidates, TrainResult, TrajectoryPolicy, check_keypoints
from kalm_policy.config import PolicyConfig
from kalm_policy.dataset import DemoRecord, SkillDataset, decode_poses, fit_frame, keypoint_input, transform_poses


class ReplayPolicy(TrajectoryPolicy):
    """The demos' execution trajectories, nearest keypoint layout first."""

    name = "replay"
    learns = False

    def __init__(self, config: PolicyConfig, reference: np.ndarray, trajectories: np.ndarray, keypoints: np.ndarray,
                 metadata: dict[str, Any] | None = None):
        self.config = config
        self.reference = reference  # (K, 3) keypoint layout in the skill frame
        self.trajectories, self.keypoints = trajectories, keypoints  # (D, H, 10), (D, K, 3 + F + 1) as trained on
        self.feature_dim = keypoints.shape[2] - 4
        self.metadata = dict(metadata or {})

    @classmethod
    def from_dataset(cls, dataset: SkillDataset, config: PolicyConfig,
                     metadata: dict[str, Any] | None = None) -> ReplayPolicy:
        return cls(config, dataset.reference, *dataset.arrays(), metadata)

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

    @classmethod
    def train(cls, demos: Sequence[DemoRecord], config: PolicyConfig, seed: int = 0, progress: bool = True,
              metadata: dict[str, Any] | None = None, device: str | None = None) -> TrainResult:
        """Index the demos (nothing to fit: `seed`, `progress` and `device` do not matter)."""
        from kalm_policy.train import prepare_dataset

        del seed, progress
        started = time.monotonic()
        dataset = prepare_dataset(demos, config)
        policy = cls.from_dataset(dataset, config, (metadata or {}) | {"demos": len(demos)})
        return TrainResult(policy, np.zeros(0), time.monotonic() - started, dataset)

    # --- checkpoint ------------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        import torch

        return {"reference": np.asarray(self.reference).tolist(),
                "trajectories": torch.from_numpy(np.ascontiguousarray(self.trajectories)),
                "keypoints": torch.from_numpy(np.ascontiguousarray(self.keypoints))}

    @classmethod
    def from_state(cls, state: dict[str, Any], config: PolicyConfig, metadata: dict[str, Any],
                   path: Path) -> ReplayPolicy:
        return cls(config, np.asarray(state["reference"], dtype=float), state["trajectories"].numpy(),
                   state["keypoints"].numpy(), metadata)
