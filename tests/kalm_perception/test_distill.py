"""Algorithm 1 end to end on synthetic demos: a failed round is re-proposed, the skill is written and loads."""

import json
import re

import cv2
import numpy as np
import pytest

from kalm_perception.detect import KeypointDetector
from kalm_perception.distill import ROUND_SHARE, ROUND_STAGES, DistillationError, DistillConfig, Distiller, round_spans
from kalm_perception.geometry import transform_points
from kalm_perception.proposal import CellProposal, Demo, Grid, MaskChoice, OpenAIProposer, ProposalError
from kalm_perception.registration.config import CloudConfig, ClusterConfig, RegistrationConfig, SupportConfig
from kalm_perception.segmentation import OfflineSegmenter
from kalm_perception.skill import SkillError, load_skill, write_skill
from tests.kalm_perception.perception_scenes import OBJECT, Part, clutter_mask, copy_at, object_pose, orbit, render
from tests.kalm_perception.stub_vlm import StubChat

CLUTTER = [Part((0.08, 0.08, 0.06), (-0.35, 0.15, 0.0), (200, 60, 200))]  # only in the seeding demo
HANDLE = np.array([0.0, -0.06, 0.06])
REGISTRATION = RegistrationConfig(cloud=CloudConfig(voxel=0.006, fpfh_radius=0.03),
                                  support=SupportConfig(plane_min_points=100),
                                  clusters=ClusterConfig(min_cluster_points=30))
POSES = [(0, (0.0, 0.0), -70), (35, (0.05, 0.02), -40), (-30, (-0.04, 0.03), -100), (60, (0.02, -0.03), -80)]


def make_demos():
    demos = []
    for k, (yaw, xy, azimuth) in enumerate(POSES):
        pose = object_pose(yaw, xy)
        frame, _ = render(orbit(azimuth + yaw, 45), pose, name=f"demo{k}", clutter=CLUTTER if k == 0 else ())
        handle = transform_points(pose, HANDLE[None])[0]
        path = np.linspace(handle + [0.0, -0.25, 0.25], handle, 20)
        demos.append(Demo(frame, path, np.r_[np.zeros(19), 1.0], name=f"demo{k}"))
    return demos


class ScriptedProposer:
    """Round 1 points at the clutter box (absent from the other demos), later rounds at the object."""

    name = "scripted"

    def __init__(self):
        self.grid = Grid(4, 4)
        self.rounds = []

    def propose_cells(self, demo, task, round_index, feedback=""):
        self.rounds.append((round_index, feedback))
        target = np.array([-0.31, 0.19, 0.06]) if round_index == 0 else HANDLE + [0.0, 0.02, -0.01]
        camera = transform_points(np.linalg.inv(demo.frame.T_world_cam), target[None])[0]
        pixel = demo.frame.K @ (camera / camera[2])
        self._pixel = (int(pixel[0]), int(pixel[1]))
        return CellProposal([self.grid.cell_of(demo.frame.shape, pixel[:2])], f"round {round_index}", self._pixel)

    def choose_mask(self, frame, masks, task):
        u, v = self._pixel
        containing = [i for i, m in enumerate(masks) if m[v, u]]
        return MaskChoice(min(containing, key=lambda i: masks[i].sum()) if containing else 0, "contains the cue")


@pytest.fixture(scope="module")
def distilled():
    demos = make_demos()
    proposer = ScriptedProposer()
    stages = []
    distiller = Distiller(proposer, OfflineSegmenter(), DistillConfig(num_candidates=16, num_keypoints=4,
                                                                       min_keypoints=4, max_rounds=3),
                          registration_config=REGISTRATION, progress=lambda s, p, d: stages.append((s, p, d)))
    return demos, proposer, distiller.run(demos, "open the drawer"), stages


def test_loop_reproposes_after_a_failed_round(distilled):
    _, proposer, result, stages = distilled
    assert result.success
    assert [r for r, _ in proposer.rounds] == [0, 1]
    first = result.rounds[0]
    assert first.kept is not None and first.kept.mean() < 0.5
    assert "candidates verified" in proposer.rounds[1][1]  # the failure is fed back to the proposer
    assert len(result.keypoints) == 4
    values = [p for _, p, _ in stages]
    assert values == sorted(values) and {"propose", "segment", "sample", "verify", "write"} <= {s for s, _, _ in stages}


def test_progress_names_the_round_and_its_stage_with_the_time_left_and_runs_on_to_the_passing_round(distilled):
    """Round 1 fails, round 2 passes: each report names its round and stage; the time left is estimated from the
    round's own pace, then from the round that ran before; the bar is not held back for rounds that never ran."""
    _, _, result, stages = distilled
    where = [re.search(r" \[round (\d) of up to 3, stage (\d)/5 (\w+), (\d+:\d\d) in the round, (.*)\]$", d)
             for _, _, d in stages]
    assert all(where), [d for (_, _, d), w in zip(stages, where, strict=True) if not w]
    for (stage, _, _), found in zip(stages, where, strict=True):
        assert found.group(3) == stage and int(found.group(2)) == ROUND_STAGES.index(stage) + 1
    rounds = [int(w.group(1)) for w in where]
    assert rounds == sorted(rounds) and set(rounds) == {1, 2}
    assert where[0].group(5) == "estimating the time left"  # nothing to go on yet
    second = [w for w in where if w.group(1) == "2"]
    assert all(re.fullmatch(r"about \d+:\d\d left if it passes", w.group(5)) for w in second)  # round 1's time
    values = [p for _, p, _ in stages]
    first_round = [p for p, r in zip(values, rounds, strict=True) if r == 1]
    assert max(first_round) < ROUND_SHARE and min(p for p, r in zip(values, rounds, strict=True) if r == 2) == \
        pytest.approx(ROUND_SHARE)
    assert values[-1] == pytest.approx(ROUND_SHARE + (1 - ROUND_SHARE) * ROUND_SHARE)  # round 2 of 3 done


@pytest.mark.parametrize("max_rounds", [1, 2, 4])
def test_round_spans_give_each_round_most_of_what_is_left_and_end_at_one(max_rounds):
    spans = round_spans(max_rounds)
    assert spans[0] == (0.0, pytest.approx(ROUND_SHARE if max_rounds > 1 else 1.0))
    for (base, span), (next_base, _) in zip(spans, spans[1:], strict=False):
        assert next_base == pytest.approx(base + span)
    assert spans[-1][0] + spans[-1][1] == pytest.approx(1.0)


def test_matches_in_every_demo_are_near_the_truth(distilled):
    demos, _, result, _ = distilled
    for k, (yaw, xy, _) in enumerate(POSES[1:], start=1):
        truth = transform_points(object_pose(yaw, xy), result.keypoints)
        found = [(m.position, t) for m, t in zip(result.matches[k], truth, strict=True) if m.found]
        assert found and max(np.linalg.norm(p - t) for p, t in found) < 0.015


def written(distilled, tmp_path):
    demos, _, result, _ = distilled
    return write_skill(tmp_path / "drawer", "drawer", result, [d.frame for d in demos], Grid(4, 4),
                       np.zeros((4, 64), np.float32), np.zeros((4, 33), np.float32), {"vlm": "scripted"}, {})


def _match_pictures_are_what_they_say(out, report, distilled):
    """One picture per verifying demo, named after it, showing the keypoints found in it at their pixels, with
    its count and the ids not found; the seed has keypoints.png and no match picture of its own."""
    demos, _, result, _ = distilled
    names = [demos[i].name for i in result.demo_order]
    assert f"![keypoints in the seed demo {names[0]}](keypoints.png)" in report
    assert not (out / f"matches_{names[0]}.png").exists()
    assert {p.name for p in out.glob("matches_*.png")} <= {f"matches_{n}.png" for n in names[1:]}  # none other
    keypoints_png = (out / "keypoints.png").read_bytes()
    for name, per_demo in zip(names[1:], result.matches[1:], strict=True):
        found = [(k, m.pixel) for k, m in enumerate(per_demo) if m.found]
        caption = f"{name}: {len(found)}/{len(per_demo)} keypoints found"
        assert f"**{caption}**" in report, caption
        missing = [k for k, m in enumerate(per_demo) if not m.found]
        if missing:
            assert f"**{caption}**; not found: {missing[0]} (" in report
        picture = out / f"matches_{name}.png"
        assert picture.read_bytes() != keypoints_png and f"![{caption}](matches_{name}.png)" in report
        image = cv2.imread(str(picture))  # BGR
        demo = demos[result.demo_order[names.index(name)]]
        for _, (u, v) in found:
            assert tuple(image[v, u]) == (0, 255, 0) and tuple(demo.frame.rgb[v, u]) != (0, 255, 0)


def test_skill_directory_round_trip_and_detection(distilled, tmp_path):
    _, _, result, _ = distilled
    out = written(distilled, tmp_path)
    for name in ("skill.json", "keypoints.json", "keypoints.npz", "reference.npz", "report.md", "keypoints.png",
                 "round1_candidates.png", "round2_masks.png"):
        assert (out / name).is_file(), name
    report = (out / "report.md").read_text()
    assert "Round 1" in report and "Round failed" in report and "Rejection reasons" in report
    _match_pictures_are_what_they_say(out, report, distilled)
    assert json.loads((out / "keypoints.json").read_text())["keypoints"][0]["id"] == 0
    skill = load_skill(out)
    assert skill.num_keypoints == 4
    assert skill.metadata["demo_yaws_deg"][0] == 0.0 and len(skill.metadata["demo_yaws_deg"]) >= 3
    positions = np.array(skill.metadata["demo_positions"])
    assert len(positions) == len(skill.metadata["demo_yaws_deg"])
    assert np.allclose(positions[0], skill.reference.points.mean(axis=0), atol=1e-3)  # the seed's own
    assert skill.metadata["yaw_symmetry"] == "none"
    assert skill.reference.outward is not None  # normals toward the cameras that saw each point, for culling
    pose = object_pose(-60, (0.03, 0.0))  # 30 deg beyond the demos' yaws (-30..60)
    frame, _ = render(orbit(-130, 50), pose, name="new view")
    detection = KeypointDetector(skill, registration_config=REGISTRATION).detect(frame)
    truth = transform_points(pose, result.keypoints)
    errors = [np.linalg.norm(m.position - t) for m, t in zip(detection.matches, truth, strict=True) if m.found]
    assert len(errors) >= 3 and max(errors) < 0.015


def test_verify_tells_an_object_in_place_from_a_moved_one_and_a_hidden_one_from_both(distilled, tmp_path):
    """The watch's placement check (depth only): the object where the keypoints say is in place, whatever the
    light; moved 8 cm and turned 20 deg it is moved; behind a nearer surface it is unknown, never moved."""
    from kalm_perception.detect import IN_PLACE, MOVED, UNKNOWN
    from kalm_perception.geometry import RGBDFrame

    _, _, result, _ = distilled
    detector = KeypointDetector(load_skill(written(distilled, tmp_path)), registration_config=REGISTRATION)
    pose, camera = object_pose(-60, (0.03, 0.0)), orbit(-130, 50)
    keypoints, found = transform_points(pose, result.keypoints), np.ones(len(result.keypoints), dtype=bool)
    frame, local = render(camera, pose, name="in place")
    dimmed = RGBDFrame((frame.rgb * 0.4).astype(np.uint8), frame.depth, frame.K, frame.T_world_cam, name="dimmed")
    for shown in (frame, dimmed):
        placement = detector.verify(shown, keypoints, found)
        assert placement.verdict == IN_PLACE and placement.support > 0.8, placement
    moved, _ = render(camera, object_pose(-40, (0.11, 0.0)), name="moved")
    placement = detector.verify(moved, keypoints, found)
    assert placement.verdict == MOVED and "of its visible surface is where it was" in placement.reason, placement
    hidden = RGBDFrame(frame.rgb, np.where(np.isfinite(local).all(axis=2), frame.depth * 0.6, frame.depth), frame.K,
                       frame.T_world_cam, name="hidden")  # something right in front of every object pixel
    placement = detector.verify(hidden, keypoints, found)
    assert placement.verdict == UNKNOWN and "in view and not hidden" in placement.reason, placement
    with pytest.raises(ValueError, match="2 keypoints found: the object's pose needs at least 3"):
        detector.verify(frame, keypoints, np.arange(len(found)) < 2)
    with pytest.raises(ValueError, match="keypoints; got positions"):
        detector.verify(frame, keypoints[:3], found[:3])


def test_a_small_object_registered_weakly_is_searched_again_on_a_finer_grid(distilled, tmp_path):
    """Detection of a reference under about 0.3 m across: a registration under accept_score is tried again on
    the finer grid and the better one kept; a good one is kept as it is (one search)."""
    from kalm_perception.registration.hypotheses import scaled_grid
    from kalm_perception.registration.search import Registration

    skill = load_skill(written(distilled, tmp_path))
    detector = KeypointDetector(skill, registration_config=REGISTRATION)
    fine = scaled_grid(skill.reference, REGISTRATION)
    assert skill.reference.diagonal < 0.3 and fine.coarse.grid_voxel < REGISTRATION.coarse.grid_voxel
    frame, _ = render(orbit(-130, 50), object_pose(0), name="view")
    asked = []

    def scores(weak: float, strong: float):
        def register(frame, config=None, **_options):
            asked.append(config)
            return Registration(np.eye(4), strong if config is not None else weak, 0.5, 0.0, 0)
        return register

    detector.matcher.register = scores(0.1, 0.6)
    assert detector.register(frame, None).score == 0.6 and asked == [None, fine]
    asked.clear()
    detector.matcher.register = scores(0.1, 0.05)
    assert detector.register(frame, None).score == 0.1 and asked == [None, fine]  # the better of the two
    asked.clear()
    detector.matcher.register = scores(REGISTRATION.acceptance.accept_score, 0.9)
    assert detector.register(frame, None).score == REGISTRATION.acceptance.accept_score and asked == [None]


def test_run_time_vlm_says_which_object_to_detect(distilled, tmp_path, stub):
    """Two identical objects in view: the keypoints land on the one whose cells the VLM names."""
    _, _, result, _ = distilled
    skill = load_skill(written(distilled, tmp_path))
    pose, copy_xy = object_pose(30, (-0.05, -0.16)), (0.05, 0.16)
    frame, local = render(orbit(-20, 50, distance=1.0), pose, clutter=copy_at(copy_xy), name="two objects")
    grid = Grid(4, 4)
    truths = {"object": transform_points(pose, result.keypoints), "copy": result.keypoints + [*copy_xy, 0.0]}
    masks = {"object": np.isfinite(local).all(axis=2), "copy": clutter_mask(frame, local)}
    locator = OpenAIProposer("stub-vlm", base_url=stub, api_key_env="KALM_TEST_KEY", grid=grid)
    detector = KeypointDetector(skill, registration_config=REGISTRATION, locator=locator)
    for name in ("copy", "object"):
        v, u = np.nonzero(masks[name])
        cells = sorted({grid.cell_of(frame.shape, (a, b)) for a, b in zip(u, v, strict=True)})
        StubChat.replies = [f"The drawer is the {name}.\n```json\n" + json.dumps({"object": "drawer", "cells": cells})
                            + "\n```"]
        detection = detector.detect(frame)
        assert detection.located.cells == cells and "locate" in detection.timings
        errors = [np.linalg.norm(m.position - t) for m, t in zip(detection.matches, truths[name], strict=True)
                  if m.found]
        assert len(errors) >= 3 and max(errors) < 0.015, name
    prompt = StubChat.requests[-1]["body"]["messages"][0]["content"]
    assert "open the drawer" in prompt[0]["text"] and prompt[1]["image_url"]["url"].startswith("data:image/png")
    StubChat.replies = [500, 500, 500]
    with pytest.raises(ProposalError, match="attempt 3: HTTP 500"):
        detector.detect(frame)


def test_failure_report_when_no_round_passes():
    demos = make_demos()

    class AlwaysClutter(ScriptedProposer):
        def propose_cells(self, demo, task, round_index, feedback=""):
            return super().propose_cells(demo, task, 0, feedback)

    distiller = Distiller(AlwaysClutter(), OfflineSegmenter(), DistillConfig(num_candidates=8, min_keypoints=4,
                                                                            max_rounds=2),
                          registration_config=REGISTRATION)
    with pytest.raises(DistillationError, match="no keypoint set passed verification in 2 rounds") as error:
        distiller.run(demos, "open the drawer")
    assert len(error.value.result.rounds) == 2


def test_loading_a_directory_that_is_not_a_skill_names_the_file(tmp_path):
    with pytest.raises(SkillError, match="skill.json: missing"):
        load_skill(tmp_path)


def test_seeds_rank_by_how_near_45_degrees_above_its_contact_the_demo_is_seen():
    from kalm_perception.distill import contact_cue, seed_order

    pose = object_pose(0)
    handle = transform_points(pose, HANDLE[None])[0]
    demos = []
    for k, elevation in enumerate((8, 80, 65, 42)):
        frame, _ = render(orbit(-70, elevation), pose, name=f"elevation{elevation}")
        path = np.linspace(handle + [0.0, -0.25, 0.25], handle, 20)
        demos.append(Demo(frame, path, np.r_[np.zeros(19), 1.0], name=f"demo{k}"))
    assert seed_order(demos, [contact_cue(d) for d in demos])[:2] == [3, 2]  # 42 then 65 deg (80 and 8: a tie)


def test_found_rate_counts_only_the_demos_that_can_see_the_candidate():
    from kalm_perception.distill import found_rate

    found = np.array([[True, False, False], [True, False, True], [False, False, False]])
    visible = np.array([[True, True, False], [True, True, True], [False, True, False]])
    np.testing.assert_allclose(found_rate(found, visible), [1.0, 0.0, 1.0])  # hidden demos do not count
    assert found_rate(np.zeros((2, 1), bool), np.zeros((2, 1), bool))[0] == 0.0  # never visible: never found


def test_the_seed_is_a_demo_where_the_object_is_seen_alone_and_whole():
    """A long rim along the object's back (a table's border) makes object and rim one cluster in that view; a
    view that shows the handle apart from its body gives a handle-sized object. The seed is the demo where the
    object is alone and whole (near the demos' typical extent), though the others are seen nearer 45 degrees."""
    from kalm_perception.distill import contact_cue, seed_order
    from kalm_perception.reference import object_extent

    rim = [Part((1.0, 0.03, 0.1), (-0.9, 0.05, 0.0), (90, 90, 90))]  # along the back, off to one side
    pose = object_pose(0)
    handle = transform_points(pose, HANDLE[None])[0]
    path = np.linspace(handle + [0.0, -0.25, 0.25], handle, 20)
    handle_only = [Part((0.06, 0.02, 0.02), (-0.03, -0.07, 0.05), (240, 240, 240))]
    views = [(45, OBJECT, rim), (40, handle_only, ()), (75, OBJECT, ()), (10, OBJECT, ())]
    demos = [Demo(render(orbit(-70, elevation, distance=1.2), pose, parts, name=f"demo{k}", clutter=clutter)[0],
                  path, np.r_[np.zeros(19), 1.0], name=f"demo{k}")
             for k, (elevation, parts, clutter) in enumerate(views)]
    contacts = [contact_cue(d) for d in demos]
    extents = [object_extent(d.frame, c, REGISTRATION) for d, c in zip(demos, contacts, strict=True)]
    assert extents[0] is None and extents[1] < 0.1 < 0.15 < extents[2] < 0.3, extents
    assert seed_order(demos, contacts, config=REGISTRATION) == [2, 3, 0, 1]  # whole (75 before 10 deg) first
    assert seed_order(demos[:1] * 2, contacts[:1] * 2, config=REGISTRATION) == [0, 1]  # none alone: by view


def test_the_typical_extent_is_the_one_most_demos_agree_on_not_the_median():
    """Meta-World's side button (cut from its box in some views, merged with the rim in others): the median,
    0.15 m, falls on two part-cut views and misses the whole box (0.43-0.5 m) that three views agree on."""
    from kalm_perception.distill import typical_extent

    extents = [0.042, 0.427, 0.146, 0.125, 0.427, 0.026, 0.504]
    assert np.median(extents) == 0.146
    assert typical_extent(extents, 0.75) == 0.504  # 0.427, 0.427 and 0.504 agree; the largest of those
    assert typical_extent([0.12, 0.13, 0.5], 0.75) == 0.13  # two agree, one apart
    assert typical_extent([0.1, 0.5], 0.75) == 0.5 and typical_extent([], 0.75) == 0.0


def test_verification_counts_a_candidate_the_run_time_search_places_elsewhere_as_not_found():
    """Per demo: under the contact-checked registration a candidate is found; where the search run-time detection
    makes (no contact cue) puts it over the tolerance away, or finds nothing, it is not found, with the reason."""
    from types import SimpleNamespace

    from kalm_perception.distill import runtime_disagreements
    from kalm_perception.geometry import rigid
    from kalm_perception.registration.search import Registration

    candidates = np.array([[0.0, 0.0, 0.1], [0.1, 0.0, 0.1], [0.0, 0.1, 0.1]])
    shifted = rigid(np.eye(3), np.array([0.05, 0.0, 0.0]))
    searched = {"same": Registration(np.eye(4), 0.9, 0.5, 0.0, 0), "shifted": Registration(shifted, 0.9, 0.5, 0.0, 0),
                "none": None}
    demos = [SimpleNamespace(frame="seed")] + [SimpleNamespace(frame=name) for name in searched]
    asked = []

    def search(frame, admissible, near):
        asked.append((frame, admissible is not None, near is not None))
        return searched[frame]

    matcher = SimpleNamespace(symmetry=None, registration_config=REGISTRATION, search=search)
    reference = SimpleNamespace(cloud=SimpleNamespace(points=candidates))
    registrations = [(Registration(np.eye(4), 0.8, 0.5, 0.0, 0), 0.0)] * 3
    found = [[True, True, False]] * 3
    found, reasons = [list(f) for f in found], [["", "", "occluded"] for _ in found]
    runtime_disagreements(matcher, reference, demos, registrations, candidates, 0.02, found, reasons)
    assert [frame for frame, _, _ in asked] == ["same", "shifted", "none"]
    assert all(window and place for _, window, place in asked)  # searched within the demos' windows
    assert found == [[True, True, False], [False, False, False], [False, False, False]]
    assert reasons[1][:2] == ["the run-time search places it 5.0 cm away"] * 2 and reasons[1][2] == "occluded"
    assert reasons[2][0] == "the run-time search does not find the object"



def test_a_yaw_symmetric_reference_is_checked_at_the_turn_nearest_its_registration():
    """A 2-fold symmetric reference: the search's half-turned pose looks the same as the registration and
    agrees; a pose shifted beyond the tolerance (at every turn) does not."""
    from types import SimpleNamespace

    from kalm_perception.distill import runtime_disagreements
    from kalm_perception.geometry import rigid, rotation_about_z
    from kalm_perception.registration.search import Registration
    from kalm_perception.registration.symmetry import YawSymmetry

    candidates = np.array([[0.1, 0.0, 0.1], [-0.1, 0.0, 0.1], [0.0, 0.05, 0.1]])
    half_turn = rigid(rotation_about_z(np.pi), np.zeros(3))
    shifted = rigid(np.eye(3), np.array([0.0, 0.08, 0.0]))
    searched = {"turned": Registration(half_turn, 0.9, 0.5, 0.0, 0), "shifted": Registration(shifted, 0.9, 0.5, 0.0, 0)}
    demos = [SimpleNamespace(frame="seed")] + [SimpleNamespace(frame=name) for name in searched]
    matcher = SimpleNamespace(symmetry=YawSymmetry(np.zeros(3), 2), registration_config=REGISTRATION,
                              search=lambda frame, admissible, near: searched[frame])
    reference = SimpleNamespace(cloud=SimpleNamespace(points=candidates))
    registrations = [(Registration(np.eye(4), 0.8, 0.5, 0.0, 0), 0.0)] * 2
    found, reasons = [[True] * 3 for _ in range(2)], [[""] * 3 for _ in range(2)]
    runtime_disagreements(matcher, reference, demos, registrations, candidates, 0.02, found, reasons)
    assert found == [[True] * 3, [False] * 3]
    assert reasons[1] == ["the run-time search places it 8.0 cm away"] * 3

    matcher.symmetry = None  # without the symmetry, the half turn puts the two side candidates 20 cm away
    found, reasons = [[True] * 3 for _ in range(2)], [[""] * 3 for _ in range(2)]
    runtime_disagreements(matcher, reference, demos, registrations, candidates, 0.02, found, reasons)
    assert found[0] == [False, False, False] and reasons[0][0] == "the run-time search places it 20.0 cm away"


def test_a_mask_on_the_table_is_dropped_before_the_choice():
    """The table is no object (its keypoints would be table keypoints, and a rectangle looks the same half-turned):
    a mask lying on it is dropped before the proposer chooses, counted in the round's record, and a round
    whose masks all lie on it fails saying so."""
    from kalm_perception.reference import on_support
    from kalm_perception.registration.clouds import scene_cloud
    from kalm_perception.registration.scene import remove_support_planes
    from kalm_perception.segmentation import ScoredMask

    demos = make_demos()
    frame = demos[0].frame
    height = np.where(frame.valid, np.nan_to_num(frame.points_world()[..., 2], nan=-1.0), -1.0)
    columns = np.arange(frame.shape[1])[None, :] < frame.shape[1] // 3
    table = frame.valid & (np.abs(height) < 0.002) & columns
    body = frame.valid & (height > 0.02)
    assert table.sum() > 500 and body.sum() > 500
    support = remove_support_planes(scene_cloud(frame, REGISTRATION)[0], REGISTRATION)[1]
    assert support is not None and abs(support) < 0.005
    assert on_support(frame, [table, body], support, REGISTRATION) == [True, False]
    assert on_support(frame, [table, body], None, REGISTRATION) == [False, False]  # no table known: no table masks

    class Segmenter:
        def __init__(self, masks):
            self.masks = masks

        def segment(self, frame, prompts):
            return [ScoredMask(m, 0.9, (0, 0)) for m in self.masks]

    class Proposer(ScriptedProposer):
        def choose_mask(self, frame, masks, task):
            self.offered = [m.sum() for m in masks]
            raise ProposalError("stop here")

    proposer = Proposer()
    config = DistillConfig(num_candidates=16, num_keypoints=4, min_keypoints=4, max_rounds=1)
    with pytest.raises(DistillationError) as error:
        Distiller(proposer, Segmenter([table, body]), config, registration_config=REGISTRATION).run(demos, "open")
    assert proposer.offered == [body.sum()] and error.value.result.rounds[0].masks_on_support == 1
    with pytest.raises(DistillationError, match="1 of those left lie on the table"):
        Distiller(ScriptedProposer(), Segmenter([table]), config, registration_config=REGISTRATION).run(demos, "open")


def test_a_demo_whose_object_lies_elsewhere_than_its_recording_says_is_named_and_set_aside(tmp_path, monkeypatch):
    """A planted outlier: demo 1's recording (its path and gripper) with the object moved 50 cm and turned in its
    frame. It is named with why in the result, skill.json and report.md, gives no training matches, and neither
    the run-time windows (the demos' positions and yaws) nor verification count it."""
    import kalm_perception.distill as distill

    searched = []
    original = distill.runtime_disagreements
    monkeypatch.setattr(distill, "runtime_disagreements",
                        lambda *args: searched.append([r is not None for r, _ in args[3]]) or original(*args))
    demos = make_demos()
    planted_pose = object_pose(35 + 120, (0.45, 0.2))
    frame, _ = render(orbit(-40 + 35, 45, target=(0.45, 0.2, 0.05)), planted_pose, name="planted")
    demos.append(Demo(frame, demos[1].ee_positions, demos[1].gripper_closed, name="planted"))

    class Direct(ScriptedProposer):  # at the object from the first round
        def propose_cells(self, demo, task, round_index, feedback=""):
            return super().propose_cells(demo, task, round_index + 1, feedback)

    config = DistillConfig(num_candidates=16, num_keypoints=4, min_keypoints=4, max_rounds=1)
    result = Distiller(Direct(), OfflineSegmenter(), config, registration_config=REGISTRATION).run(demos, "open")
    assert list(result.outlier_demos) == ["planted"]
    assert re.fullmatch(r"registered \d+ cm from the demos' median position \(limit \d+ cm\)",
                        result.outlier_demos["planted"])
    assert searched == [[True, True, True, False]]  # the run-time windows come from the consistent demos
    record = result.rounds[-1]
    assert list(record.outliers) == [3] and not record.consistent()[3] and record.consistent()[:3].all()
    row = result.demo_order.index(4)
    assert all(not m.found and m.reason.startswith("outlier demo: ") for m in result.matches[row])
    assert len(result.demo_positions) == 4  # the seed and the three consistent demos
    assert max(np.linalg.norm(np.array(p[:2])) for p in result.demo_positions) < 0.1
    out = write_skill(tmp_path / "skill", "skill", result, [d.frame for d in demos], Grid(4, 4),
                      np.zeros((4, 64), np.float32), np.zeros((4, 33), np.float32), {"vlm": "scripted"}, {})
    assert json.loads((out / "skill.json").read_text())["outlier_demos"] == result.outlier_demos
    report = (out / "report.md").read_text()
    assert f"- planted: {result.outlier_demos['planted']}" in report


def test_outliers_are_judged_by_a_robust_limit_with_an_absolute_floor():
    """Poses spread as demos spread (10 cm, 50 deg) flag nothing; one demo 50 cm off is flagged and does not widen
    the limit; a demo finding few candidates is flagged; no more than a third of the demos ever are."""
    from types import SimpleNamespace

    from kalm_perception.distill import flag_outliers
    from kalm_perception.geometry import rigid, rotation_about_z
    from kalm_perception.registration.search import Registration

    reference = SimpleNamespace(cloud=SimpleNamespace(points=np.zeros((1, 3))))

    def placed(poses):
        return [(Registration(rigid(rotation_about_z(np.radians(yaw)), np.array([x, y, 0.0])), 0.9, 0.5, 0.0, 0),
                 0.0) for x, y, yaw in poses]

    spread = [(0.05, 0.0, 20), (-0.04, 0.05, -30), (0.0, -0.05, 50), (0.05, 0.05, -45), (-0.05, -0.02, 10)]
    found, visible = np.ones((6, 8), bool), np.ones((6, 8), bool)
    config = DistillConfig()
    assert flag_outliers(reference, placed(spread[:5]), found[:5], visible[:5], config) == {}
    flagged = flag_outliers(reference, placed(spread + [(0.5, 0.1, 0)]), found, visible, config)
    assert list(flagged) == [5] and "51 cm from the demos' median position" in flagged[5]
    turned = flag_outliers(reference, placed(spread + [(0.0, 0.0, 170)]), found, visible, config)
    assert list(turned) == [5] and "170 deg turned" in turned[5]
    few = found.copy()
    few[2, 1:] = False
    assert list(flag_outliers(reference, placed(spread + [(0.0, 0.0, 0)]), few, visible, config)) == [2]
    many = placed(spread + [(0.5, 0.5, 0)] * 3)  # 3 of 8 disagree: at most 2 (a third) are set aside
    assert len(flag_outliers(reference, many, np.ones((8, 8), bool), np.ones((8, 8), bool), config)) == 2


def test_with_a_support_mask_three_quarters_of_the_candidates_lie_on_the_part_and_the_rest_on_its_support():
    from kalm_perception.distill import RoundRecord, _Round

    demo = make_demos()[0]
    _, local = render(orbit(POSES[0][2], 45), object_pose(), name="demo0")
    whole = np.isfinite(local).all(axis=2) & demo.frame.valid
    handle = whole & (local[..., 1] < -0.05)  # the white handle part
    assert handle.sum() >= 10
    distiller = Distiller(ScriptedProposer(), OfflineSegmenter(), DistillConfig(num_candidates=20))
    this = _Round([demo], [None], "open", RoundRecord(0, choice=MaskChoice(0, "part", 1)),
                  np.random.default_rng(0), 0.0, 1.0)
    distiller._sample_candidates(this, handle, whole)
    pixels = this.record.candidate_pixels
    on_part = handle[pixels[:, 1], pixels[:, 0]]
    assert len(pixels) == 20 and on_part.sum() == 15 and whole[pixels[:, 1], pixels[:, 0]].all()
