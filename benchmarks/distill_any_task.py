"""Distillation on any Meta-World v3 task with an articulated or movable part, scored against the model's bodies.

    MUJOCO_GL=osmesa KALM_TORCH_THREADS=1 nice -n 15 python -m benchmarks.distill_any_task \
        --tasks door-open-v3,drawer-open-v3 --demos 8 --seed 0 --out /tmp/distill_any.json

Per task: D demos rendered as the perception accuracy benchmark renders them (random object pose and camera in
the paper's range, Meta-World's scripted expert; `benchmarks.perception_accuracy.make_demos`), each with its last
frame: the object's joints at the expert's end state, seen from the same camera. The expert runs on the unrotated
object, so its arm's end pose does not fit the turned object; the last frame is rendered without the arm (a real
recording's last frame shows it). Distillation runs with the offline backends (`Distiller`, what `kalm distill`
runs); the keypoints' true bodies come from the seed demo's segmentation render and the object and its moving
part from the model (`benchmarks.metaworld_bodies`: no per-task table). Reported per task: success, candidates
verified per round, seconds, the share of keypoints on the moving part and on the object, outlier demos, and the
run-time search windows the skill records (`position_window_m`: the position window's radius; `yaw_window_deg`:
the yaw window's half width, None where every yaw is open), each keypoint's true body by name
(`keypoint_bodies`). `--max-outliers 0` flags no demo (to compare).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.metaworld_bodies import keypoint_shares, task_bodies
from benchmarks.perception_accuracy import make_demos
from benchmarks.perception_metaworld import MetaWorldScenes, ground_truth_local
from kalm_perception.distill import DistillationError, DistillConfig, Distiller, contact_cue, seed_order
from kalm_perception.proposal import Demo, OfflineProposer
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.yaw import position_window, yaw_window
from kalm_perception.segmentation import OfflineSegmenter
from kalm_perception.skill import write_report


def moving_joints(scenes: MetaWorldScenes, bodies) -> list[int]:
    """The qpos addresses of the hinge and slide joints that move the object's moving part."""
    model = scenes.model
    return [int(model.jnt_qposadr[j]) for j in range(model.njnt) if int(model.jnt_bodyid[j]) in bodies.moving
            and int(model.jnt_type[j]) in (2, 3)]


def with_last_frames(scenes: MetaWorldScenes, demos: list[Demo], rendered: list, bodies) -> list[Demo]:
    """Each demo with its last frame (module docstring): the expert's end joint state on the rendered scene."""
    import mujoco

    from benchmarks.perception_accuracy import expert_path

    addresses = moving_joints(scenes, bodies)
    original = scenes.set_object
    robot_alpha = scenes.model.geom_rgba[scenes.robot_geoms, 3].copy()
    out = []
    for demo, scene in zip(demos, rendered, strict=True):
        expert_path(scenes, scene.params)
        end = scenes.data.qpos[addresses].copy()

        def at_end(params, end=end):
            original(params)
            scenes.data.qpos[addresses] = end
            mujoco.mj_forward(scenes.model, scenes.data)

        scenes.set_object = at_end
        scenes.model.geom_rgba[scenes.robot_geoms, 3] = 0.0
        try:
            last = scenes.render(scene.params)
        finally:
            scenes.set_object = original
            scenes.model.geom_rgba[scenes.robot_geoms, 3] = robot_alpha
        out.append(Demo(demo.frame, demo.ee_positions, demo.gripper_closed, demo.name,
                        final_frame=None if last is None else last.frame))
    original(rendered[-1].params)
    return out


def run_task(task: str, args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    scenes = MetaWorldScenes(task, args.width, args.height)
    try:
        bodies = task_bodies(scenes.model)
        demos, rendered = make_demos(scenes, args.demos, rng, np.radians(args.yaw))
        if not args.no_motion:
            demos = with_last_frames(scenes, demos, rendered, bodies)
        contacts = [contact_cue(d) for d in demos]
        start = time.perf_counter()
        distiller = Distiller(OfflineProposer(), OfflineSegmenter(), DistillConfig(max_rounds=args.rounds,
                                                                                 max_outliers=args.max_outliers),
                              progress=lambda stage, value, detail: print(
                                  f"  [{time.perf_counter() - start:6.1f} s] {stage} {value:.0%} {detail}",
                                  file=sys.stderr) if args.verbose else None)
        row = {"task": task, "bodies": bodies.describe(scenes.model), "demos": len(demos)}
        try:
            result = distiller.run(demos, task, contacts, seed_order(demos, contacts))
        except DistillationError as exc:
            result, row["message"] = exc.result, str(exc)
        if args.reports:
            write_report(args.reports / task, result, [d.frame for d in demos], distiller.proposer.grid)
        row |= {"success": result.success, "seconds": round(time.perf_counter() - start, 1),
                "verified_per_round": [int(r.kept.sum()) if r.kept is not None else None for r in result.rounds],
                "candidates": distiller.config.num_candidates,
                "outliers": {name: why for r in result.rounds for name, why in r.outlier_names.items()},
                "choices": [r.choice.rationale if r.choice else r.failure for r in result.rounds]}
        if result.success:
            true_bodies, _ = ground_truth_local(rendered[result.demo_order[0]], result.keypoint_pixels)
            row |= keypoint_shares(true_bodies, bodies) | {"message": result.message} | search_windows(result)
            row["keypoint_bodies"] = [scenes.model.body(int(b)).name or str(int(b)) if b >= 0 else "(none)"
                                      for b in true_bodies]
        return row
    finally:
        scenes.close()


def search_windows(result) -> dict:
    """The run-time windows a skill distilled to `result` gives detection (`KeypointDetector`'s, at the default
    margins): the position window's radius (m) and the yaw window's half width (deg); None where there is none."""
    windows = RegistrationConfig().windows
    near = position_window(result.demo_positions, windows.position_margin)
    turn = yaw_window(result.demo_yaws_deg, windows.yaw_margin_deg)
    return {"position_window_m": None if near is None else round(near[1], 3),
            "yaw_window_deg": None if turn is None else round(float(np.degrees(turn.half_width)), 1)}


def table(rows: list[dict]) -> str:
    lines = ["| task | distilled | verified per round (of 50) | seconds | keypoints on moving part | on object | "
             "outlier demos |", "|---|---|---|---|---|---|---|"]
    for row in rows:
        moving, on_object = (f"{row[k]:.0%}" if k in row else "-" for k in ("on_moving", "on_object"))
        outliers = "; ".join(f"{n}: {w}" for n, w in row["outliers"].items()) or "none"
        lines.append(f"| {row['task']} | {'yes' if row['success'] else 'no'} | "
                     f"{', '.join('-' if v is None else str(v) for v in row['verified_per_round'])} | "
                     f"{row['seconds']:.0f} | {moving} | {on_object} | {outliers} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", required=True, help="comma-separated Meta-World v3 env names")
    parser.add_argument("--demos", type=int, default=8)
    parser.add_argument("--rounds", type=int, default=4)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--yaw", type=float, default=45.0, help="object yaw range +- (deg)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--max-outliers", type=float, default=DistillConfig().max_outliers,
                        help="share of the verifying demos that may be set aside as outliers (0: none)")
    parser.add_argument("--no-motion", action="store_true", help="demos without their last frame")
    parser.add_argument("--verbose", action="store_true")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--reports", type=Path, help="write each task's distillation report.md here")
    args = parser.parse_args(argv)
    from kalm_runtime.compute import configure_torch

    configure_torch()
    rows = []
    for task in args.tasks.split(","):
        rows.append(run_task(task, args))
        print(json.dumps(rows[-1]), flush=True)
        if args.out:
            args.out.write_text(json.dumps({"args": {k: str(v) for k, v in vars(args).items()}, "rows": rows},
                                           indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
