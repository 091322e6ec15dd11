"""Keypoint detection in the MuJoCo Franka cell: accuracy against the simulator's ground truth, and time.

    python -m benchmarks.cell_detection SKILL_DIR DEMOS_DIR [--task drawer-open] [--views 40] [--first-seed 1000]
                                        [--camera-distance 0.9 1.3] [--fixed-camera] [--json OUT.json]
                                        [--lighting random|nominal] [--brightness 0.45 --temperature 1]
                                        [--occluder 0.15]
                                        [--set accept_score=0.6 ...] [--against crop_margin=-1 ...]
                                        [--against-checkout DIR]

SKILL_DIR is a distilled skill (`kalm distill`), DEMOS_DIR the folder of bags it was distilled from (`kalm record`):
the bag whose camera is the skill's reference camera is the seed demo, and its /kalm/sim/object_pose gives the
object's pose in the seed frame. Each keypoint is rigidly attached to the object
(it lies on the closed drawer / the resting part at the start of every episode), so its true position in a new
scene is T_object(new) @ inv(T_object(seed)) @ keypoint. New scenes are the cell's own randomisation (object pose
and scene camera by seed, in process, no ROS); detection is `kalm_perception.detect.KeypointDetector`, the core
the perception node runs; `--set NAME=VALUE` overrides a RegistrationConfig field (to compare settings). Prints a
markdown table for docs/benchmarks.md.

`--against NAME=VALUE` also runs a second detector, with those overrides on top of `--set`'s, on every view, the
two in alternating order, and prints both median times, the median of the per-view differences and the views
where the two place the keypoints differently: a comparison of settings that holds on a machine whose speed drifts
from minute to minute (runs a few minutes apart differed by 30% here). `--against blas_threads=N` runs the second
detector on N BLAS threads instead (the first runs on $KALM_BLAS_THREADS, `kalm_runtime.compute.configure_blas`),
`--against perception_threads=N` on N perception threads (the first on $KALM_PERCEPTION_THREADS,
`kalm_runtime.compute.parallel_map`), and `--against open3d_threads=N` with Open3D's TBB pool at N threads (the first
at Open3D's default, one per core). `--against-checkout DIR` compares with another checkout's detector in the same
way (a git worktree of an older commit: `git worktree add DIR COMMIT`), run in a child process that imports DIR's
packages, on the same skill, the same views and `--set`'s settings.

Conditions (issue 26): `--lighting random` (the default) draws each view's light from the cell's randomisation
(brightness 0.4-1.5x, warm to cool; `nominal`: the scene's own light); `--brightness B --temperature T` lights
every view so instead (T in [-1, 1]: cool to warm); `--occluder SIZE` puts a grey plate of that side (m) 0.3 m in
front of the keypoints, shifted at random by up to a third of its side. Every view logs the detection's confidence
and refusal; the summary counts the confident wrong answers (set median error > 5 cm, reported found) and the views
answered among those where the detector before the refusal was right (set median error < 2 cm).

Each view's CPU steal is logged too: the share of the cores' time the hypervisor gave to other guests during its
detection (/proc/stat). On the 2-core project machine it changed within minutes: 20 button-side views at a median
14% steal took 440 ms median, 100 views at 2% a few minutes later 312 ms. The summary gives the median over the
views with under 5% steal beside the median over all.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm


def seed_object_pose(demos_dir: Path, reference_camera: np.ndarray) -> np.ndarray:
    """The object pose in the skill's seed demo: the bag whose camera is the skill's reference camera."""
    from kalm_msgs_py.bags import first_message
    from kalm_msgs_py.poses import pose_to_matrix

    for bag in sorted(p for p in demos_dir.iterdir() if (p / "metadata.yaml").is_file()):
        camera = pose_to_matrix(first_message(bag, "/camera/camera/pose").pose)
        if np.allclose(camera, reference_camera, atol=1e-4):
            return pose_to_matrix(first_message(bag, "/kalm/sim/object_pose").pose)
    raise SystemExit(f"no bag in {demos_dir} has the skill's reference camera: not the demos it was distilled from")


def registration_config(settings: list[str]):
    """RegistrationConfig with NAME=VALUE overrides (values parsed as the field's default type)."""
    from kalm_perception.registration.config import RegistrationConfig

    config = RegistrationConfig()
    types = {name: type(value) for name, value in config.settings().items()}
    overrides = {}
    for setting in settings:
        name, _, value = setting.partition("=")
        if name not in types or types[name] not in (int, float):
            raise SystemExit(f"--set {setting}: not a numeric RegistrationConfig field ({', '.join(types)})")
        overrides[name] = types[name](value)
    return config.with_settings(**overrides)


THREAD_SETTINGS = ("blas_threads", "perception_threads", "open3d_threads")
LOW_STEAL = 0.05


def cpu_ticks() -> np.ndarray | None:
    """All cores' CPU ticks so far (user, nice, system, idle, iowait, irq, softirq, steal) from /proc/stat; None
    where there is none (not Linux)."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return None
    return np.array([int(value) for value in fields[1:9]])


def steal_fraction(before: np.ndarray | None, after: np.ndarray | None) -> float:
    """The share of the ticks between two `cpu_ticks` readings that the hypervisor stole (NaN if unknown)."""
    if before is None or after is None or (after - before).sum() <= 0:
        return float("nan")
    return float((after[7] - before[7]) / (after - before).sum())


def timed_detection(detector, frame, threads: dict[str, int] | None = None) -> tuple[object, float]:
    """The detection and its seconds, on `threads`' BLAS, perception and Open3D threads where given (else as
    configured)."""
    import open3d as o3d
    from threadpoolctl import threadpool_limits

    threads = threads or {}
    configured = os.environ.get("KALM_PERCEPTION_THREADS")
    if "perception_threads" in threads:  # `parallel_map` reads it on every call
        os.environ["KALM_PERCEPTION_THREADS"] = str(threads["perception_threads"])
    open3d_threads = o3d.utility.get_max_threads()
    o3d.utility.set_max_threads(threads.get("open3d_threads", open3d_threads))
    try:
        with threadpool_limits(limits=threads.get("blas_threads"), user_api="blas"):  # None: as configured
            started = time.perf_counter()
            detection = detector.detect(frame)
            return detection, time.perf_counter() - started
    finally:
        o3d.utility.set_max_threads(open3d_threads)
        if configured is None:
            os.environ.pop("KALM_PERCEPTION_THREADS", None)
        else:
            os.environ["KALM_PERCEPTION_THREADS"] = configured


class CheckoutDetector:
    """Another checkout's `KeypointDetector` in a child process (`serve`): called on a frame, its keypoint
    positions and seconds."""

    def __init__(self, checkout: Path, skill_dir: Path, settings: list[str]) -> None:
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(checkout.resolve()),
                                                                          os.environ.get("PYTHONPATH")]))}
        self.child = subprocess.Popen([sys.executable, __file__, "--serve", str(skill_dir), *settings],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, env=env)
        imported = self._receive()
        if not Path(imported).resolve().is_relative_to(checkout.resolve()):
            self.close()
            raise SystemExit(f"--against-checkout {checkout}: the child imported kalm_perception from {imported}, "
                             "not from the checkout")
        done = subprocess.run(["git", "-C", str(checkout), "log", "-1", "--format=%h"], capture_output=True,
                              text=True)
        self.label = f"checkout {checkout} ({done.stdout.strip() or 'not a git checkout'})"

    def _receive(self):
        try:
            return pickle.load(self.child.stdout)
        except EOFError:
            raise SystemExit(f"the checkout's detector stopped (exit {self.child.wait()}); its error is above") \
                from None

    def __call__(self, frame) -> tuple[np.ndarray, float]:
        pickle.dump((frame.rgb, frame.depth, frame.K, frame.T_world_cam, frame.name), self.child.stdin)
        self.child.stdin.flush()
        return self._receive()

    def close(self) -> None:
        self.child.stdin.close()
        self.child.wait()


def serve(skill_dir: str, settings: list[str]) -> int:
    """`CheckoutDetector`'s child: pickled frames on stdin, (positions, seconds) pickled to stdout; first, where
    kalm_perception was imported from. Everything else printed goes to stderr."""
    protocol = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)

    import kalm_perception
    from kalm_perception.detect import KeypointDetector
    from kalm_perception.geometry import RGBDFrame
    from kalm_runtime.compute import configure_torch

    configure_torch()
    detector = KeypointDetector(skill_dir, registration_config=registration_config(settings))
    pickle.dump(kalm_perception.__file__, protocol)
    protocol.flush()
    while True:
        try:
            rgb, depth, K, T_world_cam, name = pickle.load(sys.stdin.buffer)
        except EOFError:
            return 0
        detection, seconds = timed_detection(detector, RGBDFrame(rgb, depth, K, T_world_cam, name=name))
        pickle.dump((detector.positions(detection), seconds), protocol)
        protocol.flush()


def _missed(errors: list[float]) -> bool:
    errors = np.asarray(errors)
    found = np.isfinite(errors)
    return found.sum() < len(errors) / 2 or float(np.median(errors[found])) >= 0.02


WRONG, RIGHT = 0.05, 0.02  # a set's median error (m): wrong beyond, right within


def set_error(errors: np.ndarray) -> float:
    """The set's error: the median over its found keypoints (NaN: none found)."""
    found = errors[np.isfinite(errors)]
    return float(np.median(found)) if len(found) else float("nan")


def refusal_summary(rows: list[dict]) -> str:
    """Confident wrong answers and answers kept, as one line (see the module doc)."""
    answered = np.array([r["answered"] for r in rows])
    raw = np.array([r["raw_set_error"] for r in rows])
    final = np.array([r["set_error"] for r in rows])
    wrong = answered & (np.nan_to_num(final, nan=0.0) > WRONG)
    right = np.nan_to_num(raw, nan=1.0) < RIGHT
    raw_wrong = np.nan_to_num(raw, nan=0.0) > WRONG
    kept = answered[right].mean() if right.any() else float("nan")
    return (f"confident wrong (set > {WRONG * 100:.0f} cm, reported found): {int(wrong.sum())}/{len(rows)} views "
            f"({wrong.mean():.0%}; before the refusal {int(raw_wrong.sum())}); answered where the unrefused "
            f"detection was right (< {RIGHT * 100:.0f} cm): {int(answered[right].sum())}/{int(right.sum())} "
            f"({kept:.0%}); refusals: {sorted({r['refusal'].split(':')[0] for r in rows if r['refusal']})}")


def occluded_frame(frame, truth: np.ndarray, size: float, seed: int):
    """`frame` with a plate of side `size` in front of the keypoints (`add_occluder`), shifted by the seed."""
    from benchmarks.perception_metaworld import add_occluder

    offset = np.random.default_rng([seed, 26]).uniform(-1 / 3, 1 / 3, size=2)
    return add_occluder(frame, truth.mean(axis=0), size, offset)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("skill_dir", type=Path)
    parser.add_argument("demos_dir", type=Path)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--views", type=int, default=40)
    parser.add_argument("--first-seed", type=int, default=1000)
    parser.add_argument("--camera-distance", type=float, nargs=2, default=(0.9, 1.3))
    parser.add_argument("--fixed-camera", action="store_true")
    parser.add_argument("--json", type=Path, help="write every view's figures here")
    parser.add_argument("--lighting", choices=["random", "nominal"], default="random",
                        help="each view's light: the cell's randomisation (default) or the scene's own")
    parser.add_argument("--brightness", type=float, help="light every view at this brightness (x the nominal)")
    parser.add_argument("--temperature", type=float, default=0.0, help="with --brightness: -1 cool .. 1 warm")
    parser.add_argument("--occluder", type=float, default=0.0, metavar="SIZE", help="a plate of this side (m)")
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="override a RegistrationConfig field, e.g. accept_score=0.6 (repeatable)")
    parser.add_argument("--against", action="append", default=[], metavar="NAME=VALUE",
                        help="time a second detector with these overrides too, view by view (repeatable)")
    parser.add_argument("--against-checkout", type=Path, metavar="DIR",
                        help="time another checkout's detector too, view by view (e.g. a worktree of an older commit)")
    args = parser.parse_args(argv)
    if args.against and args.against_checkout:
        raise SystemExit("--against and --against-checkout: one comparison at a time")

    from kalm_cell.sim.cell import CellConfig, SimCell
    from kalm_cell.sim.randomization import LightingSample, RandomizationConfig, light_tint
    from kalm_perception.detect import KeypointDetector
    from kalm_perception.geometry import RGBDFrame
    from kalm_runtime.compute import configure_torch

    configure_torch()
    against = [a for a in args.against if a.partition("=")[0] not in THREAD_SETTINGS]
    other_threads = {}
    for setting in set(args.against) - set(against):
        name, _, value = setting.partition("=")
        if not (value.isdigit() and int(value) >= 1):
            raise SystemExit(f"--against {setting}: {name} must be a whole number >= 1")
        other_threads[name] = int(value)
    detector = KeypointDetector(args.skill_dir, registration_config=registration_config(args.set))
    other, label = None, f"against {' '.join(args.against)}"
    if args.against:
        local = KeypointDetector(detector.skill, registration_config=registration_config(args.set + against))

        def other(frame) -> tuple[np.ndarray, float]:
            detection, seconds = timed_detection(local, frame, other_threads)
            return local.positions(detection), seconds
    elif args.against_checkout:
        other = CheckoutDetector(args.against_checkout, args.skill_dir, args.set)
        label = f"against {other.label}"
    seed_pose = seed_object_pose(args.demos_dir, detector.skill.reference_frame.T_world_cam)
    keypoints = detector.skill.groups.positions
    in_object = (np.linalg.inv(seed_pose) @ np.c_[keypoints, np.ones(len(keypoints))].T).T
    randomization = RandomizationConfig(camera_pose=not args.fixed_camera, lighting=args.lighting == "random",
                                        distance_range=tuple(args.camera_distance))
    cell = SimCell(args.task, CellConfig(randomization=randomization))
    rows, compared = [], []
    for seed in tqdm(range(args.first_seed, args.first_seed + args.views), desc="views", unit="view"):
        sample = cell.reset(seed)
        if args.brightness is not None:
            cell.apply_lighting(LightingSample(brightness=args.brightness, tint=light_tint(args.temperature)))
        rendered = cell.render()
        k = rendered.intrinsics
        K = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        frame = RGBDFrame(rendered.rgb, rendered.depth, K, rendered.extrinsics, name=f"seed {seed}")
        truth = (cell.object_pose() @ in_object.T).T[:, :3]
        if args.occluder > 0:
            frame = occluded_frame(frame, truth, args.occluder, seed)
        if other is not None and seed % 2 == 0:  # the two in alternating order
            against_positions, against_seconds = other(frame)
        ticks = cpu_ticks()
        detection, seconds = timed_detection(detector, frame)
        steal = steal_fraction(ticks, cpu_ticks())
        if other is not None and seed % 2 == 1:
            against_positions, against_seconds = other(frame)
        errors = np.linalg.norm(detector.positions(detection) - truth, axis=1)  # NaN where not found
        if other is not None:
            compared.append((seconds, against_seconds, np.allclose(detector.positions(detection),
                                                                  against_positions, atol=1e-4, equal_nan=True)))
        raw = np.array([m.position if m.found else np.full(3, np.nan) for m in detection.unrefused])
        raw_errors = np.linalg.norm(raw - truth, axis=1) if len(raw) else errors
        confidence = detection.confidence
        rows.append({"seed": seed, "seconds": seconds, "steal": steal, "found": int(detection.num_found),
                     "score": detection.registration_score, "errors": errors.tolist(),
                     "raw_errors": raw_errors.tolist(), "set_error": set_error(errors),
                     "raw_set_error": set_error(raw_errors), "answered": bool(detection.num_found),
                     "refusal": detection.refusal, "timings": detection.timings,
                     "confidence": None if confidence is None else confidence.value,
                     "checks": None if confidence is None else {
                         "agreement": confidence.agreement, "support": confidence.support,
                         "coverage": confidence.coverage, "occluded": int(confidence.occluded.sum()),
                         "keypoints": confidence.keypoints.round(3).tolist()},
                     "elevation_deg": float(np.degrees(sample.camera_elevation)),
                     "azimuth_deg": float(np.degrees(sample.camera_azimuth)),
                     "distance": float(sample.camera_distance)})
    cell.close()
    if isinstance(other, CheckoutDetector):
        other.close()
    errors = np.array([r["errors"] for r in rows])
    found = np.isfinite(errors)
    seconds = np.array([r["seconds"] for r in rows])
    within = (errors < 0.02) & found
    print(f"| task | views x keypoints | found | median error (found) | within 2 cm (found) | within 2 cm (all) "
          f"| detection median | p90 |\n|---|---|---|---|---|---|---|---|\n"
          f"| {args.task} | {len(rows)} x {errors.shape[1]} | {found.mean():.0%} | "
          f"{np.nanmedian(errors) * 100:.2f} cm | {within.sum() / max(found.sum(), 1):.0%} | {within.mean():.0%} | "
          f"{np.median(seconds) * 1000:.0f} ms | {np.percentile(seconds, 90) * 1000:.0f} ms |")
    steal = np.array([r["steal"] for r in rows])
    if np.isfinite(steal).any():
        calm = seconds[steal < LOW_STEAL]
        calm_median = f"{np.median(calm) * 1000:.0f} ms" if len(calm) else "none"
        print(f"CPU steal during a detection: median {np.nanmedian(steal):.0%}, above {LOW_STEAL:.0%} in "
              f"{int((steal >= LOW_STEAL).sum())}/{len(steal)} views; detection median over the {len(calm)} views "
              f"under {LOW_STEAL:.0%}: {calm_median}")
    print(refusal_summary(rows))
    misses = [(r["seed"], round(r["elevation_deg"]), round(r["azimuth_deg"])) for r in rows if _missed(r["errors"])]
    print(f"views with under half the keypoints found or their median >= 2 cm off (seed, elevation, azimuth): "
          f"{misses}")
    if compared:
        mine, theirs, same = (np.array(column) for column in zip(*compared, strict=True))
        print(f"{label}: median {np.median(theirs) * 1000:.0f} ms against "
              f"{np.median(mine) * 1000:.0f} ms; per view, median {np.median(theirs - mine) * 1000:+.0f} ms "
              f"({np.percentile(theirs - mine, 25) * 1000:+.0f} to {np.percentile(theirs - mine, 75) * 1000:+.0f} "
              f"ms quartiles); keypoints within 0.1 mm of each other in {same.sum()}/{len(same)} views")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(serve(sys.argv[2], sys.argv[3:]) if sys.argv[1:2] == ["--serve"] else main())
