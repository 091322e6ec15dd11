"""The workspace box: one definition for candidate poses, executed tool positions and keypoints."""

from __future__ import annotations

import numpy as np
import pytest

from kalm_planner.feasibility import Workspace as FeasibilityWorkspace
from kalm_planner.workspace import KEYPOINT_MARGIN, Workspace


def test_the_planner_and_the_safety_layer_use_this_box():
    from kalm_cell.safety import SafetySettings

    assert FeasibilityWorkspace is Workspace
    assert SafetySettings().workspace == Workspace()


def test_first_outside_counts_non_finite_positions_as_outside():
    box = Workspace()
    assert box.first_outside(np.array([[0.5, 0.0, 0.2], [0.5, 0.0, 0.3]])) == -1
    assert box.first_outside(np.array([[0.5, 0.0, 0.2], [np.nan, 0.0, 0.3]])) == 1
    assert box.first_outside(np.array([[0.5, 0.0, -0.05]])) == 0
    assert box.first_outside(np.array([[0.5, 0.0, -0.05]]), margin=0.1) == -1


def test_keypoints_are_checked_with_a_margin_and_named_by_index():
    box = Workspace()
    z_low = box.lower[2] - KEYPOINT_MARGIN
    assert box.keypoint_outside(np.array([[0.5, 0.0, z_low + 1e-3], [0.5, 0.0, 0.1]])) == ""
    message = box.keypoint_outside(np.array([[0.5, 0.0, 0.1], [0.5, 0.0, 0.1], [0.5, 1e6, 0.1]]))
    assert message.startswith("keypoint 2 at (0.5, 1e+06, 0.1) m is outside the workspace")
    # not-found keypoints (NaN placeholders) are skipped; the index stays the keypoint's own
    found = np.array([False, True])
    assert box.keypoint_outside(np.array([[np.nan] * 3, [0.5, 0.0, 0.1]]), found) == ""
    assert box.keypoint_outside(np.array([[np.nan] * 3, [0.5, 0.0, 9.0]]), found).startswith("keypoint 1 at")


@pytest.mark.parametrize(("lower", "upper"), [((0, 0, 0), (1, 1, 0)), ((0, 0), (1, 1)), ((0, 0, np.nan), (1, 1, 1))])
def test_a_bad_box_is_refused(lower, upper):
    with pytest.raises(ValueError, match="workspace"):
        Workspace(lower, upper)
