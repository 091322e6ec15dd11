import numpy as np
import pytest

from kalm_cell.executive.core import ExecutiveSettings, Plan, Stage, StageFailed, run_trial
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, TrajectoryCandidate
from kalm_msgs_py.trajectory import make_trajectory


class FakeBackends:
    """Records what the executive asked for; each step can be made to fail."""

    def __init__(self, skill="drawer-open", found=4, fail=None, candidates=3, cancel_after=None):
        self.skill, self.found, self.fail, self.count, self.cancel_after = skill, found, fail, candidates, cancel_after
        self.calls: list[str] = []
        self.moves: list[Stage] = []

    def cancelled(self) -> bool:
        return self.cancel_after is not None and len(self.calls) >= self.cancel_after

    def _maybe_fail(self, stage: Stage) -> None:
        self.calls.append(stage.value)
        if self.fail == stage:
            raise StageFailed(stage, f"{stage.value} backend down")

    def detect(self, skill, timeout):
        self._maybe_fail(Stage.DETECT)
        return KeypointSet(self.skill, [Keypoint(i, np.array([0.5, 0.0, 0.1 * i]), found=i < self.found)
                                        for i in range(4)])

    def sample(self, keypoints, count, seed, timeout):
        self._maybe_fail(Stage.SAMPLE)
        assert count == 16 and keypoints.skill == self.skill
        return [TrajectoryCandidate(np.tile(np.eye(4), (48, 1, 1)), np.ones(48), score=1.0 - i)
                for i in range(self.count)]

    def plan(self, candidates, keypoints, timeout):
        self._maybe_fail(Stage.FEASIBILITY)
        trajectory = make_trajectory([f"j{i}" for i in range(7)], np.zeros((3, 7)), [0.0, 0.5, 1.0])
        return Plan(1, trajectory, trajectory, np.ones(3))

    def verify(self, skill, keypoints, timeout):
        return None  # a graph without placement checks

    def execute(self, stage, trajectory, gripper, timeout):
        self._maybe_fail(stage)
        assert timeout == pytest.approx(1.0 + ExecutiveSettings().motion_margin)
        self.moves.append(stage)


def test_successful_trial_runs_every_stage_in_order():
    backends = FakeBackends()
    seen = []
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings(), on_stage=lambda s, d: seen.append(s))
    assert outcome.success and outcome.plan.chosen_index == 1 and outcome.moved
    assert backends.calls == ["detect", "sample", "feasibility", "approach", "execute"]
    assert seen == [Stage.DETECT, Stage.SAMPLE, Stage.FEASIBILITY, Stage.APPROACH, Stage.EXECUTE, Stage.DONE]
    assert set(outcome.stage_times) == {Stage.DETECT, Stage.SAMPLE, Stage.FEASIBILITY, Stage.APPROACH, Stage.EXECUTE}


def test_dry_run_plans_but_never_moves():
    backends = FakeBackends()
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings(), dry_run=True)
    assert outcome.success and not outcome.moved and backends.moves == []


@pytest.mark.parametrize("stage", [Stage.DETECT, Stage.SAMPLE, Stage.FEASIBILITY])
def test_failure_before_motion_names_the_stage_and_moves_nothing(stage):
    backends = FakeBackends(fail=stage)
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings())
    assert not outcome.success and outcome.failed_stage == stage and not outcome.moved
    assert outcome.reason == f"{stage.value}: {stage.value} backend down"
    assert backends.moves == []


def test_skill_of_another_task_is_refused_before_motion():
    backends = FakeBackends(skill="button-press")
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings())
    assert outcome.failed_stage == Stage.DETECT and "refusing to run another task's skill" in outcome.reason
    assert backends.calls == ["detect"]


def test_too_few_keypoints_and_no_candidates():
    assert "only 2 of 4 keypoints" in run_trial(FakeBackends(found=2), "", ExecutiveSettings()).reason
    outcome = run_trial(FakeBackends(candidates=0), "", ExecutiveSettings())
    assert outcome.failed_stage == Stage.SAMPLE and "no candidates" in outcome.reason


def test_cancel_between_stages_stops_before_motion():
    backends = FakeBackends(cancel_after=3)  # cancelled once feasibility has answered
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings())
    assert outcome.failed_stage == Stage.APPROACH and "cancelled" in outcome.reason
    assert backends.moves == [] and not outcome.moved


@pytest.mark.parametrize("backends, dry_run", [
    (FakeBackends(), False), (FakeBackends(), True), (FakeBackends(fail=Stage.DETECT), False),
    (FakeBackends(fail=Stage.SAMPLE), False), (FakeBackends(fail=Stage.FEASIBILITY), False),
    (FakeBackends(fail=Stage.APPROACH), False), (FakeBackends(fail=Stage.EXECUTE), False),
    (FakeBackends(found=2), False), (FakeBackends(candidates=0), False), (FakeBackends(skill="other"), False),
    (FakeBackends(cancel_after=0), False), (FakeBackends(cancel_after=4), False),
])
def test_every_trial_ends_with_a_reason_naming_its_failed_stage_or_what_ran(backends, dry_run):
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings(), dry_run=dry_run)
    assert outcome.reason
    if outcome.success:
        assert outcome.failed_stage is None
        assert outcome.reason == ("dry run: candidate 1 of 3 is feasible; nothing moved" if dry_run else
                                  "skill executed: candidate 1 of 3, to the end of its trajectory")
    else:
        assert outcome.reason.startswith(f"{outcome.failed_stage.value}: ")
