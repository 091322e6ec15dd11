"""QoS of the camera streams, shared by every node that publishes or reads them.

realsense2_camera publishes images and camera_info with SYSTEM_DEFAULT QoS, which Fast DDS makes reliable. A
best-effort reader of 640x480 frames (0.6-0.9 MB, sent in many fragments) loses most of them: 9.6 of 30 frames
per second arrived in a two-process test on this machine, against 30 of 30 for a reliable reader. So readers default
to reliable; `best_effort` is for a camera started with `<stream>_qos:=SENSOR_DATA` (a reliable reader does not
match a best-effort writer, and then receives nothing).
"""

from __future__ import annotations

from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

CAMERA_RELIABILITIES = ("reliable", "best_effort")


def camera_qos(reliability: str = "reliable", depth: int = 2) -> QoSProfile:
    """Keep-last QoS for colour, depth and camera_info topics; `reliability` as a node parameter spells it."""
    if reliability not in CAMERA_RELIABILITIES:
        raise ValueError(f"camera reliability '{reliability}': expected one of {', '.join(CAMERA_RELIABILITIES)}")
    policy = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=policy)
