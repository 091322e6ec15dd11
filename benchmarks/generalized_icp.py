"""Open3D's generalized ICP with covariances from the clouds' normals, against estimated over 20 nearest points.

    python -m benchmarks.generalized_icp [--source 7000] [--target 5000] [--repeats 20]

Two clouds of a curved surface at the cell's final-fit sizes (reference and scene points at 5 mm), the source 4 mm
off. Times `registration_generalized_icp` at most 15 iterations (`FinalFitConfig.generalized_icp_iterations`)
as `icp_refine` runs it now (both clouds with normals: Open3D builds each covariance from the normal) and as it did
before 9ca8c3a (without normals: Open3D estimates them over each point's 20 nearest first), and the estimation
alone. Prints a markdown table for docs/benchmarks.md.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import open3d as o3d


def surface(count: int, rng: np.random.Generator) -> np.ndarray:
    """`count` points of a 0.3 x 0.3 m wavy surface."""
    xy = rng.uniform(0.0, 0.3, (count, 2))
    return np.c_[xy, 0.03 * np.sin(12 * xy[:, 0]) + 0.02 * np.cos(9 * xy[:, 1])]


def cloud(points: np.ndarray, normals: bool) -> o3d.geometry.PointCloud:
    result = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    if normals:
        result.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.015, max_nn=30))
    return result


def median_ms(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return float(np.median(times)) * 1000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--source", type=int, default=7000)
    parser.add_argument("--target", type=int, default=5000)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    source_points, target_points = surface(args.source, rng) + [0.004, 0.0, 0.0], surface(args.target, rng)
    registration = o3d.pipelines.registration
    criteria = registration.ICPConvergenceCriteria(1e-6, 1e-6, 15)

    estimation = registration.TransformationEstimationForGeneralizedICP()

    def fit(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud):
        return registration.registration_generalized_icp(source, target, 0.015, np.eye(4), estimation, criteria)

    def estimate():
        for points in (source_points, target_points):
            cloud(points, False).estimate_covariances(o3d.geometry.KDTreeSearchParamKNN(20))

    given = cloud(source_points, True), cloud(target_points, True)  # `icp_refine` has the normals already
    with_normals = median_ms(lambda: fit(*given), args.repeats)
    without = median_ms(lambda: fit(cloud(source_points, False), cloud(target_points, False)), args.repeats)
    estimation_alone = median_ms(estimate, args.repeats)
    print(f"| clouds | with normals (now) | without normals (before) | 20-nearest estimation alone |\n"
          f"|---|---|---|---|\n"
          f"| {args.source} x {args.target} | {with_normals:.1f} ms | {without:.1f} ms | {estimation_alone:.1f} ms |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
