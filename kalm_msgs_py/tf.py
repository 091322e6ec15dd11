"""tf2_msgs/TFMessage and geometry_msgs/TransformStamped <-> `kalm_msgs_py.frames.Transform`.

Under pip ROS, tf2_msgs is our wire-identical copy built in ros2_ws (ros2_ws/src/compat); with apt ROS it is the
distribution's. Decoders read fields only (rclpy and rosbags messages alike).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from kalm_msgs_py.frames import Transform
from kalm_msgs_py.poses import matrix_to_pose, pose_to_matrix
from kalm_msgs_py.stamps import make_header, time_to_seconds


def _frame(name: Any) -> str:
    return str(name).lstrip("/")  # tf2 drops a leading slash from frame ids


def transform_stamped_to_transform(msg: Any, field: str = "transform") -> Transform:
    t = msg.transform
    pose = SimpleNamespace(position=t.translation, orientation=t.rotation)
    matrix = pose_to_matrix(pose, f"{field}.transform")
    return Transform(_frame(msg.header.frame_id), _frame(msg.child_frame_id), matrix,
                     time_to_seconds(msg.header.stamp))


def transform_to_transform_stamped(transform: Transform, field: str = "transform") -> Any:
    from geometry_msgs.msg import Quaternion, TransformStamped, Vector3
    from geometry_msgs.msg import Transform as TransformMsg

    pose = matrix_to_pose(np.asarray(transform.matrix, dtype=float), field)  # checked rigid there
    p, q = pose.position, pose.orientation
    return TransformStamped(header=make_header(transform.parent, transform.stamp), child_frame_id=transform.child,
                            transform=TransformMsg(translation=Vector3(x=p.x, y=p.y, z=p.z),
                                                   rotation=Quaternion(x=q.x, y=q.y, z=q.z, w=q.w)))


def tf_message_to_transforms(msg: Any, field: str = "tf") -> list[Transform]:
    return [transform_stamped_to_transform(t, f"{field}.transforms[{i}]") for i, t in enumerate(msg.transforms)]


def transforms_to_tf_message(transforms: list[Transform], field: str = "tf") -> Any:
    from tf2_msgs.msg import TFMessage

    return TFMessage(transforms=[transform_to_transform_stamped(t, f"{field}.transforms[{i}]")
                                 for i, t in enumerate(transforms)])
