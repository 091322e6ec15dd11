"""The seam every trajectory policy sits behind: keypoints of a new scene -> N candidate execution trajectories
in the world (robot base) frame, best first.

A policy is a `TrajectoryPolicy` subclass in a module of its own plus one line in `kalm_policy/registry.py`.
Its checkpoint is a dict of tensors and plain data (dict, list, tuple, str, int, float, bool, None), loaded with
`torch.load(weights_only=True)`: a file holding any other object (a pickle that could run code) is refused. The
envelope: `format`, `policy` (the registry name), `code_version`, `config`, `metadata` (JSON-able; `kalm train`
records `keypoint_set_sha256`, the hash of the skill's keypoint set the policy was trained for), then the policy's
own `state()`. A checkpoint in SKILL_DIR/policy/ that records a hash loads only against that keypoint set. Format 1
checkpoints (before policies had names) carry no `policy` field and hold the Diffuser.
Candidate score: agreement with the other candidates, exp(-mean distance to them / 2 cm), in (0, 1]; an outlier
sample (a trajectory few other samples agree with) scores low and is tried last.
"""

from __future__ import annotations

import hashlib
import pickle
import re
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Self

import numpy as np

import kalm_policy
from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.dataset import DemoRecord, SkillDataset
from kalm_runtime.files import atomic_write

AGREEMENT_SCALE = 0.02  # metres
CHECKPOINT_FORMAT = 2  # 2: the envelope names its policy; 1: no `policy` field, always the Diffuser
READABLE_FORMATS = (1, 2)
FORMAT_1_POLICY = "diffuser"
ENVELOPE = ("format", "policy", "code_version", "config", "metadata")
KEYPOINTS_FILE = "keypoints.npz"  # the skill's distilled keypoint set (kalm_perception/skill.py)
HASHED_ARRAYS = ("positions", "match_positions", "match_found")  # the set and its matches in the demos
KEYPOINT_SET_KEY = "keypoint_set_sha256"  # in a checkpoint's metadata


@dataclass
class Candidates:
    poses: np.ndarray  # (N, H, 4, 4) world
    gripper: np.ndarray  # (N, H) in [0 closed, 1 open]
    scores: np.ndarray  # (N,) best first
    frame: np.ndarray  # (4, 4) world_from_keypoint_frame used for this scene


@dataclass
class TrainResult:
    policy: TrajectoryPolicy
    losses: np.ndarray  # (steps,); empty for a policy that learns nothing
    seconds: float
    dataset: SkillDataset


class TrajectoryPolicy(ABC):
    """Keypoints (K, 3) of a new scene in the world -> `Candidates` in the world; trained from demos, saved to and
    loaded from one checkpoint file."""

    name: ClassVar[str]  # the registry name, stored in the checkpoint
    learns: ClassVar[bool] = True  # fits weights from the demos (a benchmark keeps and can reuse its checkpoints)
    config: PolicyConfig
    feature_dim: int  # keypoint feature size it conditions on (0: positions only)
    metadata: dict[str, Any]
    device: Any = "cpu"  # where `sample` runs (`to_device`); a policy without a network stays on the CPU

    @property
    @abstractmethod
    def keypoint_count(self) -> int:
        """The number of keypoints (the skill's distilled set, in its order) a request must carry."""

    @abstractmethod
    def sample(self, positions: np.ndarray, features: np.ndarray | None = None, found: np.ndarray | None = None,
               count: int = 16, seed: int | None = None, steps: int | None = None) -> Candidates:
        """Up to `count` candidates for keypoints `positions` (K, 3), best first; `steps` is a sampling budget
        that a policy without one ignores. Bad input is a PolicyError naming the problem."""

    @classmethod
    @abstractmethod
    def train(cls, demos: Sequence[DemoRecord], config: PolicyConfig, seed: int = 0, progress: bool = True,
              metadata: dict[str, Any] | None = None, device: str | None = None) -> TrainResult:
        """A policy fitted to `demos` (reproducible for a seed); `device` as `kalm_runtime.compute.torch_device`
        reads it (None: $KALM_DEVICE, else auto), ignored by a policy without a network."""

    def to_device(self, device: str | None = None) -> Self:
        """Sample on `device` (as `train` reads it); a policy without a network has nothing to move."""
        return self

    @abstractmethod
    def state(self) -> dict[str, Any]:
        """What the checkpoint holds besides the envelope: plain data and tensors."""

    @classmethod
    @abstractmethod
    def from_state(cls, state: dict[str, Any], config: PolicyConfig, metadata: dict[str, Any], path: Path) -> Self:
        """The policy saved as `state()` in checkpoint `path` (name it in errors)."""

    def save(self, path: Path) -> None:
        write_checkpoint(Path(path), self)

    @classmethod
    def load(cls, path: Path, expected: PolicyConfig | None = None) -> Self:
        """Load a checkpoint of this policy (a skill directory finds its own); with `expected`, refuse one trained
        under a different architecture config."""
        path = resolve_checkpoint(path)
        payload = read_checkpoint(path)
        if (found := policy_type(payload)) != cls.name:
            raise PolicyError(f"{path} holds a '{found}' policy, not '{cls.name}'")
        return cls.from_checkpoint(payload, path, expected)

    @classmethod
    def from_checkpoint(cls, payload: dict[str, Any], path: Path, expected: PolicyConfig | None = None) -> Self:
        config = PolicyConfig.from_dict(payload["config"], f"{path} config")
        if expected is not None and (differences := config.architecture_differences(expected)):
            raise PolicyError(f"{path} was trained with another config (checkpoint vs expected: "
                              f"{'; '.join(differences)}): retrain with {train_command(path, overwrite=True)} "
                              "or change the config")
        check_keypoint_set(path, payload.get("metadata", {}))
        metadata = payload.get("metadata", {}) | {"code_version": payload["code_version"]}
        return cls.from_state(payload, config, metadata, path)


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


# --- checkpoint files -------------------------------------------------------------------------------------------
def checkpoint_path(skill_dir: Path) -> Path:
    return Path(skill_dir) / "policy" / "checkpoint.pt"


def resolve_checkpoint(path: Path) -> Path:
    """The checkpoint file itself, or a skill directory's; a PolicyError when there is none."""
    path = Path(path)
    if path.is_dir():
        path = checkpoint_path(path)
    if not path.is_file():
        raise PolicyError(f"no policy checkpoint at {path}{_relative_to_cwd(path)}: {_missing_checkpoint_fix(path)}")
    return path


def skill_dir_of(checkpoint: Path) -> Path | None:
    """The skill directory a checkpoint path belongs to (SKILL_DIR/policy/<file>.pt), None for one outside a skill."""
    checkpoint = Path(checkpoint)
    return checkpoint.parent.parent if checkpoint.parent.name == "policy" else None


def train_command(checkpoint: Path, overwrite: bool = False) -> str:
    """`kalm train SKILL_DIR` for the skill `checkpoint` belongs to (what re-trains exactly that file)."""
    skill_dir = skill_dir_of(checkpoint)
    flag = " --overwrite" if overwrite else ""
    return f"`kalm train {skill_dir}{flag}`" if skill_dir is not None else f"`kalm train SKILL_DIR{flag}`"


def _missing_checkpoint_fix(path: Path) -> str:
    """What to run for a checkpoint that is not there: `path` is SKILL_DIR/policy/checkpoint.pt (a skill directory
    was given, or its checkpoint file) or a path that does not exist at all (a skill directory not written yet)."""
    skill_dir = skill_dir_of(path) if path.suffix == ".pt" else path
    if skill_dir is None:
        return "give a skill directory trained with `kalm train SKILL_DIR`, or its policy/checkpoint.pt"
    if not skill_dir.is_dir():
        return (f"there is no skill directory {skill_dir}: distil one with `kalm distill --task TEXT --demos BAGS "
                f"--out {skill_dir}`, then `kalm train {skill_dir}`")
    return f"train one with `kalm train {skill_dir}`"


def _relative_to_cwd(path: Path) -> str:
    """Where a relative path was looked for (a node's working directory is its launcher's, not always the user's)."""
    return "" if path.is_absolute() else f" (in {Path.cwd()})"


def write_checkpoint(path: Path, policy: TrajectoryPolicy) -> None:
    """Atomically, keeping the previous checkpoint as <name>.bak (kalm_runtime.files); numpy values become plain
    numbers and lists, so that weights-only loading reads the file."""
    import torch

    state = policy.state()
    if clash := sorted(set(state) & set(ENVELOPE)):
        raise ValueError(f"{type(policy).__name__}.state() uses the envelope's key(s) {', '.join(clash)}")
    payload = plain_data({"format": CHECKPOINT_FORMAT, "policy": policy.name, "code_version": kalm_policy.__version__,
                          "config": policy.config.to_dict(), "metadata": policy.metadata} | state,
                         "checkpoint", (torch.Tensor,))
    atomic_write(path, lambda temporary: torch.save(payload, temporary))


def plain_data(value: Any, where: str, leaves: tuple[type, ...] = ()) -> Any:
    """`value` with numpy scalars and arrays as Python numbers and lists and paths as strings; dicts, lists,
    tuples, str, int, float, bool, None and the `leaves` types stay. Anything else is a TypeError naming where."""
    if isinstance(value, np.generic | np.ndarray):  # before float: np.float64 is one
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (str, int, float, *leaves)):
        return value
    if isinstance(value, dict):
        return {key: plain_data(item, f"{where}.{key}", leaves) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return type(value)(plain_data(item, f"{where}[{i}]", leaves) for i, item in enumerate(value))
    raise TypeError(f"{where}: {type(value).__name__} is not plain data ({value!r})")


def _numpy_scalars() -> list:
    """What a numpy scalar unpickles from (its dtype and bytes: data, no code): checkpoints written before
    `plain_data` hold them (the default augmentation yaw_range is np.float64), and keep loading."""
    from numpy._core.multiarray import scalar

    return [scalar, np.dtype, *(type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32, np.bool_))]


def read_checkpoint(path: Path) -> dict[str, Any]:
    """A checkpoint file's payload, checked for a format this code reads. Weights-only loading: a file holding
    objects other than tensors and plain data is refused before any of it runs."""
    import torch

    try:
        with torch.serialization.safe_globals(_numpy_scalars()):
            payload = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        if not (unsafe := re.search(r"Unsupported global: GLOBAL (\S+)|but got <class '([^']+)'>", str(exc))):
            raise PolicyError(f"{path}: not a readable policy checkpoint (UnpicklingError)") from None
        refusal = (f"{path}: refused to load: it holds a '{unsafe[1] or unsafe[2]}' object, not only tensors and "
                   "plain data, and unpickling it could run code; load only checkpoints written by `kalm train`")
        raise PolicyError(refusal) from None
    except Exception as exc:  # torch raises many types for a damaged file
        raise PolicyError(f"{path}: not a readable policy checkpoint ({type(exc).__name__}: "
                          f"{_first_line(exc)})") from None
    if not isinstance(payload, dict) or payload.get("format") not in READABLE_FORMATS:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise PolicyError(f"{path}: checkpoint format {found!r}, this code reads formats "
                          f"{', '.join(map(str, READABLE_FORMATS))} (kalm_policy {kalm_policy.__version__}): "
                          f"retrain with {train_command(path, overwrite=True)}")
    return payload


def _first_line(exc: Exception) -> str:
    """The first sentence of an exception's message (torch's run to several lines of advice)."""
    return (str(exc).strip().splitlines() or [""])[0].split(". ")[0]


def policy_type(payload: dict[str, Any]) -> str:
    """The registry name of the policy a checkpoint payload holds (format 1 has no `policy` field)."""
    return str(payload.get("policy", FORMAT_1_POLICY))


# --- the keypoint set a checkpoint was trained for ---------------------------------------------------------------
def keypoint_set_hash(skill_dir: Path) -> str | None:
    """sha256 of the skill's keypoint set as training reads it (SKILL_DIR/keypoints.npz: positions, matches per
    demo, found flags), over the array values (not the file's bytes: the zip's time stamps differ between
    identical distillations); None when the skill has no keypoints.npz (its demos carry their keypoints)."""
    path = Path(skill_dir) / KEYPOINTS_FILE
    if not path.is_file():
        return None
    digest = hashlib.sha256()
    try:
        with np.load(path) as data:
            for name in (n for n in HASHED_ARRAYS if n in data.files):
                values = np.asarray(data[name], dtype=bool if name == "match_found" else np.float64)
                if values.dtype == np.float64:  # unmatched keypoints are NaN: one canonical value
                    values = np.where(np.isfinite(values), values, 0.0)
                digest.update(f"{name}{values.dtype.str}{values.shape}".encode())
                digest.update(np.ascontiguousarray(values).tobytes())
    except (OSError, ValueError) as exc:
        raise PolicyError(f"{path}: not a readable keypoint set ({exc})") from None
    return digest.hexdigest()


def check_keypoint_set(checkpoint: Path, metadata: dict[str, Any]) -> None:
    """A PolicyError when a skill's checkpoint (SKILL_DIR/policy/checkpoint.pt) records a keypoint set other
    than the skill's keypoints.npz now holds. Checkpoints outside a skill directory, and those from before the
    hash was recorded, are not checked."""
    checkpoint = Path(checkpoint)
    if checkpoint.parent.name != "policy" or KEYPOINT_SET_KEY not in metadata:
        return
    skill_dir = checkpoint.parent.parent
    trained, current = metadata[KEYPOINT_SET_KEY], keypoint_set_hash(skill_dir)
    if trained == current:
        return
    keypoints = skill_dir / KEYPOINTS_FILE
    what = (f"{keypoints} is missing" if current is None else
            f"{keypoints} holds another keypoint set" if trained else
            f"{keypoints} was added since (it was trained on keypoints its demos carry)")
    raise PolicyError(f"{checkpoint} was trained for another keypoint set: {what} (sha256 trained "
                      f"{str(trained)[:12]}, now {str(current)[:12]}): re-train with "
                      f"`kalm train {skill_dir} --overwrite`")


def keypoint_set_problem(skill_dir: Path) -> str | None:
    """Why SKILL_DIR's checkpoint does not fit the skill's keypoint set (check_keypoint_set), or None; a checkpoint
    that cannot be read is left to the loader, which names the problem."""
    path = checkpoint_path(skill_dir)
    try:
        metadata = read_checkpoint(path).get("metadata", {})
    except PolicyError:
        return None
    try:
        check_keypoint_set(path, metadata)
    except PolicyError as exc:
        return str(exc)
    return None
