"""The Meta-World accuracy benchmark's ground truth: the objects' own yaw symmetry, and errors judged at one turn."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from benchmarks.perception_accuracy import errors_of
from benchmarks.perception_metaworld import MetaWorldScenes, symmetric_truths
from kalm_perception.geometry import rigid, rotation_about_z


@pytest.mark.parametrize(("task", "order"), [("button-press-topdown-v3", 4), ("button-press-v3", 1),
                                             ("drawer-open-v3", 1), ("lever-pull-v3", 1)])
def test_the_true_yaw_symmetry_comes_from_the_objects_meshes(task, order):
    """The top-down button box is square about its button (4-fold); the side button's box, the drawer and the
    lever turn into something else."""
    scenes = MetaWorldScenes(task, 64, 48)
    try:
        found, axis = scenes.yaw_symmetry()
    finally:
        scenes.close()
    assert found == order
    if order == 4:
        assert np.allclose(axis[[0, 2]], 0.0, atol=1e-3)  # the button's axis: the box body's local y


def test_errors_are_judged_at_the_one_turn_that_fits_the_view_best():
    """Keypoints found a quarter turn round a 4-fold object are right; half found at one turn and half at another
    are not (the set is judged at one turn)."""
    truth = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [-0.1, 0.0, 0.0], [0.0, -0.1, 0.0]])
    scene = SimpleNamespace(body_poses={0: rigid(np.eye(3), np.zeros(3))})
    truths = symmetric_truths(scene, 0, truth, 4, np.zeros(3))
    quarter = truth @ rotation_about_z(np.pi / 2).T

    def matches(points):
        return [SimpleNamespace(found=True, position=p) for p in points]

    assert np.allclose(errors_of(matches(quarter), truths), 0.0)
    assert np.allclose(errors_of(matches(quarter), truths[:1]), np.linalg.norm(quarter - truth, axis=1))
    mixed = np.vstack([truth[:2], quarter[2:]])
    assert np.count_nonzero(np.array(errors_of(matches(mixed), truths)) > 0.05) == 2
    missing = [SimpleNamespace(found=False, position=None)] + matches(truth[1:])
    assert np.isnan(errors_of(missing, truths)[0]) and np.allclose(errors_of(missing, truths)[1:], 0.0)


def test_a_layout_the_envs_reset_rejects_is_no_scene_rather_than_a_hang():
    """box-close's reset redraws its layout until lid and box stand 0.25 m apart; with the layout frozen it would
    loop for ever. Such a layout renders as no scene (a new one is drawn), and an accepted one still renders."""
    from benchmarks.perception_metaworld import RejectedLayout, SceneParams

    scenes = MetaWorldScenes("box-close-v3", 64, 48)
    try:
        space = scenes.env._random_reset_space
        rejected = np.concatenate([space.low[:3], space.low[:2], space.high[5:]])  # box on the lid
        params = SceneParams(rejected, 0.0, 45.0, 0.0, 1.7)
        with pytest.raises(RejectedLayout):
            scenes.set_object(params)
        assert scenes.render(params) is None
        accepted = np.concatenate([space.low[:3], space.high[3:]])
        assert np.linalg.norm(accepted[:2] - accepted[3:5]) >= 0.25
        scenes.set_object(SceneParams(accepted, 0.0, 45.0, 0.0, 1.7))
        assert np.allclose(scenes.data.body("boxbody").xpos[:2], accepted[3:5], atol=1e-6)
    finally:
        scenes.close()
