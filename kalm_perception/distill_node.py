"""kalm_distill: the kalm/distill action server (kalm_msgs/action/Distill) with stage + progress feedback."""

from __future__ import annotations

import sys
from functools import partial
from pathlib import Path

from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from kalm_msgs.action import Distill
from kalm_perception.demos import DemoError, DemoTopics
from kalm_perception.distill import Cancelled
from kalm_perception.pipeline import DistillRequest, distill_skill
from kalm_runtime import graph_names
from kalm_runtime.files import ExistingFileError
from kalm_runtime.node_runtime import declare, run_node


class DistillNode(Node):
    def __init__(self) -> None:
        super().__init__("kalm_distill")
        p = partial(declare, self, dynamic=True)  # read again for every goal
        p("skills_root", "skills", "where skills go when a goal gives no output_dir")
        p("overwrite", False, "replace a skill already in a goal's folder (Distill goals have no such field; the "
                              "previous files are kept as *.bak)")
        p("base_url", "", "OpenAI-compatible endpoint")
        defaults = DemoTopics()  # names inside the demo bags (as recorded), not names on this graph
        p("color_topic", defaults.color, "colour image topic in the demo bags")
        p("depth_topic", defaults.depth, "aligned depth topic in the demo bags")
        p("camera_info_topic", defaults.camera_info, "camera_info topic in the demo bags")
        p("joint_states_topic", defaults.joint_states, "joint states in the demo bags (EE path by forward kinematics)")
        p("ee_pose_topic", defaults.ee_pose, "PoseStamped EE topic in the demo bags; empty = forward kinematics")
        p("base_frame", defaults.base_frame, "robot base frame of the bags' /tf_static chain")
        self._server = ActionServer(self, Distill, graph_names.DISTILL, self._execute, goal_callback=self._accept,
                                    cancel_callback=lambda _: CancelResponse.ACCEPT,
                                    callback_group=ReentrantCallbackGroup())

    def _accept(self, goal) -> GoalResponse:
        if not goal.task.strip() or not goal.demo_paths or not (goal.output_dir or goal.skill_name):
            self.get_logger().warning("rejected a distill goal without task, demo_paths or skill_name/output_dir")
            return GoalResponse.REJECT
        return GoalResponse.ACCEPT

    def _topics(self) -> DemoTopics:
        value = lambda name: str(self.get_parameter(name).value)  # noqa: E731
        return DemoTopics(color=value("color_topic"), depth=value("depth_topic"),
                          camera_info=value("camera_info_topic"), joint_states=value("joint_states_topic"),
                          ee_pose=value("ee_pose_topic"), base_frame=value("base_frame"))

    def _execute(self, goal_handle):
        goal = goal_handle.request
        out = Path(goal.output_dir or Path(str(self.get_parameter("skills_root").value)) / goal.skill_name)
        request = DistillRequest(task=goal.task, demos=list(goal.demo_paths), out_dir=out,
                                 vlm=goal.vlm or "offline", segmenter=goal.segmenter or "offline",
                                 features=goal.features or "xfeat",
                                 base_url=str(self.get_parameter("base_url").value) or None, topics=self._topics(),
                                 overwrite=bool(self.get_parameter("overwrite").value))

        def progress(stage: str, value: float, detail: str) -> None:
            feedback = Distill.Feedback(stage=stage, progress=float(value), detail=detail)
            goal_handle.publish_feedback(feedback)

        result = Distill.Result()
        try:
            outcome = distill_skill(request, progress, cancelled=lambda: goal_handle.is_cancel_requested)
        except Cancelled as exc:
            goal_handle.canceled()
            result.success, result.message = False, str(exc) or "cancelled"
            return result
        except ExistingFileError as exc:
            goal_handle.abort()
            result.success, result.message = False, (f"{exc}: set {self.get_fully_qualified_name()}'s parameter "
                                                     "'overwrite' to true to replace it")
            return result
        except (DemoError, ValueError) as exc:
            goal_handle.abort()
            result.success, result.message = False, str(exc) or type(exc).__name__
            return result
        except Exception as exc:  # anything else (a bug, a full disk): the client reads what, never an empty message
            self.get_logger().error(f"distill failed: {type(exc).__name__}: {exc}")
            goal_handle.abort()
            result.success, result.message = False, f"distill error: {type(exc).__name__}: {exc}"
            return result
        result.success, result.message = outcome.success, outcome.message
        result.skill_dir, result.report_path = str(outcome.skill_dir), str(outcome.report_path)
        result.num_keypoints = outcome.num_keypoints
        if outcome.success:
            goal_handle.succeed()
        else:
            goal_handle.abort()
        return result


def main() -> int:
    return run_node(DistillNode)


if __name__ == "__main__":
    sys.exit(main())
