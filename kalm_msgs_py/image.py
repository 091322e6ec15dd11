"""sensor_msgs/Image <-> numpy, including depth in millimetres (16UC1) and metres (32FC1)."""

from __future__ import annotations

import sys
from typing import Any

import numpy as np

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.stamps import make_header

# encoding -> (dtype, channels)
ENCODINGS: dict[str, tuple[np.dtype, int]] = {
    "rgb8": (np.dtype(np.uint8), 3),
    "bgr8": (np.dtype(np.uint8), 3),
    "rgba8": (np.dtype(np.uint8), 4),
    "bgra8": (np.dtype(np.uint8), 4),
    "mono8": (np.dtype(np.uint8), 1),
    "mono16": (np.dtype(np.uint16), 1),
    "16UC1": (np.dtype(np.uint16), 1),
    "32FC1": (np.dtype(np.float32), 1),
}
DEPTH_ENCODINGS = ("16UC1", "32FC1")
_HOST_BIG_ENDIAN = sys.byteorder == "big"


def image_to_array(msg: Any, field: str = "image") -> np.ndarray:
    """Decode an Image into (H, W) or (H, W, C) without copying when the layout allows it."""
    encoding = str(msg.encoding)
    if encoding not in ENCODINGS:
        raise MessageFormatError(f"{field}.encoding", f"unsupported encoding '{encoding}' "
                                 f"(supported: {', '.join(ENCODINGS)})")
    dtype, channels = ENCODINGS[encoding]
    height, width, step = int(msg.height), int(msg.width), int(msg.step)
    if height <= 0 or width <= 0:
        raise MessageFormatError(f"{field}.height/width", f"empty image {height}x{width}")
    row_bytes = width * channels * dtype.itemsize
    if step < row_bytes:
        raise MessageFormatError(f"{field}.step", f"step {step} < width*channels*bytes = {row_bytes}")
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if data.size != step * height:
        raise MessageFormatError(f"{field}.data", f"has {data.size} bytes, expected step*height = "
                                 f"{step * height}")
    rows = data.reshape(height, step)[:, :row_bytes]
    wire_dtype = dtype.newbyteorder(">" if msg.is_bigendian else "<") if dtype.itemsize > 1 else dtype
    array = rows.view(wire_dtype) if rows.flags.c_contiguous else np.ascontiguousarray(rows).view(wire_dtype)
    array = array.reshape((height, width, channels) if channels > 1 else (height, width))
    if wire_dtype.byteorder not in ("=", "|") and (wire_dtype.byteorder == ">") != _HOST_BIG_ENDIAN:
        array = array.astype(dtype)
    return array


def array_to_image(array: np.ndarray, encoding: str, frame_id: str = "", stamp: float | Any = 0.0) -> Any:
    """Encode a numpy image; the array's dtype and channel count must match the encoding."""
    from sensor_msgs.msg import Image

    if encoding not in ENCODINGS:
        raise MessageFormatError("encoding", f"unsupported encoding '{encoding}'")
    dtype, channels = ENCODINGS[encoding]
    array = np.asarray(array)
    expected_ndim = 3 if channels > 1 else 2
    if array.ndim != expected_ndim or (channels > 1 and array.shape[2] != channels):
        raise MessageFormatError("array.shape", f"{array.shape} does not fit encoding '{encoding}' "
                                 f"({channels} channel(s))")
    if array.dtype != dtype:
        raise MessageFormatError("array.dtype", f"{array.dtype} does not fit encoding '{encoding}' ({dtype})")
    if array.shape[0] == 0 or array.shape[1] == 0:
        raise MessageFormatError("array.shape", f"empty image {array.shape}")
    array = np.ascontiguousarray(array)
    height, width = array.shape[:2]
    return Image(header=make_header(frame_id, stamp), height=height, width=width, encoding=encoding,
                 is_bigendian=_HOST_BIG_ENDIAN, step=width * channels * dtype.itemsize,
                 data=array.tobytes())


def depth_to_metres(msg: Any, field: str = "depth") -> np.ndarray:
    """Depth image as float32 metres; invalid pixels (0, NaN, inf) become NaN."""
    if msg.encoding not in DEPTH_ENCODINGS:
        raise MessageFormatError(f"{field}.encoding", f"'{msg.encoding}' is not a depth encoding "
                                 f"(expected one of {DEPTH_ENCODINGS})")
    raw = image_to_array(msg, field)
    if msg.encoding == "16UC1":
        metres = raw.astype(np.float32) * np.float32(1e-3)
    else:
        metres = raw.astype(np.float32, copy=True)
    metres[~np.isfinite(metres) | (metres <= 0)] = np.nan
    return metres


def metres_to_depth_image(depth_m: np.ndarray, encoding: str = "16UC1", frame_id: str = "",
                          stamp: float | Any = 0.0) -> Any:
    """Encode metres; NaN/<=0 become the encoding's invalid value (0 for 16UC1, NaN for 32FC1).

    16UC1 rounds to whole millimetres; depths beyond 65.535 m are not representable and are an error.
    """
    depth_m = np.asarray(depth_m, dtype=np.float32)
    if depth_m.ndim != 2:
        raise MessageFormatError("depth.shape", f"expected (H, W), got {depth_m.shape}")
    invalid = ~np.isfinite(depth_m) | (depth_m <= 0)
    if encoding == "16UC1":
        millimetres = np.where(invalid, 0.0, np.round(depth_m * 1000.0))
        if np.any(millimetres > np.iinfo(np.uint16).max):
            raise MessageFormatError("depth", "values beyond 65.535 m do not fit 16UC1 millimetres")
        return array_to_image(millimetres.astype(np.uint16), "16UC1", frame_id, stamp)
    if encoding == "32FC1":
        return array_to_image(np.where(invalid, np.float32(np.nan), depth_m), "32FC1", frame_id, stamp)
    raise MessageFormatError("encoding", f"'{encoding}' is not a depth encoding (expected {DEPTH_ENCODINGS})")


def color_to_rgb(msg: Any, field: str = "color") -> np.ndarray:
    """Colour image as (H, W, 3) uint8 RGB whatever its colour encoding."""
    array = image_to_array(msg, field)
    encoding = msg.encoding
    if encoding == "rgb8":
        return array
    if encoding == "bgr8":
        return array[..., ::-1].copy()
    if encoding in ("rgba8", "bgra8"):
        rgb = array[..., :3]
        return (rgb if encoding == "rgba8" else rgb[..., ::-1]).copy()
    if encoding == "mono8":
        return np.repeat(array[..., None], 3, axis=2)
    raise MessageFormatError(f"{field}.encoding", f"'{encoding}' is not a colour encoding")
