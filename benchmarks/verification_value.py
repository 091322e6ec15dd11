"""What verification buys: distillation with and without it, seeded from each demo in turn, in the Meta-World
policy benchmark's own views, scored against the simulator's ground truth.

    MUJOCO_GL=osmesa KALM_TORCH_THREADS=1 python -m benchmarks.verification_value --task drawer-open --views 40 \
        --out /tmp/verification_value.json

The 10 expert demos of `kalm bench metaworld` seed 0 (their initial RGBD views) are distilled with the offline
backends once per seed demo (each demo as the seed in turn, the others verifying):
  verified   : Algorithm 1 as `kalm distill` runs it (delta, gamma, re-proposal up to 4 rounds); a distillation
               that no round passes is refused (no skill).
  unverified : the same first round with verification switched off (every candidate kept), 8 FPS picks.
Each skill then detects its keypoints in the first `--views` test episodes' views. Ground truth: keypoints are
rigid with the object's root body in the initial state (the articulation starts where the env's reset leaves
it), so a keypoint's true position in a test scene is the seed scene's, moved by the change of the object pose.
"within 2 cm (all)" counts a keypoint that was not found as a miss. `--set NAME=VALUE` overrides a
RegistrationConfig field for detection (e.g. yaw_margin_deg=-1: no yaw window).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from benchmarks.cell_detection import registration_config
from benchmarks.metaworld_distilled import demo_scenes, frame_of, object_local, object_world

UNVERIFIED = {"delta": 1.0, "gamma": 0.0, "min_visible": 0.0, "min_keypoints": 1, "max_rounds": 1}


def distilled_skill(demos, contacts, task: str, config, out: Path):
    """(skill directory or None, message) for one distillation of `demos` (seed first)."""
    from kalm_perception.distill import DistillationError, Distiller
    from kalm_perception.pipeline import DistillRequest, make_backends
    from kalm_perception.skill import write_skill

    proposer, segmenter, _ = make_backends(DistillRequest(task=task, demos=[], out_dir=out))
    distiller = Distiller(proposer, segmenter, config)
    try:
        result = distiller.run(demos, task, contacts)
    except DistillationError as exc:
        return None, str(exc)
    count = len(result.keypoints)  # descriptors are not used by the registration detector
    write_skill(out, task, result, [d.frame for d in demos], proposer.grid, np.zeros((count, 64), np.float32),
                np.zeros((count, 33), np.float32), {"vlm": proposer.name}, {})
    return out, result.message


def score(skill_dir: Path, seed_scene, test_scenes: list, config) -> dict:
    from kalm_perception.detect import KeypointDetector

    detector = KeypointDetector(skill_dir, registration_config=config)
    with np.load(skill_dir / "keypoints.npz") as data:
        local = object_local(data["positions"], seed_scene.object_pose)
    errors, found = [], []
    for scene in test_scenes:
        detection = detector.detect(frame_of(scene))
        hit = np.array([m.found for m in detection.matches])
        error = np.linalg.norm(detector.positions(detection) - object_world(local, scene.object_pose), axis=1)
        errors += error[hit].tolist()
        found += hit.tolist()
    errors = np.asarray(errors)
    return {"keypoint_views": len(found), "found": float(np.mean(found)),
            "median_cm": float(np.median(errors) * 100) if len(errors) else None,
            "within_2cm_of_all": float((errors < 0.02).sum() / len(found))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--views", type=int, default=40)
    parser.add_argument("--image-size", default="320x240")
    parser.add_argument("--seed-demos", default="all", help="comma-separated demo indices to seed from (default all)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a RegistrationConfig field for detection, e.g. yaw_margin_deg=-1 (repeatable)")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--keep-skills", type=Path, default=None, metavar="DIR",
                        help="write the skills (report.md, overlays) under DIR instead of a temporary directory")
    args = parser.parse_args(argv)

    from kalm_cell.metaworld_benchmark import TEST_SPLIT, scene_seed
    from kalm_envs.metaworld.world import MetaWorldWorld
    from kalm_perception.distill import DistillConfig, contact_cue
    from kalm_perception.proposal import Demo
    from kalm_runtime.compute import configure_torch

    configure_torch()
    detection_config = registration_config(args.set)
    width, height = (int(v) for v in args.image_size.split("x"))
    world = MetaWorldWorld(args.task, render=True, width=width, height=height)
    kept = demo_scenes(world, args.seed, args.demos)
    test_scenes = [world.reset(scene_seed(args.seed, TEST_SPLIT, i)) for i in range(args.views)]
    world.close()
    demos = [Demo(frame_of(scene, f"demo{k}"), demo.ee_poses[:, :3, 3], 1.0 - demo.gripper, name=f"demo{k}")
             for k, (scene, demo) in enumerate(kept)]
    contacts = [contact_cue(d) for d in demos]
    rows = []
    with tempfile.TemporaryDirectory() as scratch:
        tmp = args.keep_skills or scratch
        seeds = range(len(demos)) if args.seed_demos == "all" else [int(s) for s in args.seed_demos.split(",")]
        for seed in tqdm(seeds, desc=f"{args.task} seeds", unit="seed"):
            order = [seed] + [i for i in range(len(demos)) if i != seed]
            row = {"seed_demo": seed}
            for method, config in (("verified", DistillConfig()), ("unverified", DistillConfig(**UNVERIFIED))):
                started = time.perf_counter()
                skill, message = distilled_skill([demos[i] for i in order], [contacts[i] for i in order],
                                                 args.task, config, Path(tmp) / f"{method}{seed}")
                row[method] = {"message": message[:300], "distill_s": round(time.perf_counter() - started, 1)}
                if skill is not None:
                    row[method] |= score(skill, kept[seed][0], test_scenes, detection_config)
            rows.append(row)
            print(json.dumps(row), flush=True)
    args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows}, indent=1))
    print(table(rows))
    return 0


def table(rows: list[dict]) -> str:
    def cell(entry: dict) -> str:
        if "within_2cm_of_all" not in entry:
            return "refused"
        return f"{entry['within_2cm_of_all']:.0%} ({entry['median_cm']:.1f} cm)" if entry["median_cm"] is not None \
            else f"{entry['within_2cm_of_all']:.0%}"

    lines = ["| seed demo | verified: within 2 cm of all (median of found) | unverified |", "|---|---|---|"]
    lines += [f"| demo{r['seed_demo']} | {cell(r['verified'])} | {cell(r['unverified'])} |" for r in rows]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
