"""`kalm call distill|run|detect`: call the running graph's /kalm/distill, /kalm/run_skill, /kalm/detect_keypoints.

The command line for what `ros2 action send_goal` / `ros2 service call` do on an apt ROS PC (pip ROS has no `ros2`
CLI): the work is done by the graph's nodes, here only the goal is sent, its feedback printed as it arrives and its
result printed at the end. `kalm distill` and `kalm run` do the work themselves (distil locally; launch a sim cell,
or use the running one); `kalm call` never starts a node.

    kalm call distill --task "open the top drawer" --demos demos/drawer-open --out skills/drawer-open
    kalm call run drawer-open --trials 3           # the skill the running cell loaded ("" = whichever it is)
    kalm call detect                               # keypoints in the perception node's latest frame

Ctrl-C cancels the goal and waits (at most 10 s, then as long for its result) for the server's answer; the exit
status is then 130. Otherwise 0 when the goal succeeded (the detection found keypoints), 1 when it failed (its
reason printed), 2 when no server answered (the message says what to launch). `--namespace` addresses a cell
launched with `namespace:=NAME`, as `kalm run --namespace`. Paths (`--demos`, `--out`) are made absolute here:
the distill node resolves them, and its working directory is its launcher's.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from kalm_runtime.errors import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    verbs = parser.add_subparsers(dest="verb", metavar="VERB", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--namespace", default="", help="the cell's namespace (a launch's namespace:=; default none)")
    common.add_argument("--server-wait", type=float, default=10.0,
                        help="s to wait for the server to appear (default 10)")

    distill = verbs.add_parser("distill", parents=[common], help="send a goal to /kalm/distill (distill.launch.yaml)",
                               description="Distil task keypoints on the running distill node (kalm_distill).")
    distill.add_argument("--task", required=True, help='task description, e.g. "open the top drawer"')
    distill.add_argument("--demos", required=True, nargs="+", help="rosbag2 directories/files, or folders of them")
    distill.add_argument("--out", help="skill directory to write (default: the node's skills_root/<--skill-name>)")
    distill.add_argument("--skill-name", help="the skill's name (default: --out's folder name)")
    distill.add_argument("--vlm", default="offline", help="offline (default) | openai:<model>")
    distill.add_argument("--segmenter", default="offline", help="offline (default) | sam:<local checkpoint dir>")
    distill.add_argument("--features", default="xfeat", help="xfeat (default) | dinov2:<local model dir>")
    distill.add_argument("--timeout", type=float, default=1800.0, help="s to wait for the result (default 1800)")
    distill.set_defaults(_call=_distill)

    run = verbs.add_parser("run", parents=[common], help="send a goal to /kalm/run_skill (the executive)",
                           description="Run the loaded skill on the running cell (sim or real) through the "
                                       "executive, as `ros2 action send_goal /kalm/run_skill ... --feedback`.")
    run.add_argument("skill", nargs="?", default="",
                     help="skill name, or its skill directory (default: whichever skill the cell loaded)")
    run.add_argument("--trials", type=int, default=1, help="trials in one goal (default 1)")
    run.add_argument("--dry-run", action="store_true", help="plan every trial, move nothing")
    run.add_argument("--timeout", type=float, default=None,
                     help="s to wait for the result (default 300 per trial)")
    run.set_defaults(_call=_run)

    detect = verbs.add_parser("detect", parents=[common], help="call /kalm/detect_keypoints (perception)",
                              description="Detect the loaded skill's keypoints in the perception node's latest "
                                          "frame.")
    detect.add_argument("--skill", default="", help="skill the request names (default: whichever is loaded)")
    detect.add_argument("--timeout", type=float, default=60.0, help="s to wait for the answer (default 60)")
    detect.add_argument("--json", action="store_true", help="print the keypoints as JSON")
    detect.set_defaults(_call=_detect)


def run(args: argparse.Namespace) -> int:
    from kalm_cell.cell_client import CellClient, GoalCancelled

    if getattr(args, "trials", 1) < 1:
        raise CliError(f"--trials must be at least 1, got {args.trials}")
    with CellClient("kalm_call", namespace=args.namespace, views=False) as cell:
        try:
            return args._call(cell, args)
        except GoalCancelled as cancelled:
            print(f"kalm call {args.verb}: interrupted: {cancelled}", file=sys.stderr)
            return 130


class FeedbackLines:
    """One line per feedback message that says something new (servers repeat themselves)."""

    def __init__(self, format_line) -> None:
        self.format_line, self.last = format_line, None

    def __call__(self, feedback) -> None:
        line = self.format_line(feedback)
        if line != self.last:
            print(line, flush=True)
            self.last = line


def _local(path: str) -> str:
    """`path` absolute when it names something here (the node resolves it from its own working directory)."""
    return str(Path(path).resolve()) if Path(path).exists() else path


def _distill(cell, args: argparse.Namespace) -> int:
    from kalm_msgs.action import Distill

    out = str(Path(args.out).resolve()) if args.out else ""
    name = args.skill_name or (Path(args.out).name if args.out else "")
    if not name:
        raise CliError("give --out (the skill directory) or --skill-name (then the node's skills_root/NAME)")
    goal = Distill.Goal(task=args.task, demo_paths=[_local(d) for d in args.demos], skill_name=name,
                        output_dir=out, vlm=args.vlm, segmenter=args.segmenter, features=args.features)
    show = FeedbackLines(lambda f: f"[{f.progress * 100:5.1f}%] {f.stage}: {f.detail}")
    result = cell.distill(goal, timeout=args.timeout, on_feedback=show, server_wait=args.server_wait)
    if not result.success:
        report = f" (report: {result.report_path})" if result.report_path else ""
        print(f"distillation failed: {result.message}{report}", file=sys.stderr)
        return 1
    print(f"{result.num_keypoints} keypoints -> {result.skill_dir} (report: {result.report_path})")
    if result.message:
        print(result.message)
    print(f"next: kalm train {result.skill_dir}")
    return 0


def skill_name(text: str) -> str:
    """A skill name as the nodes know it: `text` itself, or the name a skill directory's skill.json gives."""
    metadata = Path(text) / "skill.json"
    if text and metadata.is_file():
        return json.loads(metadata.read_text()).get("name") or Path(text).resolve().name
    return text


STAGE_TIMES = ("detect", "sample", "feasibility", "execute")  # RunSkill.Result.stage_times, in this order


def _run(cell, args: argparse.Namespace) -> int:
    show = FeedbackLines(lambda f: f"trial {f.trial + 1}: {f.stage}{': ' + f.detail if f.detail else ''} "
                                   f"({f.elapsed:.1f} s)")
    timeout = args.timeout if args.timeout is not None else 300.0 * args.trials
    result = cell.run_skill(skill_name(args.skill), trials=args.trials, dry_run=args.dry_run, timeout=timeout,
                            on_feedback=show, server_wait=args.server_wait)
    times = ", ".join(f"{stage} {seconds:.1f} s" for stage, seconds in zip(STAGE_TIMES, result.stage_times,
                                                                          strict=False))
    print(f"{result.trials_succeeded}/{result.trials_run} trial(s) succeeded{' (dry run)' if args.dry_run else ''}"
          f"{f'; last trial: {times}' if times else ''}")
    if not result.success:
        print(f"failed: {result.reason}", file=sys.stderr)
        return 1
    return 0


def _detect(cell, args: argparse.Namespace) -> int:
    from kalm_msgs_py.kalm_types import msg_to_keypoint_set

    response = cell.detect(skill=skill_name(args.skill), timeout=args.timeout, server_wait=args.server_wait)
    keypoints = msg_to_keypoint_set(response.keypoints)
    reasons = list(response.unmatched_reasons) + [""] * len(keypoints.keypoints)
    if args.json:
        print(json.dumps({"success": bool(response.success), "message": response.message,
                          "skill": keypoints.skill, "frame_id": keypoints.frame_id,
                          "keypoints": [{"id": int(k.id), "found": bool(k.found), "score": float(k.score),
                                         "position": [float(v) for v in k.position], "reason": reasons[i]}
                                        for i, k in enumerate(keypoints.keypoints)]}))
        return 0 if response.success else 1
    if not response.success:
        print(f"detection failed: {response.message}", file=sys.stderr)
        return 1
    found = sum(bool(k.found) for k in keypoints.keypoints)
    print(f"{found}/{len(keypoints.keypoints)} keypoints of skill '{keypoints.skill}' in frame "
          f"'{keypoints.frame_id}'{': ' + response.message if response.message else ''}")
    for i, k in enumerate(keypoints.keypoints):
        x, y, z = (float(v) for v in k.position)
        where = (f"({x:.3f}, {y:.3f}, {z:.3f}) m, score {float(k.score):.2f}" if k.found else
                 f"not found: {reasons[i] or 'unmatched'}")
        print(f"  keypoint {int(k.id)}: {where}")
    return 0
