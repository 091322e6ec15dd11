"""The shared Franka description: files, limits, joint names, tool frame, and agreement with the MuJoCo cell."""

from __future__ import annotations

import importlib.metadata

import numpy as np
import pytest

from kalm_planner import description as desc
from kalm_planner.description import (
    FR3_LIMITS,
    PANDA_LIMITS,
    READY_POSE,
    TOOL_OFFSET_FROM_HAND,
    FrankaDescription,
    RobotDataMissingError,
    franka_paths,
    load_franka,
)


def test_paths_point_at_the_installed_panda_files():
    paths = franka_paths()
    assert paths.urdf.name == "panda.urdf" and paths.urdf.is_file()
    assert paths.collision_urdf.is_file() and paths.srdf.is_file()
    assert (paths.collision_mesh_dir / "link0.stl").is_file()
    assert (paths.share_dir / "example-robot-data").is_dir()


def test_missing_robot_data_is_a_clear_error(monkeypatch):
    def missing(name):
        raise importlib.metadata.PackageNotFoundError(name)

    monkeypatch.setattr(desc.importlib.metadata, "distribution", missing)
    with pytest.raises(RobotDataMissingError, match="example-robot-data.*not installed.*make setup"):
        franka_paths()


def test_variants_carry_franka_published_limits():
    fr3, panda = FrankaDescription("fr3"), FrankaDescription("panda")
    assert fr3.limits is FR3_LIMITS and panda.limits is PANDA_LIMITS
    assert fr3.joint_names == tuple(f"fr3_joint{i}" for i in range(1, 8))
    assert panda.joint_names == tuple(f"panda_joint{i}" for i in range(1, 8))
    # FR3 joint 6 range differs from the Panda's; both contain the ready pose.
    assert FR3_LIMITS.lower[5] == pytest.approx(0.5445) and PANDA_LIMITS.lower[5] == pytest.approx(-0.0175)
    assert FR3_LIMITS.contains(READY_POSE) and PANDA_LIMITS.contains(READY_POSE)
    model = load_franka(FrankaDescription("panda")).model
    np.testing.assert_allclose(model.upperPositionLimit, PANDA_LIMITS.upper)
    np.testing.assert_allclose(model.velocityLimit, PANDA_LIMITS.velocity)


def test_bad_description_settings_are_named():
    with pytest.raises(ValueError, match="robot variant 'ur5' is unknown"):
        FrankaDescription("ur5")
    with pytest.raises(ValueError, match="joint_names: expected 7 distinct"):
        FrankaDescription(joint_names=("a", "b"))
    with pytest.raises(ValueError, match="finger_opening"):
        FrankaDescription(finger_opening=0.1)


def test_arm_positions_map_named_joint_states_to_urdf_order():
    description = FrankaDescription(joint_names=tuple(f"j{i}" for i in range(1, 8)))
    names = ["finger", "j3", "j1", "j2", "j7", "j6", "j5", "j4"]
    positions = [9.0, 3.0, 1.0, 2.0, 7.0, 6.0, 5.0, 4.0]
    np.testing.assert_array_equal(description.arm_positions(names, positions), np.arange(1.0, 8.0))
    with pytest.raises(ValueError, match=r"missing arm joint\(s\) \['j4'\]"):
        description.arm_positions(names[:-1], positions[:-1])
    with pytest.raises(ValueError, match="8 names but 7 positions"):
        description.arm_positions(names, positions[:-1])


def test_model_is_the_7_dof_arm_with_the_tool_frame_at_the_fingertip_centre(franka):
    assert franka.model.nq == 7
    hand = franka.frame_pose("panda_hand", READY_POSE)
    tool = franka.tool_pose(READY_POSE)
    np.testing.assert_allclose(tool[:3, :3], hand[:3, :3], atol=1e-12)
    np.testing.assert_allclose(tool[:3, 3], hand[:3, 3] + TOOL_OFFSET_FROM_HAND * hand[:3, 2], atol=1e-12)
    # example-robot-data's own TCP link sits at the same place
    np.testing.assert_allclose(franka.frame_pose("panda_hand_tcp", READY_POSE), tool, atol=1e-12)


def test_srdf_removes_adjacent_and_never_colliding_pairs(franka):
    geometry = franka.collision_model
    link_of = [g.name.rsplit("_", 1)[0] for g in geometry.geometryObjects]
    pairs = {frozenset((link_of[p.first], link_of[p.second])) for p in geometry.collisionPairs}
    assert frozenset(("panda_link1", "panda_link2")) not in pairs  # adjacent
    assert frozenset(("panda_link0", "panda_link4")) not in pairs  # "Never" in the SRDF
    assert frozenset(("panda_link0", "panda_link6")) in pairs  # can fold back onto the base


def test_forward_kinematics_matches_the_mujoco_cell(franka):
    import mujoco

    from kalm_cell.sim.franka import NAMES, arm_qpos_addresses, franka_spec

    model = franka_spec().compile()
    data = mujoco.MjData(model)
    addresses = arm_qpos_addresses(model)
    site = model.site(NAMES.tool_site).id
    rng = np.random.default_rng(7)
    worst = 0.0
    for q in rng.uniform(FR3_LIMITS.lower, FR3_LIMITS.upper, size=(50, 7)):
        data.qpos[:] = 0.0
        data.qpos[addresses] = q
        mujoco.mj_kinematics(model, data)
        tool = franka.tool_pose(q)
        worst = max(worst, np.abs(data.site_xpos[site] - tool[:3, 3]).max())
        np.testing.assert_allclose(data.site_xmat[site].reshape(3, 3), tool[:3, :3], atol=1e-9)
        for link in ("panda_link2", "panda_link4", "panda_link6", "panda_hand"):
            expected = franka.frame_pose(link, q)[:3, 3]
            worst = max(worst, np.abs(data.xpos[model.body(link).id] - expected).max())
    assert worst < 1e-6
