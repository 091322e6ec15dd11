"""Object-level registration and the wide-baseline phi on synthetic scenes with known transforms."""

from dataclasses import replace

import numpy as np
import pytest

from kalm_perception.geometry import RGBDFrame, rigid, rotation_about_z, transform_points
from kalm_perception.matching import MatchConfig, RegistrationMatcher, make_groups
from kalm_perception.reference import fuse_reference
from kalm_perception.registration.clouds import make_object_cloud, scene_cloud, scene_crop
from kalm_perception.registration.config import CloudConfig, ClusterConfig, RegistrationConfig, SupportConfig
from kalm_perception.registration.scene import plausible_clusters
from kalm_perception.registration.scoring import SceneScorer, colours_agree
from kalm_perception.registration.search import SearchConstraints, flip_alternatives, register
from tests.kalm_perception.perception_scenes import clutter_mask, copy_at, object_pose, orbit, render

HANDLE = np.array([0.0, -0.06, 0.06])
CONFIG = RegistrationConfig(cloud=CloudConfig(voxel=0.006, fpfh_radius=0.03),
                            support=SupportConfig(plane_min_points=100),
                            clusters=ClusterConfig(min_cluster_points=30))


def reference_from(views, pose):
    frames = [render(orbit(az, el), pose, name=f"ref{az}")[0] for az, el in views]
    points = [f.points_world()[f.valid & (f.points_world()[..., 2] > 0.004)] for f in frames]
    colours = [f.rgb[f.valid & (f.points_world()[..., 2] > 0.004)] for f in frames]
    return make_object_cloud(np.concatenate(points), np.concatenate(colours), CONFIG)


@pytest.mark.parametrize("yaw, azimuth", [(60.0, -30.0), (-100.0, 20.0), (170.0, -80.0)])
def test_register_recovers_a_wide_baseline_yaw_and_translation(yaw, azimuth):
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose = object_pose(yaw, (0.06, -0.04))
    frame, _ = render(orbit(azimuth, 45), pose, name="scene")
    result = register(reference, frame, CONFIG)
    assert result is not None
    truth = pose @ np.linalg.inv(pose_ref)
    corners = np.array([[-0.08, -0.05, 0.0], [0.14, 0.05, 0.1], [0.0, -0.07, 0.06]])
    error = np.linalg.norm(transform_points(result.transform, corners) - transform_points(truth, corners), axis=1)
    # Object corners (up to 15 cm from the centre): 1.2 cm allows the 3-4 deg yaw that one wide-baseline case
    # keeps (its pose scores higher than the truth in this synthetic render).
    assert error.max() < 0.012


def scored_view():
    """(reference cloud, scorer of a view of it in place, the reference's centre)."""
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    frame, _ = render(orbit(-60, 40), pose_ref, name="scene")
    return reference, SceneScorer(frame, CONFIG), reference.points.mean(axis=0)


def test_free_space_term_scores_a_180_degree_flip_below_the_truth():
    reference, scorer, centre = scored_view()
    flip = np.eye(4)
    flip[:3, :3] = rotation_about_z(np.pi)
    flip[:3, 3] = centre - flip[:3, :3] @ centre
    truth_score, _, truth_violation = scorer(reference, np.eye(4))
    flip_score, _, flip_violation = scorer(reference, flip)
    assert truth_score > flip_score + 0.2
    assert flip_violation > truth_violation


def test_the_quarter_turns_are_searched_beyond_the_winners_own_centre():
    """A wrong quarter turn that fits the visible face leaves the true centre 8 cm away, out of the local search's
    reach; `flip_alternatives` must still bring the truth back among its answers."""
    reference, scorer, centre = scored_view()
    wrong = rigid(rotation_about_z(np.pi / 2), np.zeros(3))
    wrong[:3, 3] = centre + [0.08, 0.0, 0.0] - wrong[:3, :3] @ centre
    above = scorer.frame.valid & (scorer.frame.points_world()[..., 2] > 0.004)
    target = make_object_cloud(scorer.frame.points_world()[above], scorer.frame.rgb[above] / 255.0, CONFIG)
    answers = flip_alternatives(reference, target, wrong, scorer, CONFIG)
    corners = np.array([[-0.08, -0.05, 0.0], [0.14, 0.05, 0.1], [0.0, -0.07, 0.06]])
    errors = [np.linalg.norm(transform_points(T, corners) - corners, axis=1).max() for *_, T in answers]
    assert min(errors) < 0.015


def test_only_turns_the_yaw_window_can_admit_are_tried():
    """At run time the demos' yaw window rules most quarter turns out: they are not searched and refined only
    for the caller to drop them."""
    from kalm_perception.registration.yaw import YawWindow, yaw_of

    reference, scorer, centre = scored_view()
    above = scorer.frame.valid & (scorer.frame.points_world()[..., 2] > 0.004)
    target = make_object_cloud(scorer.frame.points_world()[above], scorer.frame.rgb[above] / 255.0, CONFIG)
    assert len(flip_alternatives(reference, target, np.eye(4), scorer, CONFIG)) == 3
    narrow = YawWindow(0.0, np.radians(30.0))
    assert flip_alternatives(reference, target, np.eye(4), scorer, CONFIG, window=narrow) == []
    half_turn = YawWindow(np.pi, np.radians(30.0))
    answers = flip_alternatives(reference, target, np.eye(4), scorer, CONFIG, window=half_turn)
    assert len(answers) == 1 and abs(abs(yaw_of(answers[0][3][:3, :3])) - np.pi) < np.radians(30.0)


def test_fpfh_ransac_runs_only_when_the_grid_does_not_register(monkeypatch):
    """The target's FPFH and RANSAC are costly and rarely change a detection: they are computed only when the
    grid's and the caller's hypotheses refine under accept_score."""
    import kalm_perception.registration.search as search

    calls = []
    original = search.ransac_hypotheses
    monkeypatch.setattr(search, "ransac_hypotheses", lambda *a, **k: calls.append(1) or original(*a, **k))
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    frame, _ = render(orbit(-40, 45), object_pose(30, (0.05, -0.03)), name="scene")
    assert register(reference, frame, CONFIG.with_settings(hue_tolerance_deg=0.0)) is not None
    assert calls == []
    unreachable = CONFIG.with_settings(hue_tolerance_deg=0.0, accept_score=1.01)
    assert register(reference, frame, unreachable) is not None
    assert len(calls) >= 1


def wall_clouds(thickness: float = 0.012):
    """A wall's two faces (x = 0 facing -x, x = thickness facing +x) standing on a floor in front of it, as an
    reference with outward normals, and what a camera at x = -1 sees of it (the outer face and the floor)."""
    from kalm_perception.registration.clouds import ObjectCloud

    y, z = np.mgrid[-0.1:0.1:0.005, 0.005:0.15:0.005].reshape(2, -1)
    outer = np.c_[np.zeros(len(y)), y, z]
    inner = outer + [thickness, 0.0, 0.0]
    x, y = np.mgrid[-0.15:0.0:0.005, -0.1:0.1:0.005].reshape(2, -1)
    floor = np.c_[x, y, np.zeros(len(x))]
    up, towards, away = np.tile([0.0, 0, 1], (len(floor), 1)), np.tile([-1.0, 0, 0], (len(outer), 1)), \
        np.tile([1.0, 0, 0], (len(inner), 1))
    points = np.concatenate([outer, inner, floor])
    normals = np.concatenate([towards, away, up])
    reference = ObjectCloud(points, np.full_like(points, 0.5), normals, np.zeros((len(points), 0)), normals)
    seen = np.concatenate([outer, floor])
    scene = ObjectCloud(seen, np.full_like(seen, 0.5), np.concatenate([towards, up]), np.zeros((len(seen), 0)))
    return reference, scene


def test_icp_fits_only_the_faces_turned_toward_the_camera():
    """The inside of a wall, in the reference from a demo on the other side, lies the wall's thickness behind the
    outside this camera sees: ICP must not pull the one onto the other (the cell's drawer-close, 1.6 cm off)."""
    from kalm_perception.registration.clouds import faces_camera
    from kalm_perception.registration.icp import icp_refine

    reference, scene = wall_clouds()
    camera = np.array([-1.0, 0.0, 0.1])
    facing = faces_camera(reference, np.eye(4), camera)
    inner = reference.points[:, 0] > 0.006
    assert not facing[inner].any() and facing[~inner].all()
    config = CONFIG.with_settings(icp_iterations=30)
    culled = icp_refine(reference, scene, np.eye(4), config, keep_height=True, camera=camera)
    every = icp_refine(reference, scene, np.eye(4), config, keep_height=True)
    assert abs(culled[0, 3]) < 1e-3
    assert every[0, 3] < -0.002  # without the camera, the inner face drags the wall toward the camera
    assert faces_camera(replace(reference, outward=None), np.eye(4), camera).all()


def handle_clouds(step: float = 0.004, length: float = 0.15, radius: float = 0.012):
    """A cylindrical handle along x, whole with both end caps, as the reference, and what a camera in front of
    its +x end sees of it (the near half and that cap), as the scene."""
    from kalm_perception.geometry import estimate_normals
    from kalm_perception.registration.clouds import ObjectCloud

    x, angle = np.meshgrid(np.arange(-length / 2, length / 2 + 1e-9, step), np.arange(0, 2 * np.pi, step / radius),
                           indexing="ij")
    side = np.c_[x.ravel(), radius * np.cos(angle.ravel()), radius * np.sin(angle.ravel())]
    r, angle = np.meshgrid(np.arange(0, radius, step), np.arange(0, 2 * np.pi, step / radius), indexing="ij")
    disc = np.c_[np.zeros(r.size), r.ravel() * np.cos(angle.ravel()), r.ravel() * np.sin(angle.ravel())]
    whole = np.concatenate([side, disc - [length / 2, 0, 0], disc + [length / 2, 0, 0]]) + [0.0, 0.0, 0.1]
    camera = np.array([0.6, -1.0, 1.1])
    seen = np.concatenate([side[side @ np.array([0.0, -1.0, 1.0]) > -0.003], disc + [length / 2, 0, 0]]) + \
        [0.0, 0.0, 0.1]

    def cloud(points, toward=None):
        return ObjectCloud(points, np.full_like(points, 0.5), estimate_normals(points, 0.015, toward=toward),
                           np.zeros((len(points), 0)))

    return cloud(whole), cloud(seen, camera)


def test_the_final_fit_holds_a_slide_along_a_handle_that_point_to_plane_leaves_free():
    """Seen along its length with one end cap, a handle barely resists a slide along itself under point-to-plane
    ICP (Meta-World's lever slid 8.5 mm, sd over 100 views); the final fit's plane-to-plane stage holds it."""
    from kalm_perception.registration.icp import icp_refine

    reference, scene = handle_clouds()
    config = CONFIG.with_settings(icp_iterations=30)
    plane, final = [], []
    for slide in (0.004, 0.008, 0.012):  # starts off along the handle's axis
        start = rigid(np.eye(3), [slide, 0.0, 0.0])
        plane.append(icp_refine(reference, scene, start, config, keep_height=True)[0, 3])
        final.append(icp_refine(reference, scene, start, config, keep_height=True, final=True)[0, 3])
    assert np.abs(final).max() < 0.0005
    assert np.abs(plane).max() > 0.002  # why the final fit has the second stage


def test_faces_seen_edge_on_stay_and_faces_clearly_turned_away_go():
    from kalm_perception.registration.clouds import ObjectCloud, faces_camera

    angles = np.radians([0.0, 80.0, 100.0, 110.0, 160.0])  # between each outward normal and the way to the camera
    outward = np.c_[np.cos(angles), np.sin(angles), np.zeros(len(angles))]
    cloud = ObjectCloud(np.zeros((5, 3)), np.zeros((5, 3)), outward, np.zeros((5, 0)), outward)
    assert faces_camera(cloud, np.eye(4), np.array([10.0, 0.0, 0.0])).tolist() == [True, True, True, False, False]


def test_only_the_final_fit_leaves_out_faces_turned_away(monkeypatch):
    """Culling in every hypothesis' coarse ICP changes which hypothesis wins: register passes the camera to the
    final fit alone."""
    import kalm_perception.registration.search as search

    cameras = []
    original = search.icp_refine

    def recording(*args, camera=None, **kwargs):
        cameras.append(camera)
        return original(*args, camera=camera, **kwargs)

    monkeypatch.setattr(search, "icp_refine", recording)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], object_pose(0))
    frame, _ = render(orbit(-40, 45), object_pose(30, (0.05, -0.03)), name="scene")
    assert register(reference, frame, CONFIG.with_settings(hue_tolerance_deg=0.0)) is not None
    assert len(cameras) > 2 and all(c is None for c in cameras[:-1])
    np.testing.assert_allclose(cameras[-1], frame.camera_position)


def test_the_batched_scorer_agrees_with_the_single_one():
    """SceneScorer.many (the grid search) gives each transform the score SceneScorer gives it alone, when
    the single scorer counts the reference's hidden faces too (the grid search does)."""
    reference, scorer, centre = scored_view()
    scorer = SceneScorer(scorer.frame, CONFIG.with_settings(self_occlusion_margin=np.inf))
    transforms = []
    for yaw, shift in ((0.0, 0.0), (0.3, 0.01), (np.pi, 0.0), (1.0, 0.05), (0.0, 2.0)):  # the last is out of view
        T = np.eye(4)
        T[:3, :3] = rotation_about_z(yaw)
        T[:3, 3] = centre - T[:3, :3] @ centre + [shift, 0.0, 0.0]
        transforms.append(T)
    batched = scorer.many(reference.points, reference.colors, np.array(transforms), CONFIG.scoring.free_space_margin)
    single = [scorer(reference, T)[0] for T in transforms]
    assert np.allclose(batched, single, atol=0.02)
    assert batched[0] > 0.5 and batched[-1] == -1.0


def test_the_scorer_remembers_a_placement_per_cloud_not_per_transform_alone():
    """A remembered score belongs to its cloud: the same transform of another cloud (a coarser copy, or the
    reference moved off the object) is scored afresh, and asking again gives the first answer."""
    reference, scorer, _ = scored_view()
    placed = scorer(reference, np.eye(4))
    moved = replace(reference, points=reference.points + [0.0, 0.0, 0.08])
    assert scorer(moved, np.eye(4))[0] < placed[0] - 0.3
    assert scorer(reference, np.eye(4)) == placed
    assert SceneScorer(scorer.frame, CONFIG)(reference, np.eye(4)) == placed  # what a fresh scorer says


@pytest.mark.parametrize("elevation", [10, 85])
def test_faces_the_camera_cannot_see_are_not_scored(elevation):
    """A reference fused from several views has faces a single view cannot show; the right placement keeps a
    high score from the side and from above only if those are left out rather than counted as unconfirmed."""
    pose = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose)
    frame, _ = render(orbit(-60, elevation), pose, name="scene")
    with_hidden = SceneScorer(frame, CONFIG.with_settings(self_occlusion_margin=np.inf))(reference, np.eye(4))[0]
    visible_only = SceneScorer(frame, CONFIG)(reference, np.eye(4))[0]
    assert visible_only > with_hidden + 0.15
    assert visible_only > 0.5


def test_colours_agree_across_shading_but_not_across_hues():
    """Meta-World's faces as the demos saw them and as a top-down view shows them."""
    green, lit_green = np.array([[0.42, 0.64, 0.42]]), np.array([[0.75, 0.98, 0.75]])
    red, lit_red = np.array([[0.76, 0.0, 0.0]]), np.array([[1.0, 0.2, 0.2]])
    white, dark = np.array([[0.95, 0.95, 0.95]]), np.array([[0.05, 0.09, 0.05]])
    assert not colours_agree(lit_green, green, 0.3, 0.0)[0]   # RGB alone: too far
    assert colours_agree(lit_green, green, 0.3, 12.0)[0]
    assert colours_agree(lit_red, red, 0.3, 12.0)[0]
    assert not colours_agree(white, green, 0.3, 12.0)[0]      # a lit grey is not a lit green
    assert not colours_agree(np.array([[0.42, 0.42, 0.64]]), green, 0.3, 12.0)[0]  # blue at the same brightness
    assert not colours_agree(np.array([[1.0, 0.6, 0.0]]), red, 0.3, 12.0)[0]      # orange
    # too dark for a hue to mean anything: only the RGB distance counts
    assert not colours_agree(dark, np.array([[0.3, 0.3, 0.3]]), 0.3, 12.0)[0]


def test_when_no_cluster_of_the_reference_colour_fits_every_cluster_is_tried():
    """A red wall is the only red thing in view and far too large; the object (lit to another colour) is found
    among all the points above the table."""
    rng = np.random.default_rng(0)
    cap = rng.uniform([0.0, 0.0, 0.1], [0.08, 0.08, 0.14], (400, 3))
    reference = make_object_cloud(cap, np.tile([0.8, 0.05, 0.05], (len(cap), 1)), CONFIG)
    wall = rng.uniform([1.0, -1.0, 0.05], [1.01, 1.0, 1.0], (3000, 3))
    seen = cap + [0.3, 0.2, 0.0]
    points = np.concatenate([wall, seen])
    colours = np.concatenate([np.tile([0.8, 0.05, 0.05], (len(wall), 1)), np.tile([0.9, 0.9, 0.9], (len(seen), 1))])
    found = list(plausible_clusters(points, colours, np.ones(len(points), dtype=bool), reference, CONFIG))
    assert len(found) == 1 and set(found[0].tolist()) <= set(range(len(wall), len(points)))


def test_a_look_alike_of_the_reference_colour_does_not_hide_the_object_in_shade():
    """A red arm link of the object's size matches the reference's colour and the object, seen in shade, does
    not: the link's cluster comes first, and the object's cluster (from all points above the table) after it, so
    registration can still reach it."""
    rng = np.random.default_rng(0)
    cap = rng.uniform([0.0, 0.0, 0.1], [0.08, 0.08, 0.14], (400, 3))
    reference = make_object_cloud(cap, np.tile([0.8, 0.05, 0.05], (len(cap), 1)), CONFIG)
    link = cap + [-0.4, 0.3, 0.2]
    seen = cap + [0.3, 0.2, 0.0]
    points = np.concatenate([link, seen])
    colours = np.concatenate([np.tile([0.8, 0.05, 0.05], (len(link), 1)), np.tile([0.3, 0.2, 0.2], (len(seen), 1))])
    found = list(plausible_clusters(points, colours, np.ones(len(points), dtype=bool), reference, CONFIG))
    assert len(found) == 2
    assert set(found[0].tolist()) <= set(range(len(link)))
    assert set(found[1].tolist()) <= set(range(len(link), len(points)))


def test_a_face_lit_brighter_than_in_the_demos_still_confirms_the_placement():
    """A top face seen from above is much brighter than the demos showed it; the right placement must still
    score (the RGB rule alone gave it almost nothing), and another hue must not."""
    reference, scorer, _ = scored_view()
    frame = scorer.frame
    brighter = np.clip(frame.rgb.astype(float) * 1.7, 0, 255).astype(np.uint8)
    lit = RGBDFrame(brighter, frame.depth, frame.K, frame.T_world_cam, name="lit")
    assert SceneScorer(lit, CONFIG.with_settings(hue_tolerance_deg=0.0))(reference, np.eye(4))[0] < 0.3
    assert SceneScorer(lit, CONFIG)(reference, np.eye(4))[0] > 0.5
    swapped = RGBDFrame(frame.rgb[..., [2, 0, 1]].copy(), frame.depth, frame.K, frame.T_world_cam, name="hues")
    assert SceneScorer(swapped, CONFIG)(reference, np.eye(4))[0] < 0.3


def test_hue_is_tried_only_when_rgb_does_not_register(monkeypatch):
    """In the demos' light RGB alone registers (one pass, no hue); a frame lit brighter than the demos, which RGB
    scores under accept_score, is registered by the second, hue-tolerant pass."""
    import kalm_perception.registration.search as search

    reference, scorer, _ = scored_view()
    frame = scorer.frame
    passes = []
    real = search.register_with
    monkeypatch.setattr(search, "register_with",
                        lambda *a, **k: passes.append(a[2].scoring.hue_tolerance_deg) or real(*a, **k))
    plain = register(reference, frame, CONFIG)
    assert plain is not None and plain.score >= CONFIG.acceptance.accept_score and passes == [0.0]
    passes.clear()
    brighter = np.clip(frame.rgb.astype(float) * 1.7, 0, 255).astype(np.uint8)
    lit = register(reference, RGBDFrame(brighter, frame.depth, frame.K, frame.T_world_cam, name="lit"), CONFIG)
    assert passes == [0.0, CONFIG.scoring.hue_tolerance_deg]
    assert lit is not None and lit.score >= CONFIG.acceptance.accept_score
    assert np.linalg.norm(lit.transform[:3, 3]) < 0.01 and abs(np.degrees(np.arctan2(lit.transform[1, 0],
                                                                                     lit.transform[0, 0]))) < 3


def test_matcher_finds_keypoints_and_explains_what_it_cannot_see():
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    config = MatchConfig()
    front = np.array([[-0.02, -0.05, 0.05], [0.0, -0.05, 0.02]])    # on the front face (-y side)
    back = np.array([[-0.02, 0.05, 0.05]])                           # on the back face (+y side)
    groups = make_groups(np.concatenate([front, back]), reference, config, np.random.default_rng(0))
    pose = object_pose(40, (0.03, 0.02))
    frame, _ = render(orbit(-90 + 40, 35), pose, name="scene")       # looks at the front
    matcher = RegistrationMatcher(reference, config, CONFIG)
    registration = matcher.register(frame)
    assert registration is not None
    matches = matcher.match(groups, frame, "verify", registration)
    truth = transform_points(pose, groups.positions)
    for k in range(2):
        assert matches[k].found and np.linalg.norm(matches[k].position - truth[k]) < 0.01
    assert not matches[2].found and matches[2].occluded and "occluded" in matches[2].reason  # the front hides it
    assert not matches[0].occluded
    detected = matcher.match(groups, frame, "detect", registration)
    assert detected[2].found and np.linalg.norm(detected[2].position - truth[2]) < 0.01  # occluded, predicted


def test_no_object_in_view_is_a_named_no_match():
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50)], pose_ref)
    groups = make_groups(np.array([[-0.02, -0.05, 0.05]]), reference, MatchConfig(), np.random.default_rng(0))
    empty, _ = render(orbit(-60, 45), object_pose(0, (5.0, 5.0)), name="empty table")
    matcher = RegistrationMatcher(reference, MatchConfig(), CONFIG)
    matches = matcher.match(groups, empty, "detect", matcher.register(empty))
    assert not matches[0].found and "object not found in empty table" in matches[0].reason


def test_fusion_adds_the_other_demos_views():
    pose_a, pose_b = object_pose(0), object_pose(30, (0.05, 0.0))
    frame_a, _ = render(orbit(-90, 40), pose_a, name="a")
    frame_b, _ = render(orbit(0, 40), pose_b, name="b")  # sees the object's other side
    on = frame_a.valid & (frame_a.points_world()[..., 2] > 0.004)
    fused = fuse_reference([frame_a, frame_b], frame_a.points_world()[on], frame_a.rgb[on] / 255.0, CONFIG,
                           contacts=[HANDLE, transform_points(pose_b, HANDLE)])
    assert fused.fused_demos == [0, 1]
    truth = pose_b @ np.linalg.inv(pose_a)
    assert np.linalg.norm(fused.transforms[1][:3, 3] - truth[:3, 3]) < 0.01
    single = make_object_cloud(frame_a.points_world()[on], frame_a.rgb[on], CONFIG)
    side_face = lambda cloud: int(np.sum((cloud.points[:, 0] > 0.133) & (cloud.points[:, 2] < 0.07)))  # noqa: E731
    assert side_face(fused.cloud) > side_face(single) + 50  # the +x face is seen only from b
    # each view's normals point toward its own camera: the +x face (from b) faces +x, the -y face (from a) -y
    assert fused.cloud.outward is not None and single.outward is None
    plus_x = (fused.cloud.points[:, 0] > 0.133) & (fused.cloud.points[:, 2] < 0.07)
    minus_y = fused.cloud.points[:, 1] < -0.045
    assert np.mean(fused.cloud.outward[plus_x, 0] > 0.5) > 0.9
    assert np.mean(fused.cloud.outward[minus_y, 1] < -0.5) > 0.9


def test_registration_keeps_only_transforms_that_carry_the_contact():
    from kalm_perception.reference import carries_contact

    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose = object_pose(60.0, (0.06, -0.04))
    frame, _ = render(orbit(-30, 45), pose, name="scene")
    truth = pose @ np.linalg.inv(pose_ref)
    seed_contact = transform_points(pose_ref, HANDLE[None])[0]
    demo_contact = transform_points(pose, HANDLE[None])[0]
    carried = register(reference, frame, CONFIG,
                       SearchConstraints(admissible=carries_contact(seed_contact, demo_contact, 0.04)))
    assert carried is not None and np.linalg.norm(carried.transform[:3, 3] - truth[:3, 3]) < 0.01
    assert register(reference, frame, CONFIG, SearchConstraints(admissible=lambda _T: False)) is None
    elsewhere = demo_contact + np.array([0.3, 0.0, 0.0])  # no placement of the object puts the handle there
    carries_elsewhere = SearchConstraints(admissible=carries_contact(seed_contact, elsewhere, 0.04))
    assert register(reference, frame, CONFIG, carries_elsewhere) is None



def test_a_region_picks_which_of_two_identical_objects_is_registered():
    """The run-time VLM answer: clusters inside its cells are tried first."""
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose, copy_xy = object_pose(30, (-0.05, -0.16)), (0.05, 0.16)
    frame, local = render(orbit(-20, 50, distance=1.0), pose, clutter=copy_at(copy_xy), name="two objects")
    on_object, on_copy = np.isfinite(local).all(axis=2), clutter_mask(frame, local)
    assert on_object.sum() > 300 and on_copy.sum() > 300  # both in view
    handle_on = {"object": transform_points(pose, HANDLE[None])[0],
                 "copy": HANDLE + np.array([copy_xy[0], copy_xy[1], 0.0])}
    for name, region in (("object", on_object), ("copy", on_copy)):
        result = register(reference, frame, CONFIG, SearchConstraints(region=region))
        assert result is not None
        handle = transform_points(result.transform, HANDLE[None])[0]
        assert np.linalg.norm(handle - handle_on[name]) < 0.01, name
    with pytest.raises(ValueError, match="region mask"):
        register(reference, frame, CONFIG, SearchConstraints(region=np.ones((4, 4), bool)))


def test_the_final_fit_refines_a_placement_off_every_cluster_tried():
    """A caller's hypothesis scored on another cluster (here the only one `near` allows: a copy 33 cm away) still
    gets the final ICP on the scene points where it puts the object: 2 deg and 6 mm off come back to the truth."""
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose, copy_xy = object_pose(30, (-0.05, -0.16)), (0.05, 0.16)
    frame, _ = render(orbit(-20, 50, distance=1.0), pose, clutter=copy_at(copy_xy), name="two objects")
    truth = pose @ np.linalg.inv(pose_ref)
    centre = transform_points(truth, reference.points.mean(axis=0)[None])[0]
    nudge = rigid(rotation_about_z(np.radians(2.0)), centre - rotation_about_z(np.radians(2.0)) @ centre)
    start = nudge @ truth
    start[:3, 3] += [0.004, -0.0045, 0.0]
    copy_only = (np.array([copy_xy[0], copy_xy[1], 0.0]), 0.05)
    result = register(reference, frame, CONFIG, SearchConstraints(extra=[start], search=False, near=copy_only))
    assert result is not None
    corners = np.array([[-0.08, -0.05, 0.0], [0.14, 0.05, 0.1], [0.0, -0.07, 0.06]])

    def worst(T):
        return np.linalg.norm(transform_points(T, corners) - transform_points(truth, corners), axis=1).max()

    assert worst(start) > 0.008
    assert worst(result.transform) < 0.003


def test_on_a_known_table_a_hypothesis_loses_its_vertical_offset():
    """Contact cues and FPFH matches give hypotheses a few millimetres up or down; on a table of known height
    the object stands where the seed's did, and ICP (which keeps the height there) must not keep that offset
    (Meta-World lever: 0.2-0.8 cm of its demos' keypoint error)."""
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose = object_pose(30, (0.05, -0.03))
    frame, _ = render(orbit(-40, 45), pose, name="scene")
    truth = pose @ np.linalg.inv(pose_ref)
    raised = truth.copy()
    raised[2, 3] += 0.008
    result = register(reference, frame, CONFIG, SearchConstraints(extra=[raised], search=False, support_height=0.0))
    assert result is not None
    assert abs(result.transform[2, 3] - truth[2, 3]) < 1e-9
    assert np.linalg.norm(result.transform[:2, 3] - truth[:2, 3]) < 0.005


def test_near_keeps_registration_to_where_the_object_must_be():
    """A look-alike elsewhere (the arm's red links for a red button): only clusters near the given point are
    tried, so the one at the point is registered whichever scores higher."""
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose, copy_xy = object_pose(30, (-0.05, -0.16)), (0.05, 0.16)
    frame, _ = render(orbit(-20, 50, distance=1.0), pose, clutter=copy_at(copy_xy), name="two objects")
    handle_on = {"object": transform_points(pose, HANDLE[None])[0],
                 "copy": HANDLE + np.array([copy_xy[0], copy_xy[1], 0.0])}
    for name, point in (("object", pose[:3, 3]), ("copy", np.array([*copy_xy, 0.0]))):
        result = register(reference, frame, CONFIG, SearchConstraints(near=(point, 0.08)))
        assert result is not None
        handle = transform_points(result.transform, HANDLE[None])[0]
        assert np.linalg.norm(handle - handle_on[name]) < 0.01, name
    nothing_there = SearchConstraints(near=(np.array([0.6, 0.6, 0.0]), 0.08))
    assert register(reference, frame, CONFIG, nothing_there) is None


def test_a_cropped_scene_keeps_the_whole_views_voxels_inside_the_crop_bit_for_bit():
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    frame, _ = render(orbit(-20, 50, distance=1.0), object_pose(30, (-0.05, -0.16)), clutter=copy_at((0.05, 0.16)),
                      name="two objects")
    crop = scene_crop((np.array([-0.05, -0.16, 0.05]), 0.02), reference, CONFIG, support_height=0.0)
    assert crop.radius == pytest.approx(0.02 + np.linalg.norm(reference.points[:, :2] - reference.points.mean(
        axis=0)[:2], axis=1).max() + CONFIG.windows.crop_margin)
    assert crop.floor == pytest.approx(CONFIG.support.plane_distance - CONFIG.cloud.voxel)
    whole, whole_colours = scene_cloud(frame, CONFIG)
    cropped, cropped_colours = scene_cloud(frame, CONFIG, crop)
    assert 0 < len(cropped) < len(whole) / 2
    assert crop.holds(cropped).all()
    # Away from the crop's edge (a voxel's width), every voxel is the whole view's, mean and colour exactly.
    interior = (np.linalg.norm(cropped[:, :2] - crop.centre[:2], axis=1) < crop.radius - CONFIG.cloud.voxel) & \
        (cropped[:, 2] > crop.floor + CONFIG.cloud.voxel)
    rows = {tuple(row) for row in np.c_[whole, whole_colours]}
    assert interior.sum() > 100 and all(tuple(row) in rows for row in np.c_[cropped, cropped_colours][interior])
    in_whole = (np.linalg.norm(whole[:, :2] - crop.centre[:2], axis=1) < crop.radius - CONFIG.cloud.voxel) & \
        (whole[:, 2] > crop.floor + CONFIG.cloud.voxel)
    assert in_whole.sum() == interior.sum()
    assert scene_crop(None, reference, CONFIG) is None
    assert scene_crop((crop.centre, 0.02), reference, CONFIG.with_settings(crop_margin=-1.0)) is None


def test_the_run_time_search_registers_the_object_within_its_crop_as_in_the_whole_view():
    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    pose = object_pose(30, (-0.05, -0.16))
    frame, _ = render(orbit(-20, 50, distance=1.0), pose, clutter=copy_at((0.05, 0.16)), name="two objects")
    near = (pose[:3, 3], 0.05)
    crop = scene_crop(near, reference, CONFIG, support_height=0.0)
    cropped = register(reference, frame, CONFIG, SearchConstraints(near=near, support_height=0.0), crop=crop)
    whole = register(reference, frame, CONFIG, SearchConstraints(near=near, support_height=0.0))
    assert cropped is not None and whole is not None
    handle = transform_points(pose, HANDLE[None])[0]
    for result in (cropped, whole):
        assert np.linalg.norm(transform_points(result.transform, HANDLE[None])[0] - handle) < 0.01


def test_the_matchers_run_time_search_voxelises_only_its_crop(monkeypatch):
    import kalm_perception.registration.search as search

    pose_ref = object_pose(0)
    reference = reference_from([(-90, 40), (-30, 50), (-150, 50)], pose_ref)
    frame, _ = render(orbit(-20, 50, distance=1.0), pose_ref, name="scene")
    crops = []
    whole_view = search.scene_cloud
    monkeypatch.setattr(search, "scene_cloud",
                        lambda f, c, crop=None: crops.append(crop) or whole_view(f, c, crop))
    matcher = RegistrationMatcher(reference, registration_config=CONFIG, support_height=0.0)
    near = (reference.points.mean(axis=0), 0.05)
    assert matcher.search(frame, near=near) is not None
    expected = scene_crop(near, reference, CONFIG, 0.0)
    assert crops and all(crop is not None and np.array_equal(crop.centre, expected.centre) and
                         (crop.radius, crop.floor) == (expected.radius, expected.floor) for crop in crops)
    crops.clear()
    assert matcher.register(frame) is not None  # distillation's registrations: the whole view
    assert crops == [None]


def test_the_position_window_spans_the_demos_positions_plus_the_margin():
    from kalm_perception.registration.yaw import position_window

    centre, radius = position_window([[0.0, 0.0, 0.1], [0.2, 0.0, 0.1], [0.1, 0.1, 0.3]], 0.15)
    assert np.allclose(centre, [0.1, 1 / 30, 0.5 / 3]) and radius == pytest.approx(np.hypot(0.1, 1 / 30) + 0.15)
    assert position_window([[0.0, 0.0, 0.0]] * 3, -1.0) is None and position_window([[0.0, 0.0, 0.0]] * 2, 0.1) is None


def test_the_yaw_window_spans_the_demos_yaws_plus_the_margin_across_the_wrap():
    from kalm_perception.registration.yaw import yaw_window

    def turned(deg: float) -> np.ndarray:
        return rigid(rotation_about_z(np.radians(deg)), np.zeros(3))

    admissible = yaw_window([170.0, -170.0, 180.0], 20.0)  # 160..200 deg (across the wrap), plus 20 each side
    assert [admissible(turned(d)) for d in (155.0, -155.0, 180.0, 140.0, 0.0)] == [True, True, True, False, False]
    assert yaw_window([0.0, 90.0, 180.0], 45.0)(turned(-90.0)) is False  # -45..225 deg
    assert yaw_window([0.0, 90.0, 180.0], 100.0) is None  # every yaw open
    assert yaw_window([0.0, 5.0, 10.0], -1.0) is None and yaw_window([0.0, 5.0], 45.0) is None  # too few


def synthetic_cloud(points: np.ndarray, colours: np.ndarray | None = None):
    colours = np.full((len(points), 3), 200, np.uint8) if colours is None else colours
    return make_object_cloud(points, colours, CONFIG)


def surface_grid(low, high, step=0.004):
    """Points filling the box [low, high] on its surface (a solid's outside)."""
    axes = [np.arange(a, b + 1e-9, step) for a, b in zip(low, high, strict=True)]
    grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    on_face = np.any(np.isclose(grid, low) | np.isclose(grid, high), axis=1)
    return grid[on_face]


def test_yaw_symmetry_tells_a_disc_a_square_box_and_a_box_with_a_handle_apart():
    from kalm_perception.registration.symmetry import yaw_symmetry

    angle, height = np.meshgrid(np.linspace(0, 2 * np.pi, 180, endpoint=False), np.linspace(0.0, 0.03, 8))
    cylinder = np.stack([0.04 * np.cos(angle).ravel(), 0.04 * np.sin(angle).ravel(), height.ravel()], axis=1)
    assert yaw_symmetry(synthetic_cloud(cylinder + [0.3, 0.1, 0.0])).order == 0
    square = surface_grid((-0.05, -0.05, 0.0), (0.05, 0.05, 0.04))
    assert yaw_symmetry(synthetic_cloud(square)).order == 4
    oblong = surface_grid((-0.08, -0.04, 0.0), (0.08, 0.04, 0.04))
    assert yaw_symmetry(synthetic_cloud(oblong)).order == 2
    # a 10 x 3.5 x 2 cm handle on the oblong's front only (about 1 in 7 of the points): no symmetry left
    handle = surface_grid((-0.05, -0.075, 0.01), (0.05, -0.04, 0.03))
    assert yaw_symmetry(synthetic_cloud(np.concatenate([oblong, handle]))) is None


def test_a_square_box_seen_on_some_sides_only_is_still_four_fold():
    """The demos saw the box's -x and -y sides and its top; the +x and +y sides are missing from the reference,
    which moves its centroid 1-2 cm off the axis. The turns about the footprint's middle land on seen faces or
    on the unseen ones, never on another colour or outside the box: 4-fold. A red cap off the top's centre
    breaks it."""
    from kalm_perception.registration.symmetry import yaw_symmetry

    box = surface_grid((-0.06, -0.06, 0.0), (0.06, 0.06, 0.08))
    seen = box[(box[:, 0] < 0.059) & (box[:, 1] < 0.059)]
    assert np.linalg.norm(seen[:, :2].mean(axis=0)) > 0.01
    symmetry = yaw_symmetry(synthetic_cloud(seen))
    assert symmetry is not None and symmetry.order == 4 and np.allclose(symmetry.pivot[:2], 0.0, atol=0.005)
    cap = surface_grid((0.01, 0.01, 0.08), (0.05, 0.05, 0.1))
    colours = np.vstack([np.full((len(seen), 3), 200, np.uint8), np.tile(np.uint8([200, 0, 0]), (len(cap), 1))])
    assert yaw_symmetry(synthetic_cloud(np.vstack([seen, cap]), colours)) is None


def test_a_scrap_of_what_the_box_touched_does_not_hide_its_symmetry():
    """A 4 cm strip of a table's rim fused along with a square box moves the footprint's middle 2 cm off the box's
    axis (Meta-World's top-down button box); turns about the middle fit the box badly. The axis is searched near
    the middle, so the box stays 4-fold about its own centre."""
    from kalm_perception.registration.symmetry import yaw_symmetry

    box = surface_grid((-0.06, -0.06, 0.0), (0.06, 0.06, 0.08))
    strip = surface_grid((0.06, -0.005, 0.0), (0.10, 0.005, 0.01))
    cloud = synthetic_cloud(np.vstack([box, strip]))
    low, high = cloud.points[:, :2].min(axis=0), cloud.points[:, :2].max(axis=0)
    assert abs((low + high)[0] / 2 - 0.02) < 0.003
    symmetry = yaw_symmetry(cloud)
    assert symmetry is not None and symmetry.order == 4 and np.allclose(symmetry.pivot[:2], 0.0, atol=0.004)


def test_quarter_turns_within_the_references_symmetry_are_not_tried():
    from kalm_perception.registration.symmetry import YawSymmetry

    reference, scorer, centre = scored_view()
    target = reference  # the object in place
    for order, expected in ((4, 0), (2, 2), (0, 0)):
        found = flip_alternatives(reference, target, np.eye(4), scorer, CONFIG,
                                  symmetry=YawSymmetry(centre, order))
        assert len(found) == expected
    assert len(flip_alternatives(reference, target, np.eye(4), scorer, CONFIG)) == 3


def test_the_finer_grid_is_finer_for_a_small_reference_only():
    from kalm_perception.registration.hypotheses import scaled_grid

    small = synthetic_cloud(surface_grid((-0.05, -0.04, 0.0), (0.05, 0.04, 0.06)))   # 0.14 m across
    large = synthetic_cloud(surface_grid((-0.2, -0.15, 0.0), (0.2, 0.15, 0.2)))     # 0.54 m across
    fine = scaled_grid(small, CONFIG)
    assert fine.coarse.grid_step == pytest.approx(small.diagonal / 10)
    assert fine.coarse.grid_voxel == pytest.approx(small.diagonal / 12)
    assert scaled_grid(large, CONFIG) == CONFIG


def test_canonical_turns_a_symmetric_registration_to_the_preferred_yaw_within_its_symmetry():
    from kalm_perception.registration.symmetry import YawSymmetry, canonical
    from kalm_perception.registration.yaw import yaw_of

    pivot = np.array([0.1, 0.2, 0.0])
    T = rigid(rotation_about_z(np.radians(100.0)), [0.5, 0.0, 0.0])
    for order, prefer, expected in ((4, 0.0, 10.0), (4, 60.0, 100.0), (2, 0.0, -80.0), (0, 30.0, 30.0)):
        turned = canonical(T, YawSymmetry(pivot, order), np.radians(prefer))
        assert np.degrees(yaw_of(turned[:3, :3])) == pytest.approx(expected, abs=1e-6)
        # the symmetry axis stays where the registration put it
        assert np.allclose(transform_points(turned, pivot[None]), transform_points(T, pivot[None]))


def test_the_support_plane_search_is_repeatable():
    """The same points give the same planes whatever ran before (Open3D's own RANSAC did not, across threads)."""
    import open3d as o3d

    from kalm_perception.registration.scene import remove_support_planes

    rng = np.random.default_rng(3)
    table = np.c_[rng.uniform(-0.5, 0.5, (4000, 2)), rng.normal(0.0, 0.003, 4000)]
    shelf = np.c_[rng.uniform(-0.2, 0.2, (1500, 2)), 0.3 + rng.normal(0.0, 0.003, 1500)]
    points = np.vstack([table, shelf])
    config = CONFIG.with_settings(plane_min_points=200)
    answers = []
    for state in (1, 2, 3):
        o3d.utility.random.seed(state)
        keep, height = remove_support_planes(points, config)
        answers.append((keep.tobytes(), height))
    assert answers[0] == answers[1] == answers[2]
