"""The sim bridge node in its own process: the real cell's topics, the ExecuteTrajectory action, reset."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import CameraInfo, Image, JointState

from kalm_msgs.action import ExecuteTrajectory
from kalm_msgs.msg import TaskState
from kalm_msgs.srv import PerturbObject, ResetCell
from kalm_msgs_py.camera import camera_info_to_intrinsics
from kalm_msgs_py.image import color_to_rgb, depth_to_metres
from kalm_msgs_py.joints import joint_state_to_data
from kalm_msgs_py.poses import pose_to_matrix
from kalm_msgs_py.trajectory import data_to_joint_trajectory, make_trajectory
from kalm_planner.description import FR3_JOINT_NAMES
from kalm_runtime.action_client import ActionClient
from kalm_runtime.qos import camera_qos
from kalm_runtime.service_call import call_with_resend
from tests.processes import running
from tests.ros_harness import wait_for

pytestmark = pytest.mark.graph
ROOT = Path(__file__).resolve().parents[3]
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module")
def bridge_process():
    with running([sys.executable, "-c", "from kalm_cell.sim.bridge_node import main; main()", "--ros-args",
                  "-p", "task:=drawer-open", "-p", "seed:=2", "-p", "real_time:=false",
                  "-p", "camera_rate:=5.0",
                  # this test process is the goals' client: a lease beyond a loaded machine's scheduling pauses
                  # (the 0.3 s default is tested in tests/graph/test_liveness.py)
                  "-p", "client_lease:=1.0"]) as process:
        yield process


class Latest:
    def __init__(self) -> None:
        self.messages: dict[str, object] = {}

    def keep(self, topic: str):
        return lambda msg: self.messages.__setitem__(topic, msg)


@pytest.fixture
def latest(ros, bridge_process) -> Latest:
    latest = Latest()
    node = ros.node
    node.create_subscription(JointState, "/joint_states", latest.keep("joints"), 10)
    node.create_subscription(Clock, "/clock", latest.keep("clock"), 10)
    node.create_subscription(Image, "/camera/camera/color/image_raw", latest.keep("color"), camera_qos())
    node.create_subscription(Image, "/camera/camera/aligned_depth_to_color/image_raw", latest.keep("depth"),
                             camera_qos())
    node.create_subscription(CameraInfo, "/camera/camera/color/camera_info", latest.keep("info"),
                             camera_qos("best_effort"))  # a best-effort reader matches the reliable writer
    node.create_subscription(PoseStamped, "/camera/camera/pose", latest.keep("pose"), LATCHED)
    node.create_subscription(TaskState, "/kalm/sim/task_state", latest.keep("task"), 10)
    assert wait_for(lambda: len(latest.messages) == 7, timeout=60), f"got only {sorted(latest.messages)}"
    return latest


def _goal(ros, trajectory, gripper=()) -> ExecuteTrajectory.Result:
    client = ActionClient(ros.node, ExecuteTrajectory, "/kalm/execute_trajectory", heartbeat=True)
    assert client.wait_for_server(timeout_sec=30)
    goal = ExecuteTrajectory.Goal(trajectory=data_to_joint_trajectory(trajectory), gripper=list(gripper))
    handle = client.send_goal_and_wait(goal, 30)
    assert handle is not None, "the sim bridge rejected the trajectory"
    result = handle.get_result_async()
    assert wait_for(result.done, timeout=60)
    return result.result().result  # the client goes with the test node (destroying it while spinning races)


def _arm(latest: Latest) -> np.ndarray:
    return joint_state_to_data(latest.messages["joints"]).positions_for(FR3_JOINT_NAMES)


def test_publishes_the_realsense_and_franka_topics(latest: Latest) -> None:
    joints = joint_state_to_data(latest.messages["joints"])
    assert joints.names == (*FR3_JOINT_NAMES, "fr3_finger_joint1", "fr3_finger_joint2")
    rgb = color_to_rgb(latest.messages["color"])
    depth = depth_to_metres(latest.messages["depth"])
    assert rgb.shape == (480, 640, 3) and depth.shape == (480, 640)
    assert latest.messages["depth"].encoding == "16UC1"
    assert 1.0 < np.nanmedian(depth) < 3.0
    intrinsics = camera_info_to_intrinsics(latest.messages["info"])
    assert (intrinsics.width, intrinsics.height, intrinsics.cx) == (640, 480, 319.5)
    camera = latest.messages["pose"].pose.position
    assert 1.4 < np.linalg.norm([camera.x - 0.76, camera.y, camera.z]) < 2.2  # 1.5-2 m from the object
    assert latest.messages["task"].task == "drawer-open" and latest.messages["task"].seed == 2


def test_executes_a_short_trajectory_and_reports_success(ros, latest: Latest) -> None:
    start = _arm(latest)
    shape = 0.5 - 0.5 * np.cos(np.linspace(0, np.pi, 21))
    q = start + np.outer(shape, [0.25, 0, 0, 0, 0, 0, 0])
    result = _goal(ros, make_trajectory(FR3_JOINT_NAMES, q, np.linspace(0.0, 1.0, 21)), gripper=[0.5] * 21)
    assert result.success, result.message
    assert result.points_executed == 21
    final = joint_state_to_data(result.final_state).positions_for(FR3_JOINT_NAMES)
    assert np.abs(final - q[-1]).max() < 0.02


def test_trajectory_beyond_a_joint_limit_is_rejected_and_nothing_moves(ros, latest: Latest) -> None:
    start = _arm(latest)
    q = np.repeat(start[None], 11, axis=0)
    q[:, 3] += np.linspace(0.0, 3.0, 11)  # joint 4 far past its upper limit
    result = _goal(ros, make_trajectory(FR3_JOINT_NAMES, q, np.linspace(0.0, 20.0, 11)))
    assert not result.success
    assert "joint position at waypoint" in result.message and "fr3_joint4" in result.message
    assert wait_for(lambda: latest.messages["clock"].clock.sec >= 0, timeout=1)
    assert np.abs(_arm(latest) - start).max() < 1e-3


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _table_height_seen(latest: Latest) -> float:
    """Median world height of the depth frame's points, placed with the camera-pose topic: ~0 (the table top)
    only when that pose is the pose the frame was rendered from."""
    from kalm_msgs_py.poses import pose_to_matrix
    from kalm_perception.geometry import backproject

    depth = depth_to_metres(latest.messages["depth"])
    K = camera_info_to_intrinsics(latest.messages["info"]).matrix
    points = backproject(depth, K)[np.isfinite(depth) & (depth > 0)]
    T = pose_to_matrix(latest.messages["pose"].pose)
    return float(np.median(points @ T[:3, :3].T[:, 2] + T[2, 3]))


def test_reset_service_changes_task_and_seed(ros, latest: Latest) -> None:
    client = ros.node.create_client(ResetCell, "/kalm/sim/reset")
    assert client.wait_for_service(timeout_sec=30)
    assert abs(_table_height_seen(latest)) < 0.03
    before, clock_before = latest.messages["pose"], latest.messages["clock"].clock
    answer = call_with_resend(client, ResetCell.Request(task="button-top", seed=3), timeout=60.0, resend_after=20.0)
    assert answer is not None and answer.success, answer
    assert wait_for(lambda: latest.messages["task"].task == "button-top" and latest.messages["task"].seed == 3,
                    timeout=30)
    # The camera moved: its new pose is published with (and stamped like) the first frame rendered from it.
    assert wait_for(lambda: latest.messages["pose"] is not before
                    and _stamp(latest.messages["depth"]) >= _stamp(latest.messages["pose"]), timeout=30)
    assert abs(_table_height_seen(latest)) < 0.03
    clock_after = latest.messages["clock"].clock
    assert (clock_after.sec, clock_after.nanosec) >= (clock_before.sec, clock_before.nanosec)  # never backwards
    # frames carry the same clock (the cell's own restarts at a reset): a frame is at most a camera period old
    assert abs(_stamp(latest.messages["depth"]) - (clock_after.sec + 1e-9 * clock_after.nanosec)) < 1.0
    bad = call_with_resend(client, ResetCell.Request(task="juggle", seed=0), timeout=30.0, resend_after=10.0)
    assert bad is not None and not bad.success and "unknown task 'juggle'" in bad.message


def test_perturb_service_nudges_the_object_during_a_trial(ros, latest: Latest) -> None:
    poses = []
    ros.node.create_subscription(PoseStamped, "/kalm/sim/object_pose", poses.append, 10)
    client = ros.node.create_client(PerturbObject, "/kalm/sim/perturb_object")
    assert client.wait_for_service(timeout_sec=30)
    assert wait_for(lambda: poses, timeout=30)
    before = pose_to_matrix(poses[-1].pose)
    request = PerturbObject.Request(dx=0.05, dy=0.02, dyaw=float(np.radians(15.0)))
    answer = call_with_resend(client, request, timeout=30.0, resend_after=10.0)
    assert answer is not None and answer.success, answer
    moved = pose_to_matrix(answer.object_pose)
    assert np.allclose(moved[:3, 3], before[:3, 3] + [0.05, 0.02, 0.0], atol=1e-3)  # the cell went on meanwhile
    count = len(poses)
    assert wait_for(lambda: len(poses) > count + 2, timeout=30)
    assert np.allclose(pose_to_matrix(poses[-1].pose)[:3, 3], moved[:3, 3], atol=1e-3)  # what the graph sees now
    drawn = call_with_resend(client, PerturbObject.Request(random=True, seed=4), timeout=30.0, resend_after=10.0)
    assert drawn is not None and drawn.success, drawn
    assert 0.05 <= np.hypot(drawn.dx, drawn.dy) <= 0.10 and 10.0 <= abs(np.degrees(drawn.dyaw)) <= 30.0
    bad = call_with_resend(client, PerturbObject.Request(dx=float("nan")), timeout=30.0, resend_after=10.0)
    assert bad is not None and not bad.success and "finite" in bad.message
