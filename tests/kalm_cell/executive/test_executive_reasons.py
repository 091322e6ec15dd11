"""No kalm/run_skill result has an empty reason: every way a goal can end, through the real action server of a
spun ExecutiveNode, answers with a reason that says what happened (the failed stage first, or what ran). The
graph behind the executive is replaced by fakes of its backends (RosBackends' four calls)."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
from action_msgs.msg import GoalStatus

from kalm_cell.executive.core import Plan, Stage, StageFailed
from kalm_msgs.action import RunSkill
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, TrajectoryCandidate
from kalm_msgs_py.trajectory import make_trajectory
from tests.ros_harness import wait_for

SKILL = "test-skill"


class Script:
    """What the fake backends do, set per test: a stage to fail (StageFailed, an empty answer, or a bug), a wait
    inside detect (until `release`), a stop of the executive during detect."""

    def __init__(self) -> None:
        self.fail: Stage | None = None
        self.empty_sample = False
        self.bug = False
        self.hold = threading.Event()  # set: detect waits until `release` (or a cancel)
        self.release = threading.Event()
        self.in_detect = threading.Event()
        self.stop_executive = False


@pytest.fixture(scope="module")
def spun(graph_domain):
    """One executive for the module (a node made and destroyed per test is slow to be discovered again)."""
    import rclpy
    from rclpy.executors import MultiThreadedExecutor

    from kalm_cell.executive import node as executive_node
    from kalm_runtime.node_runtime import SpinThread

    script = Script()

    def detect(self, skill, timeout):
        script.in_detect.set()
        if script.bug:
            raise RuntimeError("a malformed answer")
        if script.stop_executive:
            self.node.stopping.set()
        if script.hold.is_set():
            while not script.release.is_set():
                if self.cancelled():
                    raise self._interrupted(Stage.DETECT)
                time.sleep(0.01)
        if script.fail == Stage.DETECT:
            raise StageFailed(Stage.DETECT, "perception: no RGBD frame received yet")
        return KeypointSet(skill, [Keypoint(i, np.array([0.5, 0.0, 0.1 + 0.01 * i])) for i in range(4)])

    def sample(self, keypoints, count, seed, timeout):
        if script.fail == Stage.SAMPLE:
            raise StageFailed(Stage.SAMPLE, "policy: keypoint 2 lies outside the workspace")
        if script.empty_sample:
            return []
        return [TrajectoryCandidate(np.tile(np.eye(4), (8, 1, 1)), np.ones(8), 1.0 - 0.1 * i) for i in range(count)]

    def plan(self, candidates, keypoints, timeout):
        if script.fail == Stage.FEASIBILITY:
            raise StageFailed(Stage.FEASIBILITY, "no feasible candidate (0 of 4) #0: collision")
        trajectory = make_trajectory([f"fr3_joint{i}" for i in range(1, 8)], np.zeros((2, 7)), [0.0, 0.2])
        return Plan(2, trajectory, trajectory, np.ones(2))

    def execute(self, stage, trajectory, gripper, timeout):
        if script.fail == stage:
            raise StageFailed(stage, "bridge: the safety layer rejected waypoint 3")

    with pytest.MonkeyPatch.context() as patch:
        for name, fake in (("detect", detect), ("sample", sample), ("plan", plan), ("execute", execute)):
            patch.setattr(executive_node.RosBackends, name, fake)
        rclpy.init(args=["kalm_executive_reasons"], domain_id=graph_domain)
        node = executive_node.ExecutiveNode()
        executor = MultiThreadedExecutor(num_threads=4)
        executor.add_node(node)
        spinner = SpinThread(executor, "kalm-executive-test").start()
        yield node, script
        script.release.set()
        spinner.stop()
        node.destroy_node()
        rclpy.shutdown()


@pytest.fixture
def executive(spun):
    """The module's executive with a fresh script (and not stopping)."""
    node, script = spun
    script.__init__()
    node.stopping.clear()
    return node, script


def _send(ros, trials=1, dry_run=False):
    client = ros.action_client(RunSkill, "/kalm/run_skill")
    assert client.wait_for_server(timeout_sec=30), "executive not up"
    handle = client.send_goal_and_wait(RunSkill.Goal(skill=SKILL, trials=trials, dry_run=dry_run), 30)
    assert handle is not None, "the executive rejected the goal"
    return handle


def _result(handle, timeout=30.0):
    future = handle.get_result_async()
    assert wait_for(future.done, timeout), "no result"
    answer = future.result()
    return answer.status, answer.result


@pytest.mark.parametrize("trials, dry_run, expected", [
    (1, False, "skill executed: candidate 2 of 16, to the end of its trajectory"),
    (3, False, "3/3 trials ran; the last: skill executed: candidate 2 of 16, to the end of its trajectory"),
    (1, True, "dry run: candidate 2 of 16 is feasible; nothing moved"),
])
def test_a_successful_goal_says_what_ran(executive, ros_module, trials, dry_run, expected):
    status, result = _result(_send(ros_module, trials, dry_run))
    assert status == GoalStatus.STATUS_SUCCEEDED and result.success
    assert result.reason == expected and result.trials_succeeded == trials


@pytest.mark.parametrize("stage, empty, expected", [
    (Stage.DETECT, False, "detect: perception: no RGBD frame received yet"),
    (Stage.SAMPLE, False, "sample: policy: keypoint 2 lies outside the workspace"),
    (None, True, "sample: the policy returned no candidates"),
    (Stage.FEASIBILITY, False, "feasibility: no feasible candidate (0 of 4) #0: collision"),
    (Stage.APPROACH, False, "approach: bridge: the safety layer rejected waypoint 3"),
    (Stage.EXECUTE, False, "execute: bridge: the safety layer rejected waypoint 3"),
])
def test_a_failed_stage_is_the_reason_stage_first(executive, ros_module, stage, empty, expected):
    _, script = executive
    script.fail, script.empty_sample = stage, empty
    status, result = _result(_send(ros_module))
    assert status == GoalStatus.STATUS_ABORTED and not result.success and result.reason == expected


def test_a_cancelled_goal_a_busy_executive_and_a_bug_each_say_so(executive, ros_module):
    node, script = executive
    script.hold.set()
    first = _send(ros_module)
    assert script.in_detect.wait(10)
    second = ros_module.action_client(RunSkill, "/kalm/run_skill").send_goal_and_wait(RunSkill.Goal(skill=SKILL), 30)
    assert second is not None  # accepted, then aborted at once: the executive runs one goal at a time
    status, result = _result(second)
    assert status == GoalStatus.STATUS_ABORTED and result.reason == "another run_skill goal is executing"
    first.cancel_goal_async()
    status, result = _result(first)
    assert status == GoalStatus.STATUS_CANCELED and result.reason == "detect: cancelled"
    script.hold.clear()
    script.bug = True
    status, result = _result(_send(ros_module))
    assert status == GoalStatus.STATUS_ABORTED and result.reason == "executive error: RuntimeError: a malformed answer"


def test_an_executive_stopping_mid_trial_says_so(executive, ros_module):
    _, script = executive
    script.stop_executive = True
    status, result = _result(_send(ros_module))
    assert status == GoalStatus.STATUS_ABORTED
    assert result.reason == "the executive is stopping: sample: cancelled before this stage started"
