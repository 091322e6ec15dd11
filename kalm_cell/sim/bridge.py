"""The sim bridge's core: a SimCell stepped on one thread, with outputs due at fixed simulation-time rates.

`SimBridge.tick()` advances the physics by one control period (default 10 ms) and returns what is due:
joint state every tick, scene (and optionally wrist) RGBD frames at `camera_rate`, task state at `state_rate`.
All changes to the cell from other threads (reset, trajectory, stop) go through `request()`, which queues a call
for the stepping thread and returns a Future, so the cell is only ever touched from one thread.

`run()` is the loop the node uses: tick, publish, and in real-time mode sleep until the wall clock catches up
with simulation time (as fast as possible otherwise). When publishing is slower than real time the loop drops
nothing and falls behind; `RateMeter` in the outputs says how far.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass, field, replace
from typing import TypeVar

import numpy as np

from kalm_cell.sim.camera import RgbdFrame
from kalm_cell.sim.cell import CellConfig, ExecutionStatus, SimCell, TaskStatus
from kalm_cell.sim.limits import CheckedTrajectory
from kalm_cell.sim.randomization import SceneSample
from kalm_cell.sim.tasks import DEFAULT_TASK

T = TypeVar("T")


@dataclass(frozen=True)
class BridgeConfig:
    task: str = DEFAULT_TASK
    seed: int = 0
    control_period: float = 0.01  # s of simulation per tick (joint states at 1 / control_period)
    camera_rate: float = 30.0  # Hz of simulation time
    state_rate: float = 10.0  # Hz, task state and ground truth
    real_time: bool = True
    wrist_camera: bool = False
    cell: CellConfig = field(default_factory=CellConfig)

    def __post_init__(self) -> None:
        for name in ("control_period", "camera_rate", "state_rate"):
            if not getattr(self, name) > 0:
                raise ValueError(f"BridgeConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class JointSample:
    position: np.ndarray  # arm (7) + fingers (2)
    velocity: np.ndarray
    effort: np.ndarray


@dataclass(frozen=True)
class GroundTruth:
    task: str
    seed: int
    status: TaskStatus
    object_pose: np.ndarray  # 4x4
    keypoints: dict[str, np.ndarray]


@dataclass(frozen=True)
class BridgeOutputs:
    time: float  # simulation time, s
    joints: JointSample
    tool_pose: np.ndarray  # 4x4 kalm_tool in the base frame
    execution: ExecutionStatus
    scene_frame: RgbdFrame | None = None
    wrist_frame: RgbdFrame | None = None
    truth: GroundTruth | None = None


class SimBridge:
    def __init__(self, config: BridgeConfig | None = None):
        self.config = config or BridgeConfig()
        self.cell = SimCell(self.config.task, self.config.cell)
        self.sample: SceneSample = self.cell.reset(self.config.seed)
        self._requests: queue.SimpleQueue[tuple[Callable[[SimCell], object], Future]] = queue.SimpleQueue()
        self._steps_per_tick = max(1, int(round(self.config.control_period / self.cell.timestep)))
        self._next_frame = 0.0
        self._next_state = 0.0
        self._epoch = 0.0  # simulation time of the resets so far: stamps (and /clock) never run backwards

    @property
    def time(self) -> float:
        """Simulation time since start-up, over resets (the cell's own clock restarts at each reset)."""
        return self._epoch + self.cell.time

    # -- called from any thread --------------------------------------------------------------------------------
    def request(self, call: Callable[[SimCell], T]) -> Future[T]:
        """Run `call(cell)` on the stepping thread before its next tick; the Future carries result or error."""
        future: Future[T] = Future()
        self._requests.put((call, future))
        return future

    # -- called on the stepping thread -------------------------------------------------------------------------
    def _serve_requests(self) -> None:
        while True:
            try:
                call, future = self._requests.get_nowait()
            except queue.Empty:
                return
            if not future.set_running_or_notify_cancel():
                continue
            try:
                future.set_result(call(self.cell))
            except BaseException as exc:  # handed to the caller through the future
                future.set_exception(exc)

    def execute(self, names: list[str], positions: np.ndarray, times: np.ndarray, gripper: list[float]
                ) -> Future[tuple[CheckedTrajectory, float]]:
        """Check and start a trajectory on the stepping thread.

        The Future gives (checked trajectory, simulation time it started) or fails with TrajectoryRejected.
        """

        def check_and_start(cell: SimCell) -> tuple[CheckedTrajectory, float]:
            checked = cell.check(names, positions, times, gripper)
            cell.start_trajectory(checked)
            return checked, self.time

        return self.request(check_and_start)

    def reset(self, seed: int, task: str | None = None) -> SceneSample:
        """Reset the cell now (stepping thread only; other threads use `request(lambda c: ...)`)."""
        self._epoch += self.cell.time
        self.sample = self.cell.reset(seed, task)
        self._next_frame = self._next_state = self.time  # the new scene is published at once
        return self.sample

    def tick(self) -> BridgeOutputs:
        self._serve_requests()
        self.cell.step(self._steps_per_tick)
        return self._outputs()

    def _outputs(self) -> BridgeOutputs:
        cell, now = self.cell, self.time
        scene = wrist = truth = None
        if now + 1e-9 >= self._next_frame:  # frames carry the bridge's clock, not the cell's (it restarts)
            scene = replace(cell.render("scene"), stamp=now)
            if self.config.wrist_camera:
                wrist = replace(cell.render("wrist"), stamp=now)
            self._next_frame = max(self._next_frame + 1.0 / self.config.camera_rate, now)
        if now + 1e-9 >= self._next_state:
            truth = GroundTruth(task=cell.task.name, seed=self.sample.seed, status=cell.task_status(),
                                object_pose=cell.object_pose(), keypoints=cell.keypoints())
            self._next_state = max(self._next_state + 1.0 / self.config.state_rate, now)
        joints = JointSample(position=np.concatenate([cell.arm_positions(), cell.finger_positions()]),
                             velocity=np.concatenate([cell.arm_velocities(), np.zeros(2)]),
                             effort=np.concatenate([cell.arm_efforts(), np.zeros(2)]))
        return BridgeOutputs(time=now, joints=joints, tool_pose=cell.tool_pose(),
                             execution=cell.execution_status(), scene_frame=scene, wrist_frame=wrist, truth=truth)

    def run(self, publish: Callable[[BridgeOutputs], None], stop: threading.Event) -> None:
        """Tick and publish until `stop` is set; paced to the wall clock in real-time mode."""
        wall_start, sim_start = time.monotonic(), self.time
        while not stop.is_set():
            outputs = self.tick()
            publish(outputs)
            if self.config.real_time:
                ahead = (outputs.time - sim_start) - (time.monotonic() - wall_start)
                if ahead > 0:
                    stop.wait(ahead)
        self.cell.close()
