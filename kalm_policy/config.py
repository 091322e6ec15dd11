"""The policy's one typed configuration (stored inside every checkpoint) and its errors."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kalm_policy.dataset import FRAME_MODES, HORIZON, Augmentation


class PolicyError(ValueError):
    """A user-fixable problem with a skill directory, a checkpoint or the policy's input; says what and where."""


@dataclass(frozen=True)
class PolicyConfig:
    # data
    frame_mode: str = "local"  # world | centroid | local (dataset.py)
    split_distance: float = 0.15  # metres: execution starts this close to the closest keypoint
    horizon: int = HORIZON
    use_features: bool = False  # condition on keypoint features as well as positions
    # model (sized for 2 CPU cores: benchmarks/policy_speed.py)
    widths: tuple[int, ...] = (32, 64, 128)
    condition_dim: int = 128
    keypoint_hidden: int = 64
    # diffusion
    diffusion_steps: int = 100  # training schedule (DDPM, squared-cosine betas, predicts the clean sample)
    sampling_steps: int = 8  # DDIM steps at run time
    # training
    train_steps: int = 2000
    batch_size: int = 32
    learning_rate: float = 1e-3
    weight_decay: float = 1e-6
    ema_decay: float = 0.99
    loss_weights: tuple[float, float, float] = (30.0, 10.0, 20.0)  # xyz, 6-D rotation, gripper (L1, normalised)
    augmentation: Augmentation = field(default_factory=Augmentation)

    def __post_init__(self) -> None:
        if self.frame_mode not in FRAME_MODES:
            raise PolicyError(f"frame_mode '{self.frame_mode}' is not one of {', '.join(FRAME_MODES)}")
        for name in ("horizon", "diffusion_steps", "sampling_steps", "train_steps", "batch_size"):
            if getattr(self, name) < 1:
                raise PolicyError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.sampling_steps > self.diffusion_steps:
            raise PolicyError(f"sampling_steps {self.sampling_steps} > diffusion_steps {self.diffusion_steps}")

    # the fields a trained network depends on: a checkpoint cannot serve another value of these
    ARCHITECTURE = ("frame_mode", "horizon", "use_features", "widths", "condition_dim", "keypoint_hidden",
                    "diffusion_steps")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict[str, Any], source: str = "config") -> PolicyConfig:
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise PolicyError(f"{source}: unknown policy setting(s) {', '.join(unknown)} "
                              f"(known: {', '.join(sorted(known))})")
        values = dict(values)
        if isinstance(values.get("augmentation"), dict):
            augmentation_fields = {f.name for f in dataclasses.fields(Augmentation)}
            bad = sorted(set(values["augmentation"]) - augmentation_fields)
            if bad:
                raise PolicyError(f"{source}: unknown augmentation setting(s) {', '.join(bad)}")
            values["augmentation"] = Augmentation(**values["augmentation"])
        for name in ("widths", "loss_weights"):
            if name in values:
                values[name] = tuple(values[name])
        return cls(**values)

    @classmethod
    def from_yaml(cls, path: Path) -> PolicyConfig:
        import yaml

        try:
            values = yaml.safe_load(Path(path).read_text()) or {}
        except yaml.YAMLError as exc:
            raise PolicyError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(values, dict):
            raise PolicyError(f"{path}: expected a mapping of policy settings")
        if "augmentation" in values and isinstance(values["augmentation"], dict) and \
                "yaw_range_deg" in values["augmentation"]:
            values["augmentation"]["yaw_range"] = float(np.radians(values["augmentation"].pop("yaw_range_deg")))
        return cls.from_dict(values, str(path))

    def architecture_differences(self, other: PolicyConfig) -> list[str]:
        return [f"{name}: {getattr(self, name)!r} vs {getattr(other, name)!r}" for name in self.ARCHITECTURE
                if getattr(self, name) != getattr(other, name)]
