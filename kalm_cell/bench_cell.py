"""`kalm bench cell`: every sim task through the full graph, as `make demo` runs one.

    kalm bench cell --tasks all --demos 10 --trials 50 --out DIR [--steps N] [--camera-distance 0.9 1.3]
    kalm bench cell --tasks all --trials 50 --reuse EARLIER_OUT --out DIR   (trials only, with earlier skills)

Per task: record demos with the scripted expert, distill through the /kalm/distill action (offline backends),
train the Diffuser, launch sim_cell.launch.yaml and run trials on new scenes through /kalm/run_skill (perception,
policy and planner nodes included). Writes DIR/TASK/ (demos, skill, run report) and, over all tasks,
DIR/results.json, DIR/table.md and DIR/success.png. A task whose skill cannot be made (its distillation fails)
scores 0 with the reason, and the benchmark goes on.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from kalm_cell.demo_cli import CELL_CAMERA_DISTANCE, prepare_skill, step_banner
from kalm_cell.run_cli import run_trials
from kalm_cell.sim.tasks import task_names
from kalm_runtime.errors import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--tasks", default="all", help=f"comma-separated tasks or 'all' ({', '.join(task_names())})")
    parser.add_argument("--demos", type=int, default=10, help="demos recorded per task (default 10)")
    parser.add_argument("--trials", type=int, default=50, help="trials per task on new scenes (default 50)")
    parser.add_argument("--steps", type=int, help="training steps (default: the policy config's)")
    parser.add_argument("--first-seed", type=int, default=1000, help="scene seed of each task's first trial")
    parser.add_argument("--camera-distance", type=float, nargs=2, default=CELL_CAMERA_DISTANCE,
                        metavar=("MIN", "MAX"), help="scene camera distance range in m (default 0.9 1.3)")
    parser.add_argument("--reuse", type=Path, help="an earlier run's --out: run trials with its trained skills "
                        "(EARLIER/TASK/skills/TASK), no recording, distillation or training")
    parser.add_argument("--out", type=Path, required=True, help="output directory")


def parse_tasks(text: str) -> list[str]:
    """The tasks of `--tasks`: comma-separated registered names, or `all` (every registered task)."""
    known = task_names()
    tasks = list(known) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in known]
    if unknown or not tasks:
        raise CliError(f"--tasks: unknown task(s) {unknown or [text]} (known: {', '.join(known)}, or all)")
    return tasks


def reused_skill(earlier: Path, task: str) -> tuple[Path, dict[str, float]]:
    skill_dir = earlier.resolve() / task / "skills" / task
    if not (skill_dir / "policy" / "checkpoint.pt").is_file():
        raise CliError(f"--reuse: {skill_dir} holds no trained skill (policy/checkpoint.pt missing)")
    return skill_dir, {}


def run(args: argparse.Namespace) -> int:
    from kalm_cell.report import plot_success

    tasks = parse_tasks(args.tasks)
    if args.demos < 2 or args.trials < 1:
        raise CliError(f"--demos must be >= 2 and --trials >= 1 (got {args.demos}, {args.trials})")
    out = args.out.resolve()
    results: dict[str, dict] = {}
    for number, task in enumerate(tasks, start=1):
        step_banner(f"task {number}/{len(tasks)}: {task}")
        started = time.monotonic()
        try:
            skill_dir, timings = (reused_skill(args.reuse, task) if args.reuse else
                                  prepare_skill(task, args.demos, out / task, tuple(args.camera_distance), args.steps))
        except CliError as exc:  # a task whose skill could not be made scores 0 and the benchmark goes on
            print(f"{task}: {exc}", flush=True)
            results[task] = {"success_rate": 0.0, "trials": 0, "error": str(exc),
                             "seconds": {"total": round(time.monotonic() - started, 1)}}
            _write_summary(out, results, args)
            continue
        t = step_banner(f"4/4 run {args.trials} trials of {task} through /kalm/run_skill")
        report = run_trials(skill_dir, task, skill_dir.name, args.trials, args.first_seed, False, out / task / "run",
                            camera_distance=tuple(args.camera_distance))
        timings["run"] = time.monotonic() - t
        timings["total"] = time.monotonic() - started
        run_results = json.loads((report.parent / "results.json").read_text())
        results[task] = {"success_rate": run_results["success_rate"], "trials": len(run_results["trials"]),
                         "report": str(report), "seconds": {k: round(v, 1) for k, v in timings.items()}}
        _write_summary(out, results, args)
    plot_success(out / "success.png", [(task, r["success_rate"]) for task, r in results.items()])
    print(f"\n{(out / 'table.md').read_text()}")
    return 0


def _write_summary(out: Path, results: dict[str, dict], args: argparse.Namespace) -> None:
    mean = sum(r["success_rate"] for r in results.values()) / len(results)
    (out / "results.json").write_text(json.dumps({"demos": args.demos, "trials": args.trials,
                                                  "camera_distance": list(args.camera_distance),
                                                  "tasks": results, "mean_success_rate": mean}, indent=2))
    lines = ["| task | trials | success % | minutes (record + distill + train + trials) | note |",
             "|---|---|---|---|---|"]
    lines += [f"| {task} | {r['trials']} | {100 * r['success_rate']:.0f} | {r['seconds']['total'] / 60:.1f} | "
              f"{r.get('error', '')[:160]} |" for task, r in results.items()]
    lines.append(f"| **mean** | | **{100 * mean:.0f}** | | |")
    (out / "table.md").write_text("\n".join(lines) + "\n")
