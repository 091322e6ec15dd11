"""The Meta-World benchmark of the paper's Table 1 (`kalm bench metaworld`): per task and seed, record expert
demos in random scenes of the environment (kalm_envs.metaworld), train each policy of the registry asked for
(kalm_policy.registry; one that learns nothing, like replay, is just built), and run it on held-out random scenes.

Scenes are drawn from seeds derived from (benchmark seed, split, index), so demos and test episodes never share a
scene, every policy meets the same test scenes, and a run is reproducible. With several demo counts the smaller
demo sets are prefixes of the larger ones.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kalm_envs.metaworld.tasks import TASKS, task_spec
from kalm_envs.metaworld.world import MetaWorldWorld
from kalm_policy.base import TrajectoryPolicy
from kalm_policy.config import PolicyConfig
from kalm_policy.dataset import DemoRecord
from kalm_policy.registry import DEFAULT_POLICY, POLICIES, policy_class

DEMO_SPLIT, TEST_SPLIT = 0, 1
PAPER_MEAN = float(np.mean([spec.paper_kalm[0] for spec in TASKS.values()]))


@dataclass(frozen=True)
class BenchSettings:
    tasks: tuple[str, ...] = tuple(TASKS)
    demos: tuple[int, ...] = (10,)
    episodes: int = 100
    seeds: tuple[int, ...] = (0, 1, 2)
    policies: tuple[str, ...] = tuple(POLICIES)
    frame: str = "local"
    train_steps: int | None = None  # None: the PolicyConfig default
    candidates: int = 16  # sampled per episode; the best-scored one is executed
    width: int = 320
    height: int = 240
    config: PolicyConfig = field(default_factory=PolicyConfig)
    reuse: Path | None = None  # an earlier run's output dir: load its checkpoints instead of training

    def policy_config(self) -> PolicyConfig:
        overrides: dict[str, Any] = {"frame_mode": self.frame}
        if self.train_steps is not None:
            overrides["train_steps"] = self.train_steps
        return dataclasses.replace(self.config, **overrides)


def scene_seed(bench_seed: int, split: int, index: int) -> int:
    return int(np.random.SeedSequence([bench_seed, split, index]).generate_state(1)[0])


def collect_demos(world: MetaWorldWorld, bench_seed: int, count: int) -> tuple[list[DemoRecord], int]:
    """`count` successful expert demos (failed expert episodes are skipped and counted)."""
    demos, failures, index = [], 0, 0
    while len(demos) < count:
        scene = world.reset(scene_seed(bench_seed, DEMO_SPLIT, index))
        demo = world.run_expert()
        index += 1
        if not demo.success:
            failures += 1
            if failures > count:
                raise RuntimeError(f"{world.spec.name}: the expert failed {failures} of {index} demo episodes")
            continue
        demos.append(DemoRecord(demo.ee_poses, demo.gripper, scene.keypoints, scene.keypoint_features,
                                name=f"{world.spec.name}/seed{bench_seed}/demo{index - 1}"))
    return demos, failures


def evaluate(world: MetaWorldWorld, policy: TrajectoryPolicy, bench_seed: int, episodes: int, candidates: int,
             progress: bool = False) -> list[dict[str, Any]]:
    records = []
    indices = range(episodes)
    if progress:
        from tqdm import tqdm

        indices = tqdm(indices, desc=f"  eval {world.spec.name}", unit="ep", leave=False, dynamic_ncols=True)
    for index in indices:
        seed = scene_seed(bench_seed, TEST_SPLIT, index)
        scene = world.reset(seed)
        features = scene.keypoint_features if policy.feature_dim else None
        started = time.perf_counter()
        sampled = policy.sample(scene.keypoints, features, count=candidates, seed=seed % 2**31)
        sample_seconds = time.perf_counter() - started
        outcome = world.execute(sampled.poses[0], sampled.gripper[0])
        records.append({"scene_seed": seed, "success": outcome.success, "steps": outcome.steps,
                        "first_success_step": outcome.first_success_step,
                        "approach_error": round(outcome.approach_error, 4), "sample_seconds": round(sample_seconds, 4),
                        "object_position": np.round(scene.object_pose.position, 4).tolist(),
                        "object_yaw_deg": round(float(np.degrees(scene.object_pose.yaw)), 2),
                        "camera": {"elevation_deg": round(float(np.degrees(scene.view.elevation)), 2),
                                   "azimuth_deg": round(float(np.degrees(scene.view.azimuth)), 2),
                                   "distance": round(scene.view.distance, 3), "draws": scene.view_attempts},
                        "keypoints_visible": int(scene.keypoint_visible.sum())})
    return records


def run_benchmark(settings: BenchSettings, out_dir: Path, progress: bool = True, log=print) -> dict[str, Any]:
    """Run everything, write results.json, table.md and the chart(s) into `out_dir`; returns the results."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"settings": _settings_dict(settings, settings.policy_config()), "paper_kalm": {
        task: list(task_spec(task).paper_kalm) for task in settings.tasks}, "runs": []}
    started = time.monotonic()
    for task in settings.tasks:
        world = MetaWorldWorld(task, render=True, width=settings.width, height=settings.height)
        try:
            for bench_seed in settings.seeds:
                all_demos, failures = collect_demos(world, bench_seed, max(settings.demos))
                for count, policy_name in itertools.product(settings.demos, settings.policies):
                    run = {"task": task, "seed": bench_seed, "demos": count, "policy": policy_name,
                           "frame": settings.policy_config().frame_mode, "expert_failures": failures}
                    run |= run_policy(world, run, all_demos[:count], settings, out_dir, progress)
                    results["runs"].append(run)
                    log(_run_line(run, settings.episodes))
                    _write(results, out_dir, time.monotonic() - started)
        finally:
            world.close()
    _write(results, out_dir, time.monotonic() - started)
    return results


def run_policy(world: MetaWorldWorld, run: dict[str, Any], demos: list[DemoRecord], settings: BenchSettings,
               out_dir: Path, progress: bool) -> dict[str, Any]:
    """One run's outcome (how its policy was made, every episode, the success rate): the policy `run` names, made
    from `demos`, evaluated on the test scenes of `run`'s seed."""
    name, seed = run["policy"], run["seed"]
    policy, outcome = make_policy(name, demos, settings, out_dir, f"{run['task']}_seed{seed}_demos{run['demos']}",
                                  seed, progress)
    outcome["episodes"] = evaluate(world, policy, seed, settings.episodes, settings.candidates, progress)
    outcome["success_rate"] = 100.0 * float(np.mean([e["success"] for e in outcome["episodes"]]))
    return outcome


def _run_line(run: dict[str, Any], episodes: int) -> str:
    trained = f", trained in {run['train_seconds']:.0f} s" if policy_class(run["policy"]).learns else ""
    return (f"{run['task']:13s} seed {run['seed']} demos {run['demos']:3d} {run['policy']:8s} ({run['frame']}): "
            f"{run['success_rate']:5.1f}% of {episodes}{trained}")


def make_policy(name: str, demos: list[DemoRecord], settings: BenchSettings, out_dir: Path, run_name: str,
                bench_seed: int, progress: bool) -> tuple[TrajectoryPolicy, dict[str, Any]]:
    """The run's policy and how it was made: trained with its checkpoint kept in `out_dir`, or with
    `settings.reuse` loaded from the earlier run; a policy that learns nothing is just built (0 s of training)."""
    cls, config = policy_class(name), settings.policy_config()
    if not cls.learns:
        return cls.train(demos, config, seed=bench_seed, progress=False).policy, {"train_seconds": 0.0}
    checkpoint = Path("checkpoints") / (run_name + ("" if name == DEFAULT_POLICY else f"_{name}") + ".pt")
    if settings.reuse is not None:
        policy = cls.load(Path(settings.reuse) / checkpoint, expected=config)
        return policy, {"train_seconds": policy.metadata.get("train_seconds", 0.0),
                        "reused_checkpoint": str(Path(settings.reuse) / checkpoint)}
    trained = cls.train(demos, config, seed=bench_seed, progress=progress)
    made = {"train_seconds": round(trained.seconds, 1)}
    if "train_cpu_seconds" in trained.policy.metadata:
        made["train_cpu_seconds"] = round(trained.policy.metadata["train_cpu_seconds"], 1)
    trained.policy.save(out_dir / checkpoint)
    return trained.policy, made | {"checkpoint": str(checkpoint)}


def _settings_dict(settings: BenchSettings, config: PolicyConfig) -> dict[str, Any]:
    values = dataclasses.asdict(settings)
    values["config"] = config.to_dict()
    values["reuse"] = None if settings.reuse is None else str(settings.reuse)
    return values


def _write(results: dict[str, Any], out_dir: Path, seconds: float) -> None:
    results["wall_seconds"] = round(seconds, 1)
    (out_dir / "results.json").write_text(json.dumps(results, indent=1, default=_json_default))
    summary = summarise(results)
    (out_dir / "table.md").write_text(render_table(summary, results))
    plot_bars(summary, out_dir / "success.png")
    if len(results["settings"]["demos"]) > 1:
        plot_data_efficiency(summary, out_dir / "data_efficiency.png")


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def summarise(results: dict[str, Any]) -> dict[tuple[str, int], dict[str, tuple[float, float, int]]]:
    """(policy label, demo count) -> task (and "mean") -> (mean %, sd % over seeds, number of seeds)."""
    grouped: dict[tuple[str, int], dict[str, dict[int, float]]] = {}
    for run in results["runs"]:
        label = f"{run['policy']} ({run['frame']})"
        grouped.setdefault((label, run["demos"]), {}).setdefault(run["task"], {})[run["seed"]] = run["success_rate"]
    summary = {}
    for key, per_task in grouped.items():
        summary[key] = {task: (float(np.mean(list(v.values()))), float(np.std(list(v.values()))), len(v))
                        for task, v in per_task.items()}
        seeds = sorted(set.intersection(*(set(v) for v in per_task.values())))
        if len(per_task) == len(results["settings"]["tasks"]) and seeds:
            means = [np.mean([per_task[t][s] for t in per_task]) for s in seeds]
            summary[key]["mean"] = (float(np.mean(means)), float(np.std(means)), len(seeds))
    return summary


def _cell(value: tuple[float, float, int] | None) -> str:
    return f"{value[0]:.1f} ± {value[1]:.1f} ({value[2]})" if value else "-"


def render_table(summary, results: dict[str, Any]) -> str:
    settings = results["settings"]
    tasks, main_count = settings["tasks"], settings["demos"][0]
    keys = sorted(k for k in summary if k[1] == main_count)
    lines = [f"# Meta-World, {main_count} demos, {settings['episodes']} episodes per seed, seeds "
             f"{', '.join(map(str, settings['seeds']))}", "",
             "Success % as mean ± sd over seeds (number of seeds). Paper: KALM column of Table 1 (3 seeds).", "",
             "| task | paper KALM | " + " | ".join(k[0] for k in keys) + " |", "|---|---|" + "---|" * len(keys)]
    for task in tasks:
        spec = task_spec(task)
        lines.append(f"| {spec.paper_name} (`{spec.env_name}`) | {spec.paper_kalm[0]:.2f} ± {spec.paper_kalm[1]:.2f} | "
                     + " | ".join(_cell(summary[k].get(task)) for k in keys) + " |")
    if set(tasks) == set(TASKS):
        means = [_cell(summary[k].get("mean")) for k in keys]
        lines.append(f"| **mean** | {PAPER_MEAN:.2f} | " + " | ".join(means) + " |")
    counts = sorted({k[1] for k in summary})
    if len(counts) > 1:
        labels = sorted({k[0] for k in summary})
        lines += ["", "## Data efficiency (mean over tasks)", "", "| demos | " + " | ".join(labels) + " |",
                  "|---|" + "---|" * len(labels)]
        lines += [f"| {count} | " + " | ".join(_cell(summary.get((label, count), {}).get("mean")) for label in labels)
                  + " |" for count in counts]
    shown = {k: settings[k] for k in ("frame", "train_steps", "candidates", "width", "height")}
    lines += ["", f"Wall time {results.get('wall_seconds', 0):.0f} s. Settings: `{json.dumps(shown)}`", ""]
    return "\n".join(lines)


def plot_bars(summary, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not summary:
        return
    main_count = min(k[1] for k in summary)
    keys = sorted(k for k in summary if k[1] == main_count)
    tasks = [t for t in TASKS if any(t in summary[k] for k in keys)]
    columns = tasks + (["mean"] if all("mean" in summary[k] for k in keys) else [])
    paper_mean = float(np.mean([task_spec(t).paper_kalm[0] for t in tasks]))  # over the tasks shown
    series = [("paper KALM", [task_spec(t).paper_kalm if t != "mean" else (paper_mean, 0.0) for t in columns])]
    series += [(k[0], [summary[k].get(t, (np.nan, 0.0))[:2] for t in columns]) for k in keys]
    width = 0.8 / len(series)
    figure, axis = plt.subplots(figsize=(max(6, 1.6 * len(columns)), 3.8), dpi=100)
    for i, (label, values) in enumerate(series):
        means, sds = np.array(values, dtype=float).T
        axis.bar(np.arange(len(columns)) + (i - (len(series) - 1) / 2) * width, means, width, yerr=sds, capsize=2,
                 label=label)
    axis.set_xticks(np.arange(len(columns)), [task_spec(t).paper_name if t != "mean" else "Mean" for t in columns])
    axis.set_ylim(0, 100)
    axis.set_ylabel(f"success % ({main_count} demos)")
    axis.legend(fontsize=8, loc="lower center", bbox_to_anchor=(0.5, 1.0), ncol=len(series), frameon=False)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)


def plot_data_efficiency(summary, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(5, 3.5), dpi=100)
    for label in sorted({k[0] for k in summary}):
        points = sorted((k[1], v["mean"]) for k, v in summary.items() if k[0] == label and "mean" in v)
        if points:
            counts, values = zip(*points, strict=True)
            means, sds = np.array([v[:2] for v in values]).T
            axis.errorbar(counts, means, yerr=sds, marker="o", capsize=3, label=label)
    axis.axhline(PAPER_MEAN, color="0.5", linestyle="--", label="paper KALM, 10 demos")
    axis.set_xscale("log")
    axis.set_xlabel("demos")
    axis.set_ylabel("mean success % over tasks")
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path)
    plt.close(figure)
