"""Policy success with distilled keypoints against oracle keypoints, in the Meta-World benchmark's own scenes.

    MUJOCO_GL=osmesa python -m benchmarks.metaworld_distilled --tasks all --seed 0 --episodes 100 \
        --oracle /tmp/mw_main --out /tmp/mw_distilled

Per task, with the Meta-World benchmark's demo and test scenes of `--seed` (kalm_cell.metaworld_benchmark: same
scene seeds, same training seed, same 16 candidates): the 10 expert demos' initial RGBD views (the paper's random
camera) are distilled with the offline backends through `kalm_perception.pipeline.distill_demos` (what
`kalm distill` runs); the Diffuser is trained on the distilled keypoints as distillation matched them in each demo;
each test episode detects the keypoints in its own random view (`KeypointDetector`, what the perception node runs)
and executes the best-scored sample; its keypoint error against the simulator's truth is recorded
(`TrueKeypoints`). An episode whose detection finds fewer than 3 keypoints fails. The oracle column is the same
seed's Diffuser result from an earlier `kalm bench metaworld` run (`--oracle`: its results.json; same scenes,
same training seed).
Writes OUT/results.json and OUT/table.md. `--distill-only` stops after distillation and prints each demo's
training keypoint error against the truth (a diagnostic: 15-25 s a task). Diagnostics of what keypoint errors cost
the policy: `--train-on-truth` trains on where the distilled keypoints truly are in each demo, `--act-on-truth`
gives each episode's policy their true positions instead of the detected ones (both: the distilled keypoints'
locations without any detection error), `--train-seed` changes the Diffuser's training seed alone,
`--detect-only` skips training and prints the spread of the detections' offset from the truth along the object's
own axes (a registration that slides the object along one of them shows there; about a minute a task).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

MIN_KEYPOINTS = 3


def frame_of(scene, name: str | None = None):
    from kalm_perception.geometry import RGBDFrame

    depth = np.asarray(scene.depth, dtype=np.float32).copy()
    depth[~np.isfinite(depth) | (depth <= 0) | (depth > 10)] = np.nan
    return RGBDFrame(scene.rgb, depth, scene.camera.intrinsics, scene.camera.world_from_camera,
                     name=name or f"{scene.task} seed {scene.seed}")


def demo_scenes(world, bench_seed: int, count: int) -> list[tuple]:
    """(scene, expert demo) of the benchmark's first `count` successful demo episodes (collect_demos' scenes)."""
    from kalm_cell.metaworld_benchmark import DEMO_SPLIT, scene_seed

    kept, index = [], 0
    while len(kept) < count:
        scene = world.reset(scene_seed(bench_seed, DEMO_SPLIT, index))
        demo = world.run_expert()
        index += 1
        if demo.success:
            kept.append((scene, demo))
        elif index > 3 * count:
            raise RuntimeError(f"{world.spec.name}: the expert failed too often")
    return kept


def distill(task: str, kept: list[tuple], out_dir: Path):
    """(skill directory or None when distillation failed, seconds, distillation message)."""
    from kalm_perception.pipeline import DistillRequest, distill_demos
    from kalm_perception.proposal import Demo

    demos = [Demo(frame_of(scene, f"demo{k}"), demo.ee_poses[:, :3, 3], 1.0 - demo.gripper, name=f"demo{k}")
             for k, (scene, demo) in enumerate(kept)]
    started = time.perf_counter()
    outcome = distill_demos(demos, DistillRequest(task=task, demos=[], out_dir=out_dir))
    return outcome.skill_dir if outcome.success else None, time.perf_counter() - started, outcome.message


def object_local(points: np.ndarray, pose) -> np.ndarray:
    """World points in the frame of an object pose (position + yaw)."""
    from kalm_perception.geometry import rotation_about_z

    return (points - pose.position) @ rotation_about_z(pose.yaw)


def object_world(local: np.ndarray, pose) -> np.ndarray:
    from kalm_perception.geometry import rotation_about_z

    return local @ rotation_about_z(pose.yaw).T + pose.position


class TrueKeypoints:
    """Where the skill's keypoints truly are in a scene: they are rigid with the object's root body in the initial
    state, so they follow the object pose from the seed demo's scene (not meaningful for a yaw-symmetric object,
    whose keypoints are placed at the seed's yaw whatever the turn)."""

    def __init__(self, skill_dir: Path, kept: list[tuple]) -> None:
        names = json.loads((skill_dir / "skill.json").read_text())["demo_names"]
        with np.load(skill_dir / "keypoints.npz") as data:
            positions = data["positions"]
        self.local = object_local(positions, kept[int(names[0].removeprefix("demo"))][0].object_pose)

    def __call__(self, scene) -> np.ndarray:
        return object_world(self.local, scene.object_pose)


def distilled_matches(skill_dir: Path) -> tuple[list[str], np.ndarray, np.ndarray]:
    """skill.json's demo names and, per demo in that order, the keypoints distillation matched (K, 3) and found."""
    names = json.loads((skill_dir / "skill.json").read_text())["demo_names"]
    with np.load(skill_dir / "keypoints.npz") as data:
        return names, data["match_positions"], data["match_found"].astype(bool)


def training_demos(skill_dir: Path, kept: list[tuple], truth: TrueKeypoints | None = None):
    """DemoRecords with the keypoints distillation matched in each demo (rows follow skill.json's demo_names,
    the demos' frame names), or, with `truth` (a diagnostic), where those keypoints truly are in each demo."""
    from kalm_policy.dataset import DemoRecord

    names, positions, found = distilled_matches(skill_dir)
    records = []
    for row, name in enumerate(names):
        scene, demo = kept[int(name.removeprefix("demo"))]
        keypoints = positions[row] if truth is None else truth(scene)
        if found[row].any():
            records.append(DemoRecord(demo.ee_poses, demo.gripper, np.where(found[row][:, None], keypoints, 0.0),
                                      None, found[row], name=name))
    return records


def training_errors(skill_dir: Path, kept: list[tuple], truth: TrueKeypoints) -> dict[str, float]:
    """Median error (cm) of the keypoints distillation matched in each demo, against the simulator's truth."""
    names, positions, found = distilled_matches(skill_dir)
    errors = {}
    for row, name in enumerate(names):
        if found[row].any():
            scene = kept[int(name.removeprefix("demo"))][0]
            distances = np.linalg.norm(positions[row][found[row]] - truth(scene)[found[row]], axis=1)
            errors[name] = round(100 * float(np.median(distances)), 2)
    return errors


def evaluate(world, detector, policy, bench_seed: int, episodes: int, candidates: int,
             truth: TrueKeypoints, act_on_truth: bool = False) -> list[dict]:
    """Per episode: detection, its error against the truth, and (with a policy) the executed sample's outcome."""
    from kalm_cell.metaworld_benchmark import TEST_SPLIT, scene_seed

    records = []
    for index in tqdm(range(episodes), desc=f"  eval {world.spec.name}", unit="ep", leave=False):
        seed = scene_seed(bench_seed, TEST_SPLIT, index)
        scene = world.reset(seed)
        started = time.perf_counter()
        detection = detector.detect(frame_of(scene))
        detect_seconds = time.perf_counter() - started
        record = {"scene_seed": seed, "detect_seconds": round(detect_seconds, 3), "found": detection.num_found,
                  "elevation_deg": round(float(np.degrees(scene.view.elevation)), 1),
                  "object_yaw_deg": round(float(np.degrees(scene.object_pose.yaw)), 1)}
        positions = detector.positions(detection)
        if detection.num_found:
            errors = np.linalg.norm(positions - truth(scene), axis=1)
            record["keypoint_error_cm"] = round(100 * float(np.nanmedian(errors)), 2)
            offset = object_local(positions, scene.object_pose) - truth.local
            record["keypoint_offset_object_mm"] = [round(1000 * float(v), 1) for v in np.nanmean(offset, axis=0)]
        if policy is None:  # --detect-only
            records.append(record | {"success": None, "reason": "not executed"})
            continue
        if detection.num_found < MIN_KEYPOINTS:
            records.append(record | {"success": False, "reason": "detection"})
            continue
        found = np.array([m.found for m in detection.matches])
        if act_on_truth:  # the diagnostic: the policy gets the keypoints' true positions (found ones only)
            positions = np.where(found[:, None], truth(scene), np.nan)
        sampled = policy.sample(positions, None, found, count=candidates, seed=seed % 2**31)
        outcome = world.execute(sampled.poses[0], sampled.gripper[0])
        records.append(record | {"success": bool(outcome.success), "reason": "" if outcome.success else "execution"})
    return records


def detect_median_ms(episodes: list[dict]) -> float:
    return round(1000 * float(np.median([e["detect_seconds"] for e in episodes])), 1)


def offset_spread(episodes: list[dict]) -> str:
    """Mean and standard deviation (mm) over the episodes of the detected keypoints' mean offset from the truth,
    along the object's own x, y and z: a registration that slides the object shows as a wide spread on one axis."""
    offsets = np.array([e["keypoint_offset_object_mm"] for e in episodes if "keypoint_offset_object_mm" in e])
    if not len(offsets):
        return "no detection"
    return ", ".join(f"{axis} {m:+.1f} sd {s:.1f}" for axis, m, s in zip("xyz", offsets.mean(axis=0),
                                                                         offsets.std(axis=0), strict=True))


def error_split(episodes: list[dict]) -> str:
    """Median keypoint error (cm) of the successful episodes and of those whose execution failed."""
    def median(success: bool) -> str:
        errors = [e["keypoint_error_cm"] for e in episodes if e["success"] == success and "keypoint_error_cm" in e
                  and e["reason"] != "detection"]
        return f"{np.median(errors):.1f} cm ({len(errors)})" if errors else "-"

    return f"{median(True)} / {median(False)}"


def oracle_rates(path: Path | None, bench_seed: int) -> dict[str, float]:
    if path is None or not (path / "results.json").is_file():
        return {}
    runs = json.loads((path / "results.json").read_text())["runs"]
    return {r["task"]: r["success_rate"] for r in runs
            if r["policy"] == "diffuser" and r["seed"] == bench_seed and r["demos"] == 10}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="all")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--candidates", type=int, default=16)
    parser.add_argument("--train-steps", type=int)
    parser.add_argument("--train-seed", type=int, help="the Diffuser's training seed (default: --seed); the demo "
                                                       "and test scenes stay --seed's")
    parser.add_argument("--image-size", default="320x240", help="render size WIDTHxHEIGHT (the policy benchmark's "
                                                                 "default is 320x240)")
    parser.add_argument("--oracle", type=Path, help="an earlier `kalm bench metaworld` --out (its results.json)")
    parser.add_argument("--train-on-truth", action="store_true",
                        help="diagnostic: train on where the distilled keypoints truly are in each demo (the "
                             "simulator's truth) instead of where distillation matched them; detection at test "
                             "time is unchanged. What the training keypoints' error costs.")
    parser.add_argument("--act-on-truth", action="store_true",
                        help="diagnostic: each episode's policy gets where its detected keypoints truly are (the "
                             "simulator's truth) instead of the detected positions. What the detection error costs.")
    parser.add_argument("--distill-only", action="store_true",
                        help="diagnostic: stop after distillation and the training keypoints' error (no training, "
                             "no episodes)")
    parser.add_argument("--detect-only", action="store_true",
                        help="diagnostic: no training; detect in the test episodes' views and print the detected "
                             "keypoints' offset from the truth along the object's axes (mean and spread, mm)")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    from kalm_envs.metaworld.tasks import TASKS
    from kalm_envs.metaworld.world import MetaWorldWorld
    from kalm_perception.detect import KeypointDetector
    from kalm_policy.config import PolicyConfig, PolicyError
    from kalm_policy.train import train_policy
    from kalm_runtime.compute import configure_torch

    configure_torch()
    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    config = PolicyConfig() if args.train_steps is None else PolicyConfig(train_steps=args.train_steps)
    oracle = oracle_rates(args.oracle, args.seed)
    train_seed = args.seed if args.train_seed is None else args.train_seed
    args.out.mkdir(parents=True, exist_ok=True)
    results = []
    for task in tasks:
        width, height = (int(v) for v in args.image_size.split("x"))
        world = MetaWorldWorld(task, render=True, width=width, height=height)
        try:
            kept = demo_scenes(world, args.seed, args.demos)
            skill_dir, distill_seconds, message = distill(task, kept, args.out / "skills" / task)
            row = {"task": task, "seed": args.seed, "train_seed": train_seed,
                   "distill_seconds": round(distill_seconds, 1), "distill_message": message,
                   "oracle_success_rate": oracle.get(task)}
            if skill_dir is None:
                results.append(row | {"success_rate": 0.0, "episodes": []})
                print(f"{task}: distillation failed: {message}", file=sys.stderr)
                continue
            truth = TrueKeypoints(skill_dir, kept)
            row["training_keypoint_error_cm"] = training_errors(skill_dir, kept, truth)
            print(f"{task}: training keypoint error (cm) {row['training_keypoint_error_cm']}", flush=True)
            if args.distill_only:
                results.append(row | {"success_rate": None, "episodes": []})
                continue
            if args.detect_only:
                episodes = evaluate(world, KeypointDetector(skill_dir), None, args.seed, args.episodes,
                                    args.candidates, truth)
                row |= {"success_rate": None, "offset_spread_mm": offset_spread(episodes), "episodes": episodes,
                        "detect_ms_median": detect_median_ms(episodes)}
                results.append(row)
                print(f"{task}: detected keypoints' offset from the truth (mm, object axes): "
                      f"{row['offset_spread_mm']}; median error "
                      f"{np.nanmedian([e.get('keypoint_error_cm', np.nan) for e in episodes]):.2f} cm", flush=True)
                continue
            row["trained_on"] = "truth" if args.train_on_truth else "distilled matches"
            row["acted_on"] = "truth" if args.act_on_truth else "detections"
            demos = training_demos(skill_dir, kept, truth if args.train_on_truth else None)
            try:
                trained = train_policy(demos, config, seed=train_seed)
            except PolicyError as exc:  # e.g. keypoints so wrong that no demo's path comes near them
                results.append(row | {"success_rate": 0.0, "training_error": str(exc), "episodes": []})
                print(f"{task}: training failed: {exc}", file=sys.stderr)
                continue
            episodes = evaluate(world, KeypointDetector(skill_dir), trained.policy, args.seed, args.episodes,
                                args.candidates, truth, args.act_on_truth)
            row |= {"train_seconds": round(trained.seconds, 1), "training_demos": len(demos),
                    "success_rate": 100.0 * float(np.mean([e["success"] for e in episodes])),
                    "detection_failures": sum(e["reason"] == "detection" for e in episodes),
                    "detect_ms_median": detect_median_ms(episodes),
                    "episodes": episodes}
            results.append(row)
            failed_at = sorted(round(e["elevation_deg"]) for e in episodes if e["reason"] == "detection")
            print(f"{task}: distilled {row['success_rate']:.0f}% (oracle {row['oracle_success_rate']}), "
                  f"{row['detection_failures']} detection failures (camera elevations, deg: {failed_at})", flush=True)
        finally:  # also after a `continue` (a failed or diagnostic-only task)
            world.close()
            (args.out / "results.json").write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()},
                                                               "results": results}, indent=1))
    table = ["| task | oracle keypoints | distilled keypoints | difference | detection failures | detection median | "
             "keypoint error, median: successes / failed executions |", "|---|---|---|---|---|---|---|"]
    for row in results:
        if row["success_rate"] is None:  # --distill-only, --detect-only
            continue
        oracle_rate = row["oracle_success_rate"]
        difference = "" if oracle_rate is None else f"{row['success_rate'] - oracle_rate:+.0f}"
        table.append(f"| {row['task']} | {oracle_rate if oracle_rate is not None else '-'} | "
                     f"{row['success_rate']:.0f} | {difference} | {row.get('detection_failures', '-')} | "
                     f"{row.get('detect_ms_median', '-')} ms | {error_split(row['episodes'])} |")
    (args.out / "table.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
