"""Run reports users look at: results.json, table.md, report.md with a trajectory plot and a success chart.

Every file is written atomically (kalm_runtime.files: a temporary file, then os.replace), so a report rewritten after
each trial is always whole: a run that stops (a node died, Ctrl-C) keeps every trial that finished.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np

from kalm_runtime.files import atomic_write, atomic_write_text

STAGES = ("detect", "sample", "feasibility", "motion")


def _plot_trajectories(path: Path, views: dict, executed: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure = plt.figure(figsize=(6, 5))
    axes = figure.add_subplot(projection="3d")
    for index, candidate in enumerate(views.get("candidates", [])):
        chosen = index == views.get("chosen", -1)
        axes.plot(*candidate.T, color="tab:orange" if chosen else "tab:blue", linewidth=2.5 if chosen else 0.8,
                  alpha=1.0 if chosen else 0.4, label="chosen candidate" if chosen else None)
    keypoints = views.get("keypoints", np.zeros((0, 3)))
    if len(keypoints):
        axes.scatter(*keypoints.T, color="tab:green", s=25, label="keypoints")
    if len(executed):
        axes.plot(*np.asarray(executed).T, color="black", linewidth=1.2, label="executed tool path")
    axes.set_xlabel("x [m]")
    axes.set_ylabel("y [m]")
    axes.set_zlabel("z [m]")
    axes.set_title("sampled (blue), chosen (orange) and executed (black)")
    if axes.get_legend_handles_labels()[0]:
        axes.legend(loc="upper left", fontsize=7)
    figure.tight_layout()
    _save(figure, path)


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


def stage_summary(trials: list) -> dict[str, float]:
    """Median seconds per stage over trials that reached it."""
    summary = {}
    for index, stage in enumerate(STAGES):
        values = [t.stage_times[index] for t in trials if len(t.stage_times) > index and t.stage_times[index] > 0]
        summary[stage] = float(np.median(values)) if values else float("nan")
    decisions = [sum(t.stage_times[:3]) for t in trials if len(t.stage_times) >= 3 and t.stage_times[2] > 0]
    summary["decision (detect + sample + feasibility)"] = float(np.median(decisions)) if decisions else float("nan")
    return summary


def write_run_report(out: Path, task: str, skill_dir: Path, trials: list, views: dict | None = None,
                     executed: np.ndarray | None = None, extra: dict | None = None) -> Path:
    """Write results.json, table.md, trajectories.png, success.png and report.md into `out` (each atomically); an
    `error` in `extra` (why the run stopped) is also the report's first section."""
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
    lines = [f"# KALM cell run: {task}", "", *stopped, f"Skill: `{skill_dir}`", "", *table, "",
             "## Per-stage time (median)",
             "", "| stage | seconds |", "|---|---|", *[f"| {k} | {v:.3f} |" for k, v in timings.items()], ""]
    plot_success(out / "success.png", [(task, rate)])
    lines += ["![success](success.png)", ""]
    if views is not None:
        _plot_trajectories(out / "trajectories.png", views, np.zeros((0, 3)) if executed is None else executed)
        lines += ["## Trajectories (first trial)", "", "![trajectories](trajectories.png)", ""]
    overlays = sorted(Path(skill_dir).glob("*.png"))
    if overlays:
        lines += ["## Distilled keypoints", ""]
        for overlay in overlays[:4]:
            atomic_write(out / f"skill_{overlay.name}", partial(shutil.copyfile, overlay), backup=False)
            lines.append(f"![{overlay.stem}](skill_{overlay.name})")
        lines.append("")
    lines += ["## Trials", "", "| seed | success | executive | reason | seconds |", "|---|---|---|---|---|"]
    lines += [f"| {t.seed} | {'yes' if t.success else 'no'} | {'ok' if t.executive_success else 'failed'} | "
              f"{t.reason.replace('|', '/')[:160]} | {t.seconds:.1f} |" for t in trials]
    atomic_write_text(out / "report.md", "\n".join(lines) + "\n", backup=False)
    return out / "report.md"
