"""`kalm export-demos SKILL_DIR --demos BAGS...`: the training demos `kalm train` reads (SKILL_DIR/demos/*.npz),
from the bags the skill was distilled from.

Per bag (kalm_cell.skill_demos): the tool path over time (franka_ros2's current_pose when recorded, else forward
kinematics of /joint_states), the gripper opening, and the bag's row of the distilled keypoint matches (skill.json's
`demo_names`), so `kalm distill` -> `kalm export-demos` -> `kalm train` is the route from real bags (`make demo`
runs the same export). Demos already there are replaced only with --overwrite (the old files kept as *.npz.bak).
The bags are only read.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from kalm_runtime.errors import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("skill_dir", type=Path, help="the distilled skill directory (kalm distill --out)")
    parser.add_argument("--demos", required=True, nargs="+", type=Path, metavar="BAGS",
                        help="the rosbag2 demos (directories, or folders of them) the skill was distilled from")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace SKILL_DIR/demos/*.npz already there (kept as *.npz.bak)")


def _is_bag(path: Path) -> bool:
    return (path / "metadata.yaml").is_file() or path.suffix in (".mcap", ".db3")


def export_demos(skill_dir: Path, specs: list[Path], overwrite: bool = False) -> list[Path]:
    """SKILL_DIR/demos/*.npz from the bags in `specs` (bag directories or folders of them); the files written."""
    from kalm_cell.skill_demos import DemoExportError, demo_bags, distilled_rows, export_policy_demos

    if not (skill_dir / "skill.json").is_file():
        raise CliError(f"{skill_dir}: not a distilled skill (no skill.json): run `kalm distill --task TEXT --demos "
                       f"{' '.join(map(str, specs))} --out {skill_dir}` first")
    existing = sorted((skill_dir / "demos").glob("*.npz"))
    if existing and not overwrite:
        raise CliError(f"{skill_dir / 'demos'} already holds {len(existing)} training demo(s): pass --overwrite to "
                       "export them again (the old ones are kept as *.npz.bak)")
    try:
        bags = [bag for spec in specs for bag in ([spec] if _is_bag(spec) else demo_bags(spec))]
        distilled_rows(skill_dir, bags)  # every bag among the distilled ones: checked before a file is touched
        for old in existing:
            old.replace(old.with_name(old.name + ".bak"))
        return export_policy_demos(bags, skill_dir)
    except DemoExportError as exc:
        raise CliError(str(exc)) from None


def run(args: argparse.Namespace) -> int:
    written = export_demos(args.skill_dir, list(args.demos), args.overwrite)
    print(f"exported {len(written)} training demo(s) to {args.skill_dir / 'demos'}; next: kalm train {args.skill_dir}")
    return 0
