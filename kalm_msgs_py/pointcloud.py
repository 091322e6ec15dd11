"""sensor_msgs/PointCloud2 with xyz and extra float32 fields (e.g. features) <-> arrays."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from kalm_msgs_py.errors import MessageFormatError
from kalm_msgs_py.stamps import make_header

# sensor_msgs/PointField datatypes
_DATATYPES = {1: np.int8, 2: np.uint8, 3: np.int16, 4: np.uint16, 5: np.int32, 6: np.uint32,
              7: np.float32, 8: np.float64}
FLOAT32 = 7


def points_to_cloud(xyz: np.ndarray, features: np.ndarray | None = None,
                    feature_names: Sequence[str] | None = None, frame_id: str = "",
                    stamp: float | Any = 0.0) -> Any:
    """Unorganised cloud (height 1) with float32 x, y, z and one float32 field per feature column."""
    from sensor_msgs.msg import PointCloud2, PointField

    xyz = np.asarray(xyz, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise MessageFormatError("xyz", f"expected (N, 3), got {xyz.shape}")
    columns = [xyz]
    names = ["x", "y", "z"]
    if features is not None:
        features = np.asarray(features, dtype=np.float32)
        if features.ndim != 2 or features.shape[0] != xyz.shape[0]:
            raise MessageFormatError("features", f"expected ({xyz.shape[0]}, F), got {features.shape}")
        feature_names = list(feature_names or [f"f{i}" for i in range(features.shape[1])])
        if len(feature_names) != features.shape[1] or len(set(feature_names) | set(names)) != 3 + len(feature_names):
            raise MessageFormatError("feature_names", f"need {features.shape[1]} unique names other than x, y, z")
        columns.append(features)
        names += feature_names
    block = np.ascontiguousarray(np.concatenate(columns, axis=1))
    fields = [PointField(name=n, offset=4 * i, datatype=FLOAT32, count=1) for i, n in enumerate(names)]
    point_step = 4 * len(names)
    return PointCloud2(header=make_header(frame_id, stamp), height=1, width=xyz.shape[0], fields=fields,
                       is_bigendian=False, point_step=point_step, row_step=point_step * xyz.shape[0],
                       data=block.tobytes(), is_dense=bool(np.all(np.isfinite(xyz))))


def cloud_to_points(msg: Any, field: str = "cloud") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """Returns xyz (N, 3) float32, the other fields as (N, F) float32, and their names."""
    descriptors = list(msg.fields)
    dtype_fields: dict[str, tuple[np.dtype, int]] = {}
    for f in descriptors:
        if f.datatype not in _DATATYPES:
            raise MessageFormatError(f"{field}.fields[{f.name}].datatype", f"unknown datatype {f.datatype}")
        if f.count != 1:
            raise MessageFormatError(f"{field}.fields[{f.name}].count", f"count {f.count} is not supported (1)")
        base = np.dtype(_DATATYPES[f.datatype]).newbyteorder(">" if msg.is_bigendian else "<")
        dtype_fields[f.name] = (base, int(f.offset))
    if not {"x", "y", "z"} <= dtype_fields.keys():
        raise MessageFormatError(f"{field}.fields", f"needs x, y, z; has {list(dtype_fields)}")
    point_step, count = int(msg.point_step), int(msg.width) * int(msg.height)
    for name, (base, offset) in dtype_fields.items():
        if offset + base.itemsize > point_step:
            raise MessageFormatError(f"{field}.fields[{name}].offset", f"{offset} beyond point_step {point_step}")
    data = np.frombuffer(memoryview(msg.data), dtype=np.uint8)
    if data.size != point_step * count or int(msg.row_step) * int(msg.height) != data.size:
        raise MessageFormatError(f"{field}.data", f"has {data.size} bytes, expected point_step*width*height = "
                                 f"{point_step * count} (row_step {msg.row_step})")
    structured = np.dtype({"names": list(dtype_fields), "formats": [b for b, _ in dtype_fields.values()],
                           "offsets": [o for _, o in dtype_fields.values()], "itemsize": point_step})
    records = data.view(structured)
    xyz = np.stack([records[c].astype(np.float32) for c in ("x", "y", "z")], axis=1)
    others = [n for n in dtype_fields if n not in ("x", "y", "z")]
    features = (np.stack([records[n].astype(np.float32) for n in others], axis=1) if others
                else np.zeros((count, 0), np.float32))
    return xyz, features, others
