"""A detection's confidence separates right placements from wrong ones, and a refusal names why; colours under
another light match up to per-channel gains."""

from dataclasses import replace

import numpy as np

from kalm_perception.geometry import rigid, rotation_about_z, transform_points
from kalm_perception.registration.confidence import ConfidenceConfig, ConfidenceModel
from kalm_perception.registration.scoring import SceneScorer
from tests.kalm_perception.perception_scenes import Part, object_pose, orbit, render
from tests.kalm_perception.test_registration import CONFIG, reference_from

KEYPOINTS = np.array([[-0.02, -0.05, 0.05], [0.0, -0.05, 0.02], [0.1, 0.0, 0.08], [-0.06, 0.0, 0.1]])
VIEWS = [(-90, 40), (-30, 50), (-150, 50)]


def model(config: ConfidenceConfig | None = None, parts=None) -> ConfidenceModel:
    reference = reference_from(VIEWS, object_pose(0)) if parts is None else reference_of(parts)
    return ConfidenceModel(reference, KEYPOINTS, CONFIG, config)


def reference_of(parts):
    """The reference of `parts` seen from every side (so that its turns have every face too)."""
    from kalm_perception.registration.clouds import make_object_cloud

    frames = [render(orbit(az, 45), object_pose(0), parts, name=f"ref{az}")[0] for az in (-135, -45, 45, 135)]
    above = [f.valid & (f.points_world()[..., 2] > 0.004) for f in frames]
    return make_object_cloud(np.concatenate([f.points_world()[a] for f, a in zip(frames, above, strict=True)]),
                             np.concatenate([f.rgb[a] for f, a in zip(frames, above, strict=True)]), CONFIG)


def turned(yaw_deg: float, about: np.ndarray) -> np.ndarray:
    R = rotation_about_z(np.radians(yaw_deg))
    return rigid(R, about - R @ about)


def test_the_right_placement_is_trusted_and_a_wrong_one_refused_for_its_poor_fit():
    checks = model()
    frame, _ = render(orbit(-60, 40), object_pose(0), name="scene")
    right = checks(frame, np.eye(4), [])
    assert right.value > 0.8 and right.refusal(checks.config) == "" and not right.occluded.any()
    assert (right.keypoints > 0.7).all()
    shifted = rigid(np.eye(3), np.array([0.07, 0.05, 0.0]))  # 8.6 cm off: the camera sees past most of it
    wrong = checks(frame, shifted, [])
    assert wrong.support < 0.5 and wrong.value < checks.config.min_confidence
    assert wrong.refusal(checks.config).startswith("poor fit")


def test_a_plate_in_front_of_the_object_marks_its_keypoints_occluded():
    checks = model()
    plate = Part((0.02, 0.4, 0.3), (0.3, -0.2, 0.0), (128, 128, 128))  # between the camera (at +x) and the object
    frame, _ = render(orbit(0, 20), object_pose(0), clutter=[plate], name="occluded")
    confidence = checks(frame, np.eye(4), [])
    assert confidence.occluded.all() and (confidence.keypoints == 0).all()
    assert confidence.refusal(checks.config).startswith("occluded: 4/4 keypoints")
    clear, _ = render(orbit(0, 20), object_pose(0), name="clear")
    assert not checks(clear, np.eye(4), []).occluded.any()


def test_a_rival_placement_that_scores_as_well_is_low_agreement():
    box = [Part((0.12, 0.12, 0.1), (-0.06, -0.06, 0.0), (200, 60, 60))]  # a red cube: its turns fit as well
    checks = model(parts=box)
    frame, _ = render(orbit(-60, 40), object_pose(0), box, name="cube")
    half = turned(180, np.zeros(3))
    ambiguous = checks(frame, np.eye(4), [(0.0, half)])
    assert ambiguous.agreement < 0.3 and ambiguous.rival_cm > 3
    assert ambiguous.refusal(checks.config).startswith("low agreement")
    # the L-shaped object's half turn scores far lower than the truth: no doubt
    checks = model()
    frame, _ = render(orbit(-60, 40), object_pose(0), name="scene")
    scorer = SceneScorer(frame, CONFIG)
    flip = turned(180, checks.reference.points.mean(axis=0))
    assert scorer(checks.reference, flip)[0] < scorer(checks.reference, np.eye(4))[0] - 0.1
    assert checks(frame, np.eye(4), [(0.0, flip)]).agreement == 1.0


def test_a_turn_of_the_references_own_symmetry_is_no_rival():
    """The red cube's quarter turns look the same as the truth and registrations are given at one canonical turn
    of the symmetry, so a turned placement is the same answer, not a coin toss (the cell's top button box was
    refused in most views for it); a look-alike cube 25 cm away still is a rival."""
    from kalm_perception.registration.symmetry import yaw_symmetry

    box = [Part((0.12, 0.12, 0.1), (-0.06, -0.06, 0.0), (200, 60, 60))]
    reference = reference_of(box)
    symmetry = yaw_symmetry(reference)
    assert symmetry is not None and symmetry.order == 4
    checks = ConfidenceModel(reference, KEYPOINTS, CONFIG, symmetry=symmetry)
    twin = Part((0.12, 0.12, 0.1), (-0.06, 0.19, 0.0), (200, 60, 60))
    frame, _ = render(orbit(-60, 40, distance=1.2), object_pose(0), box, clutter=[twin], name="cubes")
    for yaw in (90, 180, 270):
        rival = turned(yaw, symmetry.pivot)
        assert np.median(np.linalg.norm(transform_points(rival, KEYPOINTS) - KEYPOINTS, axis=1)) > 0.03
        assert checks(frame, np.eye(4), [(0.0, rival)]).agreement == 1.0
    elsewhere = checks(frame, np.eye(4), [(0.0, rigid(np.eye(3), np.array([0.0, 0.25, 0.0])))])
    assert elsewhere.agreement < 0.3 and abs(elsewhere.rival_cm - 25) < 0.5
    # without the symmetry, the turn is a rival (as for any reference that has none)
    unaware = ConfidenceModel(reference, KEYPOINTS, CONFIG)
    assert unaware(frame, np.eye(4), [(0.0, turned(180, symmetry.pivot))]).agreement < 0.3


def test_a_view_that_holds_too_few_of_the_objects_points_is_too_far():
    checks = model(ConfidenceConfig(min_visible_points=100_000))
    frame, _ = render(orbit(-60, 40), object_pose(0), name="scene")
    confidence = checks(frame, np.eye(4), [])
    assert confidence.coverage < 0.5 and confidence.refusal(checks.config).startswith("too far / too few points")


def dimmed(frame, gains):
    from kalm_perception.geometry import RGBDFrame

    rgb = np.clip(frame.rgb * np.asarray(gains), 0, 255).astype(np.uint8)
    return RGBDFrame(rgb, frame.depth, frame.K, frame.T_world_cam, name="dim warm")


def test_under_a_dim_warm_light_colours_match_up_to_per_channel_gains():
    from kalm_perception.registration.search import register

    reference = reference_from(VIEWS, object_pose(0))
    pose = object_pose(30, (0.04, -0.03))
    frame, _ = render(orbit(-40, 45), pose, name="scene")
    dim = dimmed(frame, np.array([1.0, 0.8, 0.6]) * 0.45)
    lost = register(reference, dim, CONFIG)
    assert lost is None or lost.score < CONFIG.acceptance.min_score  # the colours no longer match as they are
    gained = replace(CONFIG, scoring=replace(CONFIG.scoring, colour_gain_limit=3.0))
    found = register(reference, dim, gained)
    assert found is not None and found.score >= CONFIG.acceptance.accept_score
    corners = np.array([[-0.08, -0.05, 0.0], [0.14, 0.05, 0.1]])
    assert np.linalg.norm(transform_points(found.transform, corners) - transform_points(pose, corners),
                          axis=1).max() < 0.012


def test_the_gains_are_fitted_per_placement_and_kept_within_their_limit():
    from kalm_perception.registration.scoring import colour_gains

    expected = np.array([[0.5, 0.5, 0.5], [0.2, 0.4, 0.6], [0.5, 0.5, 0.5], [0.8, 0.1, 0.1]])
    seen = expected * np.array([[0.9, 0.72, 0.54], [0.9, 0.72, 0.54], [1.0, 1.0, 1.0], [0.05, 1.0, 1.0]])
    gains = colour_gains(seen, expected, np.array([0, 0, 1, 2]), 3, 3.0)
    np.testing.assert_allclose(gains[0], [0.9, 0.72, 0.54], rtol=1e-5)
    np.testing.assert_allclose(gains[1], 1.0)
    assert gains[2, 0] == np.float32(1 / 3)  # far darker red than any light makes: held at the limit


def test_a_refused_set_is_all_not_found_with_the_reason_and_a_trusted_one_carries_its_confidence():
    from types import SimpleNamespace

    from kalm_perception.correspondence import Match
    from kalm_perception.detect import KeypointDetector

    checks = model()
    frame, _ = render(orbit(-60, 40), object_pose(0), name="scene")
    detector = SimpleNamespace(confidence=checks)
    matches = [Match(p.copy(), (1, 1), 0.5) for p in KEYPOINTS]
    trusted, refusal = KeypointDetector.trusted(detector, matches, checks(frame, np.eye(4), []))
    assert refusal == "" and all(m.found for m in trusted) and all(m.score > 0.7 for m in trusted)
    wrong = checks(frame, rigid(np.eye(3), np.array([0.07, 0.05, 0.0])), [])
    refused, refusal = KeypointDetector.trusted(detector, matches, wrong)
    assert refusal.startswith("poor fit") and not any(m.found for m in refused)
    assert all(m.reason == f"refused: {refusal}" for m in refused)


def test_with_a_vlms_region_only_placements_inside_it_are_rivals():
    from types import SimpleNamespace

    from kalm_perception.detect import KeypointDetector
    from kalm_perception.geometry import world_to_pixels
    from kalm_perception.registration.search import Registration

    checks = model()
    frame, _ = render(orbit(-60, 40, distance=1.2), object_pose(0), name="scene")
    detector = SimpleNamespace(skill=SimpleNamespace(reference=checks.reference))
    elsewhere = rigid(np.eye(3), np.array([0.0, 0.25, 0.0]))  # a look-alike 25 cm away
    registration = Registration(np.eye(4), 0.9, 0.9, 0.0, 0, [(0.9, elsewhere)])
    assert KeypointDetector.rivals(detector, frame, registration, None) == registration.alternatives
    u, v = np.rint(world_to_pixels(frame, checks.reference.points.mean(axis=0)[None])[0]).astype(int)
    region = np.zeros(frame.shape, dtype=bool)
    region[v - 5: v + 6, u - 5: u + 6] = True  # the VLM's cells around the object itself
    assert KeypointDetector.rivals(detector, frame, registration, region) == []
    u, v = np.rint(world_to_pixels(frame, (checks.reference.points.mean(axis=0) + [0, 0.25, 0])[None])[0]).astype(int)
    region[v - 5: v + 6, u - 5: u + 6] = True
    assert len(KeypointDetector.rivals(detector, frame, registration, region)) == 1
