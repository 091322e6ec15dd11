"""Keypoint detection accuracy against Meta-World ground truth, per view-angle bin.

For each task: render D demos (random object pose and camera in the paper's range; end-effector path from
Meta-World's scripted expert, rotated with the object), distil keypoints with the offline backends, then detect
them in V new random scenes and compare with the simulator's ground truth (body-local coordinates of the points).
Methods:
  distilled   : the skill's keypoints, registration-based detector (kalm_perception.detect)
  unverified  : 8 FPS candidates of the same mask without verification, same detector
  pixel       : the distilled keypoints matched per pixel with XFeat + FPFH (0.75/0.25) and the group check
                (the paper's phi, as first measured in issue 3)
  unverified-pixel : the unverified candidates with the per-pixel matcher
View angle: between the reference (seeding demo) camera and the test camera, in the object's frame.
Error: to the true position, at the turn of the object's own yaw symmetry (from its meshes; Meta-World's top-down
button box is 4-fold) that fits the view's keypoints best; objects without one have a single true position.

    MUJOCO_GL=osmesa KALM_TORCH_THREADS=1 python -m benchmarks.perception_accuracy --tasks drawer-open-v3 \
        --demos 10 --views 100 --out /tmp/perception_accuracy.json

`--conditions` (issue 26) of the test views only, the demos keep the task's own light and range (`CONDITIONS`):
nominal, dim-warm (every light at 0.45x, warm), bright-cool (1.5x, cool), dim (0.4x), occluded (a grey 15 cm
plate 0.3 m in front of the keypoints), far (camera at 2.5-3 m), random-light (each view's light drawn as the
sim cell's: 0.4-1.5x, cool to warm); `--view-seed` draws each condition's views from
that seed (the same poses in every condition; held-out views: a seed no tuning used). The distilled method's
views also count the confident wrong answers and the answers kept (`benchmarks.cell_detection.refusal_summary`).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tqdm import tqdm

from benchmarks.cell_detection import refusal_summary, set_error
from benchmarks.perception_metaworld import (
    MetaWorldScenes,
    Scene,
    SceneParams,
    add_occluder,
    ground_truth_local,
    ground_truth_world,
    symmetric_truths,
)
from kalm_cell.sim.randomization import BRIGHTNESS_RANGE, light_tint
from kalm_perception.correspondence import PhiConfig, make_queries, phi
from kalm_perception.detect import KeypointDetector
from kalm_perception.distill import (
    DistillationError,
    DistillConfig,
    Distiller,
    contact_cue,
    seed_order,
)
from kalm_perception.features import FeatureCache, XFeatBackend
from kalm_perception.geometry import farthest_points, rotation_about_z
from kalm_perception.matching import make_groups
from kalm_perception.proposal import Demo, OfflineProposer
from kalm_perception.segmentation import OfflineSegmenter
from kalm_perception.skill import load_skill, write_skill

BINS = ((0, 30, "<30"), (30, 60, "30-60"), (60, 181, ">60"))


def render_valid(scenes: MetaWorldScenes, rng: np.random.Generator, yaw_range: float) -> Scene:
    while True:
        scene = scenes.render(scenes.sample(rng, yaw_range))
        if scene is not None:
            return scene


def expert_path(scenes: MetaWorldScenes, params: SceneParams, steps: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """Scripted expert rollout with the object unrotated; path rotated with the object about its origin."""
    from metaworld.policies import ENV_POLICY_MAP

    unrotated = SceneParams(params.object_xy, 0.0, params.elevation, params.azimuth, params.distance)
    scenes.set_object(unrotated)
    origin = scenes.object_centre()
    env, policy = scenes.env, ENV_POLICY_MAP[scenes.task]()
    obs = env.unwrapped._get_obs()
    path, gripper = [], []
    for _ in range(steps):
        action = policy.get_action(obs)
        path.append(obs[:3].copy())
        gripper.append((float(action[3]) + 1.0) / 2.0)
        obs, *_ = env.step(action)
    R = rotation_about_z(params.yaw)
    return (np.array(path) - origin) @ R.T + origin, np.array(gripper)


def make_demos(scenes: MetaWorldScenes, count: int, rng: np.random.Generator, yaw_range: float
               ) -> tuple[list[Demo], list[Scene]]:
    demos, rendered = [], []
    for k in range(count):
        scene = render_valid(scenes, rng, yaw_range)
        path, gripper = expert_path(scenes, scene.params)
        scenes.set_object(scene.params)  # back to the rendered state
        demos.append(Demo(scene.frame, path, gripper, name=f"demo{k}"))
        rendered.append(scene)
    return demos, rendered


def object_direction(scene: Scene, root: int) -> np.ndarray:
    T = scene.body_poses[root]
    return T[:3, :3].T @ (scene.frame.camera_position - T[:3, 3])


def view_angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))))


def errors_of(matches, truths: list[np.ndarray]) -> list[float]:
    """Per keypoint, the distance to its true position, under the one turn of the object's symmetry (`truths`:
    one set per turn; nothing in the scene tells the turns apart) that puts the view's keypoints nearest (least
    median): the whole set is judged at one turn, so keypoints found at different turns still count as wrong."""
    def errors(truth: np.ndarray) -> list[float]:
        return [float(np.linalg.norm(m.position - t)) if m.found else float("nan")
                for m, t in zip(matches, truth, strict=True)]

    options = [errors(truth) for truth in truths]
    found = [np.asarray(e)[np.isfinite(e)] for e in options]
    return options[int(np.argmin([np.median(f) if len(f) else 0.0 for f in found]))]


def summarise(records: list[dict], symmetric: bool = False) -> dict:
    """Per method and view-angle bin; for a `symmetric` object also "METHOD all, unturned": the errors against
    the seed's own turn only (what the table showed before the symmetry was counted)."""
    methods = sorted({r["method"] for r in records})
    rows = [(method, low, high, label, "errors") for method in methods for low, high, label in
            BINS + ((0, 181, "all"),)]
    rows += [(method, 0, 181, "all, unturned", "errors_unturned") for method in methods] if symmetric else []
    out = {}
    for method, low, high, label, key in rows:
        errors = np.array([e for r in records if r["method"] == method and low <= r["angle"] < high
                           for e in r[key]], dtype=float)
        if len(errors) == 0:
            continue
        found = errors[np.isfinite(errors)]
        out[f"{method} {label}"] = {
            "keypoint_views": len(errors), "found": float(np.mean(np.isfinite(errors))),
            "median_cm": float(np.median(found) * 100) if len(found) else None,
            "within_2cm_of_found": float(np.mean(found < 0.02)) if len(found) else None,
            "within_2cm_of_all": float(np.mean(np.nan_to_num(errors, nan=9.0) < 0.02))}
    return out


# The test views' conditions (issue 26); the demos keep the task's own light and camera range.
CONDITIONS: dict[str, dict] = {
    "nominal": {},
    "dim-warm": {"brightness": 0.45, "temperature": 1.0},
    "bright-cool": {"brightness": 1.5, "temperature": -1.0},
    "dim": {"brightness": 0.4},
    "occluded": {"occluder": 0.15},
    "far": {"distance": (2.5, 3.0)},
    "random-light": {"random_light": True},  # each view's light drawn as the sim cell's (0.4-1.5x, cool to warm)
}


def set_condition(scenes: MetaWorldScenes, condition: str) -> None:
    """Light and camera range of `condition` (`CONDITIONS`)."""
    settings = CONDITIONS[condition]
    scenes.set_lighting(settings.get("brightness", 1.0), light_tint(settings.get("temperature", 0.0)))
    scenes.distance_range = settings.get("distance", (1.5, 2.0))


def refusal_record(detection, truths: list[np.ndarray], errors: list[float]) -> dict:
    """A distilled view's confidence, refusal and errors before the refusal (`refusal_summary`'s fields)."""
    raw = errors_of(detection.unrefused or detection.matches, truths)
    confidence = detection.confidence
    return {"answered": bool(detection.num_found), "refusal": detection.refusal, "raw_errors": raw,
            "set_error": set_error(np.asarray(errors)), "raw_set_error": set_error(np.asarray(raw)),
            "confidence": None if confidence is None else confidence.value,
            "checks": None if confidence is None else {"agreement": confidence.agreement,
                                                       "support": confidence.support,
                                                       "coverage": confidence.coverage,
                                                       "occluded": int(confidence.occluded.sum())}}


def run_task(task: str, args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    scenes = MetaWorldScenes(task, args.width, args.height)
    yaw_range = np.radians(args.yaw)
    demos, demo_scenes = make_demos(scenes, args.demos, rng, yaw_range)
    contacts = [contact_cue(d) for d in demos]
    # "chosen": the seeds the product tries (what `kalm distill` runs); "first": the first demo rendered
    seeds = seed_order(demos, contacts) if args.seed_demo == "chosen" else [0]
    start = time.perf_counter()
    distiller = Distiller(OfflineProposer(), OfflineSegmenter(), DistillConfig(),
                          progress=lambda stage, value, detail: print(f"  [{time.perf_counter() - start:6.1f} s] "
                                                                      f"{stage} {value:.0%} {detail}", file=sys.stderr))
    try:
        result = distiller.run(demos, task, contacts, seeds)
    except DistillationError as exc:
        scenes.close()
        return {"task": task, "distill_s": time.perf_counter() - start, "distill_message": str(exc),
                "rounds": len(exc.result.rounds), "detect_ms_median": float("nan"), "summary": {}, "records": []}
    distill_s = time.perf_counter() - start
    seed_scene = demo_scenes[result.demo_order[0]]
    features = FeatureCache(XFeatBackend(), capacity=4)
    seed_features = features.get(seed_scene.frame)
    with tempfile.TemporaryDirectory() as tmp:
        pixels = result.keypoint_pixels
        write_skill(Path(tmp) / task, task, result, [d.frame for d in demos], distiller.proposer.grid,
                    seed_features.descriptors.sample(pixels.astype(np.float32)),
                    seed_features.geometry.fpfh[seed_features.geometry.pixel_voxel[pixels[:, 1], pixels[:, 0]]],
                    {"vlm": "offline", "segmenter": "offline", "features": "xfeat"}, {})
        detector = KeypointDetector(load_skill(Path(tmp) / task))
    # Unverified: 8 FPS picks among the successful round's candidates, no verification.
    final = result.rounds[-1]
    pick = farthest_points(final.candidates, len(pixels))
    unverified_pixels = final.candidate_pixels[pick]
    unverified = make_groups(final.candidates[pick], result.reference.cloud, detector.matcher.config,
                             np.random.default_rng(1))
    truth_local = {name: ground_truth_local(seed_scene, p) for name, p in
                   (("distilled", pixels), ("unverified", unverified_pixels))}
    truth_local["pixel"] = truth_local["distilled"]
    truth_local["unverified-pixel"] = truth_local["unverified"]
    queries = make_queries(seed_scene.frame, seed_features, pixels, PhiConfig())
    unverified_queries = make_queries(seed_scene.frame, seed_features, unverified_pixels, PhiConfig())
    root_direction = object_direction(seed_scene, scenes.root)
    symmetry = scenes.yaw_symmetry()
    records, detect_s = [], []
    for condition in args.conditions:
        views = rng if args.view_seed is None else np.random.default_rng(args.view_seed)  # the same views each
        set_condition(scenes, condition)
        lights = np.random.default_rng([args.seed, 26])  # apart from the views', which stay those of the others
        for _ in tqdm(range(args.views), desc=f"{task} {condition} views", leave=False):
            if CONDITIONS[condition].get("random_light"):
                scenes.set_lighting(float(lights.uniform(*BRIGHTNESS_RANGE)), light_tint(lights.uniform(-1, 1)))
            scene = render_valid(scenes, views, yaw_range)
            if CONDITIONS[condition].get("occluder"):
                bodies, local = truth_local["distilled"]
                target = np.nanmean(ground_truth_world(scene, bodies, local), axis=0)
                scene = replace(scene, frame=add_occluder(scene.frame, target, CONDITIONS[condition]["occluder"],
                                                          views.uniform(-1 / 3, 1 / 3, size=2)))
            angle = view_angle(root_direction, object_direction(scene, scenes.root))
            t0 = time.perf_counter()
            detection = detector.detect(scene.frame)
            detect_s.append(time.perf_counter() - t0)
            matches = {"distilled": detection.matches}
            matches["unverified"] = detector.matcher.match(unverified, scene.frame, "detect", detection.registration)
            if "pixel" in args.methods:
                matches["pixel"] = phi(queries, scene.frame, features.get(scene.frame), config=PhiConfig())
            if "unverified-pixel" in args.methods:
                matches["unverified-pixel"] = phi(unverified_queries, scene.frame, features.get(scene.frame),
                                                  config=PhiConfig())
            for method, found in matches.items():
                if method not in args.methods:
                    continue
                bodies, local = truth_local[method]
                truths = symmetric_truths(scene, scenes.root, ground_truth_world(scene, bodies, local), *symmetry)
                label = method if condition == "nominal" else f"{method} {condition}"
                records.append({"method": label, "condition": condition, "angle": angle,
                                "elevation": scene.params.elevation, "errors": errors_of(found, truths),
                                "errors_unturned": errors_of(found, truths[:1])})
                if method == "distilled":
                    records[-1].update(refusal_record(detection, truths, records[-1]["errors"]))
    scenes.set_lighting()
    scenes.close()
    return {"task": task, "distill_s": distill_s, "distill_message": result.message, "true_yaw_symmetry": symmetry[0],
            "skill_yaw_symmetry": result.yaw_symmetry,
            "seed_demo": demos[result.demo_order[0]].name,
            "found_rate_per_candidate": final.found.mean(axis=0).round(2).tolist(),
            "distill_timings_s": result.timings, "rounds": len(result.rounds),
            "detect_ms_median": float(np.median(detect_s) * 1000), "summary": summarise(records, symmetry[0] > 1),
            "records": records}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=["drawer-open-v3", "lever-pull-v3"])
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--views", type=int, default=100)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--yaw", type=float, default=45.0, help="object yaw range +- (deg)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seed-demo", choices=["chosen", "first"], default="chosen",
                        help="seed demo: the one distillation picks (default) or the first rendered")
    parser.add_argument("--conditions", nargs="+", choices=sorted(CONDITIONS), default=["nominal"],
                        help="the test views' conditions, each on the same views where --view-seed is given")
    parser.add_argument("--view-seed", type=int, default=None, help="the test views' own seed (default: --seed's "
                        "generator, after the demos)")
    parser.add_argument("--methods", nargs="+", default=["distilled", "unverified", "pixel", "unverified-pixel"])
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    from kalm_runtime.compute import configure_torch

    configure_torch()
    results = [run_task(task, args) for task in args.tasks]
    for result in results:
        print(f"\n{result['task']}: distilled in {result['distill_s']:.1f} s ({result['rounds']} round(s)): "
              f"{result['distill_message']}; detection median {result['detect_ms_median']:.0f} ms; the object's "
              f"true yaw symmetry: {result.get('true_yaw_symmetry', 1)}-fold, the skill's: "
              f"{result.get('skill_yaw_symmetry', '-')}")
        print(f"{'method bin':22s} {'n':>5s} {'found':>6s} {'median':>8s} {'<2cm|found':>10s} {'<2cm all':>9s}")
        for key, row in result["summary"].items():
            median = "-" if row["median_cm"] is None else f"{row['median_cm']:.1f} cm"
            within = "-" if row["within_2cm_of_found"] is None else f"{row['within_2cm_of_found']:.0%}"
            print(f"{key:22s} {row['keypoint_views']:5d} {row['found']:6.0%} {median:>8s} {within:>10s} "
                  f"{row['within_2cm_of_all']:9.0%}")
        missed = sorted(round(r["elevation"]) for r in result["records"]
                        if r["method"] == "distilled" and np.isnan(r["errors"]).all())
        print(f"camera elevations (deg) of the views where the distilled detection found nothing: {missed}")
        for condition in args.conditions:
            distilled = [r for r in result["records"] if r["method"].split()[0] == "distilled"
                         and r["condition"] == condition]
            if distilled:
                print(f"{condition}: {refusal_summary(distilled)}")
    if args.out:
        args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "results": results},
                                       indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
