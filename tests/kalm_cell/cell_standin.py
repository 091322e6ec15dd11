"""A stand-in of a running cell's servers for the `kalm call` / `kalm run` tests
(`python -m tests.kalm_cell.cell_standin --ros-args -p record:=PATH ...`).

One node (`cell_standin`) serves, as `serve` lists them (default all): kalm/run_skill (per trial the stages detect,
sample, feasibility, execute, `delay` s each, with feedback; honours cancel between stages), kalm/distill (stages
load_demos, propose, verify, write, `delay` s each; honours cancel), kalm/detect_keypoints (three keypoints of the
loaded skill, the third unmatched), kalm/sim/reset (kalm/sim/task_state, published at 5 Hz as the sim bridge
does, then carries the new seed and success true), and the rest of a cell's names as stubs (kalm/sample_trajectories,
kalm/check_feasibility, kalm/execute_trajectory). Its `skill_dir` parameter is the skill it "loaded" (perception's
parameter of that name); the skill's name is that folder's name. Every goal and how it ended is appended to
`record` as a JSON line.
"""

from __future__ import annotations

import json
import threading
import time
from pathlib import Path

import numpy as np
from rclpy.action import ActionServer, CancelResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

from kalm_msgs.action import Distill, ExecuteTrajectory, RunSkill
from kalm_msgs.msg import TaskState
from kalm_msgs.srv import CheckFeasibility, DetectKeypoints, ResetCell, SampleTrajectories
from kalm_msgs_py.kalm_types import Keypoint, KeypointSet, keypoint_set_to_msg
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node

RUN_STAGES = ("detect", "sample", "feasibility", "execute")
DISTILL_STAGES = ("load_demos", "propose", "verify", "write")


class CellStandIn(Node):
    def __init__(self) -> None:
        super().__init__("cell_standin")
        self.record = Path(declare(self, "record", "", "JSON lines of the goals received"))
        self.delay = float(declare(self, "delay", 0.3, "s per stage"))
        self.skill_dir = str(declare(self, "skill_dir", "", "the skill this stand-in loaded"))
        serve = str(declare(self, "serve", "run_skill,distill,detect,reset,sample,feasibility,execute",
                            "which servers to run")).split(",")
        self.skill = Path(self.skill_dir).name
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        group = ReentrantCallbackGroup()
        if "run_skill" in serve:
            self._run_server = ActionServer(self, RunSkill, graph_names.RUN_SKILL, self._run, callback_group=group,
                                            cancel_callback=lambda _: CancelResponse.ACCEPT)
        if "distill" in serve:
            self._distill_server = ActionServer(self, Distill, graph_names.DISTILL, self._distill,
                                                callback_group=group, cancel_callback=lambda _: CancelResponse.ACCEPT)
        if "detect" in serve:
            self.create_service(DetectKeypoints, graph_names.DETECT_KEYPOINTS, self._detect, callback_group=group)
        # the rest of a cell's names (kalm_cell.cell_client.CELL_NAMES), served so that the set is whole; unused
        for kind, service_type, name in (("sample", SampleTrajectories, graph_names.SAMPLE_TRAJECTORIES),
                                         ("feasibility", CheckFeasibility, graph_names.CHECK_FEASIBILITY)):
            if kind in serve:
                self.create_service(service_type, name, lambda _request, response: response, callback_group=group)
        if "execute" in serve:
            self._execute_server = ActionServer(self, ExecuteTrajectory, graph_names.EXECUTE_TRAJECTORY,
                                                self._refuse_motion, callback_group=group)
        if "reset" in serve:
            self.create_service(ResetCell, graph_names.SIM_RESET, self._reset, callback_group=group)
            latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
            self.task_state = self.create_publisher(TaskState, graph_names.SIM_TASK_STATE, latched)
            self._state = TaskState(task="", seed=-1)
            self.create_timer(0.2, lambda: self.task_state.publish(self._state), callback_group=group)  # as the
            # sim bridge: the state at its rate, so a client that reads it after the reset's answer gets it

    def _write(self, entry: dict) -> None:
        if str(self.record) not in ("", "."):
            with self._lock, open(self.record, "a") as handle:
                handle.write(json.dumps(entry) + "\n")

    def _stages(self, goal_handle, stages, feedback) -> str | None:
        """Runs `stages`, publishing feedback; the stage it was cancelled in, None when all ran."""
        for index, stage in enumerate(stages):
            if goal_handle.is_cancel_requested or self._stopping.is_set():
                return stage
            goal_handle.publish_feedback(feedback(index, stage))
            self._stopping.wait(self.delay)
        return None

    def _run(self, goal_handle) -> RunSkill.Result:
        goal = goal_handle.request
        result = RunSkill.Result()
        entry = {"action": "run_skill", "skill": goal.skill, "trials": int(goal.trials), "dry_run": goal.dry_run}
        if goal.skill and goal.skill != self.skill:
            goal_handle.abort()
            result.reason = f"skill '{goal.skill}' is not loaded (loaded: '{self.skill}')"
            self._write(entry | {"ended": "aborted"})
            return result
        for trial in range(max(1, goal.trials)):
            started = time.monotonic()
            cancelled = self._stages(goal_handle, RUN_STAGES, lambda i, stage, trial=trial, started=started:
                                     RunSkill.Feedback(stage=stage, trial=trial, detail="started",
                                                       elapsed=time.monotonic() - started))
            if cancelled is not None:
                goal_handle.canceled()
                result.reason = f"cancelled during {cancelled}"
                self._write(entry | {"ended": "canceled", "stage": cancelled})
                return result
            result.trials_run += 1
            result.trials_succeeded += 1
            result.stage_times = [self.delay] * 4
        goal_handle.succeed()
        result.success = True
        self._write(entry | {"ended": "succeeded"})
        return result

    def _distill(self, goal_handle) -> Distill.Result:
        goal = goal_handle.request
        result = Distill.Result()
        entry = {"action": "distill", "task": goal.task, "demo_paths": list(goal.demo_paths),
                 "output_dir": goal.output_dir, "skill_name": goal.skill_name}
        cancelled = self._stages(goal_handle, DISTILL_STAGES, lambda i, stage: Distill.Feedback(
            stage=stage, progress=(i + 1) / len(DISTILL_STAGES), detail=f"{len(goal.demo_paths)} demos"))
        if cancelled is not None:
            goal_handle.canceled()
            result.message = f"cancelled during {cancelled}"
            self._write(entry | {"ended": "canceled", "stage": cancelled})
            return result
        goal_handle.succeed()
        result.success, result.num_keypoints = True, 8
        result.skill_dir = goal.output_dir
        result.report_path = str(Path(goal.output_dir) / "report.md")
        self._write(entry | {"ended": "succeeded"})
        return result

    def _detect(self, request, response):
        positions = np.array([[0.5, 0.0, 0.2], [0.55, 0.05, 0.2], [0.0, 0.0, 0.0]])
        response.keypoints = keypoint_set_to_msg(KeypointSet(self.skill, [
            Keypoint(i, p, score=0.9, found=i < 2) for i, p in enumerate(positions)], frame_id="base"))
        response.unmatched_reasons = ["", "", "no match above the score threshold"]
        response.success, response.message = True, "2 of 3 keypoints matched"
        self._write({"service": "detect_keypoints", "skill": request.skill, "use_latest": request.use_latest})
        return response

    def _reset(self, request, response):
        self._state = TaskState(task=request.task, seed=request.seed, success=True, progress=1.0)
        self.task_state.publish(self._state)
        self._write({"service": "reset", "task": request.task, "seed": int(request.seed)})
        response.success = True
        return response

    @staticmethod
    def _refuse_motion(goal_handle) -> ExecuteTrajectory.Result:
        goal_handle.abort()
        return ExecuteTrajectory.Result(message="the stand-in moves nothing")

    def destroy_node(self) -> None:
        self._stopping.set()
        super().destroy_node()


def main() -> int:
    return run_node(CellStandIn)


if __name__ == "__main__":
    raise SystemExit(main())
