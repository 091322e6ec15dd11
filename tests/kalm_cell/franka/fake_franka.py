"""A stand-in for franka_ros2 (Jazzy, v3.4.0 names) in another process: arm controller, gripper, error recovery.

Run: `python -m tests.kalm_cell.franka.fake_franka RECORD.jsonl`. Every goal it receives (and every cancel) is
appended to RECORD.jsonl so tests can check exactly what the bridge sent. The controller interpolates the
trajectory in real time, publishes /joint_states at 100 Hz, aborts the running goal when a new one arrives
(preemption, as joint_trajectory_controller does), and stops where it is on cancel (a gripper action too). Every
record carries its wall-clock time `t`. Like joint_trajectory_controller with allow_nonzero_velocity_at_trajectory_end:
false (its default) the controller rejects a trajectory whose last point has non-zero velocities. Services under ~/
switch behaviours: reject_goals, stall (accept but never move), publish_joint_states, slow_gripper (a gripper action
takes 5 s instead of 0.1 s), reflex (the next arm goal aborts after REFLEX_AFTER s of motion, as franka_hardware's
deactivation on a reflex aborts it, and the robot is in error: arm goals are rejected until an ErrorRecovery
succeeds), recovery_fails (ErrorRecovery aborts). The deactivated controllers' re-activation is not modelled: a
successful ErrorRecovery makes the arm take goals again.
"""

from __future__ import annotations

import json
import sys
import threading
import time

import numpy as np
from control_msgs.action import FollowJointTrajectory
from franka_msgs.action import ErrorRecovery, Grasp, Homing, Move
from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

from kalm_msgs_py.trajectory import joint_trajectory_to_data
from kalm_planner.description import FR3_JOINT_NAMES, READY_POSE
from kalm_runtime.node_runtime import run_node

RATE = 100.0
REFLEX_AFTER = 0.2  # s of motion before a `reflex` aborts the goal
REFLEX_ERROR = "Current goal cancelled during deactivate transition."  # joint_trajectory_controller's on_deactivate
GRIPPER_ACTIONS = {"move": Move, "grasp": Grasp, "homing": Homing}


class FakeFranka(Node):
    def __init__(self, record_path: str) -> None:
        super().__init__("fake_franka")
        self.record_path = record_path
        self.q = READY_POSE.copy()
        self.width = 0.08
        self.flags = {"reject_goals": False, "stall": False, "publish_joint_states": True, "slow_gripper": False,
                      "reflex": False, "recovery_fails": False}
        self.robot_error = False  # after a reflex, until an ErrorRecovery succeeds
        self.lock = threading.Lock()
        self.generation = 0
        group = ReentrantCallbackGroup()
        self.joints = self.create_publisher(JointState, "/joint_states", 10)
        self.create_timer(1.0 / RATE, self._publish_state, callback_group=group)
        for flag in self.flags:
            self.create_service(SetBool, f"~/{flag}", self._setter(flag), callback_group=group)
        ActionServer(self, FollowJointTrajectory, "/fr3_arm_controller/follow_joint_trajectory",
                     execute_callback=self._follow, goal_callback=self._accept_arm,
                     cancel_callback=self._cancel, callback_group=group)
        for kind, action in GRIPPER_ACTIONS.items():
            ActionServer(self, action, f"/franka_gripper/{kind}", execute_callback=self._gripper(kind),
                         cancel_callback=self._cancel_gripper(kind), callback_group=group)
        ActionServer(self, ErrorRecovery, "/action_server/error_recovery", execute_callback=self._recover,
                     callback_group=group)

    def _record(self, entry: dict) -> None:
        """Appends `entry` with its wall-clock time `t` (time.time(): comparable across processes on one host)."""
        with open(self.record_path, "a") as record:
            record.write(json.dumps({**entry, "t": time.time()}) + "\n")

    def _setter(self, flag: str):
        def set_flag(request: SetBool.Request, response: SetBool.Response):
            self.flags[flag] = request.data
            response.success = True
            return response
        return set_flag

    def _publish_state(self) -> None:
        if not self.flags["publish_joint_states"]:
            return
        with self.lock:
            positions = list(self.q) + [self.width / 2]
        msg = JointState(name=list(FR3_JOINT_NAMES) + ["fr3_finger_joint1"], position=positions)
        msg.header.stamp = self.get_clock().now().to_msg()
        self.joints.publish(msg)

    def _accept_arm(self, goal) -> GoalResponse:
        names = list(goal.trajectory.joint_names)
        points = goal.trajectory.points
        reason = ("reject_goals" if self.flags["reject_goals"] else
                  "joint names" if sorted(names) != sorted(FR3_JOINT_NAMES) else
                  "robot in error (controller inactive)" if self.robot_error else
                  "non-zero velocity at trajectory end" if points and any(
                      abs(v) > np.finfo(np.float32).eps for v in points[-1].velocities) else None)
        if reason is not None:
            self._record({"kind": "rejected", "joint_names": names, "reason": reason})
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _recover(self, goal_handle):
        """franka_hardware's ~/error_recovery: succeeds (clearing the robot's error) unless `recovery_fails`."""
        failed = self.flags["recovery_fails"]
        self._record({"kind": "error_recovery", "succeeded": not failed})
        if failed:
            goal_handle.abort()
        else:
            self.robot_error = False
            goal_handle.succeed()
        return ErrorRecovery.Result()

    def _cancel(self, _handle) -> CancelResponse:
        self._record({"kind": "cancel"})
        return CancelResponse.ACCEPT

    def _cancel_gripper(self, kind: str):
        def cancel(_handle) -> CancelResponse:
            self._record({"kind": "cancel", "action": kind})
            return CancelResponse.ACCEPT
        return cancel

    def _follow(self, goal_handle):
        data = joint_trajectory_to_data(goal_handle.request.trajectory)
        order = [list(data.names).index(n) for n in FR3_JOINT_NAMES]
        positions = data.positions[:, order]
        self._record({"kind": "trajectory", "joint_names": list(data.names), "positions": data.positions.tolist(),
                      "times": data.times.tolist(),
                      "velocities": None if data.velocities is None else data.velocities.tolist(),
                      "accelerations": None if data.accelerations is None else data.accelerations.tolist()})
        with self.lock:
            self.generation += 1
            mine = self.generation
        result = FollowJointTrajectory.Result()
        start = time.monotonic()
        while True:
            t = time.monotonic() - start
            if goal_handle.is_cancel_requested:
                goal_handle.canceled()
                return result
            if self.generation != mine:  # a newer goal took over
                result.error_code = FollowJointTrajectory.Result.INVALID_GOAL
                result.error_string = "preempted by a newer trajectory"
                goal_handle.abort()
                return result
            if self.flags["reflex"] and t >= REFLEX_AFTER:
                self.flags["reflex"], self.robot_error = False, True
                result.error_code = FollowJointTrajectory.Result.INVALID_GOAL
                result.error_string = REFLEX_ERROR
                goal_handle.abort()
                return result
            if not self.flags["stall"]:
                target = np.array([np.interp(t, data.times, positions[:, j]) for j in range(7)])
                with self.lock:
                    self.q = target
                feedback = FollowJointTrajectory.Feedback(joint_names=list(FR3_JOINT_NAMES))
                feedback.desired.positions = target.tolist()
                feedback.desired.time_from_start.sec = int(t)
                feedback.desired.time_from_start.nanosec = int((t % 1) * 1e9)
                goal_handle.publish_feedback(feedback)
                if t >= data.times[-1]:
                    goal_handle.succeed()
                    return result
            time.sleep(1.0 / RATE)

    def _gripper(self, kind: str):
        def execute(goal_handle):
            request = goal_handle.request
            entry = {"kind": kind}
            if kind != "homing":
                entry.update(width=request.width, speed=request.speed)
            if kind == "grasp":
                entry.update(force=request.force, inner=request.epsilon.inner, outer=request.epsilon.outer)
            self._record(entry)
            action = GRIPPER_ACTIONS[kind]
            goal_handle.publish_feedback(action.Feedback(current_width=self.width))
            deadline = time.monotonic() + (5.0 if self.flags["slow_gripper"] else 0.1)
            while time.monotonic() < deadline:
                if goal_handle.is_cancel_requested:
                    goal_handle.canceled()
                    return action.Result(success=False)
                time.sleep(0.01)
            with self.lock:
                self.width = 0.08 if kind in ("move", "homing") else 0.02
            goal_handle.succeed()
            return action.Result(success=True)
        return execute


def main() -> int:
    record_path = sys.argv[1]
    return run_node(lambda: FakeFranka(record_path), args=[sys.argv[0], *sys.argv[2:]])


if __name__ == "__main__":
    raise SystemExit(main())
