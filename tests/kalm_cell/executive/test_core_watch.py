"""Watching the object during the approach (executive core): a move beyond the thresholds stops the arm and the
trial detects, samples and plans again; answers too thin to act on are ignored; a bounded number of
re-plans."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from kalm_cell.executive.core import (
    MOVED,
    ExecutiveSettings,
    Stage,
    WatchSettings,
    object_motion,
    run_trial,
)
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet
from tests.kalm_cell.executive.test_core import FakeBackends

POINTS = np.array([[0.55, 0.05, 0.10], [0.55, -0.05, 0.10], [0.60, 0.0, 0.20], [0.50, 0.0, 0.15]])
# no placement checks unless a test asks; re-detections in the caller's thread (the counts below are exact)
WATCH = WatchSettings(enabled=True, period=0.0, verify_period=0.0, background=False)


def keypoint_set(points: np.ndarray, found=(True, True, True, True)) -> KeypointSet:
    return KeypointSet("drawer-open", [Keypoint(i, p, found=f) for i, (p, f) in enumerate(zip(points, found,
                                                                                             strict=True))])


def moved(points: np.ndarray, shift=(0.0, 0.0, 0.0), turn_deg: float = 0.0) -> np.ndarray:
    centre = points.mean(axis=0)
    turned = Rotation.from_euler("z", turn_deg, degrees=True).apply(points - centre) + centre
    return turned + np.asarray(shift)


FAR = np.array([0.3, 0.3, 0.5])  # a tool position 0.3 m and more from every keypoint


class WatchedBackends(FakeBackends):
    """Re-detections follow a script of answers (None: a refused answer); each watched motion polls the check
    `polls` times; the tool is at `tools[stage]` (one position, or one per poll), by default far from the object;
    placement checks follow `verdicts` (then "in place")."""

    def __init__(self, answers: list, polls: int = 3, tools: dict | None = None, verdicts: list | None = None) -> None:
        super().__init__()
        self.answers, self.polls, self.verdicts = list(answers), polls, list(verdicts or [])
        self.checks = 0
        self.watched = 0
        self.where = keypoint_set(POINTS)
        self.planned_for: list[np.ndarray] = []
        self.tools = tools or {}
        self.tool: np.ndarray | None = FAR

    def tool_position(self):
        return self.tool

    def verify(self, skill, keypoints, timeout):
        self.checks += 1
        verdict = self.verdicts.pop(0) if self.verdicts else "in place"
        return None if verdict is None else (verdict, f"{verdict}: scripted")

    def detect(self, skill, timeout):
        self.calls.append("detect")
        return self.where  # where the object is now

    def sample(self, keypoints, count, seed, timeout):
        self.planned_for.append(keypoints.positions())
        return super().sample(keypoints, count, seed, timeout)

    def watch(self, skill, timeout):
        """The next scripted answer; once they are spent, the object stays where the last real answer saw it."""
        self.watched += 1
        if not self.answers:
            return self.where
        answer = self.answers.pop(0)
        if answer is not None and sum(k.found for k in answer.keypoints) == len(answer.keypoints):
            self.where = answer
        return answer

    def execute(self, stage, trajectory, gripper, timeout, check=None):
        tools = self.tools.get(stage, FAR)
        for poll in range(self.polls if check else 0):
            self.tool = tools if tools is None or np.ndim(tools) == 1 else tools[min(poll, len(tools) - 1)]
            if (stop := check()) is not None:
                self.calls.append(f"{stage.value} stopped")
                raise stop
        super().execute(stage, trajectory, gripper, timeout)


def settings(**watch) -> ExecutiveSettings:
    return ExecutiveSettings(watch=dataclasses.replace(WATCH, **watch))


def test_the_motion_of_the_keypoints_is_measured_rigidly():
    before = keypoint_set(POINTS)
    assert object_motion(before, keypoint_set(moved(POINTS, (0.03, 0.04, 0.0)))) == pytest.approx((0.05, 0.0),
                                                                                                  abs=1e-9)
    shift, turn = object_motion(before, keypoint_set(moved(POINTS, turn_deg=12.0)))
    assert shift == pytest.approx(0.0, abs=1e-9) and turn == pytest.approx(12.0, abs=1e-6)
    thin = keypoint_set(moved(POINTS, (0.1, 0, 0)), found=(True, True, False, False))
    assert object_motion(before, thin) is None  # two keypoints in common: nothing to act on


def test_a_move_during_the_approach_stops_the_arm_and_triggers_exactly_one_replan():
    backends = WatchedBackends([keypoint_set(POINTS), keypoint_set(moved(POINTS, (0.06, 0.0, 0.0), 15.0))])
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(), on_stage=lambda s, d: seen.append((s, d)))
    assert outcome.success, outcome.reason
    assert backends.calls == ["detect", "sample", "feasibility", "approach stopped",
                              "detect", "sample", "feasibility", "approach", "execute"]
    replans = [d for s, d in seen if s == Stage.REPLAN]
    assert len(replans) == 1 and "moved 6.0 cm and turned 15.0 deg" in replans[0], replans
    # detected again (the arm at rest): the new keypoints
    assert np.allclose(backends.planned_for[1], moved(POINTS, (0.06, 0.0, 0.0), 15.0))
    assert outcome.replans == replans and "after 1 re-plan(s)" in outcome.reason


def test_small_moves_and_refused_or_thin_answers_trigger_none():
    occluded = keypoint_set(moved(POINTS, (0.2, 0, 0)), found=(True, False, False, True))  # the arm in the way
    answers = [keypoint_set(moved(POINTS, (0.01, 0.0, 0.0), 3.0)), None, occluded]
    backends = WatchedBackends(answers)
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(), on_stage=lambda s, d: seen.append(s))
    assert outcome.success and not outcome.replans and Stage.REPLAN not in seen
    assert backends.watched == 6 and backends.calls.count("sample") == 1  # 3 in the approach, 3 in the execution


def test_a_move_in_the_execution_before_contact_triggers_exactly_one_replan():
    still = [keypoint_set(POINTS)] * 3  # the approach sees the object where it was
    backends = WatchedBackends([*still, keypoint_set(moved(POINTS, (0.0, 0.07, 0.0), 20.0))])
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(), on_stage=lambda s, d: seen.append((s, d)))
    assert outcome.success, outcome.reason
    assert backends.calls == ["detect", "sample", "feasibility", "approach", "execute stopped",
                              "detect", "sample", "feasibility", "approach", "execute"]
    replans = [d for s, d in seen if s == Stage.REPLAN]
    assert replans == ["the object moved 7.0 cm and turned 20.0 deg during the execution, before contact"]
    assert np.allclose(backends.planned_for[1], moved(POINTS, (0.0, 0.07, 0.0), 20.0))


def test_from_contact_on_the_execution_is_not_watched_the_part_moves_with_the_gripper():
    touching = POINTS[0] + [0.0, 0.0, 0.03]  # 3 cm above a keypoint: within the 5 cm contact distance
    pulled = [keypoint_set(moved(POINTS, (-0.1 * k, 0.0, 0.0))) for k in range(1, 4)]  # the drawer opening
    backends = WatchedBackends([*[keypoint_set(POINTS)] * 4, *pulled],
                               tools={Stage.EXECUTE: [FAR, touching, touching]})
    outcome = run_trial(backends, "drawer-open", settings(), on_stage=lambda s, d: None)
    assert outcome.success and not outcome.replans, outcome.reason
    assert backends.watched == 3 + 1  # the approach's 3, the execution's one poll before contact
    assert backends.calls.count("sample") == 1 and len(backends.answers) == 3  # the drawer's motion never read


def test_without_a_tool_position_the_execution_is_not_watched():
    backends = WatchedBackends([*[keypoint_set(POINTS)] * 3, keypoint_set(moved(POINTS, (0.1, 0.0, 0.0)))],
                               tools={Stage.EXECUTE: None})
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(), on_stage=lambda s, d: seen.append((s, d)))
    assert outcome.success and not outcome.replans and backends.watched == 3
    from kalm_cell.cell_client import WATCHED

    said = [d for s, d in seen if s == Stage.EXECUTE and d.startswith("watched:")]
    assert len(said) == 1 and ", no tool position at 0." in said[0] and WATCHED.fullmatch(said[0]), said


def test_an_object_that_keeps_moving_ends_the_trial_naming_why_after_the_last_replan():
    away = [keypoint_set(moved(POINTS, (0.05 * (i + 1), 0.0, 0.0))) for i in range(5)]
    backends = WatchedBackends(away, polls=1)
    outcome = run_trial(backends, "drawer-open", settings(max_replans=2))
    assert not outcome.success and outcome.failed_stage == Stage.APPROACH
    assert outcome.reason.startswith("approach: the object kept moving: the object moved 5.0 cm")
    assert "gave up after 2 re-plan(s), the arm stopped" in outcome.reason
    assert backends.calls.count("approach stopped") == 3 and "execute" not in backends.calls


def test_without_watching_the_approach_is_not_checked():
    backends = WatchedBackends([keypoint_set(moved(POINTS, (0.3, 0, 0)))])
    backends.execute = lambda stage, trajectory, gripper, timeout: backends.moves.append(stage)  # takes no check
    outcome = run_trial(backends, "drawer-open", ExecutiveSettings())
    assert outcome.success and backends.watched == 0 and backends.moves == [Stage.APPROACH, Stage.EXECUTE]


def test_each_watched_motion_reports_what_the_watch_did_in_the_form_the_cell_client_reads():
    from kalm_cell.cell_client import WATCHED

    touching = POINTS[0] + [0.0, 0.0, 0.03]
    backends = WatchedBackends([], tools={Stage.EXECUTE: [FAR, FAR, touching]})
    seen = []
    assert run_trial(backends, "drawer-open", settings(), on_stage=lambda s, d: seen.append((s, d))).success
    watched = [(s, WATCHED.fullmatch(d)) for s, d in seen if d.startswith("watched:")]
    assert [s for s, _ in watched] == [Stage.APPROACH, Stage.EXECUTE] and all(m is not None for _, m in watched)
    assert [(m["detections"], m["usable"]) for _, m in watched] == [("3", "3"), ("2", "2")]
    assert ", contact at" in seen[[d for _, d in seen].index(watched[1][1].string)][1]


def test_a_moved_verdict_with_the_object_hidden_stops_the_arm_and_replans_once():
    hidden = keypoint_set(POINTS, found=(True, False, False, True))  # the arm in front: no answer to act on
    backends = WatchedBackends([hidden] * 6, verdicts=["in place", MOVED])
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(period=60.0, verify_period=1e-6),
                        on_stage=lambda s, d: seen.append((s, d)))
    assert outcome.success, outcome.reason
    assert backends.calls == ["detect", "sample", "feasibility", "approach stopped",
                              "detect", "sample", "feasibility", "approach", "execute"]
    replans = [d for s, d in seen if s == Stage.REPLAN]
    assert len(replans) == 1 and replans[0].startswith("the object is no longer where it was during the approach"), \
        replans
    assert backends.watched == 1  # the verdict brought the (60 s away) re-detection forward


def test_a_moved_verdict_that_a_usable_re_detection_contradicts_triggers_none():
    backends = WatchedBackends([keypoint_set(moved(POINTS, (0.005, 0.0, 0.0)))] * 6, verdicts=[MOVED] * 6)
    outcome = run_trial(backends, "drawer-open", settings(period=60.0, verify_period=1e-6, verify_confirm=0))
    assert outcome.success and not outcome.replans, outcome.reason
    assert backends.watched >= 2 and backends.checks >= 2


def test_placement_checks_are_counted_in_the_watch_feedback():
    from kalm_cell.cell_client import WATCHED

    backends = WatchedBackends([], verdicts=["in place"] * 6)
    seen = []
    assert run_trial(backends, "drawer-open", settings(period=60.0, verify_period=1e-6),
                     on_stage=lambda s, d: seen.append((s, d))).success
    said = [WATCHED.fullmatch(d) for s, d in seen if d.startswith("watched:")]
    assert len(said) == 2 and all(m is not None for m in said), seen
    assert [m["checks"] for m in said] == ["3", "3"] and [m["detections"] for m in said] == ["0", "0"]


class SlowWatchBackends(WatchedBackends):
    """Re-detections take `seconds` each; the motion polls its check every 10 ms for `motion` s."""

    def __init__(self, answers: list, seconds: float, motion: float, verdicts: list) -> None:
        super().__init__(answers, verdicts=verdicts)
        self.seconds, self.motion = seconds, motion

    def watch(self, skill, timeout):
        import time

        time.sleep(self.seconds)
        return super().watch(skill, timeout)

    def execute(self, stage, trajectory, gripper, timeout, check=None):
        import time

        end = time.monotonic() + (self.motion if check else 0.0)
        while time.monotonic() < end:
            if (stop := check()) is not None:
                self.calls.append(f"{stage.value} stopped")
                raise stop
            time.sleep(0.01)
        self.moves.append(stage)
        self.calls.append(stage.value)


def test_placement_checks_go_on_while_a_background_re_detection_takes_its_time():
    """A 0.5 s re-detection in its own thread: the checks meanwhile say "moved"; the answer asked before that
    (the object where it was) does not clear it, the one asked after (too thin: the arm in the way) stops the arm."""
    hidden = keypoint_set(POINTS, found=(True, False, False, True))
    backends = SlowWatchBackends([keypoint_set(POINTS), hidden] + [keypoint_set(POINTS)] * 8, seconds=0.5,
                                 motion=1.5, verdicts=["in place", "in place", MOVED] + ["unknown"] * 200)
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(period=0.0, verify_period=0.05, background=True),
                        on_stage=lambda s, d: seen.append((s, d)))
    assert outcome.success, outcome.reason
    replans = [d for s, d in seen if s == Stage.REPLAN]
    assert len(replans) == 1 and replans[0].startswith("the object is no longer where it was during the approach"), \
        seen
    watched = [d for s, d in seen if d.startswith("watched:")]
    assert watched[0].startswith("watched: 2 re-detections (1 usable)"), watched  # the 2nd: asked after "moved"
    assert int(watched[0].split(", ")[1].split()[0]) >= 5, watched  # checks went on during the detections


def test_moved_checks_in_a_row_stop_the_arm_before_a_slow_re_detection_answers():
    """A re-detection that takes longer than the motion (a loaded PC): 3 "moved" verdicts in a row decide."""
    backends = SlowWatchBackends([keypoint_set(POINTS)] * 10, seconds=2.0, motion=1.0,
                                 verdicts=["in place", MOVED, "unknown", MOVED, MOVED, MOVED])
    seen = []
    outcome = run_trial(backends, "drawer-open", settings(period=0.0, verify_period=0.02, background=True),
                        on_stage=lambda s, d: seen.append((s, d)))
    assert outcome.success, outcome.reason
    replans = [d for s, d in seen if s == Stage.REPLAN]
    assert len(replans) == 1 and replans[0].endswith("3 placement checks in a row)"), seen  # "unknown" broke a row
    assert backends.calls[:4] == ["detect", "sample", "feasibility", "approach stopped"], backends.calls


def test_in_the_execution_moved_checks_in_a_row_wait_for_a_re_detection_a_pushed_part_moves_before_contact():
    """drawer-close: the tool pushes the drawer front before it is within contact distance of a keypoint, the checks
    see the front move; the re-detection (the keypoints' rigid motion) says the object stands where it was."""
    still = [keypoint_set(POINTS)] * 10
    backends = WatchedBackends(still, polls=6, verdicts=["in place"] * 6 + [MOVED] * 6)
    outcome = run_trial(backends, "drawer-open", settings(period=0.0, verify_period=1e-6))
    assert outcome.success and not outcome.replans, outcome.reason
    assert backends.calls == ["detect", "sample", "feasibility", "approach", "execute"]
