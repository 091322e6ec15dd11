"""Diffusion pieces around the UNet: the normaliser, diffusers' DDPM (training) / DDIM (sampling) schedulers,
the training loss and the sampling loop."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

# std floors: a channel that barely varies over the demos (e.g. the hand's orientation in the keypoint frame) is
# scaled as if it varied by this much, so sampling noise in it stays physically small
POSITION_STD_FLOOR = 0.02  # metres
ROTATION_STD_FLOOR = 0.05
GRIPPER_STD_FLOOR = 0.25


@dataclass
class Normaliser:
    """Per-channel affine maps of trajectories (10-D poses) and keypoint positions to roughly unit scale."""

    trajectory_mean: np.ndarray  # (10,)
    trajectory_std: np.ndarray  # (10,)
    keypoint_mean: np.ndarray  # (3,)
    keypoint_std: np.ndarray  # (3,)

    @classmethod
    def fit(cls, trajectories: np.ndarray, keypoints: np.ndarray) -> Normaliser:
        flat = trajectories.reshape(-1, trajectories.shape[-1])
        floors = np.array([POSITION_STD_FLOOR] * 3 + [ROTATION_STD_FLOOR] * 6 + [GRIPPER_STD_FLOOR])
        found = keypoints[..., -1] > 0.5
        positions = keypoints[..., :3][found]
        return cls(flat.mean(0), np.maximum(flat.std(0), floors), positions.mean(0),
                   np.maximum(positions.std(0), POSITION_STD_FLOOR))

    def to_dict(self) -> dict[str, list[float]]:
        return {k: np.asarray(v, dtype=float).tolist() for k, v in vars(self).items()}

    @classmethod
    def from_dict(cls, values: dict[str, list[float]]) -> Normaliser:
        return cls(**{k: np.asarray(v, dtype=np.float32) for k, v in values.items()})

    def trajectory_in(self, trajectory: torch.Tensor) -> torch.Tensor:
        return (trajectory - _t(self.trajectory_mean)) / _t(self.trajectory_std)

    def trajectory_out(self, normalised: torch.Tensor) -> torch.Tensor:
        return normalised * _t(self.trajectory_std) + _t(self.trajectory_mean)

    def keypoints_in(self, keypoints: torch.Tensor) -> torch.Tensor:
        """Scales positions of found keypoints; features and the found flag pass through; missing stay 0."""
        found = keypoints[..., -1:] > 0.5
        positions = torch.where(found, (keypoints[..., :3] - _t(self.keypoint_mean)) / _t(self.keypoint_std), 0.0)
        return torch.cat([positions, keypoints[..., 3:]], dim=-1)


def _t(array: np.ndarray) -> torch.Tensor:
    return torch.as_tensor(np.asarray(array), dtype=torch.float32)


def make_schedulers(diffusion_steps: int):
    """DDPM for training (noise added at random steps), DDIM from the same config for few-step sampling."""
    from diffusers import DDIMScheduler, DDPMScheduler

    training = DDPMScheduler(num_train_timesteps=diffusion_steps, beta_schedule="squaredcos_cap_v2",
                             prediction_type="sample", clip_sample=False)
    sampling = DDIMScheduler.from_config(training.config)
    return training, sampling


def diffusion_loss(model: torch.nn.Module, scheduler, trajectories: torch.Tensor, keypoints: torch.Tensor,
                   weights: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Weighted L1 between the clean trajectory and the model's estimate of it from a noised copy."""
    # drawn on the CPU generator and moved: the same seed gives the same batches on every device
    steps = torch.randint(0, scheduler.config.num_train_timesteps, (len(trajectories),), generator=generator)
    noise = torch.randn(trajectories.shape, generator=generator)
    steps, noise = steps.to(trajectories.device), noise.to(trajectories.device)
    noisy = scheduler.add_noise(trajectories, noise, steps)
    estimate = model(noisy, steps, keypoints)
    return ((estimate - trajectories).abs() * weights).mean()


@torch.inference_mode()
def sample(model: torch.nn.Module, scheduler, keypoints: torch.Tensor, count: int, horizon: int, pose_dim: int,
           steps: int, generator: torch.Generator) -> torch.Tensor:
    """`count` normalised trajectories (count, H, D) for one keypoint set (1, K, C) by DDIM in `steps` steps, on
    the keypoints' device; the initial noise comes from the CPU `generator` (one seed, one start on any device)."""
    scheduler.set_timesteps(steps)
    condition = keypoints.expand(count, -1, -1)
    x = torch.randn((count, horizon, pose_dim), generator=generator).to(keypoints.device)
    for step in scheduler.timesteps:
        estimate = model(x, step.expand(count).to(keypoints.device), condition)
        x = scheduler.step(estimate, step, x, eta=0.0).prev_sample
    return x
