"""`kalm distill`: distil task keypoints from recorded demos into a skill directory. A skill already there is
replaced only with --overwrite (its files are kept as *.bak; a checkpoint trained for the old keypoints then refuses
to load until `kalm train SKILL --overwrite`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from kalm_cell.cli import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, help='task description, e.g. "open the drawer"')
    parser.add_argument("--demos", required=True, nargs="+", help="rosbag2 directories/files, or folders of them")
    parser.add_argument("--out", required=True, help="skill directory to write, e.g. skills/drawer")
    parser.add_argument("--vlm", default="offline", help="offline (default) | openai:<model>")
    parser.add_argument("--base-url", default=None, help="OpenAI-compatible endpoint (default $OPENAI_BASE_URL)")
    parser.add_argument("--segmenter", default="offline", help="offline (default) | sam:<local checkpoint dir>")
    parser.add_argument("--features", default="xfeat", help="xfeat (default) | dinov2:<local model dir>")
    parser.add_argument("--camera-pose", default=None,
                        help="camera optical frame in the base frame as 'x y z qx qy qz qw' (default: /tf_static)")
    parser.add_argument("--color-topic", default=None)
    parser.add_argument("--depth-topic", default=None)
    parser.add_argument("--camera-info-topic", default=None)
    parser.add_argument("--joint-states-topic", default=None)
    parser.add_argument("--ee-pose-topic", default=None, help="PoseStamped topic; default: forward kinematics")
    parser.add_argument("--base-frame", default=None)
    parser.add_argument("--rounds", type=int, default=4, help="maximum proposal rounds")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a skill already in --out (its files are kept as *.bak)")


def _camera_pose(text: str | None):
    if text is None:
        return None
    from kalm_msgs_py.errors import MessageFormatError
    from kalm_msgs_py.poses import xyz_quaternion_to_matrix

    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise CliError(f"--camera-pose: '{text}' is not 7 numbers 'x y z qx qy qz qw'") from None
    if len(values) != 7:
        raise CliError(f"--camera-pose: expected 7 numbers 'x y z qx qy qz qw', got {len(values)}")
    try:
        return xyz_quaternion_to_matrix(values, "--camera-pose")
    except MessageFormatError as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from tqdm import tqdm

    from kalm_perception.demos import DemoError, DemoTopics
    from kalm_perception.pipeline import DistillRequest, distill_skill
    from kalm_runtime.files import ExistingFileError

    overrides = {name: value for name, value in (
        ("color", args.color_topic), ("depth", args.depth_topic), ("camera_info", args.camera_info_topic),
        ("joint_states", args.joint_states_topic), ("ee_pose", args.ee_pose_topic),
        ("base_frame", args.base_frame)) if value is not None}
    request = DistillRequest(task=args.task, demos=list(args.demos), out_dir=Path(args.out), vlm=args.vlm,
                             segmenter=args.segmenter, features=args.features, base_url=args.base_url,
                             topics=replace(DemoTopics(), **overrides), camera_pose=_camera_pose(args.camera_pose),
                             max_rounds=args.rounds, overwrite=args.overwrite)
    bar = tqdm(total=100, unit="%", desc="distill", bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}] {postfix}",
               dynamic_ncols=True)
    last = [""]

    def progress(stage: str, value: float, detail: str) -> None:
        """Each stage's start as a line of its own (what it works on); the bar: the round, its stage and the
        time left (kalm_perception.distill: '... [round 1 of up to 4, stage 4/5 verify, ...]')."""
        what, _, where = detail.partition(" [")
        if stage != last[0]:
            tqdm.write(f"distill: {stage}: {what}", file=sys.stderr)
            last[0] = stage
        bar.n = round(100 * value, 1)
        bar.set_postfix_str(where.rstrip("]") or f"{stage}: {what}")
        bar.refresh()

    try:
        outcome = distill_skill(request, progress)
    except ExistingFileError as exc:
        raise CliError(f"{exc}: pass --overwrite to replace the skill (its files are kept as *.bak)") from None
    except (DemoError, ValueError) as exc:
        raise CliError(str(exc)) from None
    finally:
        bar.close()
    print(outcome.message)
    print(f"report: {outcome.report_path}")
    return 0 if outcome.success else 1
