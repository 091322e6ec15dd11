"""`kalm demo` (`make demo`): the main job, offline on a CPU, through the ROS 2 graph.

1. record demos of the task in the MuJoCo Franka cell with the scripted expert (`kalm record`, rosbag2 MCAP);
2. distill keypoints through the /kalm/distill action (offline backends) into a skill directory;
3. turn the bags into training demos and train the keypoint-conditioned Diffuser (`kalm train`);
4. launch sim_cell.launch.yaml and run trials on new random scenes and views through /kalm/run_skill;
5. write runs/<timestamp>/report.md: keypoint overlays, sampled and executed trajectories, per-stage timings,
   success table.
"""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
import time
from pathlib import Path

from kalm_cell.run_cli import run_trials
from kalm_cell.sim.tasks import DEFAULT_TASK, TASKS, task_names
from kalm_runtime.errors import CliError

CELL_CAMERA_DISTANCE = (0.9, 1.3)  # m: a scene camera in a real Franka cell sits about a metre from the object


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", default=DEFAULT_TASK, choices=task_names(),
                        help=f"sim task (default {DEFAULT_TASK})")
    parser.add_argument("--demos", type=int, default=10, help="demonstrations to record (default 10)")
    parser.add_argument("--trials", type=int, default=20, help="evaluation trials on new scenes (default 20)")
    parser.add_argument("--steps", type=int, help="training steps (default: the policy config's)")
    parser.add_argument("--out", type=Path, help="run folder (default runs/<timestamp>-demo)")
    parser.add_argument("--camera-distance", type=float, nargs=2, default=CELL_CAMERA_DISTANCE, metavar=("MIN", "MAX"),
                        help="scene camera distance range in m (default 0.9 1.3: a RealSense in a Franka cell; "
                             "the paper's Meta-World range is 1.5 2.0)")


def step_banner(title: str) -> float:
    print(f"\n=== {title} ===", flush=True)
    return time.monotonic()


def _kalm(*args: str) -> None:
    result = subprocess.run([sys.executable, "-m", "kalm_cell.cli", *args])
    if result.returncode != 0:
        raise CliError(f"`kalm {' '.join(args)}` failed (exit {result.returncode})")


def _distill(bags: list[Path], task_text: str, skill_dir: Path, log_path: Path) -> None:
    from kalm_cell.cell_client import CellClient
    from kalm_msgs.action import Distill

    with open(log_path, "w") as log:
        server = subprocess.Popen([sys.executable, "-m", "kalm_cell.cli", "launch", "kalm_bringup",
                                   "distill.launch.yaml"], stdout=log, stderr=subprocess.STDOUT)
        try:
            with CellClient("kalm_demo_distill") as cell:
                last = [""]

                def show(feedback) -> None:
                    line = f"  [{feedback.progress * 100:5.1f}%] {feedback.stage}: {feedback.detail}"
                    if line != last[0]:
                        print(line, flush=True)
                        last[0] = line

                goal = Distill.Goal(task=task_text, demo_paths=[str(b) for b in bags], skill_name=skill_dir.name,
                                    output_dir=str(skill_dir), vlm="offline", segmenter="offline", features="xfeat")
                result = cell.distill(goal, on_feedback=show)
        finally:
            server.send_signal(signal.SIGINT)
            try:
                server.wait(timeout=20)
            except subprocess.TimeoutExpired:
                server.kill()
    if not result.success:
        raise CliError(f"distillation failed: {result.message} (report: {result.report_path or 'none'})")
    print(f"  {result.num_keypoints} keypoints -> {result.skill_dir} (report {result.report_path})")


def prepare_skill(task: str, demos: int, out: Path, camera_distance: tuple[float, float],
                  steps: int | None = None) -> tuple[Path, dict[str, float]]:
    """Steps 1-3 of the main job for one task: record demos into out/demos/TASK, distill them through the
    /kalm/distill action into out/skills/TASK, train its Diffuser. Returns the skill directory and step times."""
    from kalm_cell.skill_demos import demo_bags, export_policy_demos

    demos_dir, skill_dir = out / "demos" / task, out / "skills" / task
    timings: dict[str, float] = {}
    t = step_banner(f"1/4 record {demos} demos of {task} in the MuJoCo Franka cell")
    _kalm("record", "--task", task, "--demos", str(demos), "--out", str(demos_dir), "--camera-distance",
          *[str(d) for d in camera_distance])
    bags = demo_bags(demos_dir)
    timings["record"] = time.monotonic() - t

    t = step_banner("2/4 distill keypoints through /kalm/distill (offline backends)")
    _distill(bags, TASKS[task].text, skill_dir, out / f"distill_{task}.log")
    timings["distill"] = time.monotonic() - t

    t = step_banner("3/4 train the keypoint-conditioned Diffuser")
    export_policy_demos(bags, skill_dir)
    _kalm("train", str(skill_dir), *(["--steps", str(steps)] if steps else []))
    timings["train"] = time.monotonic() - t
    return skill_dir, timings


def run(args: argparse.Namespace) -> int:
    started = time.monotonic()
    out = (args.out or Path("runs") / f"{time.strftime('%Y%m%d-%H%M%S')}-demo").resolve()
    skill_dir, timings = prepare_skill(args.task, args.demos, out, tuple(args.camera_distance), args.steps)

    t = step_banner(f"4/4 run {args.trials} trials on new scenes through /kalm/run_skill")
    report = run_trials(skill_dir, args.task, skill_dir.name, args.trials, 1000, False, out,
                        camera_distance=tuple(args.camera_distance))
    timings["run"] = time.monotonic() - t
    timings["total"] = time.monotonic() - started
    with open(report, "a") as handle:
        handle.write("\n## Time per step\n\n| step | seconds |\n|---|---|\n" +
                     "".join(f"| {k} | {v:.0f} |\n" for k, v in timings.items()))
    print(f"\nmake demo finished in {timings['total'] / 60:.1f} min: {report}")
    return 0
