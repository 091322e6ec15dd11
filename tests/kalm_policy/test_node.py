"""The policy node in its own process, called over the graph: candidates for a skill, and bad requests."""

from __future__ import annotations

import dataclasses
import functools
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kalm_msgs.srv import SampleTrajectories
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg, msg_to_candidates
from kalm_policy.base import KEYPOINT_SET_KEY, keypoint_set_hash
from kalm_policy.registry import load_policy
from kalm_policy.train import train_policy, write_training_outputs
from tests.kalm_policy.test_train import TINY, demo
from tests.processes import running

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[2]


def node_command(skill_dir: Path) -> list[str]:
    return [sys.executable, "-m", "kalm_policy.node", "--ros-args", "-p", f"skill_dir:={skill_dir}"]


@pytest.fixture(scope="module")
def skill_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("skill") / "skill_a"  # the skill's name comes from skill.json
    demos = [demo("pull"), demo("press")]
    write_training_outputs(train_policy(demos, dataclasses.replace(TINY, train_steps=5), progress=False),
                           path / "policy")
    (path / "skill.json").write_text(json.dumps({"format": 1, "name": "pull_handle"}))
    return path


@pytest.fixture(scope="module")
def policy_process(skill_dir):
    with running(node_command(skill_dir)) as process:
        yield process


@pytest.fixture
def call(policy_process, ros):
    return functools.partial(ros.call, SampleTrajectories, "/kalm/sample_trajectories", timeout=30.0,
                             appear_timeout=90.0)


def keypoint_request(positions, skill="pull_handle", frame="base", count=5, seed=3, found=None):
    keypoints = [Keypoint(id=i, position=np.asarray(p, float), found=True if found is None else bool(found[i]))
                 for i, p in enumerate(positions)]
    return SampleTrajectories.Request(keypoints=keypoint_set_to_msg(KeypointSet(skill, keypoints, frame_id=frame)),
                                      num_samples=count, seed=seed)


def test_node_answers_with_candidates_in_the_base_frame(call):
    keypoints = demo("pull").keypoints
    response = call(keypoint_request(keypoints))
    assert response.success, response.message
    candidates = msg_to_candidates(response.candidates)
    assert len(candidates) == 5 and response.candidates.header.frame_id == "base"
    assert all(c.poses.shape == (TINY.horizon, 4, 4) and np.all(np.isfinite(c.poses)) for c in candidates)
    scores = [c.score for c in candidates]
    assert scores == sorted(scores, reverse=True) and 0 < scores[-1] <= 1
    assert response.sampling_time > 0
    again = msg_to_candidates(call(keypoint_request(keypoints)).candidates)  # same seed, same candidates
    np.testing.assert_allclose(again[0].poses, candidates[0].poses, atol=1e-5)


def test_node_accepts_a_missing_keypoint(call):
    keypoints = demo("pull").keypoints.copy()
    keypoints[1] = 0.0  # not detected: the position means nothing
    response = call(keypoint_request(keypoints, found=[True, False, True, True]))
    assert response.success, response.message
    assert len(response.candidates.candidates) == 5


@pytest.mark.parametrize(("change", "message"), [
    ({"positions": demo("pull").keypoints[:3] + 0.0, "count": 2}, None),  # fewer ids: treated as missing
    ({"skill": "open_drawer"}, "request is for skill 'open_drawer', this node serves 'pull_handle'"),
    ({"frame": "camera"}, "keypoints are in frame 'camera', expected 'base'"),
    ({"positions": np.zeros((5, 3))}, "keypoint id 4 is outside the skill's ids 0..3"),
    ({"count": 1000}, "num_samples 1000 exceeds max_samples 64"),
])
def test_node_answers_bad_requests_with_a_reason(call, change, message):
    arguments = {"positions": demo("pull").keypoints} | change
    response = call(keypoint_request(**arguments))
    if message is None:
        assert response.success, response.message
    else:
        assert not response.success and message in response.message


def test_keypoint_outside_the_workspace_is_refused_naming_it(call):
    keypoints = demo("pull").keypoints.copy()
    keypoints[2] = [1e6, 0.0, 0.1]
    response = call(keypoint_request(keypoints))
    assert not response.success and not response.candidates.candidates
    assert "keypoints: keypoint 2 at (1e+06, 0, 0.1) m is outside the workspace" in response.message
    far_but_missing = demo("pull").keypoints.copy()
    far_but_missing[2] = 1e6  # not found: its position is not used, so it is not checked
    assert call(keypoint_request(far_but_missing, found=[True, True, False, True])).success


def test_node_without_checkpoint_exits_with_one_line(tmp_path):
    result = subprocess.run(node_command(tmp_path), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "no policy checkpoint at" in result.stderr and "Traceback" not in result.stderr


def test_node_with_a_checkpoint_for_other_keypoints_exits_with_one_line(skill_dir, tmp_path):
    skill = tmp_path / "redistilled"
    shutil.copytree(skill_dir, skill)
    np.savez(skill / "keypoints.npz", positions=demo("pull").keypoints)
    policy = load_policy(skill)
    policy.metadata[KEYPOINT_SET_KEY] = keypoint_set_hash(skill)  # trained for this set
    policy.save(skill / "policy" / "checkpoint.pt")
    np.savez(skill / "keypoints.npz", positions=demo("pull").keypoints + 0.01)  # distilled again: other keypoints
    result = subprocess.run(node_command(skill), cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    line = f"{skill}/policy/checkpoint.pt was trained for another keypoint set: {skill}/keypoints.npz holds another"
    assert line in result.stderr and f"`kalm train {skill} --overwrite`" in result.stderr
    assert "Traceback" not in result.stderr


def test_node_with_a_device_torch_cannot_use_exits_with_one_line(skill_dir):
    command = [*node_command(skill_dir), "-p", "device:=gpu"]
    result = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert "parameter 'device': device must be one of auto, cpu, cuda (or cuda:N), got 'gpu'" in result.stderr
    assert "Traceback" not in result.stderr
