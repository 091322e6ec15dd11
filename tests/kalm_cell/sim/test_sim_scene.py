"""The MuJoCo Franka is the planner's description: same kinematics, same limits, actuated, a working gripper."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from kalm_cell.sim.cell import CellConfig, SimCell
from kalm_cell.sim.franka import NAMES, mujoco_urdf_text
from kalm_cell.sim.tasks import TASKS, task_spec
from kalm_planner.description import FrankaDescription, franka_paths, load_franka


@pytest.fixture(scope="module")
def cell() -> SimCell:
    cell = SimCell("drawer-open")
    cell.reset(0)
    yield cell
    cell.close()


def test_tool_frame_matches_the_planner_model_to_a_micrometre(cell: SimCell) -> None:
    franka = load_franka(cell.config.description)
    rng = np.random.default_rng(1)
    limits = cell.config.description.limits
    for _ in range(20):
        q = rng.uniform(limits.lower, limits.upper)
        cell.data.qpos[cell._arm_qpos] = q
        mujoco.mj_forward(cell.model, cell.data)
        np.testing.assert_allclose(cell.tool_pose(), franka.tool_pose(q), atol=1e-6)


@pytest.mark.parametrize("variant", ["fr3", "panda"])
def test_joint_ranges_are_the_description_variant_limits(variant: str) -> None:
    description = FrankaDescription(variant=variant)
    cell = SimCell("button-top", CellConfig(description=description))
    ranges = np.array([cell.model.jnt_range[cell.model.joint(n).id] for n in NAMES.arm_joints])
    np.testing.assert_allclose(ranges[:, 0], description.limits.lower)
    np.testing.assert_allclose(ranges[:, 1], description.limits.upper)
    cell.close()


def test_urdf_meshes_are_switched_to_existing_stl_files() -> None:
    paths = franka_paths()
    text = mujoco_urdf_text(paths.urdf, paths.collision_mesh_dir)
    assert ".dae" not in text and "package://" not in text
    assert f'meshdir="{paths.collision_mesh_dir}"' in text


def test_gripper_closes_both_fingers_and_opens_again(cell: SimCell) -> None:
    cell.reset(0)
    assert cell.gripper_opening() == pytest.approx(1.0, abs=0.02)
    cell.data.ctrl[cell._gripper_actuator] = 0.0
    cell.step_for(1.0)
    left, right = cell.finger_positions()
    assert left < 0.002 and right < 0.002
    assert left == pytest.approx(right, abs=1e-3)  # the equality mirrors finger 2 on finger 1
    cell.data.ctrl[cell._gripper_actuator] = 0.04
    cell.step_for(1.0)
    assert cell.gripper_opening() > 0.95


def test_arm_holds_its_pose_under_gravity(cell: SimCell) -> None:
    cell.reset(0)
    start = cell.arm_positions()
    cell.step_for(1.0)
    assert np.abs(cell.arm_positions() - start).max() < 1e-3


@pytest.mark.parametrize("task", list(TASKS))
def test_every_task_scene_builds_with_its_sites_and_starts_unsolved(task: str) -> None:
    cell = SimCell(task)
    cell.reset(0)
    for site in cell.keypoints():
        assert np.all(np.isfinite(cell.site_position(site)))
    status = cell.task_status()
    assert not status.success and status.progress < 0.05
    cell.close()


def test_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(ValueError, match="unknown task 'drawer-opne'.*drawer-open"):
        task_spec("drawer-opne")
