"""`kalm bench cell`: every sim task through the full graph, as `make demo` runs one.

    kalm bench cell --tasks all --demos 10 --trials 50 --out DIR [--steps N] [--camera-distance 0.9 1.3]
    kalm bench cell --tasks all --trials 50 --reuse EARLIER_OUT --out DIR   (trials only, with earlier skills)
    kalm bench cell --tasks all --trials 20 --perturb approach --out DIR     (open vs closed loop, nudged object)

Per task: record demos with the scripted expert, distill through the /kalm/distill action (offline backends),
train the Diffuser, launch sim_cell.launch.yaml and run trials on new scenes through /kalm/run_skill (perception,
policy and planner nodes included). Writes DIR/TASK/ (demos, skill, run report) and, over all tasks,
DIR/results.json, DIR/table.md and DIR/success.png. A task whose skill cannot be made (its distillation fails)
scores 0 with the reason, and the benchmark goes on.

`--perturb approach|execute`: each task's trials run in four arms on the same seeds, each with its own launched
graph: open loop and closed loop (the executive watching the object, `watch_object:=true`), each unperturbed and
with the object nudged by the trial seed's random 5-10 cm / 10-30 deg `--perturb-delay` s into the stage (the same
nudge in both loops). The success rate is the closed loop's under perturbation; the table gives all four and the
closed loop's re-plans. `--arms` runs some of them (`--arms open-perturbed,closed-perturbed`).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from kalm_cell.demo_cli import CELL_CAMERA_DISTANCE, prepare_skill, step_banner
from kalm_cell.run_cli import add_perturb_arguments, perturb_option, run_trials
from kalm_cell.sim.tasks import task_names
from kalm_runtime.errors import CliError

# (name, closed loop, nudged) of the arms `--perturb` runs, in this order on the same seeds
ARMS = (("open", False, False), ("closed", True, False), ("open perturbed", False, True),
        ("closed perturbed", True, True))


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
    add_perturb_arguments(parser, "run open and closed loop, each unperturbed and with the object nudged (5-10 cm, "
                                  "10-30 deg, seeded by the trial) during that stage, on the same seeds")
    parser.add_argument("--arms", default="all", help="with --perturb: comma-separated arms to run, or 'all' "
                        f"({', '.join(name.replace(' ', '-') for name, _, _ in ARMS)})")
    parser.add_argument("--out", type=Path, required=True, help="output directory")




def parse_tasks(text: str) -> list[str]:
    """The tasks of `--tasks`: comma-separated registered names, or `all` (every registered task)."""
    known = task_names()
    tasks = list(known) if text == "all" else [t.strip() for t in text.split(",") if t.strip()]
    unknown = [t for t in tasks if t not in known]
    if unknown or not tasks:
        raise CliError(f"--tasks: unknown task(s) {unknown or [text]} (known: {', '.join(known)}, or all)")
    return tasks


def parse_arms(text: str) -> list[str]:
    """The arm names of `--arms` (spelt with '-' for ' '), in ARMS order; `all` is every arm."""
    known = [name for name, _, _ in ARMS]
    chosen = known if text == "all" else [t.strip().replace("-", " ") for t in text.split(",") if t.strip()]
    unknown = [t for t in chosen if t not in known]
    if unknown or not chosen:
        raise CliError(f"--arms: unknown arm(s) {unknown or [text]} (known: "
                       f"{', '.join(n.replace(' ', '-') for n in known)}, or all)")
    return [name for name in known if name in chosen]


def reused_skill(earlier: Path, task: str) -> tuple[Path, dict[str, float]]:
    skill_dir = earlier.resolve() / task / "skills" / task
    if not (skill_dir / "policy" / "checkpoint.pt").is_file():
        raise CliError(f"--reuse: {skill_dir} holds no trained skill (policy/checkpoint.pt missing)")
    return skill_dir, {}


def run(args: argparse.Namespace) -> int:
    from kalm_cell.report import plot_arms, plot_success

    tasks = parse_tasks(args.tasks)
    args.arm_names, args.nudge = parse_arms(args.arms), perturb_option(args)  # refused before any work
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
        t = time.monotonic()
        results[task] = (_run_arms(args, task, skill_dir, out / task) if args.perturb else
                         _run_plain(args, task, skill_dir, out / task))
        timings["run"] = time.monotonic() - t
        timings["total"] = time.monotonic() - started
        results[task]["seconds"] = {k: round(v, 1) for k, v in timings.items()}
        _write_summary(out, results, args)
    if args.perturb:
        plot_arms(out / "success.png", {task: r.get("arms", {}) for task, r in results.items()})
    else:
        plot_success(out / "success.png", [(task, r["success_rate"]) for task, r in results.items()])
    print(f"\n{(out / 'table.md').read_text()}")
    return 0


def _run_plain(args: argparse.Namespace, task: str, skill_dir: Path, out: Path) -> dict:
    step_banner(f"4/4 run {args.trials} trials of {task} through /kalm/run_skill")
    report = run_trials(skill_dir, task, skill_dir.name, args.trials, args.first_seed, False, out / "run",
                        camera_distance=tuple(args.camera_distance))
    run_results = json.loads((report.parent / "results.json").read_text())
    return {"success_rate": run_results["success_rate"], "trials": len(run_results["trials"]), "report": str(report)}


def _run_arms(args: argparse.Namespace, task: str, skill_dir: Path, out: Path) -> dict:
    """The chosen ARMS on the same seeds; the task's success rate is the closed loop's under perturbation (else
    the last arm's)."""
    arms = {}
    chosen = [arm for arm in ARMS if arm[0] in args.arm_names]
    for number, (name, closed_loop, nudged) in enumerate(chosen, start=1):
        step_banner(f"4/4 arm {number}/{len(chosen)}: {args.trials} trials of {task}, {name} "
                    f"({'watching the object' if closed_loop else 'detect once'}"
                    f"{f', nudged {args.perturb_delay:g} s into the {args.perturb}' if nudged else ''})")
        report = run_trials(skill_dir, task, skill_dir.name, args.trials, args.first_seed, False,
                            out / f"run-{name.replace(' ', '-')}", camera_distance=tuple(args.camera_distance),
                            perturb=args.nudge if nudged else None,
                            closed_loop=closed_loop)
        trials = json.loads((report.parent / "results.json").read_text())["trials"]
        watched = [w for t in trials for w in t.get("watched", [])]
        seconds = sum(w["seconds"] for w in watched)
        arms[name] = {"success_rate": sum(t["success"] for t in trials) / len(trials), "trials": len(trials),
                      "replans": sum(len(t.get("replans", [])) for t in trials),
                      "replanned_trials": sum(bool(t.get("replans")) for t in trials), "report": str(report),
                      "redetections_per_s": round(sum(w["detections"] for w in watched) / seconds, 2)
                      if seconds > 0 else None,
                      "checks_per_s": round(sum(w.get("checks", 0) for w in watched) / seconds, 2)
                      if seconds > 0 else None}
    headline = arms.get("closed perturbed") or arms[chosen[-1][0]]
    return {"success_rate": headline["success_rate"], "trials": headline["trials"], "arms": arms}


def _write_summary(out: Path, results: dict[str, dict], args: argparse.Namespace) -> None:
    mean = sum(r["success_rate"] for r in results.values()) / len(results)
    perturbation = {"stage": args.perturb, "delay_s": args.perturb_delay} if args.perturb else None
    (out / "results.json").write_text(json.dumps({"demos": args.demos, "trials": args.trials,
                                                  "camera_distance": list(args.camera_distance),
                                                  "perturbation": perturbation, "first_seed": args.first_seed,
                                                  "tasks": results, "mean_success_rate": mean}, indent=2))
    lines = _arms_table(results) if args.perturb else _plain_table(results)
    (out / "table.md").write_text("\n".join(lines) + "\n")


def _plain_table(results: dict[str, dict]) -> list[str]:
    mean = sum(r["success_rate"] for r in results.values()) / len(results)
    lines = ["| task | trials | success % | minutes (record + distill + train + trials) | note |",
             "|---|---|---|---|---|"]
    lines += [f"| {task} | {r['trials']} | {100 * r['success_rate']:.0f} | {r['seconds']['total'] / 60:.1f} | "
              f"{r.get('error', '')[:160]} |" for task, r in results.items()]
    return [*lines, f"| **mean** | | **{100 * mean:.0f}** | | |"]


def _rate_range(arms: dict[str, dict], key: str) -> str:
    """'lo-hi' of a per-watched-second rate over the closed-loop arms ('-' where none was watched)."""
    rates = [arms[name][key] for name in ("closed", "closed perturbed") if arms.get(name, {}).get(key) is not None]
    return f"{min(rates):.1f}-{max(rates):.1f}" if rates else "-"


def _arms_table(results: dict[str, dict]) -> list[str]:
    """Success % per arm (trials each), and the closed loop's re-plans without and with the nudge."""
    lines = [f"| task | trials per arm | {' | '.join(f'{name} %' for name, _, _ in ARMS)} | re-plans closed "
             "(unperturbed / perturbed) | re-detections / placement checks per watched s | minutes | note |",
             "|---|---|" + "---|" * len(ARMS) + "---|---|---|---|"]
    for task, r in results.items():
        arms = r.get("arms", {})
        rates = [f"{100 * arms[name]['success_rate']:.0f}" if name in arms else "-" for name, _, _ in ARMS]
        replans = " / ".join(str(arms[name]["replans"]) if name in arms else "-"
                             for name in ("closed", "closed perturbed"))
        hz = " / ".join(_rate_range(arms, key) for key in ("redetections_per_s", "checks_per_s"))
        lines.append(f"| {task} | {r['trials']} | {' | '.join(rates)} | {replans} | {hz} | "
                     f"{r['seconds']['total'] / 60:.1f} | {r.get('error', '')[:160]} |")
    means = []
    for name, _, _ in ARMS:
        rates = [r["arms"][name]["success_rate"] for r in results.values() if name in r.get("arms", {})]
        means.append(f"**{100 * sum(rates) / len(rates):.0f}**" if rates else "-")  # over the tasks it ran on
    return [*lines, f"| **mean** | | {' | '.join(means)} | | | | |"]
