"""`kalm train SKILL_DIR`: train the skill's policy (default the keypoint-conditioned Diffuser; `--policy` picks
another of kalm_policy.registry) from SKILL_DIR/demos/*.npz.

Writes SKILL_DIR/policy/checkpoint.pt (policy type + weights + normaliser + config + code version + the hash of
the keypoint set in SKILL_DIR/keypoints.npz it was trained for), loss.json and loss_curve.png (for a policy that
learns; `kalm run`'s report shows the curve) and train_log.json. An existing checkpoint is replaced only with
--overwrite, and kept as checkpoint.pt.bak. Settings come from SKILL_DIR/policy.yaml when present
(kalm_policy.config.PolicyConfig), then from the flags. The demo format is described in kalm_policy/skill.py.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

from kalm_runtime.errors import CliError

if TYPE_CHECKING:
    from kalm_policy.base import TrainResult


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from kalm_policy.registry import DEFAULT_POLICY, POLICIES

    parser.add_argument("skill_dir", type=Path, help="skill directory with demos/*.npz")
    parser.add_argument("--policy", choices=list(POLICIES), default=DEFAULT_POLICY,
                        help=f"which policy to train (default {DEFAULT_POLICY})")
    parser.add_argument("--steps", type=int, help="training steps (default: the config's train_steps)")
    parser.add_argument("--seed", type=int, default=0, help="seed for initialisation, batches and noise")
    parser.add_argument("--frame", choices=("local", "centroid", "world"), help="keypoint frame (default: config)")
    parser.add_argument("--config", type=Path, help="PolicyConfig YAML (default: SKILL_DIR/policy.yaml if present)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--device", help="torch device: auto (CUDA when present, the default, or $KALM_DEVICE), "
                                         "cpu, cuda or cuda:N")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace an existing policy/checkpoint.pt (the previous one is kept as checkpoint.pt.bak)")


def run(args: argparse.Namespace) -> int:
    from kalm_policy.base import KEYPOINT_SET_KEY, checkpoint_path, keypoint_set_hash
    from kalm_policy.config import PolicyConfig, PolicyError
    from kalm_policy.registry import policy_class
    from kalm_policy.skill import POLICY_DIR, load_config, load_demos
    from kalm_policy.train import write_training_outputs
    from kalm_runtime.files import ExistingFileError, refuse_existing

    try:
        refuse_existing(checkpoint_path(args.skill_dir), args.overwrite)
    except ExistingFileError as exc:
        raise CliError(f"{exc}: pass --overwrite to replace it (it is then kept as checkpoint.pt.bak)") from None
    try:
        config = PolicyConfig.from_yaml(args.config) if args.config else load_config(args.skill_dir)
        overrides = {k: v for k, v in (("train_steps", args.steps), ("frame_mode", args.frame)) if v is not None}
        device = _device(args.device)
        config = dataclasses.replace(config, **overrides)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            demos = load_demos(args.skill_dir)
            metadata = {"skill_dir": str(args.skill_dir), KEYPOINT_SET_KEY: keypoint_set_hash(args.skill_dir)}
        for warning in caught:
            print(f"kalm train: warning: {warning.message}", file=sys.stderr)
        result = policy_class(args.policy).train(demos, config, seed=args.seed, progress=not args.quiet,
                                                 metadata=metadata, device=str(device))
    except PolicyError as exc:
        raise CliError(str(exc)) from None
    paths = write_training_outputs(result, args.skill_dir / POLICY_DIR)
    print(_summary(result, len(demos)))
    for label, path in paths.items():
        print(f"  {label}: {path}")
    return 0


def _device(requested: str | None):
    from kalm_runtime.compute import torch_device

    try:
        return torch_device(requested)
    except ValueError as exc:
        raise CliError(f"--device: {exc}") from None


def _summary(result: TrainResult, demo_count: int) -> str:
    if not len(result.losses):
        return f"{result.policy.name}: indexed {demo_count} demos in {result.seconds:.1f} s (nothing to learn)"
    return (f"trained on {demo_count} demos, {len(result.losses)} steps in {result.seconds:.1f} s "
            f"(final loss {result.policy.metadata['final_loss']:.4f})")
