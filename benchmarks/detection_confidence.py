"""Error against confidence: calibrate the detector's refusal threshold on tuning views, report it on held-out ones.

    python -m benchmarks.detection_confidence --tune /tmp/tune-*.json --held-out /tmp/held-*.json \
        [--plot docs/detection_confidence.png]

Each file is one condition's views, as `benchmarks.cell_detection --json` writes them (the file name's last
part after '-' names the condition). A view's set error is the median error of its keypoints before the refusal
(`raw_set_error`), its confidence the detection's (`Confidence.value`). The threshold is the lowest of the
candidate thresholds at which every tuning condition has at most `--max-wrong` confident wrong views (set > 5 cm,
confidence at or above it); the table gives, per held-out condition at that threshold, the confident wrong
views and the views answered among those the unrefused detector got right (set < 2 cm). Prints markdown.

`--threshold T` reports the views at T instead (e.g. the detector's committed `ConfidenceConfig.min_confidence`)
and calibrates nothing: held-out views alone, `--tune` optional (where given, its table is printed at T too).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from benchmarks.cell_detection import RIGHT, WRONG


def load(paths: list[Path]) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """condition -> (set errors, confidences, keypoint errors as answered) of its views (NaN error: nothing found;
    NaN confidence: none)."""
    out = {}
    for path in paths:
        rows = json.loads(path.read_text())
        errors = np.array([np.nan if r["raw_set_error"] is None else r["raw_set_error"] for r in rows], float)
        confidence = np.array([np.nan if r["confidence"] is None else r["confidence"] for r in rows], float)
        keypoints = np.array([r["errors"] for r in rows], float)
        out[path.stem.rsplit("-", 1)[-1]] = (errors, confidence, keypoints)
    return out


def counts(errors: np.ndarray, confidence: np.ndarray, threshold: float) -> tuple[int, int, int, int]:
    """(confident wrong, views, answered among the right ones, right ones) at `threshold`."""
    answered = np.nan_to_num(confidence, nan=-1.0) >= threshold
    wrong = answered & (np.nan_to_num(errors, nan=0.0) > WRONG)
    right = np.nan_to_num(errors, nan=1.0) < RIGHT
    return int(wrong.sum()), len(errors), int((answered & right).sum()), int(right.sum())


def calibrate(tune: dict[str, tuple[np.ndarray, ...]], max_wrong: float) -> float:
    """The lowest threshold (of 0, 0.05, ... 1) with at most `max_wrong` confident wrong views per condition."""
    for threshold in np.round(np.arange(0.0, 1.0001, 0.05), 2):
        if all(counts(*views[:2], threshold)[0] <= max_wrong * len(views[0]) for views in tune.values()):
            return float(threshold)
    return 1.0


def table(views: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], threshold: float) -> str:
    """Per condition: the refusal's counts at `threshold`, and the keypoints as the detector answered them
    (`errors`, at the detector's own threshold) against all keypoints."""
    lines = ["| condition | views | confident wrong (> 5 cm) | answered where right (< 2 cm) | wrong before the "
             "refusal | keypoints answered: median error, within 2 cm of all |", "|---|---|---|---|---|---|"]
    for name, (errors, confidence, keypoints) in views.items():
        wrong, total, kept, right = counts(errors, confidence, threshold)
        before = counts(errors, confidence, -0.5)[0]
        kept_share = f"{kept / right:.0%}" if right else "-"
        found = keypoints[np.isfinite(keypoints)]
        median = f"{np.median(found) * 100:.2f} cm" if len(found) else "-"
        within = np.mean(np.nan_to_num(keypoints, nan=1.0) < RIGHT)
        lines.append(f"| {name} | {total} | {wrong} ({wrong / total:.0%}) | {kept}/{right} ({kept_share}) | "
                     f"{before} | {median}, {within:.0%} |")
    return "\n".join(lines)


def plot(views: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], threshold: float, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axes = plt.subplots(figsize=(6.5, 4.2))
    for name, (errors, confidence, _) in views.items():
        shown = np.isfinite(errors) & np.isfinite(confidence)
        axes.scatter(confidence[shown], np.maximum(errors[shown] * 100, 0.01), s=14, label=name, alpha=0.75)
    axes.set_yscale("log")
    axes.axhline(WRONG * 100, color="red", lw=0.8, ls="--", label="5 cm")
    axes.axvline(threshold, color="black", lw=0.8, ls=":", label=f"threshold {threshold:.2f}")
    axes.set_xlabel("detection confidence")
    axes.set_ylabel("set error before the refusal (cm, median over keypoints)")
    axes.legend(fontsize=7, loc="upper left")
    figure.tight_layout()
    figure.savefig(out, dpi=110)
    plt.close(figure)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tune", type=Path, nargs="+", default=[])
    parser.add_argument("--held-out", type=Path, nargs="+", required=True)
    parser.add_argument("--max-wrong", type=float, default=0.01, help="share of views per condition")
    parser.add_argument("--threshold", type=float, help="report at this threshold instead of calibrating one")
    parser.add_argument("--plot", type=Path)
    args = parser.parse_args(argv)
    if args.threshold is None and not args.tune:
        parser.error("--tune is required unless --threshold is given")
    tune, held = load(args.tune), load(args.held_out)
    if args.threshold is None:
        threshold = calibrate(tune, args.max_wrong)
        print(f"threshold calibrated on the tuning views: {threshold:.2f}")
    else:
        threshold = args.threshold
        print(f"threshold given: {threshold:.2f} (nothing calibrated)")
    if tune:
        print(f"\ntuning views:\n{table(tune, threshold)}")
    print(f"\nheld-out views:\n{table(held, threshold)}")
    if args.plot:
        plot(held, threshold, args.plot)
        print(f"\nplot of the held-out views: {args.plot}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
