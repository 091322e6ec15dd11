"""How much of the arm's own body stays in the planner's depth scene after `robot_body_mask`, with the arm near
the object: the sim cell's arm set part way along the scripted expert's path, rendered from the scene camera.

    python -m benchmarks.robot_self_filter [--task button-top] [--seeds 3001 3007 3014] [--margins 0.03 0.05 0.07]

The arm's pixels are those that are nearer with the arm there than with the arm swung away (base joint +1.5 rad);
each row gives, per margin, how many of them `robot_body_mask` leaves in the scene at the arm's configuration. Any
left over is an obstacle where the arm stands, which a re-plan from there (the closed loop) collides with.
"""

from __future__ import annotations

import argparse

import mujoco
import numpy as np

from kalm_cell.sim.cell import SimCell
from kalm_cell.sim.experts import _franka_model, plan_expert
from kalm_planner.scene import depth_to_points, robot_body_mask

SWUNG_AWAY = np.array([1.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])  # rad added to the arm's configuration


def arm_points(cell: SimCell, q: np.ndarray) -> np.ndarray:
    """Base-frame points of the pixels the arm covers at q."""
    rest = cell.arm_positions()

    def render_at(arm: np.ndarray):
        cell.data.qpos[cell._arm_qpos] = arm
        mujoco.mj_forward(cell.model, cell.data)
        return cell.render()

    there, away = render_at(q), render_at(rest + SWUNG_AWAY)
    render_at(rest)
    arm = np.isfinite(there.depth) & (~np.isfinite(away.depth) | (there.depth < away.depth - 0.01))
    return depth_to_points(np.where(arm, there.depth, np.nan), there.intrinsics, there.extrinsics, 1, 5.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="button-top")
    parser.add_argument("--seeds", type=int, nargs="+", default=[3001, 3007, 3014])
    parser.add_argument("--margins", type=float, nargs="+", default=[0.03, 0.05, 0.07])
    parser.add_argument("--fractions", type=float, nargs="+", default=[0.5, 0.8],
                        help="where along the expert's path the arm stands")
    args = parser.parse_args(argv)
    cell, franka = SimCell(args.task), _franka_model("fr3")
    print(f"| seed | path fraction | arm pixels | {' | '.join(f'left at {m:.2f} m' for m in args.margins)} |")
    print("|---|---|---|" + "---|" * len(args.margins))
    for seed in args.seeds:
        cell.reset(seed)
        path = plan_expert(cell).positions
        for fraction in args.fractions:
            q = path[int(fraction * (len(path) - 1))]
            points = arm_points(cell, q)
            left = [int((~robot_body_mask(franka, q, points, margin)).sum()) for margin in args.margins]
            print(f"| {seed} | {fraction:.1f} | {len(points)} | {' | '.join(map(str, left))} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
