"""The keypoint-conditioned 1-D temporal UNet (Janner et al.'s Diffuser backbone, as in KALM).

Input: a noisy trajectory (B, H, 10), the diffusion step (B,), the keypoint set (B, K, 3 + F + 1). The keypoint set
is encoded by a shared per-keypoint MLP, flattened in keypoint order (ids are stable within a skill) and projected;
the result is added to the diffusion-step embedding and the sum conditions every residual block (a per-channel
bias after the block's first convolution). Output: the clean trajectory (the model predicts the sample, not the
noise, like the reference code).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn


@dataclass(frozen=True)
class UNetShape:
    horizon: int = 48
    pose_dim: int = 10
    keypoints: int = 6
    keypoint_channels: int = 4  # 3 (xyz) + F (feature) + 1 (found)
    widths: tuple[int, ...] = (64, 128, 256)
    condition_dim: int = 128
    keypoint_hidden: int = 64
    kernel: int = 5
    groups: int = 8


class SinusoidalEmbedding(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        self.dim = dim

    def forward(self, steps: torch.Tensor) -> torch.Tensor:
        half = self.dim // 2
        scale = math.log(10000.0) / (half - 1)
        freqs = torch.exp(torch.arange(half, device=steps.device, dtype=torch.float32) * -scale)
        angles = steps.float()[:, None] * freqs[None, :]
        return torch.cat([angles.sin(), angles.cos()], dim=-1)


class ConvBlock(nn.Sequential):
    def __init__(self, channels_in: int, channels_out: int, kernel: int, groups: int):
        super().__init__(nn.Conv1d(channels_in, channels_out, kernel, padding=kernel // 2),
                         nn.GroupNorm(groups, channels_out), nn.Mish())


class ResidualBlock(nn.Module):
    """Two conv blocks; the condition is added (per channel) after the first."""

    def __init__(self, channels_in: int, channels_out: int, condition_dim: int, kernel: int, groups: int):
        super().__init__()
        self.first = ConvBlock(channels_in, channels_out, kernel, groups)
        self.second = ConvBlock(channels_out, channels_out, kernel, groups)
        self.condition = nn.Sequential(nn.Mish(), nn.Linear(condition_dim, channels_out))
        self.skip = nn.Conv1d(channels_in, channels_out, 1) if channels_in != channels_out else nn.Identity()

    def forward(self, x: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        h = self.first(x) + self.condition(condition)[:, :, None]
        return self.second(h) + self.skip(x)


class KeypointEncoder(nn.Module):
    def __init__(self, shape: UNetShape):
        super().__init__()
        self.per_keypoint = nn.Sequential(nn.Linear(shape.keypoint_channels, shape.keypoint_hidden), nn.Mish(),
                                          nn.Linear(shape.keypoint_hidden, shape.keypoint_hidden))
        self.project = nn.Sequential(nn.Mish(), nn.Linear(shape.keypoints * shape.keypoint_hidden, shape.condition_dim))

    def forward(self, keypoints: torch.Tensor) -> torch.Tensor:
        return self.project(self.per_keypoint(keypoints).flatten(1))


class KeypointUNet(nn.Module):
    def __init__(self, shape: UNetShape):
        super().__init__()
        if shape.horizon % (2 ** (len(shape.widths) - 1)):
            raise ValueError(f"horizon {shape.horizon} must be divisible by 2^{len(shape.widths) - 1}")
        self.shape = shape
        dim = shape.condition_dim
        self.step_embedding = nn.Sequential(SinusoidalEmbedding(dim), nn.Linear(dim, dim * 2), nn.Mish(),
                                            nn.Linear(dim * 2, dim))
        self.keypoint_encoder = KeypointEncoder(shape)
        pairs = list(zip((shape.pose_dim, *shape.widths[:-1]), shape.widths, strict=True))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([self._block(a, b), self._block(b, b),
                                            nn.Identity() if last else nn.Conv1d(b, b, 3, stride=2, padding=1)]))
        self.middle = nn.ModuleList([self._block(shape.widths[-1], shape.widths[-1]) for _ in range(2)])
        self.up = nn.ModuleList()
        for a, b in reversed(pairs[1:]):
            self.up.append(nn.ModuleList([self._block(b * 2, a), self._block(a, a),
                                          nn.ConvTranspose1d(a, a, 4, stride=2, padding=1)]))
        self.head = nn.Sequential(ConvBlock(shape.widths[0], shape.widths[0], shape.kernel, shape.groups),
                                  nn.Conv1d(shape.widths[0], shape.pose_dim, 1))

    def _block(self, channels_in: int, channels_out: int) -> ResidualBlock:
        return ResidualBlock(channels_in, channels_out, self.shape.condition_dim, self.shape.kernel, self.shape.groups)

    def forward(self, trajectory: torch.Tensor, steps: torch.Tensor, keypoints: torch.Tensor) -> torch.Tensor:
        condition = self.step_embedding(steps) + self.keypoint_encoder(keypoints)
        x = trajectory.transpose(1, 2)  # (B, D, H)
        skips = []
        for first, second, downsample in self.down:
            x = second(first(x, condition), condition)
            skips.append(x)
            x = downsample(x)
        for middle in self.middle:
            x = middle(x, condition)
        for first, second, upsample in self.up:  # as in Janner's Diffuser, the finest skip is not concatenated
            x = torch.cat([x, skips.pop()], dim=1)
            x = upsample(second(first(x, condition), condition))
        return self.head(x).transpose(1, 2)
