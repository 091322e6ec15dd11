"""`kalm demo`: the main job (record -> distill -> train -> run in the simulated cell through the graph).

Not available yet: it needs the perception, policy, planner and sim-cell packages and the skill executive
(see README "What works today"). Until then it says so and exits non-zero instead of pretending.
"""

from __future__ import annotations

import argparse

from kalm_cell.errors import CliError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="runs", help="folder for the run report (default: runs/)")


def run(args: argparse.Namespace) -> int:
    raise CliError("the end-to-end demo is not available yet (it needs the skill executive); "
                   "see README.md 'What works today'")
