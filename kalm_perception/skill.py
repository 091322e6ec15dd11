"""Skill directory: what distillation writes and detection loads.

    skill.json        task, backends, parameters, keypoint summary, per-stage timings
    keypoints.json    per keypoint: id, reference position and pixel, verification per demo
    keypoints.npz     positions (K,3), pixels (K,2), colours, group neighbours, descriptors (K,C) + fpfh (K,33)
                      of the reference view, matches per demo (D,K,3) + found (D,K), reference object cloud
    reference.npz     the seeding RGBD frame (rgb, depth, K, T_world_cam)
    report.md         rounds, kept and rejected candidates with reasons, grid, masks, timings; overlay PNGs:
                      keypoints.png (the seed demo), matches_<demo>.png (each verifying demo's matches, by id)

Every file is written atomically (kalm_runtime.files: temporary file + os.replace); the data files and report.md
keep their previous version as <name>.bak, the overlay PNGs (drawn from them) are replaced without one.
skill.json is written last. `refuse_existing_skill` is the check before a distillation replaces a skill.
"""

from __future__ import annotations

import json
import re
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from kalm_perception.distill import DistillResult, RoundRecord, found_rate
from kalm_perception.geometry import RGBDFrame
from kalm_perception.matching import KeypointGroups
from kalm_perception.proposal import Grid, draw_grid, draw_masks
from kalm_perception.registration.clouds import ObjectCloud
from kalm_runtime.files import atomic_write, atomic_write_text, refuse_existing

FORMAT_VERSION = 1
SKILL_FILES = ("keypoints.npz", "skill.json")  # what makes a folder a distilled skill


class SkillError(ValueError):
    """A skill directory that cannot be loaded; the message names the file and the problem."""


@dataclass
class Skill:
    name: str
    task: str
    groups: KeypointGroups
    pixels: np.ndarray
    reference: ObjectCloud
    reference_frame: RGBDFrame
    descriptors: np.ndarray
    fpfh: np.ndarray
    metadata: dict

    @property
    def num_keypoints(self) -> int:
        return len(self.groups.positions)


def refuse_existing_skill(out_dir: Path, overwrite: bool) -> None:
    """An ExistingFileError naming the skill's keypoint set (or skill.json) when `out_dir` holds a distilled skill
    and replacing it is not allowed."""
    for name in SKILL_FILES:
        refuse_existing(Path(out_dir) / name, overwrite)


def _write_png(path: Path, rgb: np.ndarray) -> None:
    def encode(temporary: Path) -> None:
        if not cv2.imwrite(str(temporary), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
            raise OSError(f"{path}: the image could not be written")

    atomic_write(path, encode, backup=False)


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    atomic_write(path, lambda temporary: np.savez_compressed(temporary, **arrays))


def _draw_points(rgb: np.ndarray, pixels: np.ndarray, colour: tuple[int, int, int], labels: bool = True,
                 ids=None) -> np.ndarray:
    """Dots at `pixels`, labelled with `ids` (default their index) unless not `labels`."""
    out = rgb.copy()
    for k, (u, v) in enumerate(np.asarray(pixels, dtype=int)):
        cv2.circle(out, (int(u), int(v)), 4, colour, -1)
        cv2.circle(out, (int(u), int(v)), 4, (0, 0, 0), 1)
        if labels:
            label = str(k if ids is None else ids[k])
            cv2.putText(out, label, (int(u) + 5, int(v) - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1)
    return out


def write_skill(out_dir: str | Path, name: str, result: DistillResult, frames: list[RGBDFrame], grid: Grid,
                descriptors: np.ndarray, fpfh: np.ndarray, backends: dict[str, str], parameters: dict) -> Path:
    """Write a successful distillation (result.success) as a skill directory; returns it. `frames`: the demos'
    frames in the order distillation was given them."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    given, frames = frames, in_result_order(frames, result)
    seed = frames[0]
    groups, reference = result.groups, result.reference
    positions = np.full((len(result.matches), len(result.keypoints), 3), np.nan)
    found = np.zeros(positions.shape[:2], dtype=bool)
    for d, per_demo in enumerate(result.matches):
        for k, match in enumerate(per_demo):
            if match.found:
                positions[d, k], found[d, k] = match.position, True
    _write_npz(
        out / "keypoints.npz", positions=result.keypoints, pixels=result.keypoint_pixels, colors=groups.colors,
        neighbours=groups.neighbours, neighbour_colors=groups.neighbour_colors, descriptors=descriptors, fpfh=fpfh,
        match_positions=positions, match_found=found, reference_points=reference.cloud.points,
        reference_colors=reference.cloud.colors, reference_normals=reference.cloud.normals,
        reference_fpfh=reference.cloud.fpfh,
        **({} if reference.cloud.outward is None else {"reference_outward": reference.cloud.outward}))
    _write_npz(out / "reference.npz", rgb=seed.rgb, depth=seed.depth, K=seed.K, T_world_cam=seed.T_world_cam)
    keypoints = [{"id": k, "position": [round(float(x), 5) for x in result.keypoints[k]],
                  "pixel": [int(x) for x in result.keypoint_pixels[k]],
                  "found_in_demos": [bool(x) for x in found[:, k]]} for k in range(len(result.keypoints))]
    atomic_write_text(out / "keypoints.json", json.dumps({"frame": "world", "keypoints": keypoints}, indent=2))
    metadata = {"format": FORMAT_VERSION, "name": name, "task": result.task,
                "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "backends": backends,
                "parameters": parameters, "num_keypoints": len(keypoints), "num_demos": len(frames),
                "demo_names": [frame.name for frame in frames],  # the rows of match_positions, seed first
                "fused_demos": reference.fused_demos, "registration_scores": reference.scores,
                "support_height": reference.support_height, "demo_yaws_deg": result.demo_yaws_deg,
                "yaw_symmetry": result.yaw_symmetry, "demo_positions": result.demo_positions,
                "outlier_demos": result.outlier_demos,  # set aside: no matches, no part in the windows above
                "descriptor_dim": int(descriptors.shape[1]),
                "timings_s": {k: round(v, 3) for k, v in result.timings.items()}, "message": result.message}
    write_report(out, result, given, grid)
    atomic_write_text(out / "skill.json", json.dumps(metadata, indent=2))  # last: the skill is complete
    return out


def in_result_order(frames: list, result: DistillResult) -> list:
    """The demos (frames) in the order of the result's match rows: its seed first."""
    return [frames[i] for i in result.demo_order] if result.demo_order else list(frames)


def write_report(out: Path, result: DistillResult, frames: list[RGBDFrame], grid: Grid) -> Path:
    """report.md with overlay PNGs; also written for a failed distillation (then without keypoints). `frames`:
    the demos' frames in the order distillation was given them."""
    out.mkdir(parents=True, exist_ok=True)
    seeds = ", ".join(dict.fromkeys(frames[r.seed].name for r in result.rounds))
    lines = [f"# Distillation report: {result.task}", "", f"**{'Success' if result.success else 'Failure'}**: "
             f"{result.message}", "", f"Demos: {len(frames)}; seed demos tried: {seeds} (the object seen alone "
             f"and whole, its contact nearest 45 deg above first); rounds: {len(result.rounds)}.", ""]
    for record in result.rounds:
        lines += _round_lines(out, record, frames[record.seed], grid)
    frames = in_result_order(frames, result)
    seed = frames[0]
    if result.success:
        _write_png(out / "keypoints.png", _draw_points(seed.rgb, result.keypoint_pixels, (0, 255, 0)))
        lines += ["## Keypoints", "", f"Yaw symmetry of the registered object: {result.yaw_symmetry} (a symmetric "
                  "object is registered at the symmetric turn nearest the seed's yaw).", "",
                  f"![keypoints in the seed demo {seed.name}](keypoints.png)", "",
                  "| id | x | y | z | found in demos |", "|---|---|---|---|---|"]
        for k, p in enumerate(result.keypoints):
            hits = sum(per_demo[k].found for per_demo in result.matches)
            lines.append(f"| {k} | {p[0]:.3f} | {p[1]:.3f} | {p[2]:.3f} | {hits}/{len(result.matches)} |")
        lines.append("")
        lines += _match_lines(out, frames[1:], result.matches[1:])
    lines += ["## Timings (s)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {stage} | {seconds:.2f} |" for stage, seconds in result.timings.items()]
    return atomic_write_text(out / "report.md", "\n".join(lines) + "\n")


def match_picture(demo_name: str) -> str:
    """The file name of a verifying demo's match picture: matches_<demo name>.png."""
    return f"matches_{re.sub(r'[^A-Za-z0-9_.-]', '_', demo_name)}.png"


def _match_lines(out: Path, frames: list[RGBDFrame], matches: list[list]) -> list[str]:
    """Per verifying demo (the seed's picture is keypoints.png): its image with the keypoints it matched, each
    labelled with its keypoint id, the count found and the ids not found with why."""
    lines = ["### Matches in the other demos", "",
             "Each verifying demo's image with the keypoints found in it (green, labelled with the keypoint id).", ""]
    for frame, per_demo in zip(frames, matches, strict=True):
        found = [(k, m.pixel) for k, m in enumerate(per_demo) if m.found and m.pixel is not None]
        missing = [f"{k} ({m.reason or 'not found'})" for k, m in enumerate(per_demo) if not m.found]
        caption = f"{frame.name}: {len(found)}/{len(per_demo)} keypoints found"
        lines.append(f"**{caption}**" + (f"; not found: {', '.join(missing)}" if missing else ""))
        if found:
            name = match_picture(frame.name)
            ids, pixels = zip(*found, strict=True)
            _write_png(out / name, _draw_points(frame.rgb, np.array(pixels), (0, 255, 0), ids=ids))
            lines += ["", f"![{caption}]({name})"]
        lines.append("")
    return lines


def _round_lines(out: Path, record: RoundRecord, seed: RGBDFrame, grid: Grid) -> list[str]:
    n = record.index + 1
    lines = [f"## Round {n} (seed {seed.name})", ""]
    if record.proposal is not None:
        _write_png(out / f"round{n}_grid.png", draw_grid(seed.rgb, grid))
        lines += [f"Cells: {', '.join(record.proposal.cells)}", "", "Proposal rationale:", "",
                  "> " + record.proposal.rationale.replace("\n", "\n> "), "", f"![grid](round{n}_grid.png)", ""]
    if record.masks:
        _write_png(out / f"round{n}_masks.png", draw_masks(seed.rgb, [m.mask for m in record.masks]))
        scores = ", ".join(f"{i + 1}: {m.score:.2f}" for i, m in enumerate(record.masks))
        dropped = (f"; {record.masks_on_support} more lie on the table and were dropped"
                   if record.masks_on_support else "")
        lines += [f"Masks after NMS (score): {scores}{dropped}", "", f"![masks](round{n}_masks.png)", ""]
    if record.choice is not None:
        lines += [f"Chosen mask: {record.choice.index + 1}: {record.choice.rationale}", ""]
    if record.kept is not None and record.candidate_pixels is not None:
        overlay = _draw_points(seed.rgb, record.candidate_pixels[record.kept], (0, 255, 0), labels=False)
        overlay = _draw_points(overlay, record.candidate_pixels[~record.kept], (255, 0, 0), labels=False)
        _write_png(out / f"round{n}_candidates.png", overlay)
        rows = record.consistent()
        rate = found_rate(record.found[rows], record.visible[rows])
        lines += [f"Candidates: {int(record.kept.sum())}/{len(record.kept)} kept (green), rejected in red.", "",
                  f"![candidates](round{n}_candidates.png)", ""]
        reasons = Counter(r for per_demo in record.reasons for r in per_demo if r)
        if reasons:
            lines += ["Rejection reasons (candidate x demo):", ""]
            lines += [f"- {count} x {reason}" for reason, count in reasons.most_common(8)]
            lines.append("")
        lines.append(f"Found-rate per candidate (of the consistent demos where it is not occluded): "
                     f"{', '.join(f'{r:.0%}' for r in rate)}")
        lines.append("")
        lines.append("Registration score per demo (seed first): " +
                     ", ".join(f"{s:.2f}" for s in record.registration_scores))
        lines.append("")
    if record.outlier_names:
        lines += ["Outlier demos, excluded from verification and from the run-time search windows:", ""]
        lines += [f"- {name}: {why}" for name, why in record.outlier_names.items()]
        lines.append("")
    if record.failure:
        lines += [f"Round failed: {record.failure}", ""]
    return lines


def load_skill(skill_dir: str | Path) -> Skill:
    root = Path(skill_dir)
    for name in ("skill.json", "keypoints.npz", "reference.npz"):
        if not (root / name).is_file():
            raise SkillError(f"{root / name}: missing (is '{root}' a skill directory written by `kalm distill`?)")
    try:
        metadata = json.loads((root / "skill.json").read_text())
    except json.JSONDecodeError as exc:
        raise SkillError(f"{root / 'skill.json'}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if metadata.get("format") != FORMAT_VERSION:
        raise SkillError(f"{root / 'skill.json'}: format {metadata.get('format')!r}, this version reads "
                         f"{FORMAT_VERSION}")
    with np.load(root / "keypoints.npz") as data:
        arrays = {key: data[key] for key in data.files}
    with np.load(root / "reference.npz") as data:
        frame = RGBDFrame(data["rgb"], data["depth"], data["K"], data["T_world_cam"], name=f"{root} reference")
    groups = KeypointGroups(arrays["positions"], arrays["colors"], arrays["neighbours"], arrays["neighbour_colors"])
    outward = arrays.get("reference_outward")  # older skills have none
    reference = ObjectCloud(arrays["reference_points"], arrays["reference_colors"], arrays["reference_normals"],
                            arrays["reference_fpfh"], outward)
    return Skill(metadata.get("name", root.name), metadata.get("task", ""), groups, arrays["pixels"], reference,
                 frame, arrays["descriptors"], arrays["fpfh"], metadata)
