"""Recording time of `kalm record` (issue target: 10 demos of one task <= 2 minutes).

    python -m benchmarks.sim_record [--task drawer-open] [--demos 10] [--rate 10] [--keep DIR]

Runs the same code as `kalm record --task TASK --demos N --out DIR` into a temporary folder (deleted afterwards
unless --keep), and prints wall time, frames, bag sizes and the machine's load average (the 2 CI cores are
shared, so the load says how much of them the run had).
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
import time
from pathlib import Path

from kalm_cell.record import RecordSettings, record


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="drawer-open")
    parser.add_argument("--demos", type=int, default=10)
    parser.add_argument("--rate", type=float, default=10.0)
    parser.add_argument("--keep", type=Path, default=None, help="write the bags here and keep them")
    args = parser.parse_args(argv)
    out = args.keep or Path(tempfile.mkdtemp(prefix="kalm_record_bench_"))
    load_before = os.getloadavg()[0]
    started = time.perf_counter()
    try:
        results = record(RecordSettings(task=args.task, demos=args.demos, out=out, rate=args.rate,
                                        overwrite=True))
        wall = time.perf_counter() - started
        kept = [r for r in results if r.path is not None]
        size = sum(f.stat().st_size for r in kept for f in r.path.iterdir())
        frames = sum(r.frames for r in kept)
        print(f"{len(kept)} demos of {args.task} ({len(results) - len(kept)} seeds skipped) in {wall:.1f} s: "
              f"{wall / len(kept):.1f} s per demo, {frames} RGBD frames at {args.rate} Hz, "
              f"{sum(r.duration for r in kept):.0f} s of simulation, {size / 1e6:.0f} MB of bags; "
              f"load average {load_before:.1f} -> {os.getloadavg()[0]:.1f}")
    finally:
        if args.keep is None:
            shutil.rmtree(out, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
