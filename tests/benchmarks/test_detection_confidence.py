"""The detection benchmarks' conditions and their counts: the occluder plate, confident wrong answers, calibration."""

from __future__ import annotations

import numpy as np

from benchmarks.cell_detection import refusal_summary
from benchmarks.detection_confidence import calibrate, counts
from benchmarks.perception_metaworld import add_occluder
from kalm_perception.geometry import RGBDFrame, world_to_pixels


def test_the_plate_hides_the_target_behind_a_nearer_grey_surface():
    K = np.array([[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]])
    frame = RGBDFrame(np.full((240, 320, 3), 200, np.uint8), np.full((240, 320), 2.0, np.float32), K)
    target = np.array([0.1, 0.05, 2.0])  # camera at the origin looking down +z (identity pose)
    occluded = add_occluder(frame, target, 0.15, np.zeros(2))
    u, v = np.rint(world_to_pixels(frame, target[None])[0]).astype(int)
    plate = target * (1 - 0.3 / np.linalg.norm(target))  # 0.3 m nearer along the ray to the target
    assert occluded.depth[v, u] == np.float32(plate[2]) and (occluded.rgb[v, u] == 118).all()
    side = 300.0 * 0.15 / occluded.depth[v, u]  # the plate's side in pixels
    assert abs((occluded.depth < 2.0).sum() - side ** 2) < 4 * side
    assert (frame.depth == 2.0).all()  # the frame itself is untouched


def test_confident_wrong_counts_only_answered_sets_beyond_5_cm():
    rows = [{"answered": True, "set_error": 0.08, "raw_set_error": 0.08, "refusal": ""},       # confident wrong
            {"answered": False, "set_error": float("nan"), "raw_set_error": 0.09, "refusal": "poor fit: x"},
            {"answered": True, "set_error": 0.001, "raw_set_error": 0.001, "refusal": ""},     # right, answered
            {"answered": False, "set_error": float("nan"), "raw_set_error": 0.01, "refusal": "occluded: y"}]
    line = refusal_summary(rows)
    assert "1/4 views (25%; before the refusal 2)" in line and "1/2 (50%)" in line
    assert "['occluded', 'poor fit']" in line


def test_the_threshold_is_the_lowest_that_keeps_every_tuning_condition_under_its_share():
    errors = np.array([0.001, 0.002, 0.2, 0.003])
    confidence = np.array([0.9, 0.95, 0.6, 0.4])
    assert counts(errors, confidence, 0.65) == (0, 4, 2, 3)
    assert calibrate({"a": (errors, confidence)}, 0.0) == 0.65
    assert calibrate({"a": (errors, confidence)}, 0.25) == 0.0


def test_a_given_threshold_reports_the_held_out_views_at_it_without_tuning_views(tmp_path, capsys):
    import json

    from benchmarks.detection_confidence import main

    view = {"errors": [0.001, 0.001], "refusal": ""}
    rows = [view | {"raw_set_error": 0.001, "confidence": 0.9}, view | {"raw_set_error": 0.2, "confidence": 0.8},
            view | {"raw_set_error": 0.2, "confidence": 0.5}, view | {"raw_set_error": None, "confidence": None}]
    (tmp_path / "held-far.json").write_text(json.dumps(rows))
    assert main(["--held-out", str(tmp_path / "held-far.json"), "--threshold", "0.75"]) == 0
    printed = capsys.readouterr().out
    assert "threshold given: 0.75" in printed and "tuning views" not in printed
    assert "| far | 4 | 1 (25%) | 1/1 (100%) | 2 |" in printed
