"""kalm_planner node: serves kalm_msgs/srv/CheckFeasibility on kalm/check_feasibility.

It decodes the request with kalm_msgs_py, asks `kalm_planner.feasibility.FeasibilityChecker` for the first
feasible candidate, encodes the approach and execution trajectories, and publishes the chosen approach and
execution tool paths as a visualization_msgs/MarkerArray on kalm/planner/markers (transient local, for a late
RViz).
Requests are served one at a time (the node's default mutually exclusive callback group). Every request is
planned with OMPL seeded by `planning_seed` (logged with each answer), so a request replays alike; the bridges'
limits the answers must pass (`max_tool_speed`, `velocity_fraction`) are parameters of the same names as the
Franka bridge's, and are to be set alike.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
from geometry_msgs.msg import Point
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from kalm_msgs.srv import CheckFeasibility
from kalm_msgs_py.camera import camera_info_to_intrinsics
from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.image import depth_to_metres
from kalm_msgs_py.joints import joint_state_to_data
from kalm_msgs_py.kalm_types import msg_to_candidate
from kalm_msgs_py.poses import pose_to_matrix
from kalm_msgs_py.trajectory import JointTrajectoryData, data_to_joint_trajectory
from kalm_planner.collision import Box
from kalm_planner.description import FrankaDescription, load_franka
from kalm_planner.feasibility import (
    MAX_TIME_LIMIT,
    TABLE_CENTER,
    TABLE_SIZE,
    FeasibilityChecker,
    FeasibilityResult,
    FeasibilitySettings,
    InvalidRequestError,
    Reason,
    check_time_limit,
)
from kalm_planner.planning import PlannerSettings, check_seed
from kalm_planner.safety import SafetySettings
from kalm_planner.scene import SceneSettings
from kalm_planner.timing import TimedPath, TimingSettings
from kalm_planner.workspace import workspace_parameters
from kalm_runtime import graph_names
from kalm_runtime.node_runtime import declare, run_node

MARKER_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _color(r: float, g: float, b: float, a: float = 1.0) -> ColorRGBA:
    return ColorRGBA(r=r, g=g, b=b, a=a)


def obstacle_boxes(numbers: np.ndarray) -> list[Box]:
    """The `obstacle_boxes` parameter as boxes: 6 numbers each ([0.0]: none)."""
    if numbers.size <= 1:
        return []
    if numbers.size % 6:
        raise ValueError(f"parameter obstacle_boxes: {numbers.size} numbers is not a multiple of 6")
    return [Box(f"obstacle{i}", row[:3], row[3:]) for i, row in enumerate(numbers.reshape(-1, 6))]


def _time_limit(p: Callable[..., Any], name: str, default: float, description: str) -> float:
    """A time-limit parameter, refused at start-up (one line naming it) unless finite and in range."""
    return check_time_limit(f"parameter {name}", p(name, default, f"{description}; in (0, {MAX_TIME_LIMIT:g}]"))


class PlannerNode(Node):
    def __init__(self) -> None:
        super().__init__("kalm_planner")
        p = partial(declare, self)
        variant = p("robot_variant", "fr3", "Franka variant whose joint limits apply: 'fr3' or 'panda'")
        joint_names = p("joint_names", [""], "the 7 arm joint names on joint_states, joint1..joint7 ([''] = the "
                                             "variant's defaults: fr3_joint1..7 / panda_joint1..7)")
        self.base_frame = p("base_frame", graph_names.BASE_FRAME,
                            "robot base frame: frame of the candidates' poses and of camera_pose; candidates in "
                            "another frame are rejected")
        self.description = FrankaDescription(variant=variant, joint_names=tuple(n for n in joint_names if n))
        self.franka = load_franka(self.description)
        self.checker = FeasibilityChecker(self.franka, self._settings(p))
        self.markers = self.create_publisher(MarkerArray, graph_names.PLANNER_MARKERS, MARKER_QOS)
        service = self.create_service(CheckFeasibility, graph_names.CHECK_FEASIBILITY, self._serve)
        self.get_logger().info(f"serving {service.srv_name}: {self.description.variant}, joints "
                               f"{list(self.description.joint_names)}, frame '{self.base_frame}'")

    @staticmethod
    def _settings(p: Callable[..., Any]) -> FeasibilitySettings:
        """The checker's settings from the node's parameters (`p`: declare on this node)."""
        # Checked here, before PlannerSettings, so that a bad value is refused under its parameter's name.
        seed = p("planning_seed", PlannerSettings.seed, "OMPL's seed, the same for every request (so that a request "
                                                        "replays alike; logged with each answer), in [1, 2^32 - 1]")
        planner = PlannerSettings(time_limit=_time_limit(p, "planning_time_limit", 0.2,
                                                         "seconds of RRT-Connect per candidate when the request "
                                                         "gives 0"),
                                  seed=check_seed("parameter planning_seed", seed))
        request_time_limit = _time_limit(p, "request_time_limit", 1.0,
                                         "seconds for all candidates of one request; later candidates are not "
                                         "planned")
        approach_padding = p("approach_padding", 0.01,
                             "metres of clearance the approach keeps from the table, boxes and the depth scene")
        escape = p("start_escape_distance", FeasibilitySettings.start_escape_distance,
                   "a start inside approach_padding (but collision-free) plans out with the padding relaxed until "
                   "no joint frame nor the tool moved farther than this (m)")
        # what the bridges accept: set these as the bridges' parameters of the same names are set
        bridge = SafetySettings(
            max_tool_speed=p("max_tool_speed", SafetySettings.max_tool_speed,
                             "m/s cap on the tool frame (the bridges' max_tool_speed)"),
            velocity_fraction=p("velocity_fraction", SafetySettings.velocity_fraction,
                                "fraction of the joint velocity limits the bridges allow (their velocity_fraction)"))
        scene = SceneSettings(
            keypoint_margin=p("keypoint_margin", 0.08,
                              "radius (m) around each keypoint removed from the scene for the approach check"),
            robot_margin=p("robot_margin", SceneSettings.robot_margin,
                           "points this close (m) to the robot at its start state are the robot, not obstacles"),
            resolution=p("scene_resolution", 0.02, "octree leaf size (m) of the depth scene"),
            pixel_stride=p("pixel_stride", 2, "use every n-th depth row and column"))
        timing = TimingSettings(
            velocity_scale=p("velocity_scale", 0.5, "fraction of the joint velocity limits the trajectories use"),
            acceleration_scale=p("acceleration_scale", 0.5,
                                 "fraction of the joint acceleration limits the trajectories use"))
        workspace = workspace_parameters(p)
        table = Box("table", np.array(p("table_center", list(TABLE_CENTER),
                                        "centre (m, base frame) of the table box the robot stands on"), dtype=float),
                    np.array(p("table_size", list(TABLE_SIZE), "edge lengths (m) of the table box"), dtype=float),
                    support=True)
        extra = np.asarray(p("obstacle_boxes", [0.0], "extra fixed boxes, 6 numbers each: centre x y z, size x y z "
                                                       "([0.0] = none)"), dtype=float)
        return FeasibilitySettings(planner=planner, timing=timing, scene=scene, boxes=(table, *obstacle_boxes(extra)),
                                   workspace=workspace, safety=bridge, approach_padding=approach_padding,
                                   start_escape_distance=escape, request_time_limit=request_time_limit)

    def _serve(self, request: Any, response: Any) -> Any:
        count = len(request.candidates.candidates)
        started = time.perf_counter()
        try:
            q_start = self._start_state(request)
            keypoints = self.checker.keypoints([[p.x, p.y, p.z] for p in request.keypoint_positions])
            scene = self._scene(request, q_start, keypoints)
            scened = time.perf_counter()
            candidates = self._candidates(request)
            decoded = time.perf_counter()
            result = self.checker.check(candidates, q_start, scene, request.planning_time_limit)
        except (MessageFormatError, InvalidRequestError, ValueError) as exc:
            self.get_logger().warning(f"invalid request: {exc}")
            return self._invalid(response, count, str(exc))
        self._fill(response, result)
        stages = {"scene": scened - started, "decode": decoded - scened, **result.seconds,
                  "served": time.perf_counter() - started}
        self.get_logger().info(f"{result.message} (seed {result.seed}; ms: "
                               + ", ".join(f"{name} {seconds * 1e3:.0f}" for name, seconds in stages.items()) + ")")
        if result.success:
            self._publish_markers(result)
        return response

    def _start_state(self, request: Any) -> np.ndarray:
        state = joint_state_to_data(request.start_state, "start_state")
        return self.description.arm_positions(state.names, state.position, "start_state")

    def _check_frame(self, frame_id: str, field: str) -> None:
        if frame_id and frame_id != self.base_frame:
            raise InvalidRequestError(f"{field}: frame '{frame_id}' is not the base frame '{self.base_frame}' "
                                      "(the planner does not transform; express poses in the base frame)")

    def _candidates(self, request: Any) -> list:
        self._check_frame(request.candidates.header.frame_id, "candidates.header.frame_id")
        decoded: list = []
        for index, message in enumerate(request.candidates.candidates):
            field = f"candidates[{index}]"
            try:
                self._check_frame(message.header.frame_id, f"{field}.header.frame_id")
                decoded.append(msg_to_candidate(message, field))
            except (MessageFormatError, InvalidRequestError) as exc:
                decoded.append(exc)
        return decoded

    def _scene(self, request: Any, q_start: np.ndarray, keypoints: np.ndarray) -> np.ndarray | None:
        depth = request.depth
        if depth.width == 0 and depth.height == 0 and len(depth.data) == 0:
            return None  # no depth given: boxes only
        depth_m = depth_to_metres(depth, "depth")
        intrinsics = camera_info_to_intrinsics(request.camera_info, "camera_info")
        if (intrinsics.width, intrinsics.height) != (depth_m.shape[1], depth_m.shape[0]):
            raise InvalidRequestError(f"depth is {depth_m.shape[1]}x{depth_m.shape[0]} but camera_info says "
                                      f"{intrinsics.width}x{intrinsics.height}")
        camera_pose = pose_to_matrix(request.camera_pose, "camera_pose")
        return self.checker.scene_points(depth_m, intrinsics, camera_pose, q_start, keypoints)

    def _trajectory(self, timed: TimedPath) -> Any:
        data = JointTrajectoryData(self.description.joint_names, timed.positions, timed.times, timed.velocities,
                                   timed.accelerations)
        return data_to_joint_trajectory(data, frame_id=self.base_frame)

    def _fill(self, response: Any, result: FeasibilityResult) -> None:
        response.success = result.success
        response.message = result.message
        response.chosen_index = result.chosen_index
        response.rejection_codes = [int(v.reason) for v in result.verdicts]
        response.rejection_reasons = [v.message for v in result.verdicts]
        if result.success:
            response.approach = self._trajectory(result.approach)
            response.execution = self._trajectory(result.execution)
            response.execution_gripper = np.asarray(result.execution_gripper, dtype=np.float32).tolist()

    @staticmethod
    def _invalid(response: Any, count: int, message: str) -> Any:
        response.success = False
        response.message = message
        response.chosen_index = -1
        response.rejection_codes = [int(Reason.INVALID_INPUT)] * count
        response.rejection_reasons = [message] * count
        return response

    def _publish_markers(self, result: FeasibilityResult) -> None:
        stamp = self.get_clock().now().to_msg()
        markers = MarkerArray(markers=[Marker(action=Marker.DELETEALL)])
        paths = (("approach", result.approach, _color(0.1, 0.6, 1.0)),
                 ("execution", result.execution, _color(1.0, 0.5, 0.0)))
        for marker_id, (name, timed, color) in enumerate(paths):
            positions = self.franka.tool_positions(timed.positions)
            marker = Marker(type=Marker.LINE_STRIP, action=Marker.ADD, ns=f"kalm_planner/{name}", id=marker_id,
                            color=color, points=[Point(x=float(x), y=float(y), z=float(z)) for x, y, z in positions])
            marker.header.frame_id, marker.header.stamp = self.base_frame, stamp
            marker.scale.x = 0.005
            marker.pose.orientation.w = 1.0
            markers.markers.append(marker)
        self.markers.publish(markers)


def main() -> int:
    return run_node(PlannerNode)


if __name__ == "__main__":
    raise SystemExit(main())
