"""A client of the running cell graph for CLIs (`kalm run`, `kalm demo`, `kalm bench cell`).

Holds one rclpy node spun in a background thread, with the simulator's reset service and task state (when a sim
bridge runs), kalm/run_skill, and kalm/distill. The node sits in the cell's namespace (`namespace`, default none),
so every name resolves as the cell's nodes resolve it. Every wait is bounded; errors name the service or action.
A trial's waits also watch the nodes serving the cell (kalm_cell.graph_watch): one that leaves the graph ends the
wait at once with a `NodeGone` naming it.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from kalm_cell.graph_watch import GraphWatch, Server, left, lost_node_in
from kalm_runtime import graph_names
from kalm_runtime.action_client import ActionClient
from kalm_runtime.errors import CliError
from kalm_runtime.node_runtime import SpinThread
from kalm_runtime.service_call import call_with_resend

POLL = 0.02
RESET_TIMEOUT = 60.0  # s for the sim reset (sent again after a third of it without an answer)
GOAL_TIMEOUT = 30.0  # s for an action server to accept a goal
REAPPEAR = 5.0  # s a server seen in an earlier trial may take to be discovered again (a node started again)
# The cell's names whose servers a trial watches: (graph name, is an action). The sim reset only where one runs.
CELL_NAMES = ((graph_names.RUN_SKILL, True), (graph_names.DETECT_KEYPOINTS, False),
              (graph_names.SAMPLE_TRAJECTORIES, False), (graph_names.CHECK_FEASIBILITY, False),
              (graph_names.EXECUTE_TRAJECTORY, True), (graph_names.SIM_RESET, False))


class NodeGone(CliError):
    """A node of the cell (or the process that runs them) went away during a trial; the message names it."""

    def __init__(self, message: str, node: str = ""):
        self.node = node
        super().__init__(message)


FaultCheck = Callable[[], NodeGone | None]  # why the cell cannot go on, None while it can


@dataclass
class TrialRecord:
    seed: int
    success: bool  # the simulator's task check (or the executive's result without a simulator)
    executive_success: bool
    reason: str  # never empty: the failed stage and why, the task's success condition and by how much it was missed
    stage_times: list[float] = field(default_factory=list)  # detect, sample, feasibility, motion
    seconds: float = 0.0


class CellClient:
    def __init__(self, name: str = "kalm_cli", namespace: str = "") -> None:
        import rclpy
        from rclpy.executors import MultiThreadedExecutor

        from kalm_msgs.action import Distill, RunSkill
        from kalm_msgs.msg import TaskState
        from kalm_msgs.srv import ResetCell

        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node(name, namespace=namespace, context=self._context)
        self._executor = MultiThreadedExecutor(num_threads=2, context=self._context)
        self._executor.add_node(self.node)
        self._spinner = SpinThread(self._executor, "kalm-cli-spin").start()
        self.run_skill_client = ActionClient(self.node, RunSkill, graph_names.RUN_SKILL)
        self.distill_client = ActionClient(self.node, Distill, graph_names.DISTILL)
        self.reset_client = self.node.create_client(ResetCell, graph_names.SIM_RESET)
        self._task_state = None
        self.node.create_subscription(TaskState, graph_names.SIM_TASK_STATE, self._on_task_state, 10)
        self.watch = GraphWatch(self.node)
        self._servers: dict[str, Server] = {}  # the last server seen of each of CELL_NAMES
        self.markers = None  # latest kalm/executive/markers (keypoints, candidates, chosen)
        self.tool_path: list[tuple[float, float, float]] = []  # tool positions during the last trial
        self._subscribe_views()

    def close(self) -> None:
        import rclpy

        self._spinner.stop()
        self.node.destroy_node()
        rclpy.shutdown(context=self._context)
        if self._spinner.error is not None:
            raise self._spinner.error

    def __enter__(self) -> CellClient:
        return self

    def __exit__(self, *_) -> None:
        self.close()

    def name(self, relative: str) -> str:
        """The absolute name a graph name has in the addressed cell (for messages)."""
        return self.node.resolve_topic_name(relative)

    def _subscribe_views(self) -> None:
        from geometry_msgs.msg import PoseStamped
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy, qos_profile_sensor_data
        from visualization_msgs.msg import MarkerArray

        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.node.create_subscription(MarkerArray, graph_names.EXECUTIVE_MARKERS, self._on_markers, latched)
        self.node.create_subscription(PoseStamped, graph_names.TOOL_POSE, self._on_tool_pose, qos_profile_sensor_data)

    def _on_markers(self, msg) -> None:
        self.markers = msg

    def _on_tool_pose(self, msg) -> None:
        p = msg.pose.position
        self.tool_path.append((p.x, p.y, p.z))

    def _on_task_state(self, msg) -> None:
        self._task_state = msg

    @staticmethod
    def _wait(future, timeout: float, what: str, fault: FaultCheck = lambda: None):
        """The future's result; a CliError after `timeout` s, `fault()`'s NodeGone meanwhile."""
        deadline = time.monotonic() + timeout
        while not future.done():
            _raise_fault(fault)
            if time.monotonic() > deadline:
                raise CliError(f"{what}: no answer within {timeout:.0f} s")
            time.sleep(POLL)
        return future.result()

    @staticmethod
    def _accepted(client: ActionClient, goal, what: str, on_feedback: Callable[[object], None] | None,
                  fault: FaultCheck = lambda: None):
        """The goal's handle once accepted, sent from a worker thread so that `fault` is watched meanwhile."""
        answer: dict[str, object] = {}

        def send() -> None:
            try:
                answer["handle"] = client.send_goal_and_wait(
                    goal, GOAL_TIMEOUT, (lambda f: on_feedback(f.feedback)) if on_feedback else None)
            except Exception as exc:  # TimeoutError; or the node destroyed after a fault ended the wait below
                answer["error"] = exc

        sender = threading.Thread(target=send, name="kalm-cli-goal", daemon=True)
        sender.start()
        while sender.is_alive():
            _raise_fault(fault)
            sender.join(timeout=POLL)
        if "error" in answer:
            raise CliError(str(answer["error"]))
        if answer.get("handle") is None:
            raise CliError(f"{what} rejected the goal")
        return answer["handle"]

    def cell_servers(self) -> list[Server]:
        """The servers of the cell's names (CELL_NAMES) on the graph now; a `NodeGone` for a name an earlier call saw
        served that has no server now nor within REAPPEAR s (a node started again may not be discovered yet)."""
        deadline = time.monotonic() + REAPPEAR
        while True:
            found = {name: self.watch.server(self.name(name), action) for name, action in CELL_NAMES}
            missing = [self._servers[name] for name, server in found.items()
                       if server is None and name in self._servers]
            if not missing:
                break
            if time.monotonic() > deadline:
                raise NodeGone(left(missing[0]), node=missing[0].node)
            time.sleep(0.1)
        self._servers.update({name: server for name, server in found.items() if server is not None})
        return [server for server in found.values() if server is not None]

    def fault_check(self, also: FaultCheck | None = None) -> FaultCheck:
        """Why the cell lost a node (any of `cell_servers()` now, or `also()`), None while none is lost."""
        watcher = self.watch.watcher(self.cell_servers())

        def check() -> NodeGone | None:
            fault = also() if also is not None else None
            if fault is None and watcher() is not None:
                fault = NodeGone(str(watcher.why), node=watcher.lost.node if watcher.lost else "")
            return fault

        return check

    def wait_for_graph(self, timeout: float = 120.0, simulator: bool = True) -> None:
        """Until kalm/run_skill (and the simulator's reset) answer; names what is missing."""
        if not self.run_skill_client.wait_for_server(timeout_sec=timeout):
            raise CliError(f"action {self.name(graph_names.RUN_SKILL)} is not available: is the cell graph launched?")
        if simulator and not self.reset_client.wait_for_service(timeout_sec=timeout):
            raise CliError(f"service {self.name(graph_names.SIM_RESET)} is not available: is the sim bridge running?")

    def reset(self, task: str, seed: int, settle: float = 1.0, also: FaultCheck | None = None) -> None:
        """The simulator reset to `seed`; a `NodeGone` as soon as a node of the cell is lost meanwhile."""
        from kalm_msgs.srv import ResetCell

        fault = self.fault_check(also)
        lost: list[NodeGone] = []

        def stop() -> bool:
            lost.extend(filter(None, [fault()]))
            return bool(lost)

        response = call_with_resend(self.reset_client, ResetCell.Request(task=task, seed=seed), RESET_TIMEOUT,
                                    resend_after=RESET_TIMEOUT / 3, stop=stop)
        if lost:
            raise lost[0]
        if response is None:
            raise CliError(f"{self.name(graph_names.SIM_RESET)}: no answer within {RESET_TIMEOUT:.0f} s")
        if not response.success:
            raise CliError(f"{self.name(graph_names.SIM_RESET)}: {response.message}")
        self._task_state = None
        deadline = time.monotonic() + 30.0
        while (self._task_state is None or self._task_state.seed != seed) and time.monotonic() < deadline:
            time.sleep(POLL)
        time.sleep(settle)  # let the perception node receive frames of the new scene

    def run_trial(self, skill: str, seed: int, dry_run: bool = False, timeout: float = 300.0,
                  on_feedback: Callable[[object], None] | None = None, also: FaultCheck | None = None) -> TrialRecord:
        """One trial through kalm/run_skill. A `NodeGone` (after cancelling the goal) as soon as a node serving
        the cell leaves the graph or `also()` says why the cell cannot go on."""
        from kalm_msgs.action import RunSkill

        started = time.monotonic()
        self.tool_path = []
        goal = RunSkill.Goal(skill=skill, trials=1, dry_run=dry_run)
        action = self.name(graph_names.RUN_SKILL)
        fault = self.fault_check(also)
        handle = self._accepted(self.run_skill_client, goal, action, on_feedback, fault)
        try:
            result = self._wait(handle.get_result_async(), timeout, action, fault).result
            lost = lost_node_in(result.reason)
            if lost is not None:  # the executive saw the node leave before this client's graph did
                raise NodeGone(result.reason, node=lost)
        except NodeGone:
            handle.cancel_goal_async()  # the executive, if it is still there, stops the arm
            raise
        state = self._task_state
        simulated = state is not None and state.seed == seed
        success = bool(state.success) if simulated and not dry_run else bool(result.success)
        from kalm_cell.report import trial_reason  # never empty; a missed success condition says by how much

        reason = trial_reason(bool(result.success), result.reason, state.summary if simulated and not dry_run else None,
                              success)
        return TrialRecord(seed=seed, success=success, executive_success=bool(result.success), reason=reason,
                           stage_times=list(result.stage_times), seconds=time.monotonic() - started)

    def distill(self, goal, timeout: float = 1800.0, on_feedback: Callable[[object], None] | None = None):
        action = self.name(graph_names.DISTILL)
        if not self.distill_client.wait_for_server(timeout_sec=60.0):
            raise CliError(f"action {action} is not available: is the distill node running?")
        handle = self._accepted(self.distill_client, goal, action, on_feedback)
        return self._wait(handle.get_result_async(), timeout, action).result


def _raise_fault(fault: FaultCheck) -> None:
    found = fault()
    if found is not None:
        raise found


def marker_views(markers) -> dict:
    """Keypoints (K, 3), candidate tool paths [(H, 3)] and the chosen index from the executive's markers."""
    import numpy as np

    views = {"keypoints": np.zeros((0, 3)), "candidates": [], "chosen": -1}
    if markers is None:
        return views
    keypoints = [(m.pose.position.x, m.pose.position.y, m.pose.position.z) for m in markers.markers
                 if m.ns == "keypoints"]
    views["keypoints"] = np.array(keypoints).reshape(-1, 3)
    for marker in (m for m in markers.markers if m.ns == "candidates"):
        views["candidates"].append(np.array([(p.x, p.y, p.z) for p in marker.points]).reshape(-1, 3))
        if marker.scale.x > 0.004:  # the executive draws the chosen candidate thicker
            views["chosen"] = len(views["candidates"]) - 1
    return views
