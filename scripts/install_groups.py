"""Split requirements/lock.txt into install groups for scripts/setup_venv.sh, so that set-up can say what it is
installing and how far it is (one silent pip run took about 6 minutes on a new machine).

`python scripts/install_groups.py LOCK OUT_DIR` writes OUT_DIR/NN.txt (one requirement a line, lock order) and
prints one line per group: `NN<TAB>label<TAB>count`. The largest distributions get groups of their own, the rest
go in the last one; every locked requirement is in exactly one group (the lock is installed with --no-deps, so any
split installs the same set).
"""

from __future__ import annotations

import re
import sys
from pathlib import Path

# (label, pattern on the distribution name), in install order; the first match wins.
GROUPS = (
    ("torch (CPU build, the largest download)", r"torch"),
    ("Pinocchio, Coal and their cmeel libraries", r"cmeel.*|pin|coal|eigenpy|example-robot-data"),
    ("Open3D", r"open3d.*"),
    ("MuJoCo, Meta-World, Gymnasium", r"mujoco|metaworld|gymnasium"),
    ("OpenCV, OMPL", r"opencv.*|ompl"),
    ("ROS 2 Jazzy wheels", r"ros-.*"),
)
REST = "everything else (numpy, matplotlib, rosbags, ...)"


def requirements(lock: str) -> list[str]:
    """The lock's requirement lines, without comments and blank lines."""
    lines = (line.split("#", 1)[0].strip() for line in lock.splitlines())
    return [line for line in lines if line]


def name_of(requirement: str) -> str:
    return re.split(r"[=<>!~;\[ ]", requirement, maxsplit=1)[0].lower().replace("_", "-")


def split(lines: list[str]) -> list[tuple[str, list[str]]]:
    """(label, requirements) per non-empty group, in install order."""
    groups: list[tuple[str, list[str]]] = [(label, []) for label, _ in GROUPS] + [(REST, [])]
    for line in lines:
        name = name_of(line)
        index = next((i for i, (_, pattern) in enumerate(GROUPS) if re.fullmatch(pattern, name)), len(GROUPS))
        groups[index][1].append(line)
    return [(label, members) for label, members in groups if members]


def main(argv: list[str]) -> int:
    lock, out = Path(argv[0]), Path(argv[1])
    out.mkdir(parents=True, exist_ok=True)
    for number, (label, members) in enumerate(split(requirements(lock.read_text())), start=1):
        (out / f"{number:02d}.txt").write_text("\n".join(members) + "\n")
        print(f"{number:02d}\t{label}\t{len(members)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
