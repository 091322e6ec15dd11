"""QoS of the camera streams, static transforms and latched topics, shared by every node that uses them.

realsense2_camera publishes images and camera_info with SYSTEM_DEFAULT QoS, which Fast DDS makes reliable. A
best-effort reader of 640x480 frames (0.6-0.9 MB, sent in many fragments) loses most of them: 9.6 of 30 frames
per second arrived in a two-process test on this machine, against 30 of 30 for a reliable reader. So readers default
to reliable; `best_effort` is for a camera started with `<stream>_qos:=SENSOR_DATA` (a reliable reader does not
match a best-effort writer, and then receives nothing).
"""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

CAMERA_RELIABILITIES = ("reliable", "best_effort")


def camera_qos(reliability: str = "reliable", depth: int = 2) -> QoSProfile:
    """Keep-last QoS for colour, depth and camera_info topics; `reliability` as a node parameter spells it."""
    if reliability not in CAMERA_RELIABILITIES:
        raise ValueError(f"camera reliability '{reliability}': expected one of {', '.join(CAMERA_RELIABILITIES)}")
    policy = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=policy)


# Static transforms (tf2_ros's StaticBroadcasterQoS / StaticListenerQoS): the last message of each publisher stays
# with it for late joiners; a listener keeps up to 100 so that several publishers' latched messages all arrive.
STATIC_TF_PUBLISHER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL)
STATIC_TF_LISTENER = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                durability=DurabilityPolicy.TRANSIENT_LOCAL)
# One latched message (markers, camera pose, skill status): a late reader gets the last one.
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
