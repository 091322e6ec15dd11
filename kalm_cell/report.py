"""Run reports users look at: results.json, table.md, report.md with a trajectory plot and a success chart.

report.md, top to bottom: the success table; why the trials that failed failed (grouped by cause); the median time
per stage; the trajectory plot of the first trial that sampled (every element in its legend); the skill's training
loss curve (SKILL_DIR/policy/loss_curve.png and loss.json); the distilled keypoints in the seed demo and the
matches in the other demos (the pictures the skill's own report.md shows); every trial with its reason and its
time per stage.

Every file is written atomically (kalm_runtime.files: a temporary file, then os.replace), so a report rewritten after
each trial is always whole: a run that stops (a node died, Ctrl-C) keeps every trial that finished.
"""

from __future__ import annotations

import json
import re
import shutil
from collections import Counter
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np

from kalm_runtime.files import atomic_write, atomic_write_text

STAGES = ("detect", "sample", "feasibility", "motion")
EXECUTIVE_STAGES = ("detect", "sample", "feasibility", "approach", "execute")  # kalm_cell.executive.core.Stage
MATCH_PICTURES = 3  # verifying demos' match pictures copied into a run report
NOT_ACHIEVED = "task not achieved"


def trial_reason(executive_success: bool, executive_reason: str, task_summary: str | None,
                 task_success: bool) -> str:
    """What a trial record says, never empty. `task_summary`: the simulator's account of the task's success
    condition after the trial (kalm_msgs/TaskState.summary), None without a simulator or in a dry run.

    A stage the executive failed comes first, as the executive said it ('execute: bridge: ...'; a motion stage's
    failure also says where the task stood); a skill that ran to its end but missed the task's success condition
    says by how much ('task not achieved: drawer opening 0.040 m; success needs >= 0.130 m (...): 0.090 m
    short; ...')."""
    said = executive_reason.strip() or ("the executive reported success without a reason" if executive_success
                                        else "the executive reported a failure without a reason")
    if task_summary is None:
        return said
    if not executive_success:
        moved = said.split(":", 1)[0] in ("approach", "execute")
        return f"{said}; task: {task_summary}" if moved and task_summary else said
    if task_success:
        return f"task achieved: {task_summary}" if task_summary else "task achieved"
    return f"{NOT_ACHIEVED}: {task_summary or 'the simulator gave no account of its success condition'}"


def failure_cause(reason: str) -> str:
    """The group a failed trial's reason falls in: the executive stage that failed, or 'task not achieved'."""
    head = reason.split(":", 1)[0].strip()
    return head if head in EXECUTIVE_STAGES or head == NOT_ACHIEVED else "other"


def trajectory_figure(views: dict, executed: np.ndarray):
    """A 3-D view and a top view of the sampled candidates, the chosen one, the keypoints and the executed tool path,
    every element in the legend. The chosen candidate is a wide translucent band under the thin executed path, so
    both show where they coincide (drawn in this order: computed z-order would hide one under the other)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    candidates = list(views.get("candidates", []))
    chosen = views.get("chosen", -1)
    keypoints = np.asarray(views.get("keypoints", np.zeros((0, 3)))).reshape(-1, 3)
    executed = np.asarray(executed).reshape(-1, 3)
    figure = plt.figure(figsize=(11, 5))
    axes3d = figure.add_subplot(1, 2, 1, projection="3d")
    axes3d.computed_zorder = False
    top = figure.add_subplot(1, 2, 2)
    others = [c for i, c in enumerate(candidates) if i != chosen]
    for axes, columns in ((axes3d, slice(0, 3)), (top, slice(0, 2))):
        for index, candidate in enumerate(others):
            axes.plot(*candidate[:, columns].T, color="tab:blue", linewidth=0.8, alpha=0.45, zorder=1,
                      label=f"sampled candidates ({len(others)} not chosen)" if index == 0 else None)
        if 0 <= chosen < len(candidates):
            axes.plot(*candidates[chosen][:, columns].T, color="tab:orange", linewidth=6, alpha=0.55, zorder=2,
                      solid_capstyle="round", label=f"chosen candidate (#{chosen})")
        if len(executed):
            axes.plot(*executed[:, columns].T, color="black", linewidth=1.2, zorder=3, label="executed tool path")
            axes.scatter(*executed[0, columns], color="black", marker="o", s=18, zorder=4, label="executed: start")
            axes.scatter(*executed[-1, columns], color="black", marker="x", s=30, zorder=4, label="executed: end")
        if len(keypoints):
            axes.scatter(*keypoints[:, columns].T, color="tab:green", edgecolor="black", s=30, zorder=5,
                         label="keypoints")
    axes3d.set_xlabel("x [m]")
    axes3d.set_ylabel("y [m]")
    axes3d.set_zlabel("z [m]")
    axes3d.set_title("3-D view (robot base frame)")
    top.set_xlabel("x [m]")
    top.set_ylabel("y [m]")
    top.set_aspect("equal", adjustable="datalim")
    top.set_title("top view")
    if top.get_legend_handles_labels()[0]:
        top.legend(loc="best", fontsize=7)
    figure.tight_layout()
    return figure


def _plot_trajectories(path: Path, views: dict, executed: np.ndarray) -> None:
    _save(trajectory_figure(views, executed), path)


def _save(figure, path: Path) -> None:
    import matplotlib.pyplot as plt

    atomic_write(path, lambda temporary: figure.savefig(temporary, dpi=120), backup=False)
    plt.close(figure)


def plot_success(path: Path, rows: list[tuple[str, float]]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(max(3, 1.2 * len(rows)), 3))
    axes.bar([r[0] for r in rows], [100 * r[1] for r in rows], color="tab:green")
    axes.set_ylim(0, 100)
    axes.set_ylabel("success [%]")
    figure.tight_layout()
    _save(figure, path)


def plot_arms(path: Path, arms_per_task: dict[str, dict[str, dict]]) -> None:
    """Grouped bars: success % per task, one bar per arm (`kalm bench cell --perturb`)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(name for arms in arms_per_task.values() for name in arms))
    figure, axes = plt.subplots(figsize=(max(4, 1.6 * len(arms_per_task)), 3.2))
    width = 0.8 / max(1, len(names))
    for index, name in enumerate(names):
        xs = [task + (index - (len(names) - 1) / 2) * width for task in range(len(arms_per_task))]
        axes.bar(xs, [100 * arms.get(name, {}).get("success_rate", 0.0) for arms in arms_per_task.values()],
                 width, label=name)
    axes.set_xticks(range(len(arms_per_task)), list(arms_per_task))
    axes.set_ylim(0, 105)
    axes.set_ylabel("success [%]")
    axes.legend(fontsize=7, loc="lower right")
    figure.tight_layout()
    _save(figure, path)


def stage_summary(trials: list) -> dict[str, float]:
    """Median seconds per stage over trials that reached it."""
    summary = {}
    for index, stage in enumerate(STAGES):
        values = [t.stage_times[index] for t in trials if len(t.stage_times) > index and t.stage_times[index] > 0]
        summary[stage] = float(np.median(values)) if values else float("nan")
    decisions = [sum(t.stage_times[:3]) for t in trials if len(t.stage_times) >= 3 and t.stage_times[2] > 0]
    summary["decision (detect + sample + feasibility)"] = float(np.median(decisions)) if decisions else float("nan")
    return summary


def _cell(text: str, limit: int = 400) -> str:
    text = text.replace("|", "/").replace("\n", " ")
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _failure_lines(trials: list) -> list[str]:
    failed = [t for t in trials if not t.success]
    if not failed:
        return []
    causes = Counter(failure_cause(t.reason) for t in failed)
    lines = [f"## Why {len(failed)} of {len(trials)} trial(s) failed", "",
             "| cause | trials | seeds |", "|---|---|---|"]
    for cause, count in causes.most_common():
        seeds = ", ".join(str(t.seed) for t in failed if failure_cause(t.reason) == cause)
        lines.append(f"| {cause} | {count} | {seeds} |")
    lines.append("")
    lines += [f"- seed {t.seed}: {_cell(t.reason)}" for t in failed]
    return lines + [""]


def _loss_lines(out: Path, skill_dir: Path) -> list[str]:
    """The skill's training loss curve, copied into the run, with the final loss from loss.json."""
    policy = Path(skill_dir) / "policy"
    curve = policy / "loss_curve.png"
    if not curve.is_file():
        return []
    atomic_write(out / "loss_curve.png", partial(shutil.copyfile, curve), backup=False)
    lines = ["## Training loss", ""]
    try:
        history = json.loads((policy / "loss.json").read_text())
        lines += [f"{history['steps']} steps; final loss {history['final_loss']:.4f} (mean of the last 100 steps).",
                  ""]
    except (OSError, ValueError, KeyError, TypeError):
        pass
    return lines + ["![training loss](loss_curve.png)", ""]


def skill_pictures(skill_dir: Path) -> list[tuple[str, Path]]:
    """(caption, file) of the keypoint pictures the skill's report.md shows: keypoints.png (the seed demo) and
    the first MATCH_PICTURES verifying demos' matches. A match picture identical to keypoints.png (the seed's,
    which skills distilled before the seed got none of its own carry) is left out."""
    skill_dir = Path(skill_dir)
    try:
        text = (skill_dir / "report.md").read_text()
    except OSError:
        return []
    pictures, matches = [], 0
    keypoints = skill_dir / "keypoints.png"
    seen = keypoints.read_bytes() if keypoints.is_file() else None
    for caption, name in re.findall(r"!\[([^\]]*)\]\((keypoints|matches_[^)]*?)\.png\)", text):
        path = skill_dir / f"{name}.png"
        if not path.is_file() or (name != "keypoints" and path.read_bytes() == seen):
            continue
        if name != "keypoints":
            if matches == MATCH_PICTURES:
                continue
            matches += 1
        pictures.append((caption, path))
    return pictures


def _picture_lines(out: Path, skill_dir: Path) -> list[str]:
    pictures = skill_pictures(skill_dir)
    if not pictures:
        return []
    lines = ["## Distilled keypoints", ""]
    for caption, path in pictures:
        atomic_write(out / f"skill_{path.name}", partial(shutil.copyfile, path), backup=False)
        lines += [f"**{caption}**", "", f"![{caption}](skill_{path.name})", ""]
    return lines


def _seconds(value: float) -> str:
    return f"{value:.2f}" if value > 0 else "-"


def _perturbation(nudge: dict | None) -> str:
    """A trial's nudge of the object, as the trial table shows it."""
    if not nudge:
        return "-"
    if "error" in nudge:
        return _cell(f"{nudge['stage']}: not applied ({nudge['error']})")
    return (f"{nudge['stage']} +{nudge['delay_s']:g} s: ({nudge['dx'] * 100:+.1f}, {nudge['dy'] * 100:+.1f}) cm, "
            f"{nudge['dyaw_deg']:+.1f} deg at {nudge['after_s']:.1f} s")


def write_run_report(out: Path, task: str, skill_dir: Path, trials: list, views: dict | None = None,
                     executed: np.ndarray | None = None, extra: dict | None = None) -> Path:
    """Write results.json, table.md, trajectories.png, success.png, loss_curve.png and report.md into `out` (each
    atomically); an `error` in `extra` (why the run stopped) is also the report's first section."""
    out.mkdir(parents=True, exist_ok=True)
    successes = sum(t.success for t in trials)
    rate = successes / len(trials) if trials else 0.0
    timings = stage_summary(trials)
    atomic_write_text(out / "results.json", json.dumps({
        "task": task, "skill_dir": str(skill_dir), "success_rate": rate, "trials": [asdict(t) for t in trials],
        "stage_seconds": timings, **(extra or {})}, indent=2), backup=False)
    table = ["| task | trials | successes | success % |", "|---|---|---|---|",
             f"| {task} | {len(trials)} | {successes} | {100 * rate:.1f} |"]
    atomic_write_text(out / "table.md", "\n".join(table) + "\n", backup=False)
    error = (extra or {}).get("error")
    stopped = [f"**The run stopped after {len(trials)} trial(s):** {error}", ""] if error else []
    lines = [f"# KALM cell run: {task}", "", *stopped, f"Skill: `{skill_dir}`", "", *table, ""]
    lines += _failure_lines(trials)
    lines += ["## Per-stage time (median)",
              "", "| stage | seconds |", "|---|---|", *[f"| {k} | {v:.3f} |" for k, v in timings.items()], ""]
    plot_success(out / "success.png", [(task, rate)])
    lines += ["![success](success.png)", ""]
    if views is not None:
        _plot_trajectories(out / "trajectories.png", views, np.zeros((0, 3)) if executed is None else executed)
        lines += ["## Trajectories (first trial that sampled)", "", "![trajectories](trajectories.png)", ""]
    lines += _loss_lines(out, skill_dir)
    lines += _picture_lines(out, skill_dir)
    nudged = any(getattr(t, "perturbation", None) for t in trials)
    replanned = nudged or any(getattr(t, "replans", None) for t in trials)
    lines += ["## Trials", "", "| seed | success | executive | reason | "
              + " | ".join(f"{s} s" for s in STAGES) + " | total s |" + (" perturbation |" if nudged else "")
              + (" re-plans |" if replanned else ""),
              "|---|---|---|---|" + "---|" * (len(STAGES) + 1 + nudged + replanned)]
    for t in trials:
        stages = [_seconds(t.stage_times[i]) if len(t.stage_times) > i else "-" for i in range(len(STAGES))]
        lines.append(f"| {t.seed} | {'yes' if t.success else 'no'} | {'ok' if t.executive_success else 'failed'} | "
                     f"{_cell(t.reason)} | {' | '.join(stages)} | {t.seconds:.1f} |"
                     + (f" {_perturbation(t.perturbation)} |" if nudged else "")
                     + (f" {len(getattr(t, 'replans', []))} |" if replanned else ""))
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n", backup=False)
    return out / "report.md"
