"""Scripted-expert success per task over randomised scenes (issue target: >= 95% over 100 seeds per task).

    python -m benchmarks.sim_experts --seeds 100 [--tasks drawer-open lever-pull] [--first-seed 0]

Prints a Markdown table (task, successes, rate, IK failures, mean episode sim time, wall time) for
docs/benchmarks.md, and the failing seeds.
"""

from __future__ import annotations

import argparse
import time

from tqdm import tqdm

from kalm_cell.sim.cell import SimCell
from kalm_cell.sim.experts import ExpertFailure, run_expert
from kalm_cell.sim.tasks import TASKS


def evaluate(task: str, seeds: range) -> dict:
    cell = SimCell(task)
    successes, ik_failures, failed, sim_time = 0, 0, [], 0.0
    started = time.perf_counter()
    for seed in tqdm(seeds, desc=task, leave=False):
        cell.reset(seed)
        try:
            ok = run_expert(cell)
        except ExpertFailure:
            ok = False
            ik_failures += 1
        sim_time += cell.time
        successes += ok
        if not ok:
            failed.append(seed)
    cell.close()
    return {"task": task, "successes": successes, "episodes": len(seeds), "ik_failures": ik_failures,
            "failed": failed, "sim_time": sim_time / len(seeds), "wall": time.perf_counter() - started}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=100)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    args = parser.parse_args(argv)
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    rows = [evaluate(task, seeds) for task in args.tasks]
    print(f"\nseeds {seeds.start}..{seeds.stop - 1}")
    print("| task | success | rate | IK failures | mean episode (sim s) | wall (s) |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        rate = 100.0 * row["successes"] / row["episodes"]
        print(f"| {row['task']} | {row['successes']}/{row['episodes']} | {rate:.0f}% | {row['ik_failures']} | "
              f"{row['sim_time']:.1f} | {row['wall']:.0f} |")
    for row in rows:
        if row["failed"]:
            print(f"{row['task']}: failed seeds {row['failed']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
