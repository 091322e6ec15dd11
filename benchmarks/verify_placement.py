"""How well `KeypointDetector.verify` (the watch's depth-only "is the object still there?") tells a moved object
from one in place, in the MuJoCo Franka cell, and what it costs beside a full detection.

    python -m benchmarks.verify_placement TASK=SKILL_DIR [TASK=SKILL_DIR ...] [--views 20] [--first-seed 5000]
                                          [--occluder 0.15] [--json OUT.json]

Per view (the cell's own randomisation of object, camera and light, by seed): the keypoints are detected in a
first frame; `verify` then judges those keypoints against
- the same scene (in place), and the same scene with the object nudged by less than the watch's threshold (1 cm,
  2 deg: in place or unknown, never moved);
- the object nudged as `kalm bench cell --perturb` does (`random_perturbation(seed)`: 5-10 cm, 10-30 deg: moved);
- each of those again with a grey plate (`--occluder`, m; 0: none) between the camera and the object, shifted by
  the seed, as the arm in the way is.
Prints a markdown table per task and condition: verdict shares, median support, median time of a verification
beside the median full detection. Views whose first detection is refused are counted and skipped.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np
from tqdm import tqdm

SMALL = (0.01, 0.0, np.radians(2.0))  # dx, dy (m), dyaw (rad): under the watch's 2 cm / 5 deg threshold


def task_skills(pairs: list[str]) -> list[tuple[str, Path]]:
    out = []
    for pair in pairs:
        task, _, skill = pair.partition("=")
        if not skill or not Path(skill).is_dir():
            raise SystemExit(f"{pair}: expected TASK=SKILL_DIR with an existing skill directory")
        out.append((task, Path(skill)))
    return out


def view_rows(task: str, skill: Path, seeds: range, occluder: float) -> list[dict]:
    from benchmarks.cell_detection import occluded_frame, timed_detection
    from kalm_cell.sim.cell import CellConfig, SimCell
    from kalm_cell.sim.randomization import Perturbation, RandomizationConfig, random_perturbation
    from kalm_perception.detect import KeypointDetector
    from kalm_perception.geometry import RGBDFrame

    detector = KeypointDetector(skill)
    cell = SimCell(task, CellConfig(randomization=RandomizationConfig()))

    def frame(name: str) -> RGBDFrame:
        rendered = cell.render()
        k = rendered.intrinsics
        K = np.array([[k.fx, 0.0, k.cx], [0.0, k.fy, k.cy], [0.0, 0.0, 1.0]])
        return RGBDFrame(rendered.rgb, rendered.depth, K, rendered.extrinsics, name=name)

    rows = []
    for seed in tqdm(seeds, desc=task, unit="view"):
        cell.reset(seed)
        first = frame(f"seed {seed}")
        detection, seconds = timed_detection(detector, first)
        positions, found = detector.positions(detection), np.array([m.found for m in detection.matches])
        if found.sum() < 3:
            rows.append({"task": task, "seed": seed, "refused": detection.refusal or "fewer than 3 found"})
            continue
        centre = positions[found].mean(axis=0)
        frames = {"in place": first}
        cell.move_object(Perturbation(*SMALL))
        frames["nudged 1 cm, 2 deg"] = frame("small")
        cell.move_object(Perturbation(-SMALL[0], -SMALL[1], -SMALL[2]))
        cell.move_object(random_perturbation(seed))
        frames["moved 5-10 cm, 10-30 deg"] = frame("moved")
        if occluder > 0:
            frames.update({f"{name}, occluded": occluded_frame(shown, centre[None], occluder, seed)
                           for name, shown in list(frames.items())})
        for name, shown in frames.items():
            placement = detector.verify(shown, positions, found)
            rows.append({"task": task, "seed": seed, "condition": name, "verdict": placement.verdict,
                         "support": placement.support, "visible": placement.visible,
                         "verify_s": placement.seconds, "detect_s": seconds})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| task | condition | views | moved | in place | unknown | median support | verify median | "
             "detection median |", "|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for row in rows:
        if "condition" in row:
            groups[(row["task"], row["condition"])].append(row)
    for (task, condition), group in groups.items():
        verdicts = Counter(r["verdict"] for r in group)
        share = {v: f"{verdicts[v] / len(group):.0%}" for v in ("moved", "in place", "unknown")}
        lines.append(f"| {task} | {condition} | {len(group)} | {share['moved']} | {share['in place']} | "
                     f"{share['unknown']} | {np.median([r['support'] for r in group]):.2f} | "
                     f"{np.median([r['verify_s'] for r in group]) * 1000:.1f} ms | "
                     f"{np.median([r['detect_s'] for r in group]) * 1000:.0f} ms |")
    refused = Counter(r["task"] for r in rows if "refused" in r)
    if refused:
        lines.append("")
        lines.append("first detection refused (view skipped): " + ", ".join(f"{t} {n}" for t, n in refused.items()))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("skills", nargs="+", metavar="TASK=SKILL_DIR")
    parser.add_argument("--views", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=5000)
    parser.add_argument("--occluder", type=float, default=0.15, metavar="SIZE")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    from kalm_runtime.compute import configure_torch

    configure_torch()
    rows = []
    for task, skill in task_skills(args.skills):
        rows += view_rows(task, skill, range(args.first_seed, args.first_seed + args.views), args.occluder)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    print(table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
