"""Training, checkpoints and sampling: a tiny run that overfits two demos, and the clear errors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from kalm_cell.cli import main as kalm
from kalm_policy.base import checkpoint_path
from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.dataset import Augmentation, DemoRecord, decode_poses, transform_points, transform_poses, yaw_matrix
from kalm_policy.diffuser import DiffusionPolicy
from kalm_policy.replay import ReplayPolicy
from kalm_policy.skill import save_demo
from kalm_policy.train import prepare_dataset, train_policy, write_training_outputs

NO_AUGMENTATION = Augmentation(yaw_range=0.0, noise_fraction=0.0, dropout=0.0)
TINY = PolicyConfig(frame_mode="centroid", split_distance=0.1, widths=(16, 32), condition_dim=32, keypoint_hidden=16,
                    diffusion_steps=50, sampling_steps=5, train_steps=300, batch_size=16, learning_rate=3e-3,
                    ema_decay=0.9, augmentation=NO_AUGMENTATION)


def demo(kind: str, origin=(0.0, 0.8, 0.0), yaw: float = 0.0) -> DemoRecord:
    """Two distinguishable skills: 'pull' (come to the handle, pull it 15 cm back) for a wide, low keypoint
    layout, 'press' (come down onto the top and press 5 cm down) for a narrow, tall one."""
    layout = (np.array([[0, -0.16, 0], [-0.1, -0.16, 0], [0.1, -0.16, 0], [0, -0.1, 0.06]]) if kind == "pull" else
              np.array([[0, -0.05, 0.25], [-0.03, -0.05, 0.25], [0.03, -0.05, 0.25], [0, 0.0, 0.1]]))
    s = np.linspace(0, 1, 40)[:, None]
    if kind == "pull":
        local = np.vstack([[0, -0.22, 0.1] + s * [0, 0.06, -0.1], [0, -0.16, 0] + s * [0, -0.15, 0]])
        gripper = np.r_[np.ones(40), np.zeros(40)]
    else:
        local = np.vstack([[0.05, -0.05, 0.33] + s * [-0.05, 0, -0.07], [0, -0.05, 0.26] + s * [0, 0, -0.05]])
        gripper = np.zeros(80)
    world = np.eye(4)
    world[:3, :3], world[:3, 3] = yaw_matrix(yaw), origin
    poses = np.tile(np.eye(4), (len(local), 1, 1))
    poses[:, :3, :3] = world[:3, :3] @ yaw_matrix(np.pi / 2)
    poses[:, :3, 3] = transform_points(world, local)
    return DemoRecord(poses, gripper, transform_points(world, layout), name=kind)


@pytest.fixture(scope="module")
def tiny_run():
    demos = [demo("pull"), demo("press", origin=(0.1, 0.75, 0.0))]
    return demos, train_policy(demos, TINY, seed=0, progress=False)


def targets(result):
    trajectories, _ = result.dataset.arrays()
    poses, gripper = decode_poses(trajectories.astype(float))
    return [transform_poses(s.frame, p) for s, p in zip(result.dataset.samples, poses, strict=True)], gripper


def test_tiny_run_overfits_two_demos_and_reproduces_them(tiny_run):
    demos, result = tiny_run
    assert result.losses[-50:].mean() < 0.2 * result.losses[:50].mean()
    wanted, wanted_gripper = targets(result)
    for i, source in enumerate(demos):
        candidates = result.policy.sample(source.keypoints, count=4, seed=1)
        assert candidates.poses.shape == (4, TINY.horizon, 4, 4)
        own = np.linalg.norm(candidates.poses[:, :, :3, 3] - wanted[i][:, :3, 3], axis=-1).mean()
        other = np.linalg.norm(candidates.poses[:, :, :3, 3] - wanted[1 - i][:, :3, 3], axis=-1).mean()
        assert own < 0.015, f"demo {source.name}: mean position error {own:.4f} m"
        assert other > 5 * own
        assert np.mean((candidates.gripper > 0.5) == (wanted_gripper[i] > 0.5)) >= 0.9  # open / closed
        assert np.all(np.diff(candidates.scores) <= 0)  # best first


def test_same_seed_same_training():
    demos = [demo("pull"), demo("press")]
    short = dataclasses.replace(TINY, train_steps=15)
    first = train_policy(demos, short, seed=3, progress=False)
    second = train_policy(demos, short, seed=3, progress=False)
    np.testing.assert_array_equal(first.losses, second.losses)


def test_checkpoint_round_trip_samples_the_same(tiny_run, tmp_path):
    demos, result = tiny_run
    write_training_outputs(result, tmp_path / "policy")
    loaded = DiffusionPolicy.load(tmp_path)  # a skill dir is accepted as well as the file
    assert loaded.config == TINY and loaded.metadata["code_version"]
    a = result.policy.sample(demos[0].keypoints, count=3, seed=5)
    b = loaded.sample(demos[0].keypoints, count=3, seed=5)
    np.testing.assert_allclose(a.poses, b.poses, atol=1e-6)
    assert (tmp_path / "policy" / "loss_curve.png").stat().st_size > 1000
    history = json.loads((tmp_path / "policy" / "loss.json").read_text())  # beside the checkpoint, for reports
    steps = len(result.losses)
    assert history["steps"] == steps and history["loss"] == pytest.approx(list(result.losses), abs=1e-6)
    assert history["final_loss"] == pytest.approx(result.policy.metadata["final_loss"])
    window = history["window"]
    assert len(history["mean"]) == steps - window + 1
    assert history["mean"][-1] == pytest.approx(float(np.mean(result.losses[-window:])), abs=1e-6)


def test_skill_dir_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(PolicyError, match=r"no policy checkpoint at .*policy/checkpoint.pt: train one with `kalm tr"):
        DiffusionPolicy.load(tmp_path)


def test_checkpoint_from_another_config_is_a_clear_error(tiny_run, tmp_path):
    _, result = tiny_run
    result.policy.save(checkpoint_path(tmp_path))
    other = dataclasses.replace(TINY, frame_mode="world", widths=(32, 64))
    with pytest.raises(PolicyError, match=r"trained with another config .*frame_mode: 'centroid' vs 'world'; "
                                          r"widths: \(16, 32\) vs \(32, 64\)"):
        DiffusionPolicy.load(checkpoint_path(tmp_path), expected=other)


def test_not_a_checkpoint_is_a_clear_error(tmp_path):
    path = checkpoint_path(tmp_path)
    path.parent.mkdir(parents=True)
    path.write_text("not torch")
    with pytest.raises(PolicyError, match="not a readable policy checkpoint"):
        DiffusionPolicy.load(path)


def test_keypoint_count_mismatch_is_a_clear_error(tiny_run):
    demos, result = tiny_run
    with pytest.raises(PolicyError, match="trained on 4 keypoints, got 3"):
        result.policy.sample(demos[0].keypoints[:3])


def test_nan_keypoint_is_a_clear_error_unless_marked_missing(tiny_run):
    demos, result = tiny_run
    keypoints = demos[0].keypoints.copy()
    keypoints[2] = np.nan
    with pytest.raises(PolicyError, match=r"keypoint 2 is marked found but its position is NaN"):
        result.policy.sample(keypoints)
    found = np.array([True, True, False, True])
    assert np.all(np.isfinite(result.policy.sample(keypoints, found=found, count=2, seed=0).poses))


def test_replay_carries_the_nearest_demo_into_the_new_frame():
    demos = [demo("pull"), demo("press")]
    replay = ReplayPolicy.from_dataset(prepare_dataset(demos, dataclasses.replace(TINY, frame_mode="local")),
                                       dataclasses.replace(TINY, frame_mode="local"))
    moved = demo("pull", origin=(-0.1, 0.7, 0.02), yaw=0.35)  # the same skill, object moved and turned
    candidates = replay.sample(moved.keypoints, count=2)
    wanted = np.asarray(moved.ee_poses[-1])
    np.testing.assert_allclose(candidates.poses[0, -1], wanted, atol=1e-6)  # samples are stored as float32
    assert candidates.scores[0] > candidates.scores[1]


def test_kalm_train_writes_checkpoint_curve_and_log(tmp_path, capsys):
    for i, kind in enumerate(("pull", "press")):
        save_demo(tmp_path / "demos" / f"demo_{i:03d}.npz", demo(kind))
    (tmp_path / "policy.yaml").write_text("widths: [16, 32]\ncondition_dim: 32\nkeypoint_hidden: 16\n"
                                          "split_distance: 0.1\naugmentation: {yaw_range_deg: 10}\n")
    assert kalm(["train", str(tmp_path), "--steps", "5", "--seed", "1", "--quiet"]) == 0
    assert "trained on 2 demos, 5 steps" in capsys.readouterr().out
    loaded = DiffusionPolicy.load(tmp_path)
    assert loaded.config.widths == (16, 32) and np.isclose(loaded.config.augmentation.yaw_range, np.radians(10))
    assert (tmp_path / "policy" / "train_log.json").is_file() and (tmp_path / "policy" / "loss_curve.png").is_file()


def test_kalm_train_without_demos_is_one_line(tmp_path, capsys):
    assert kalm(["train", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kalm train: error:") and "demos: no demo .npz files" in err and len(err.splitlines()) == 1


def test_kalm_train_with_nan_demo_names_the_file(tmp_path, capsys):
    bad = demo("pull")
    save_demo(tmp_path / "demos" / "demo_000.npz", bad)
    poses = bad.ee_poses.copy()
    poses[3, 1, 3] = np.nan
    np.savez(tmp_path / "demos" / "demo_001.npz", ee_poses=poses, gripper=bad.gripper, keypoints=bad.keypoints)
    assert kalm(["train", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "demo_001.npz" in err and "ee_poses contains NaN" in err


def test_demos_can_take_their_keypoints_from_the_distilled_matches(tmp_path):
    from kalm_policy.skill import load_demos

    pull = demo("pull")
    matches = np.stack([pull.keypoints, pull.keypoints + 0.01])
    found = np.array([[True] * 4, [True, False, True, True]])
    matches[1, 1] = np.nan  # distillation writes NaN where a keypoint was not matched
    np.savez(tmp_path / "keypoints.npz", match_positions=matches, match_found=found)
    (tmp_path / "demos").mkdir()
    for index in (0, 1):
        np.savez(tmp_path / "demos" / f"demo_{index}.npz", ee_poses=pull.ee_poses, gripper=pull.gripper,
                 demo_index=index)
    first, second = load_demos(tmp_path)
    np.testing.assert_allclose(first.keypoints, pull.keypoints)
    np.testing.assert_array_equal(second.found, found[1])
    np.testing.assert_allclose(second.keypoints[2], pull.keypoints[2] + 0.01)
    np.savez(tmp_path / "demos" / "demo_2.npz", ee_poses=pull.ee_poses, gripper=pull.gripper, demo_index=5)
    with pytest.raises(PolicyError, match="demo_index 5 outside the 2 demos"):
        load_demos(tmp_path)


def test_a_demo_distillation_matched_nothing_in_is_left_out_with_a_warning(tmp_path):
    from kalm_policy.skill import load_demos

    pull = demo("pull")
    matches = np.stack([pull.keypoints, np.full_like(pull.keypoints, np.nan)])
    np.savez(tmp_path / "keypoints.npz", match_positions=matches, match_found=np.array([[True] * 4, [False] * 4]))
    (tmp_path / "demos").mkdir()
    for index in (0, 1):
        np.savez(tmp_path / "demos" / f"demo_{index}.npz", ee_poses=pull.ee_poses, gripper=pull.gripper,
                 demo_index=index)
    with pytest.warns(UserWarning, match="left out demo_1.npz: distillation matched no keypoint"):
        [kept] = load_demos(tmp_path)
    np.testing.assert_allclose(kept.keypoints, pull.keypoints)
    (tmp_path / "demos" / "demo_0.npz").unlink()
    with pytest.raises(PolicyError, match="matched no keypoint in any demo"), pytest.warns(UserWarning):
        load_demos(tmp_path)


def test_training_and_sampling_name_their_device_and_moving_keeps_the_samples(tiny_run):
    demos, result = tiny_run
    import torch

    expected = "cuda" if torch.cuda.is_available() else "cpu"  # the default is auto
    assert result.policy.metadata["device"] == expected and result.policy.device.type == expected
    before = result.policy.sample(demos[0].keypoints, count=3, seed=5)
    moved = result.policy.to_device("cpu")
    assert moved is result.policy and {p.device.type for p in moved.model.parameters()} == {"cpu"}
    after = moved.sample(demos[0].keypoints, count=3, seed=5)
    np.testing.assert_allclose(after.poses, before.poses, atol=1e-4)  # same noise (CPU generator) on any device


def test_kalm_train_on_a_device_torch_cannot_use_is_one_line_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    for i, kind in enumerate(("pull", "press")):
        save_demo(tmp_path / "demos" / f"demo_{i:03d}.npz", demo(kind))
    assert kalm(["train", str(tmp_path), "--steps", "5", "--quiet", "--device", "cuda"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("kalm train: error: --device: device is 'cuda' but torch") and len(err.splitlines()) == 1
    assert not checkpoint_path(tmp_path).exists()
