"""The scene cloud's voxel downsampling: `geometry.voxel_means` against Open3D's legacy `voxel_down_sample`, on the
first frame of a recorded demo (the points `registration.scene_cloud` cuts from every detected frame).

    python benchmarks/voxel_means.py DEMO_BAG [--repeats 30]

Prints the median time of each and whether they give the same points.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def median_ms(call, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return float(np.median(times) * 1000)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag", type=Path)
    parser.add_argument("--repeats", type=int, default=30)
    args = parser.parse_args()

    from kalm_perception.demos import read_demo
    from kalm_perception.geometry import to_cloud, voxel_means
    from kalm_perception.registration import RegistrationConfig

    frame = read_demo(args.bag).frame
    config = RegistrationConfig()
    valid = frame.valid & (frame.depth < config.max_depth)
    points, colors = frame.points_world()[valid], frame.rgb[valid].astype(np.float64) / 255.0
    ours = voxel_means(points, colors, config.voxel)[0]
    theirs = np.asarray(to_cloud(points, colors).voxel_down_sample(config.voxel).points)
    same = len(ours) == len(theirs) and np.allclose(ours[np.lexsort(ours.T)], theirs[np.lexsort(theirs.T)])
    numpy_ms = median_ms(lambda: voxel_means(points, colors, config.voxel), args.repeats)
    open3d_ms = median_ms(lambda: to_cloud(points, colors).voxel_down_sample(config.voxel), args.repeats)
    print(f"{len(points)} points -> {len(ours)} voxels; same points: {same}")
    print(f"voxel_means {numpy_ms:.1f} ms, Open3D voxel_down_sample (with the cloud's conversion) {open3d_ms:.1f} ms "
          f"(median of {args.repeats})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
