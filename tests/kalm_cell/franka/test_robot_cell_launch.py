"""robot_cell.launch.yaml end to end against a fake franka_ros2 and a replayed camera, with a real trained skill.

The camera is a bag of a new scene of the MuJoCo cell replayed on realsense2_camera's topics (its first frame, in a
loop: the arm at rest, the drawer closed); the hand-eye calibration is that scene's camera pose in a YAML file; the
arm is the fake franka_ros2 of fake_franka.py. The skill is distilled and trained here from 4 recorded demos.
Dry run: the skill runs end to end and nothing reaches the controller. Armed: the controller receives exactly the
trajectories the bridge checked (published on ~/planned), split at the gripper step.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

pytest.importorskip("control_msgs.action", reason="run via scripts/run_tests.sh (builds the test-only "
                    "control_msgs / franka_msgs workspace)")

from geometry_msgs.msg import PoseStamped  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import Image  # noqa: E402
from trajectory_msgs.msg import JointTrajectory  # noqa: E402

from kalm_cell.cli import main  # noqa: E402
from kalm_cell.record import CAMERA_POSE  # noqa: E402  (the topic in the recorded bags)
from kalm_msgs.action import RunSkill  # noqa: E402
from kalm_msgs_py.bags import first_message  # noqa: E402
from kalm_msgs_py.poses import pose_to_matrix  # noqa: E402
from kalm_msgs_py.trajectory import joint_trajectory_to_data  # noqa: E402
from kalm_runtime.qos import camera_qos  # noqa: E402
from tests.processes import read_records, start_process, stop_process, wait_for_graph  # noqa: E402
from tests.ros_harness import wait_for  # noqa: E402

pytestmark = pytest.mark.graph

CAMERA_TOPICS = ["/camera/camera/color/image_raw", "/camera/camera/aligned_depth_to_color/image_raw",
                 "/camera/camera/color/camera_info"]
PLANNED = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.fixture(scope="module")
def robot_cell(tmp_path_factory) -> dict[str, Path]:
    from kalm_cell.skill_demos import demo_bags, export_policy_demos

    root = tmp_path_factory.mktemp("robot_cell")
    demos, scene, skill = root / "demos", root / "scene", root / "drawer-open"
    assert main(["record", "--task", "drawer-open", "--demos", "4", "--out", str(demos), "--fixed-camera"]) == 0
    assert main(["record", "--task", "drawer-open", "--demos", "1", "--first-seed", "50", "--out", str(scene),
                 "--fixed-camera", "--rate", "10", "--joint-rate", "10"]) == 0
    assert main(["distill", "--task", "open the drawer", "--demos", str(demos), "--out", str(skill)]) == 0
    export_policy_demos(demo_bags(demos), skill)
    # In its own process, as a user runs it: torch next to Open3D's busy-waiting OpenMP threads in one process
    # trains an order of magnitude slower.
    training = subprocess.run([sys.executable, "-m", "kalm_cell.cli", "train", str(skill), "--steps", "150",
                               "--quiet"], capture_output=True, text=True, timeout=600)
    assert training.returncode == 0, training.stdout + training.stderr
    scene_bag = next(p for p in scene.iterdir() if (p / "metadata.yaml").is_file())
    calibration = root / "hand_eye.yaml"
    calibration.write_text(yaml.safe_dump({"frame_id": "base", "camera_in_base":
                                           pose_to_matrix(first_message(scene_bag, CAMERA_POSE).pose).tolist()}))
    return {"skill": skill, "scene_bag": scene_bag, "calibration": calibration, "root": root}


def _run_skill_once(domain: int, processes: dict, ros, planned: list):
    """Wait for the graph (every node's service: the policy node loads its skill after the executive is up), the
    camera stream and the bridge's latched hand-eye pose (on a loaded machine either may start later than the
    executive), then run drawer-open once through /kalm/run_skill."""
    wait_for_graph(domain, processes, ["/kalm/run_skill/_action/send_goal",
                                       "/kalm/detect_keypoints", "/kalm/sample_trajectories",
                                       "/kalm/check_feasibility",
                                       "/kalm/execute_trajectory/_action/send_goal",
                                       "/fr3_arm_controller/follow_joint_trajectory/_action/send_goal"])
    ros.node.create_subscription(JointTrajectory, "/franka_bridge/planned", planned.append, PLANNED)
    seen: set[str] = set()
    subscriptions = [
        ros.node.create_subscription(Image, CAMERA_TOPICS[0], lambda _m: seen.add("colour"), camera_qos()),
        ros.node.create_subscription(PoseStamped, CAMERA_POSE, lambda _m: seen.add("pose"), PLANNED)]
    assert wait_for(lambda: seen == {"colour", "pose"}, 60), f"camera / bridge pose not publishing (seen: {seen})"
    for subscription in subscriptions:
        ros.node.destroy_subscription(subscription)
    client = ros.action_client(RunSkill, "/kalm/run_skill")
    assert client.wait_for_server(timeout_sec=60), "executive not up"
    handle = client.send_goal_and_wait(RunSkill.Goal(skill="drawer-open", trials=1), 30)
    assert handle is not None, "the executive rejected the goal"
    result_future = handle.get_result_async()
    assert wait_for(result_future.done, 240), "run_skill gave no result"
    result = result_future.result().result
    if result.success:
        wait_for(lambda: len(planned) >= 2, 10)
    return result


def _run_cell(cell: dict[str, Path], armed: bool, domain: int, ros) -> tuple[object, list, list[dict]]:
    """Start fake franka + camera replay + robot_cell.launch.yaml, run the skill once, stop everything."""
    record = cell["root"] / f"franka_{'armed' if armed else 'dry'}.jsonl"
    record.touch()
    processes = {
        "fake_franka": start_process([sys.executable, "-m", "tests.kalm_cell.franka.fake_franka", record], domain),
        "camera": start_process([sys.executable, "-m", "kalm_cell.cli", "replay", cell["scene_bag"], "--loop",
                                 "--duration", "0.05", "--wait", "60", "--topics", *CAMERA_TOPICS], domain),
        "robot_cell": start_process([sys.executable, "-m", "kalm_cell.cli", "launch", "kalm_bringup",
                                     "robot_cell.launch.yaml", f"skill_dir:={cell['skill']}",
                                     f"armed:={str(armed).lower()}",
                                     f"camera_calibration_file:={cell['calibration']}"], domain),
    }
    planned: list = []
    result, failure = None, None
    try:
        result = _run_skill_once(domain, processes, ros, planned)
    except AssertionError as exc:
        failure = exc
    finally:
        outputs = {name: stop_process(p, timeout=20) for name, p in processes.items()}
    logs = (f"\n{outputs['robot_cell'][-6000:]}\ncamera replay:\n{outputs['camera'][-1500:]}\nfake franka:\n"
            f"{outputs['fake_franka'][-1500:]}")
    assert failure is None, f"{failure}{logs}"
    assert result.success, f"{result.reason}{logs}"
    assert len(planned) >= 2, f"the bridge published {len(planned)} planned trajectories"
    return result, planned, read_records(record)


def _segments_rebuild(planned: JointTrajectory, sent: list[dict]) -> bool:
    """The controller segments, joined at their shared points, are the planned trajectory point for point."""
    data = joint_trajectory_to_data(planned)
    positions = [np.array(sent[0]["positions"])] + [np.array(s["positions"])[1:] for s in sent[1:]]
    joined = np.concatenate(positions)
    return joined.shape == data.positions.shape and np.array_equal(joined, data.positions) and \
        all(s["joint_names"] == list(data.names) for s in sent)


def test_dry_run_executes_the_skill_end_to_end_and_sends_no_motion(robot_cell, graph_domain, ros_module):
    result, planned, sent = _run_cell(robot_cell, armed=False, domain=graph_domain, ros=ros_module)
    assert result.trials_succeeded == 1
    assert [joint_trajectory_to_data(p).positions.shape[1] for p in planned] == [7, 7]  # approach, then the skill
    assert sent == [], f"the dry run sent {[s['kind'] for s in sent]} to the arm"


def test_armed_run_sends_exactly_the_checked_trajectories(robot_cell, graph_domain, ros_module):
    result, planned, sent = _run_cell(robot_cell, armed=True, domain=graph_domain, ros=ros_module)
    assert result.trials_succeeded == 1
    approach, skill = planned[-2], planned[-1]
    arm = [s for s in sent if s["kind"] == "trajectory"]
    assert arm, f"nothing reached the controller: {sent}"
    approach_segments = arm[:1]
    assert _segments_rebuild(approach, approach_segments), "the approach sent differs from the one checked"
    assert _segments_rebuild(skill, arm[1:]), "the skill trajectory sent differs from the one checked"
    assert any(s["kind"] in ("grasp", "move") for s in sent), "no gripper step reached the gripper"
    assert not any(s["kind"] in ("rejected", "cancel") for s in sent)
