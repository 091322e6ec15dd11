"""Policies by name: the checkpoint says which policy it holds, old checkpoints load as the Diffuser, an unknown
type is a clear error, and a new policy (one class + one registry entry) serves through the real policy node."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from kalm_cell.cli import main as kalm
from kalm_msgs.srv import SampleTrajectories
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg, msg_to_candidates
from kalm_policy import registry
from kalm_policy.base import CHECKPOINT_FORMAT, Candidates, TrainResult, TrajectoryPolicy, checkpoint_path
from kalm_policy.config import PolicyConfig, PolicyError
from kalm_policy.dataset import DemoRecord
from kalm_policy.diffuser import DiffusionPolicy
from kalm_policy.replay import ReplayPolicy
from kalm_policy.skill import save_demo
from kalm_policy.train import prepare_dataset, train_policy, write_training_outputs
from tests.kalm_policy.test_train import TINY, demo

TINY_FEW_STEPS = dataclasses.replace(TINY, train_steps=5)


class HoverPolicy(TrajectoryPolicy):
    """A throwaway policy: every candidate hovers `height` above the keypoints' centroid, open gripper."""

    name = "hover"
    learns = False

    def __init__(self, config: PolicyConfig, keypoint_count: int, height: float, metadata: dict | None = None):
        self.config, self.feature_dim, self.metadata = config, 0, dict(metadata or {})
        self._keypoint_count, self.height = keypoint_count, height

    @property
    def keypoint_count(self) -> int:
        return self._keypoint_count

    def sample(self, positions, features=None, found=None, count=16, seed=None, steps=None) -> Candidates:
        poses = np.tile(np.eye(4), (count, self.config.horizon, 1, 1))
        poses[:, :, :3, 3] = np.asarray(positions, float).mean(0) + [0.0, 0.0, self.height]
        return Candidates(poses, np.ones((count, self.config.horizon)), np.ones(count), np.eye(4))

    @classmethod
    def train(cls, demos: Sequence[DemoRecord], config: PolicyConfig, seed: int = 0, progress: bool = True,
              metadata: dict | None = None, device: str | None = None) -> TrainResult:
        policy = cls(config, len(demos[0].keypoints), 0.1, metadata)
        return TrainResult(policy, np.zeros(0), 0.0, prepare_dataset(demos, config))

    def state(self) -> dict[str, Any]:
        return {"keypoint_count": self._keypoint_count, "height": self.height}

    @classmethod
    def from_state(cls, state, config, metadata, path) -> HoverPolicy:
        return cls(config, int(state["keypoint_count"]), float(state["height"]), metadata)


@pytest.fixture
def hover_registered(monkeypatch):
    monkeypatch.setitem(registry.POLICIES, HoverPolicy.name, HoverPolicy)


@pytest.fixture(scope="module")
def diffuser_checkpoint(tmp_path_factory) -> Path:
    path = checkpoint_path(tmp_path_factory.mktemp("skill"))
    train_policy([demo("pull"), demo("press")], TINY_FEW_STEPS, progress=False).policy.save(path)
    return path


def rewritten(path: Path, out: Path, change) -> Path:
    """A copy of checkpoint `path` at `out` with its payload passed through `change`."""
    payload = torch.load(path, map_location="cpu", weights_only=False)
    change(payload)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(payload, out)
    return out


def assert_same_samples(a: TrajectoryPolicy, b: TrajectoryPolicy) -> None:
    keypoints = demo("pull").keypoints
    first, second = (policy.sample(keypoints, count=3, seed=2) for policy in (a, b))
    np.testing.assert_array_equal(first.poses, second.poses)
    np.testing.assert_array_equal(first.scores, second.scores)


def test_registry_names_the_diffuser_and_the_replay_floor():
    registered = registry.POLICIES
    assert registered == {"diffuser": DiffusionPolicy, "replay": ReplayPolicy}
    assert registry.DEFAULT_POLICY == "diffuser" and registry.policy_class("replay") is ReplayPolicy


def test_checkpoint_stores_its_policy_type_and_format(diffuser_checkpoint):
    payload = torch.load(diffuser_checkpoint, map_location="cpu", weights_only=False)
    assert payload["policy"] == "diffuser" and payload["format"] == CHECKPOINT_FORMAT == 2
    loaded = registry.load_policy(diffuser_checkpoint.parents[1])  # a skill dir finds its checkpoint
    assert isinstance(loaded, DiffusionPolicy)
    assert_same_samples(loaded, DiffusionPolicy.load(diffuser_checkpoint))


def test_format_1_checkpoint_without_a_type_loads_as_the_diffuser(diffuser_checkpoint, tmp_path):
    def to_format_1(payload):
        del payload["policy"]
        payload["format"] = 1

    old = rewritten(diffuser_checkpoint, tmp_path / "old.pt", to_format_1)
    loaded = registry.load_policy(old)
    assert isinstance(loaded, DiffusionPolicy)
    assert_same_samples(loaded, registry.load_policy(diffuser_checkpoint))


def test_unknown_policy_type_names_the_file_and_the_known_types(diffuser_checkpoint, tmp_path):
    path = rewritten(diffuser_checkpoint, tmp_path / "magic.pt", lambda payload: payload.update(policy="magic"))
    with pytest.raises(PolicyError, match=rf"{path}: unknown policy type 'magic' \(known: diffuser, replay\)"):
        registry.load_policy(path)


def test_unknown_format_and_wrong_class_are_clear_errors(diffuser_checkpoint, tmp_path):
    path = rewritten(diffuser_checkpoint, tmp_path / "future.pt", lambda payload: payload.update(format=99))
    with pytest.raises(PolicyError, match=r"checkpoint format 99, this code reads formats 1, 2"):
        registry.load_policy(path)
    with pytest.raises(PolicyError, match=r"holds a 'diffuser' policy, not 'replay'"):
        ReplayPolicy.load(diffuser_checkpoint)


def test_kalm_train_policy_replay_writes_a_replay_checkpoint(tmp_path, capsys):
    demos = [demo("pull"), demo("press")]
    for i, record in enumerate(demos):
        save_demo(tmp_path / "demos" / f"demo_{i:03d}.npz", record)
    (tmp_path / "policy.yaml").write_text("frame_mode: centroid\nsplit_distance: 0.1\n")
    assert kalm(["train", str(tmp_path), "--policy", "replay", "--quiet"]) == 0
    assert "replay: indexed 2 demos" in capsys.readouterr().out
    assert not (tmp_path / "policy" / "loss_curve.png").exists()
    loaded = registry.load_policy(tmp_path)
    assert isinstance(loaded, ReplayPolicy) and loaded.metadata["skill_dir"] == str(tmp_path)
    fresh = ReplayPolicy.from_dataset(prepare_dataset(demos, loaded.config), loaded.config)
    assert_same_samples(loaded, fresh)


def test_kalm_train_refuses_an_unknown_policy(tmp_path, capsys):
    with pytest.raises(SystemExit):
        kalm(["train", str(tmp_path), "--policy", "magic"])
    assert "invalid choice: 'magic'" in capsys.readouterr().err


def test_a_registered_policy_saves_and_loads_by_its_name(hover_registered, tmp_path):
    result = HoverPolicy.train([demo("pull")], TINY)
    write_training_outputs(result, tmp_path / "policy")
    loaded = registry.load_policy(tmp_path)
    assert isinstance(loaded, HoverPolicy) and loaded.height == 0.1


@pytest.fixture
def hover_node(hover_registered, ros, tmp_path):
    """The real policy node for a skill trained as `hover`, spun in-process on the test harness's executor."""
    from rclpy.parameter import Parameter

    from kalm_policy.node import PolicyNode

    write_training_outputs(HoverPolicy.train([demo("pull")], TINY), tmp_path / "skill" / "policy")
    node = PolicyNode(context=ros.context, namespace="/registry_test",
                      parameter_overrides=[Parameter("skill_dir", value=str(tmp_path / "skill"))])
    ros.executor.add_node(node)
    try:
        yield node
    finally:
        ros.executor.remove_node(node)
        node.destroy_node()


@pytest.mark.graph
def test_a_registered_policy_serves_through_the_policy_node(hover_node, ros):
    assert isinstance(hover_node.policy, HoverPolicy)
    service = next(name for name, types in hover_node.get_service_names_and_types_by_node(
        hover_node.get_name(), hover_node.get_namespace()) if "kalm_msgs/srv/SampleTrajectories" in types)
    positions = demo("pull").keypoints
    keypoints = [Keypoint(id=i, position=p, found=True) for i, p in enumerate(positions)]
    request = SampleTrajectories.Request(keypoints=keypoint_set_to_msg(KeypointSet("", keypoints,
                                                                                   frame_id=hover_node.frame)),
                                         num_samples=2, seed=0)
    response = ros.call(SampleTrajectories, service, request)
    assert response.success, response.message
    candidates = msg_to_candidates(response.candidates)
    assert len(candidates) == 2
    hover = np.tile(positions.mean(0) + [0.0, 0.0, 0.1], (TINY.horizon, 1))
    np.testing.assert_allclose(candidates[0].poses[:, :3, 3], hover, atol=1e-6)
