"""A client of the running cell graph: the Python API behind `kalm call`, `kalm run`, `kalm demo`, `kalm bench cell`.

    from kalm_cell.cell_client import CellClient
    from kalm_msgs.action import Distill

    with CellClient(namespace="") as cell:                      # a node of its own, spun in a background thread
        result = cell.distill(Distill.Goal(task="open the top drawer", demo_paths=["/abs/demos/drawer-open"],
                                           output_dir="/abs/skills/drawer-open"), on_feedback=print)
        result = cell.run_skill("drawer-open", trials=1, on_feedback=print)   # kalm_msgs/action/RunSkill.Result
        response = cell.detect()                   # kalm_msgs/srv/DetectKeypoints.Response, the latest frame

Holds one rclpy node spun in a background thread, with the simulator's reset service and task state (when a sim
bridge runs), kalm/run_skill, kalm/distill and kalm/detect_keypoints. The node sits in the cell's namespace
(`namespace`, default none), so every name resolves as the cell's nodes resolve it. Every wait is bounded; errors
(CliError) name the service or action and what to start when nothing serves it. A goal this client sent is
cancelled when its wait ends early: a Ctrl-C (then `GoalCancelled`, a KeyboardInterrupt saying how the server
answered the cancel), its time limit, or a lost node. A trial's waits also watch the nodes serving the cell
(kalm_cell.graph_watch): one that leaves the graph ends the wait at once with a `NodeGone` naming it.
`running_cell()` says which of the cell's names are served, and by which nodes (`kalm run` uses a running cell
instead of launching a second one on the same names).
"""

from __future__ import annotations

import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from kalm_cell.graph_watch import GraphWatch, Server, left, lost_node_in
from kalm_runtime import graph_names
from kalm_runtime.action_client import ActionClient
from kalm_runtime.errors import CliError
from kalm_runtime.node_runtime import SpinThread, wait_for
from kalm_runtime.service_call import call_with_resend

POLL = 0.02
CANCEL_TIMEOUT = 10.0  # s for the server to answer a cancel, and again for the cancelled goal's result
DISCOVERY = 2.5  # s a new client gives the graph to show the servers already running
PARTIAL_DISCOVERY = 10.0  # s it waits for the rest once some of a cell's servers showed
SERVER_WAIT = 10.0  # s `kalm call` waits for a server to appear
# what starts the servers a `kalm call` needs (for the message when none runs)
START_CELL = "kalm launch kalm_bringup sim_cell.launch.yaml skill_dir:=SKILL_DIR"
START_DISTILL = "kalm launch kalm_bringup distill.launch.yaml"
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


class GoalCancelled(KeyboardInterrupt):
    """A wait interrupted by Ctrl-C, after the goal was cancelled; the message says how the server answered."""


FaultCheck = Callable[[], NodeGone | None]  # why the cell cannot go on, None while it can
# the executive's feedback after a watched motion (kalm_cell.executive.core.ObjectWatch.summary)
WATCHED = re.compile(r"watched: (?P<detections>\d+) re-detections \((?P<usable>\d+) usable\)"
                     r"(, (?P<checks>\d+) placement checks)? in "
                     r"(?P<seconds>[\d.]+) s(, (contact|no tool position) at [\d.]+ s)?")


@dataclass
class TrialRecord:
    seed: int
    success: bool  # the simulator's task check (or the executive's result without a simulator)
    executive_success: bool
    reason: str  # never empty: the failed stage and why, the task's success condition and by how much it was missed
    stage_times: list[float] = field(default_factory=list)  # detect, sample, feasibility, motion
    seconds: float = 0.0
    perturbation: dict | None = None  # the object's nudge during the trial (`Nudger`): stage, offset, when
    replans: list[str] = field(default_factory=list)  # why the executive sampled and planned again (stage `replan`)
    watched: list[dict] = field(default_factory=list)  # per watched motion: stage, re-detections, usable, seconds


@dataclass(frozen=True)
class Perturb:
    """When to nudge the object in a trial: `delay` s after the executive reports `stage` started (approach:
    during the approach; execute: just before contact, the approach having ended at the pre-contact pose)."""

    stage: str = "approach"
    delay: float = 0.5


class Nudger:
    """A RunSkill feedback callback that nudges the object once, `perturb.delay` s after `perturb.stage` starts,
    from its own thread (a feedback callback must not block); other feedback goes on to `then`."""

    def __init__(self, cell: CellClient, perturb: Perturb, seed: int,
                 then: Callable[[object], None] | None = None) -> None:
        self.cell, self.perturb, self.seed, self.then = cell, perturb, seed, then
        self._thread: threading.Thread | None = None
        self._applied: dict | None = None
        self._started = time.monotonic()

    def __call__(self, feedback) -> None:
        if feedback.stage == self.perturb.stage and feedback.detail == "started" and self._thread is None:
            self._thread = threading.Thread(target=self._nudge, name="kalm-nudge", daemon=True)
            self._thread.start()
        if self.then is not None:
            self.then(feedback)

    def _nudge(self) -> None:
        time.sleep(self.perturb.delay)
        at = time.monotonic() - self._started
        try:
            self._applied = {**self.cell.perturb(self.seed), "after_s": round(at, 2)}
        except CliError as exc:
            self._applied = {"error": str(exc), "after_s": round(at, 2)}

    def record(self) -> dict:
        """What was done: the stage, and the offset with when (s into the trial), an error, or "not reached"."""
        if self._thread is not None:
            self._thread.join(timeout=15.0)
        applied = self._applied if self._thread is not None else {"error": "the trial never reached the stage"}
        return {"stage": self.perturb.stage, "delay_s": self.perturb.delay, **(applied or {"error": "no answer"})}


class CellClient:
    """`views`: also follow the executive's markers and the tool pose (what `kalm run`'s report draws)."""

    def __init__(self, name: str = "kalm_cli", namespace: str = "", views: bool = True) -> None:
        import rclpy
        from rclpy.executors import MultiThreadedExecutor

        from kalm_msgs.action import Distill, RunSkill
        from kalm_msgs.msg import TaskState
        from kalm_msgs.srv import DetectKeypoints, PerturbObject, ResetCell

        self._context = rclpy.Context()
        rclpy.init(context=self._context)
        self.node = rclpy.create_node(name, namespace=namespace, context=self._context)
        self._executor = MultiThreadedExecutor(num_threads=2, context=self._context)
        self._executor.add_node(self.node)
        self._spinner = SpinThread(self._executor, "kalm-cli-spin").start()
        self.run_skill_client = ActionClient(self.node, RunSkill, graph_names.RUN_SKILL)
        self.distill_client = ActionClient(self.node, Distill, graph_names.DISTILL)
        self.reset_client = self.node.create_client(ResetCell, graph_names.SIM_RESET)
        self.perturb_client = self.node.create_client(PerturbObject, graph_names.SIM_PERTURB)
        self.detect_client = self.node.create_client(DetectKeypoints, graph_names.DETECT_KEYPOINTS)
        self._task_state = None
        self.node.create_subscription(TaskState, graph_names.SIM_TASK_STATE, self._on_task_state, 10)
        self.watch = GraphWatch(self.node)
        self._servers: dict[str, Server] = {}  # the last server seen of each of CELL_NAMES
        self.markers = None  # latest kalm/executive/markers (keypoints, candidates, chosen)
        self.tool_path: list[tuple[float, float, float]] = []  # tool positions during the last trial
        if views:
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
                  fault: FaultCheck = lambda: None, answer: dict[str, object] | None = None):
        """The goal's handle once accepted, sent from a worker thread so that `fault` is watched meanwhile (and
        a Ctrl-C can end the wait: `answer` then gets the handle, or the error, when the send ends)."""
        answer = {} if answer is None else answer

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

    def _run_goal(self, client: ActionClient, goal, what: str, timeout: float,
                  on_feedback: Callable[[object], None] | None = None, fault: FaultCheck = lambda: None):
        """The goal's result (the action's Result message), cancelling the goal if the wait ends early: Ctrl-C
        (`GoalCancelled`), no result within `timeout` s (CliError), `fault()` (its NodeGone)."""
        answer: dict[str, object] = {}
        try:
            handle = self._accepted(client, goal, what, on_feedback, fault, answer)
        except KeyboardInterrupt:  # the goal may be accepted meanwhile: cancel it once its handle comes
            deadline = time.monotonic() + CANCEL_TIMEOUT
            while "handle" not in answer and "error" not in answer and time.monotonic() < deadline:
                time.sleep(POLL)
            handle = answer.get("handle")
            raise GoalCancelled(self.cancel(handle, what) if handle is not None else
                                f"{what}: interrupted before the server accepted the goal") from None
        result = handle.get_result_async()
        try:
            return self._wait(result, timeout, what, fault).result
        except KeyboardInterrupt:
            raise GoalCancelled(self.cancel(handle, what, result)) from None
        except NodeGone:
            handle.cancel_goal_async()  # the server, if it is still there, stops (the executive: the arm)
            raise
        except CliError as exc:  # no result in time: the goal is given up on, so it must not run on
            raise CliError(f"{exc}; {self.cancel(handle, what, result)}") from None

    def cancel(self, handle, what: str, result=None, timeout: float = CANCEL_TIMEOUT) -> str:
        """Cancel an accepted goal and wait (at most `timeout` s for the answer, as long again for the goal's
        result); what the server said, in one line."""
        from action_msgs.msg import GoalStatus
        from action_msgs.srv import CancelGoal

        answer = handle.cancel_goal_async()
        if not wait_for(answer.done, timeout, period=POLL):
            return f"{what}: the server did not answer the cancel within {timeout:.0f} s (the goal may still run)"
        response = answer.result()
        if response.return_code != CancelGoal.Response.ERROR_NONE or not response.goals_canceling:
            codes = {CancelGoal.Response.ERROR_REJECTED: "rejected",
                     CancelGoal.Response.ERROR_UNKNOWN_GOAL_ID: "unknown goal",
                     CancelGoal.Response.ERROR_GOAL_TERMINATED: "the goal had already ended"}
            return f"{what}: the server refused the cancel ({codes.get(response.return_code, response.return_code)})"
        result = result if result is not None else handle.get_result_async()
        if not wait_for(result.done, timeout, period=POLL):
            return f"{what}: cancel accepted; no result within {timeout:.0f} s (the goal is still stopping)"
        ended = result.result()
        states = {GoalStatus.STATUS_CANCELED: "cancelled", GoalStatus.STATUS_SUCCEEDED: "succeeded before the cancel",
                  GoalStatus.STATUS_ABORTED: "aborted"}
        said = getattr(ended.result, "reason", "") or getattr(ended.result, "message", "")
        return f"{what}: goal {states.get(ended.status, f'ended with status {ended.status}')}" + \
            (f" ({said})" if said else "")

    def wait_for_action(self, client: ActionClient, action: str, timeout: float, start: str) -> None:
        """Until `client`'s server is up; a CliError naming the action and the command `start` that serves it."""
        if not client.wait_for_server(timeout_sec=timeout):
            raise CliError(f"action {action} has no server (waited {timeout:.0f} s): start it with "
                           f"`{start}`{self._namespace_argument()}")

    def _namespace_argument(self) -> str:
        namespace = self.node.get_namespace().strip("/")
        return f" (and namespace:={namespace})" if namespace else ""

    def run_skill(self, skill: str = "", trials: int = 1, dry_run: bool = False, timeout: float = 600.0,
                  on_feedback: Callable[[object], None] | None = None, server_wait: float = SERVER_WAIT):
        """kalm/run_skill's result (RunSkill.Result) for `trials` trials of `skill` ("" = the loaded skill),
        as `ros2 action send_goal /kalm/run_skill ...` gives it; no simulator needed (a real cell runs it too)."""
        from kalm_msgs.action import RunSkill

        action = self.name(graph_names.RUN_SKILL)
        self.wait_for_action(self.run_skill_client, action, server_wait, START_CELL)
        goal = RunSkill.Goal(skill=skill, trials=max(1, trials), dry_run=dry_run)
        return self._run_goal(self.run_skill_client, goal, action, timeout, on_feedback, self.fault_check())

    def detect(self, skill: str = "", timeout: float = 60.0, server_wait: float = SERVER_WAIT):
        """kalm/detect_keypoints's answer (DetectKeypoints.Response) for the perception node's latest frame."""
        from kalm_msgs.srv import DetectKeypoints

        service = self.name(graph_names.DETECT_KEYPOINTS)
        if not self.detect_client.wait_for_service(timeout_sec=server_wait):
            raise CliError(f"service {service} has no server (waited {server_wait:.0f} s): start the cell with "
                           f"`{START_CELL}`{self._namespace_argument()}")
        response = call_with_resend(self.detect_client, DetectKeypoints.Request(skill=skill, use_latest=True),
                                    timeout, resend_after=max(timeout / 3, 1.0))
        if response is None:
            raise CliError(f"{service}: no answer within {timeout:.0f} s")
        return response

    def running_cell(self, names=CELL_NAMES, discovery: float = DISCOVERY,
                     partial: float = PARTIAL_DISCOVERY) -> dict[str, Server]:
        """{graph name: its server} for the `names` (CELL_NAMES: (name, is an action)) served in this client's
        namespace: once all are found, else after `discovery` s with none found (a new client's view of the graph
        fills in over that time), or `partial` s with some (on loaded cores a cell's nodes are discovered one by
        one: part of one seen early is not yet part of a cell)."""
        started = time.monotonic()
        while True:
            found = {name: server for name, action in names
                     if (server := self.watch.server(self.name(name), action)) is not None}
            if len(found) == len(names) or time.monotonic() - started >= (partial if found else discovery):
                return found
            time.sleep(0.1)

    def parameter(self, node: str, name: str, timeout: float = 5.0):
        """Parameter `name` of `node` (fully qualified) as a Python value, None when the node does not answer or
        has no such parameter."""
        from rcl_interfaces.msg import ParameterType
        from rcl_interfaces.srv import GetParameters
        from rclpy.parameter import parameter_value_to_python

        client = self.node.create_client(GetParameters, f"{node}/get_parameters")
        try:
            if not client.wait_for_service(timeout_sec=timeout):
                return None
            response = call_with_resend(client, GetParameters.Request(names=[name]), timeout,
                                        resend_after=timeout / 3)
            if response is None or not response.values or response.values[0].type == ParameterType.PARAMETER_NOT_SET:
                return None
            return parameter_value_to_python(response.values[0])
        finally:
            self.node.destroy_client(client)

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

    def perturb(self, nudge_seed: int, timeout: float = 10.0) -> dict:
        """Nudge the sim cell's object by the random perturbation of `nudge_seed` (5-10 cm, 10-30 deg); what the
        bridge applied: dx, dy (m), dyaw_deg."""
        from kalm_msgs.srv import PerturbObject

        name = self.name(graph_names.SIM_PERTURB)
        response = call_with_resend(self.perturb_client, PerturbObject.Request(random=True, seed=nudge_seed), timeout,
                                    resend_after=timeout / 2)
        if response is None:
            raise CliError(f"{name}: no answer within {timeout:.0f} s (is the sim bridge running?)")
        if not response.success:
            raise CliError(f"{name}: {response.message}")
        return {"dx": round(response.dx, 4), "dy": round(response.dy, 4),
                "dyaw_deg": round(math.degrees(response.dyaw), 2)}

    def run_trial(self, skill: str, seed: int, dry_run: bool = False, timeout: float = 300.0,
                  on_feedback: Callable[[object], None] | None = None, also: FaultCheck | None = None,
                  perturb: Perturb | None = None) -> TrialRecord:
        """One trial through kalm/run_skill. A `NodeGone` (after cancelling the goal) as soon as a node serving
        the cell leaves the graph or `also()` says why the cell cannot go on. `perturb`: nudge the object once
        during the trial (`Nudger`; the nudge's seed is the trial's), recorded in the record."""
        from kalm_msgs.action import RunSkill

        started = time.monotonic()
        self.tool_path = []
        goal = RunSkill.Goal(skill=skill, trials=1, dry_run=dry_run)
        action = self.name(graph_names.RUN_SKILL)
        fault = self.fault_check(also)
        replans: list[str] = []
        watched: list[dict] = []

        def feedback(message) -> None:
            if message.stage == "replan":
                replans.append(message.detail)
            elif (watch := WATCHED.fullmatch(message.detail)) is not None:
                watched.append({"stage": message.stage, "detections": int(watch["detections"]),
                                "usable": int(watch["usable"]), "checks": int(watch["checks"] or 0),
                                "seconds": float(watch["seconds"])})
            if on_feedback is not None:
                on_feedback(message)

        nudger = Nudger(self, perturb, seed, feedback) if perturb is not None else None
        result = self._run_goal(self.run_skill_client, goal, action, timeout, nudger or feedback, fault)
        lost = lost_node_in(result.reason)
        if lost is not None:  # the executive saw the node leave before this client's graph did
            raise NodeGone(result.reason, node=lost)
        state = self._task_state
        simulated = state is not None and state.seed == seed
        success = bool(state.success) if simulated and not dry_run else bool(result.success)
        from kalm_cell.report import trial_reason  # never empty; a missed success condition says by how much

        reason = trial_reason(bool(result.success), result.reason, state.summary if simulated and not dry_run else None,
                              success)
        return TrialRecord(seed=seed, success=success, executive_success=bool(result.success), reason=reason,
                           stage_times=list(result.stage_times), seconds=time.monotonic() - started,
                           perturbation=nudger.record() if nudger is not None else None, replans=replans,
                           watched=watched)

    def distill(self, goal, timeout: float = 1800.0, on_feedback: Callable[[object], None] | None = None,
                server_wait: float = 60.0):
        """kalm/distill's result (Distill.Result) for `goal` (kalm_msgs/action/Distill.Goal; paths as the distill
        node sees them)."""
        action = self.name(graph_names.DISTILL)
        self.wait_for_action(self.distill_client, action, server_wait, START_DISTILL)
        return self._run_goal(self.distill_client, goal, action, timeout, on_feedback)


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
