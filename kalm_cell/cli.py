"""`kalm`: one entry point, one subcommand per job.

Each subcommand lives in its own module exposing `add_arguments(parser)` and `run(args) -> int`. Modules are
imported only when their subcommand runs (or its --help is asked for), so `kalm launch` never pays for torch.
To add a subcommand, add one line to SUBCOMMANDS.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys
import threading

from kalm_runtime.errors import CliError

# name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "launch": ("kalm_cell.launcher.cli", "run a ROS 2 YAML launch file (the subset our files use) without ros2 launch"),
    "demo": ("kalm_cell.demo_cli", "the main job: record -> distill -> train -> run in the simulated cell"),
    "run": ("kalm_cell.run_cli", "run a trained skill in the sim cell through /kalm/run_skill, with a report "
                                 "(launches the cell, or uses the one running)"),
    "interfaces": ("kalm_cell.interfaces_cli", "check that the kalm_msgs interfaces are built and importable"),
    "distill": ("kalm_cell.distill_cli", "distil task keypoints from recorded demos into a skill directory"),
    "record": ("kalm_cell.record", "record scripted-expert demos in the sim cell, one rosbag2 (MCAP) per demo"),
    "replay": ("kalm_cell.replay", "publish rosbag2 demos to the graph with their original timing and QoS"),
    "export-demos": ("kalm_cell.export_demos_cli", "write SKILL_DIR/demos/*.npz, the training demos `kalm train` "
                                                   "reads, from the bags the skill was distilled from"),
    "train": ("kalm_cell.train_cli", "train a skill's keypoint-conditioned Diffuser from SKILL_DIR/demos"),
    "call": ("kalm_cell.call_cli", "call the running graph: `kalm call distill|run|detect` (/kalm/distill, "
                                   "/kalm/run_skill, /kalm/detect_keypoints), with feedback; Ctrl-C cancels"),
    "bench": ("kalm_cell.bench_cli", "benchmarks: `kalm bench metaworld` (the paper's Table 1), `kalm bench cell`"),
}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread as Ctrl-C is, so that every `finally` runs: the graph a `kalm run` or
    `kalm bench` launched is stopped, not orphaned (`kalm launch` handles SIGTERM itself)."""


def _terminate(signum, frame) -> None:
    raise Terminated("terminated (SIGTERM)")


def build_parser(selected: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="kalm", description="KALM cell command line.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        if name == selected:
            module = importlib.import_module(module_name)
            module.add_arguments(sub_parser)
            sub_parser.set_defaults(_run=module.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    selected = next((a for a in argv if not a.startswith("-")), None)
    parser = build_parser(selected if selected in SUBCOMMANDS else None)
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    from kalm_runtime.compute import configure_blas

    main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _terminate) if main_thread else None
    try:
        try:
            configure_blas()
        except ValueError as exc:  # a bad $KALM_BLAS_THREADS
            raise CliError(str(exc)) from None
        return int(args._run(args) or 0)
    except Terminated as terminated:
        print(f"kalm {args.command}: {terminated}", file=sys.stderr)
        return 143
    except KeyboardInterrupt as interrupt:
        if str(interrupt):  # cell_client.GoalCancelled: how the server answered the cancel
            print(f"kalm {args.command}: interrupted: {interrupt}", file=sys.stderr)
        return 130
    except CliError as exc:
        print(f"kalm {args.command}: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
