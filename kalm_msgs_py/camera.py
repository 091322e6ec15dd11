"""sensor_msgs/CameraInfo <-> pinhole intrinsics."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.stamps import make_header


@dataclass(frozen=True)
class Intrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion_model: str = "plumb_bob"
    distortion: tuple[float, ...] = field(default_factory=lambda: (0.0,) * 5)

    @property
    def matrix(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


def intrinsics_from_fovy(fovy_degrees: float, width: int, height: int) -> Intrinsics:
    """Square-pixel pinhole intrinsics of a camera with vertical field of view `fovy_degrees` (MuJoCo's model).

    Pixel centres sit at integer coordinates (sensor_msgs/CameraInfo), so the principal point of a symmetric
    frustum is ((W-1)/2, (H-1)/2).
    """
    focal = 0.5 * height / np.tan(np.radians(fovy_degrees) / 2)
    return Intrinsics(width=width, height=height, fx=focal, fy=focal, cx=(width - 1) / 2, cy=(height - 1) / 2)


def camera_info_to_intrinsics(msg: Any, field_name: str = "camera_info") -> Intrinsics:
    k = np.asarray(msg.k, dtype=float)
    if k.size != 9:
        raise MessageFormatError(f"{field_name}.k", f"expected 9 values, got {k.size}")
    fx, fy, cx, cy = k[0], k[4], k[2], k[5]
    if not np.all(np.isfinite(k)) or fx <= 0 or fy <= 0:
        raise MessageFormatError(f"{field_name}.k", f"not a valid pinhole matrix (fx={fx}, fy={fy}); "
                                 "is the camera_info topic publishing calibrated intrinsics?")
    width, height = int(msg.width), int(msg.height)
    if width <= 0 or height <= 0:
        raise MessageFormatError(f"{field_name}.width/height", f"empty image size {width}x{height}")
    return Intrinsics(width=width, height=height, fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy),
                      distortion_model=str(msg.distortion_model), distortion=tuple(float(v) for v in msg.d))


def intrinsics_to_camera_info(intrinsics: Intrinsics, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    from sensor_msgs.msg import CameraInfo

    k = intrinsics.matrix
    projection = np.zeros((3, 4))
    projection[:, :3] = k
    return CameraInfo(header=make_header(frame_id, stamp), width=intrinsics.width, height=intrinsics.height,
                      distortion_model=intrinsics.distortion_model, d=list(intrinsics.distortion),
                      k=k.ravel().tolist(), r=np.eye(3).ravel().tolist(), p=projection.ravel().tolist())
