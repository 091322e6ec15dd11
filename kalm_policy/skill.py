"""What the policy reads from and writes to a skill directory.

```
SKILL_DIR/
  demos/*.npz            one file per demo (sorted by name), arrays:
                           ee_poses (T, 4, 4)  end-effector poses in the robot base frame
                           gripper (T,)        opening in [0 closed, 1 open]
                           keypoints (K, 3)    the skill's keypoints matched in the demo's first frame (same frame)
                             or instead demo_index (): row of match_positions / match_found in SKILL_DIR/keypoints.npz
                             (what `kalm distill` writes, kalm_perception/skill.py)
                           keypoint_features (K, F)  optional
                           keypoint_found (K,)       optional bool (missing keypoints: positions are ignored)
                           split_index ()            optional int: start of the execution segment
  policy.yaml            optional PolicyConfig overrides for `kalm train`
  policy/checkpoint.pt   written by `kalm train` (policy type + its state + config + code version; base.py)
  policy/loss.json       every training step's loss, its running mean and the final loss (a policy that learns)
  policy/loss_curve.png, policy/train_log.json
```
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np

from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.dataset import DemoRecord

DEMOS_DIR = "demos"
CONFIG_FILE = "policy.yaml"
POLICY_DIR = "policy"


def save_demo(path: Path, demo: DemoRecord) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {"ee_poses": demo.ee_poses, "gripper": demo.gripper, "keypoints": demo.keypoints,
              "keypoint_features": demo.features, "keypoint_found": demo.found}
    if demo.split_index is not None:
        arrays["split_index"] = np.array(demo.split_index)
    np.savez_compressed(path, **arrays)


def load_demo(path: Path) -> DemoRecord:
    return _demo_record(path, _demo_arrays(path)[0])


def _demo_arrays(path: Path) -> tuple[dict[str, np.ndarray], bool]:
    """A demo file's arrays, with its keypoints taken from the distilled matches when it refers to them (then
    the flag is True)."""
    path = Path(path)
    try:
        with np.load(path) as data:
            arrays = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise PolicyError(f"{path}: not a readable demo .npz ({exc})") from None
    distilled = "keypoints" not in arrays and "demo_index" in arrays
    if distilled:
        arrays |= distilled_matches(path.parent.parent / "keypoints.npz", int(arrays["demo_index"]), path)
    return arrays, distilled


def _demo_record(path: Path, arrays: dict[str, np.ndarray]) -> DemoRecord:
    missing = [k for k in ("ee_poses", "gripper", "keypoints") if k not in arrays]
    if missing:
        raise PolicyError(f"{path}: missing array(s) {', '.join(missing)} (a demo needs ee_poses, gripper and "
                          "keypoints or demo_index)")
    split = arrays.get("split_index")
    try:
        return DemoRecord(arrays["ee_poses"], arrays["gripper"], arrays["keypoints"], arrays.get("keypoint_features"),
                          arrays.get("keypoint_found"), None if split is None else int(split), name=str(path))
    except ValueError as exc:
        raise PolicyError(str(exc)) from None


def distilled_matches(keypoints_file: Path, index: int, demo_path: Path) -> dict[str, np.ndarray]:
    """Keypoints matched in demo `index` by distillation (keypoints.npz: match_positions (D, K, 3), match_found)."""
    if not keypoints_file.is_file():
        raise PolicyError(f"{demo_path}: has demo_index but {keypoints_file} does not exist (distil the skill first: "
                          f"`kalm distill --task TEXT --demos BAGS --out {keypoints_file.parent}`)")
    with np.load(keypoints_file) as data:
        if "match_positions" not in data.files or "match_found" not in data.files:
            raise PolicyError(f"{keypoints_file}: no match_positions / match_found arrays")
        positions, found = data["match_positions"], data["match_found"].astype(bool)
    if not 0 <= index < len(positions):
        raise PolicyError(f"{demo_path}: demo_index {index} outside the {len(positions)} demos of {keypoints_file}")
    return {"keypoints": np.where(found[index][:, None], positions[index], 0.0), "keypoint_found": found[index]}


def load_demos(skill_dir: Path) -> list[DemoRecord]:
    skill_dir = Path(skill_dir)
    if not skill_dir.is_dir():
        raise PolicyError(f"skill directory {skill_dir} does not exist")
    files = sorted((skill_dir / DEMOS_DIR).glob("*.npz"))
    if not files:
        raise PolicyError(f"{skill_dir / DEMOS_DIR}: no demo .npz files: export them from the bags the skill was "
                          f"distilled from with `kalm export-demos {skill_dir} --demos BAGS` (the format: "
                          "kalm_policy/skill.py)")
    demos, unmatched = [], []
    for path in files:
        arrays, distilled = _demo_arrays(path)
        if distilled and not arrays["keypoint_found"].any():
            unmatched.append(path.name)
        else:
            demos.append(_demo_record(path, arrays))
    if unmatched:
        # Verification keeps keypoints found in most demos, not all: a demo where distillation registered no
        # keypoint at all has nothing to condition on and is left out of training.
        warnings.warn(f"{skill_dir / DEMOS_DIR}: left out {', '.join(unmatched)}: distillation matched no "
                      "keypoint in them", stacklevel=2)
    if not demos:
        raise PolicyError(f"{skill_dir / DEMOS_DIR}: distillation matched no keypoint in any demo")
    return demos


def load_config(skill_dir: Path) -> PolicyConfig:
    path = Path(skill_dir) / CONFIG_FILE
    return PolicyConfig.from_yaml(path) if path.is_file() else PolicyConfig()
