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
