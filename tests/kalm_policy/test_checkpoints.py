"""A skill's checkpoint is user data: loading runs no code from it (weights only), `kalm train` replaces one only
with --overwrite and keeps the previous one, and a checkpoint loads only against the keypoint set it was trained
for."""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from kalm_cell.cli import main as kalm
from kalm_cell.run_cli import skill_identity
from kalm_policy import registry
from kalm_policy.base import KEYPOINT_SET_KEY, checkpoint_path, keypoint_set_hash, keypoint_set_problem
from kalm_policy.config import PolicyError
from kalm_policy.dataset import Augmentation
from kalm_policy.replay import ReplayPolicy
from kalm_policy.train import train_policy
from kalm_runtime.errors import CliError
from kalm_runtime.files import backup_path
from tests.kalm_policy.test_train import TINY, demo


class PlantedCode:
    """Unpickling this creates `marker`: what a malicious checkpoint could do instead."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (open, (str(self.marker), "w"))


def test_a_checkpoint_that_would_run_code_is_refused_and_runs_nothing(tmp_path):
    marker = tmp_path / "ran"
    path = checkpoint_path(tmp_path / "sent_to_you")
    path.parent.mkdir(parents=True)
    torch.save({"format": 2, "policy": "diffuser", "metadata": {}, "payload": PlantedCode(marker)}, path)
    with pytest.raises(PolicyError, match=rf"^{path}: refused to load: it holds a '\S*open' object, not only "
                                          r"tensors and plain data") as caught:
        registry.load_policy(path.parents[1])
    assert len(str(caught.value).splitlines()) == 1
    assert not marker.exists()
    torch.load(path, weights_only=False)  # the plant is real: an unsafe load runs it
    assert marker.exists()


def test_a_truncated_checkpoint_is_one_line_naming_the_file(tmp_path):
    source = tmp_path / "whole.pt"
    ReplayPolicy.train([demo("pull"), demo("press")], TINY).policy.save(source)
    data = source.read_bytes()
    path = tmp_path / "truncated.pt"
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(PolicyError, match=rf"^{path}: not a readable policy checkpoint \(RuntimeError: ") as caught:
        registry.load_policy(path)
    assert len(str(caught.value).splitlines()) == 1


def test_the_envelope_is_tensors_and_plain_data(tmp_path):
    result = ReplayPolicy.train([demo("pull"), demo("press")], TINY,
                                metadata={"count": np.int64(3), "spread": np.array([0.5, 1.5]), "where": tmp_path})
    path = tmp_path / "checkpoint.pt"
    result.policy.save(path)
    assert torch.serialization.get_unsafe_globals_in_checkpoint(path) == []  # nothing but tensors and plain data
    payload = torch.load(path, weights_only=True)
    assert payload["metadata"] == {"count": 3, "spread": [0.5, 1.5], "where": str(tmp_path), "demos": 2}
    assert type(payload["metadata"]["count"]) is int
    result.policy.metadata["bad"] = object()
    with pytest.raises(TypeError, match=r"^checkpoint.metadata.bad: object is not plain data"):
        result.policy.save(path)
    assert torch.load(path, weights_only=True)["metadata"]["count"] == 3  # the failed save changed nothing


def test_a_checkpoint_saved_before_weights_only_loading_still_loads(tmp_path):
    """Today's format-2 envelope, written as the earlier code wrote it (torch.save of the dict, no conversion:
    the default augmentation's yaw_range is a numpy scalar)."""
    config = dataclasses.replace(TINY, train_steps=3, augmentation=Augmentation())
    policy = train_policy([demo("pull"), demo("press")], config, progress=False).policy
    path = tmp_path / "earlier.pt"
    torch.save({"format": 2, "policy": policy.name, "code_version": "0.1.0", "config": policy.config.to_dict(),
                "metadata": policy.metadata} | policy.state(), path)
    assert "numpy._core.multiarray.scalar" in torch.serialization.get_unsafe_globals_in_checkpoint(path)
    loaded = registry.load_policy(path)
    assert loaded.config == config
    keypoints = demo("pull").keypoints
    np.testing.assert_allclose(loaded.sample(keypoints, count=2, seed=1).poses,
                               policy.sample(keypoints, count=2, seed=1).poses, atol=1e-6)


def distilled_skill(skill_dir: Path, offset: float = 0.0) -> Path:
    """A skill whose demos take their keypoints from keypoints.npz (what `kalm distill` writes)."""
    pull = demo("pull")
    matches = np.stack([pull.keypoints, pull.keypoints + 0.01]) + offset
    found = np.array([[True] * 4, [True, False, True, True]])
    matches[1, 1] = np.nan
    np.savez_compressed(skill_dir / "keypoints.npz", positions=pull.keypoints + offset, match_positions=matches,
                        match_found=found)
    return skill_dir


@pytest.fixture
def trained_skill(tmp_path) -> Path:
    skill = tmp_path / "drawer-open"
    (skill / "demos").mkdir(parents=True)
    pull = demo("pull")
    for index in (0, 1):
        np.savez(skill / "demos" / f"demo_{index}.npz", ee_poses=pull.ee_poses, gripper=pull.gripper,
                 demo_index=index)
    distilled_skill(skill)
    (skill / "skill.json").write_text('{"name": "drawer-open"}')
    (skill / "policy.yaml").write_text("frame_mode: centroid\nsplit_distance: 0.1\n")
    assert kalm(["train", str(skill), "--policy", "replay", "--quiet"]) == 0
    return skill


def test_kalm_train_refuses_to_replace_a_checkpoint_without_overwrite(trained_skill, capsys):
    checkpoint = checkpoint_path(trained_skill)
    before = checkpoint.read_bytes()
    capsys.readouterr()
    assert kalm(["train", str(trained_skill), "--policy", "replay", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err == (f"kalm train: error: {checkpoint} already exists: pass --overwrite to replace it (it is then "
                   "kept as checkpoint.pt.bak)\n")
    assert checkpoint.read_bytes() == before and not backup_path(checkpoint).exists()
    assert kalm(["train", str(trained_skill), "--steps", "2", "--quiet", "--overwrite"]) == 0
    assert backup_path(checkpoint).read_bytes() == before  # the replay checkpoint, kept
    assert registry.load_policy(trained_skill).name == "diffuser"
    assert backup_path(checkpoint.with_name("train_log.json")).is_file()


def test_the_checkpoint_records_the_keypoint_set_and_refuses_another(trained_skill):
    recorded = registry.load_policy(trained_skill).metadata[KEYPOINT_SET_KEY]
    assert recorded == keypoint_set_hash(trained_skill) and len(recorded) == 64
    assert skill_identity(trained_skill, None) == ("drawer-open", "drawer-open")
    distilled_skill(trained_skill)  # distilled again to the same keypoints: a new file, the same set
    assert keypoint_set_problem(trained_skill) is None and registry.load_policy(trained_skill)
    distilled_skill(trained_skill, offset=0.002)  # other keypoints
    checkpoint, keypoints = checkpoint_path(trained_skill), trained_skill / "keypoints.npz"
    message = (rf"^{checkpoint} was trained for another keypoint set: {keypoints} holds another keypoint set "
               rf"\(sha256 trained {recorded[:12]}, now [0-9a-f]{{12}}\): re-train with "
               rf"`kalm train {trained_skill} --overwrite`$")
    with pytest.raises(PolicyError, match=message):
        registry.load_policy(trained_skill)
    with pytest.raises(PolicyError, match=message):
        ReplayPolicy.load(checkpoint)
    with pytest.raises(CliError, match=message):
        skill_identity(trained_skill, None)
    os.remove(keypoints)
    with pytest.raises(PolicyError, match=rf"{keypoints} is missing"):
        registry.load_policy(trained_skill)


def test_a_checkpoint_outside_a_skill_or_from_before_the_hash_is_not_checked(trained_skill, tmp_path):
    policy = registry.load_policy(trained_skill)
    del policy.metadata[KEYPOINT_SET_KEY]
    policy.save(checkpoint_path(trained_skill))  # as checkpoints were before the hash
    distilled_skill(trained_skill, offset=0.002)
    assert registry.load_policy(trained_skill).keypoint_count == 4
    assert keypoint_set_problem(trained_skill) is None
    loose = tmp_path / "benchmark" / "checkpoint_seed0.pt"  # kalm bench metaworld's, no skill around it
    registry.load_policy(trained_skill).save(loose)
    assert registry.load_policy(loose).keypoint_count == 4
