"""`kalm bench metaworld`: the paper's Table 1 protocol on Meta-World v3 (kalm_envs/metaworld).

    kalm bench metaworld --tasks all --demos 10 --episodes 100 --seeds 0,1,2 --out DIR

writes DIR/results.json (every episode), DIR/table.md (mean ± sd per task beside the paper's KALM column),
DIR/success.png (bar chart), and with several demo counts (`--demos 10,20,50,100`) DIR/data_efficiency.png.
`--policy` chooses policies of kalm_policy.registry (diffuser, replay: the no-learning floor, ...); `--frame world`
is the ablation without the keypoint-centric frame. The run itself is kalm_cell/metaworld_benchmark.py.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from kalm_runtime.errors import CliError


def _int_list(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated whole numbers, got '{text}'") from None
    if not values:
        raise argparse.ArgumentTypeError("expected at least one number")
    return values


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from kalm_envs.metaworld.tasks import TASKS
    from kalm_policy.registry import POLICIES

    parser.add_argument("--tasks", default="all", help=f"comma-separated tasks or env names, or 'all' "
                        f"({', '.join(TASKS)})")
    parser.add_argument("--demos", type=_int_list, default=(10,), help="demos per task, e.g. 10 or 10,20,50,100")
    parser.add_argument("--episodes", type=int, default=100, help="test episodes per task and seed")
    parser.add_argument("--seeds", type=_int_list, default=(0, 1, 2), help="benchmark seeds, e.g. 0,1,2")
    parser.add_argument("--policy", default=",".join(POLICIES),
                        help=f"comma-separated policies of {', '.join(POLICIES)} (default: all)")
    parser.add_argument("--frame", choices=("local", "centroid", "world"), default="local",
                        help="keypoint frame of the policies (world = the ablation without it)")
    parser.add_argument("--train-steps", type=int, help="Diffuser training steps (default: PolicyConfig's)")
    parser.add_argument("--candidates", type=int, default=16, help="trajectories sampled per episode")
    parser.add_argument("--sampling-steps", type=int, help="DDIM steps (default: PolicyConfig's)")
    parser.add_argument("--reuse", type=Path, help="an earlier run's --out: evaluate its checkpoints, no training")
    parser.add_argument("--config", type=Path, help="PolicyConfig YAML for the Diffuser")
    parser.add_argument("--image-size", default="320x240", help="render size WIDTHxHEIGHT")
    parser.add_argument("--out", type=Path, required=True, help="output directory")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from kalm_cell.metaworld_benchmark import BenchSettings, run_benchmark
    from kalm_envs.metaworld.tasks import TASKS, task_spec
    from kalm_policy.config import PolicyConfig, PolicyError
    from kalm_policy.registry import POLICIES

    try:
        tasks = tuple(TASKS) if args.tasks == "all" else tuple(task_spec(t.strip()).name for t in args.tasks.split(","))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    policies = tuple(p.strip() for p in args.policy.split(",") if p.strip())
    if not policies or any(p not in POLICIES for p in policies):
        raise CliError(f"--policy must list {' and/or '.join(POLICIES)}, got '{args.policy}'")
    if args.episodes < 1 or args.candidates < 1 or min(args.demos) < 1:
        raise CliError("--episodes, --candidates and --demos must be >= 1")
    try:
        width, height = (int(v) for v in args.image_size.lower().split("x"))
    except ValueError:
        raise CliError(f"--image-size must look like 320x240, got '{args.image_size}'") from None
    try:
        config = PolicyConfig.from_yaml(args.config) if args.config else PolicyConfig()
        if args.sampling_steps is not None:
            config = dataclasses.replace(config, sampling_steps=args.sampling_steps)
    except PolicyError as exc:
        raise CliError(str(exc)) from None
    if args.reuse is not None and not (args.reuse / "checkpoints").is_dir():
        raise CliError(f"--reuse {args.reuse}: no checkpoints/ folder there (the --out of an earlier run)")
    settings = BenchSettings(tasks=tasks, demos=tuple(sorted(set(args.demos))), episodes=args.episodes,
                             seeds=args.seeds, policies=policies, frame=args.frame, train_steps=args.train_steps,
                             candidates=args.candidates, width=width, height=height, config=config, reuse=args.reuse)
    try:
        results = run_benchmark(settings, args.out, progress=not args.quiet)
    except PolicyError as exc:  # e.g. a reused checkpoint that does not fit the settings
        raise CliError(str(exc)) from None
    print((args.out / "table.md").read_text())
    print(f"wrote {args.out / 'results.json'}, {args.out / 'table.md'}, {args.out / 'success.png'}"
          + (f", {args.out / 'data_efficiency.png'}" if len(settings.demos) > 1 else "")
          + f" in {results['wall_seconds']:.0f} s")
    return 0
