"""Synthetic demo bags for the CLI and node tests (the demos of test_distill, as rosbag2 files)."""

from __future__ import annotations

from pathlib import Path

from tests.kalm_perception.test_demos import write_bag
from tests.kalm_perception.test_distill import make_demos


def write_demo_bags(folder: Path) -> list:
    """Four demo bags under `folder` (extrinsics in /tf_static, EE path on /ee_pose); returns the demos."""
    demos = make_demos()
    for k, demo in enumerate(demos):
        write_bag(folder / f"demo{k}", frame=demo.frame, ee_path=demo.ee_positions, gripper=demo.gripper_closed,
                  tf_static=True)
    return demos
