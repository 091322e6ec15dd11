"""ICP refinement (Open3D), re-projected to yaw-only after each stage."""

from __future__ import annotations

import numpy as np
import open3d as o3d

from kalm_perception.geometry import to_cloud, transform_points
from kalm_perception.registration.clouds import ObjectCloud, faces_camera
from kalm_perception.registration.config import RegistrationConfig
from kalm_perception.registration.yaw import upright


def icp_refine(source: ObjectCloud, target: ObjectCloud, T: np.ndarray, config: RegistrationConfig,
               coarse: bool = False, keep_height: bool = False, camera: np.ndarray | None = None,
               final: bool = False) -> np.ndarray:
    """Open3D ICP from T, re-projected to yaw-only after each stage.

    coarse: point-to-point at 4 cm then 2 cm correspondence distance (pulls in hypotheses a few cm off);
    otherwise one point-to-plane stage at `icp_distance`, and with `final` (the winner's fit at full resolution)
    then a plane-to-plane (generalized ICP) stage at that distance: point-to-plane leaves a slide along a face the
    camera sees flat almost free (a lever's handle seen along its length), and plane-to-plane alone does not hold
    it either. The second stage's covariances are flat discs about the clouds' own normals (Open3D's construction
    for a cloud with normals), since estimating them over each point's nearest neighbours costs about half of the
    stage (`benchmarks/generalized_icp.py`).
    keep_height: the object stands on a table of known height, so only x, y and yaw move (seen from the side, a
    vertical face leaves ICP free to slide it up or down). camera: only the source's points that face it at T
    take part (`faces_camera`; a source with `outward`).
    """
    registration = o3d.pipelines.registration
    pivot = source.points.mean(axis=0)
    refine = config.refine
    stages = [(0.04, registration.TransformationEstimationPointToPoint()),
              (0.02, registration.TransformationEstimationPointToPoint())] if coarse else \
        [(refine.icp_distance, registration.TransformationEstimationPointToPlane())]
    seen = faces_camera(source, T, camera) if camera is not None else np.ones(len(source.points), dtype=bool)
    if seen.sum() < config.clusters.min_cluster_points:
        seen[:] = True
    source_cloud, target_cloud = to_cloud(source.points[seen]), _with_normals(target)
    criteria = registration.ICPConvergenceCriteria(refine.icp_convergence, refine.icp_convergence,
                                                   refine.icp_iterations)
    if final and not coarse and config.final.generalized_icp_iterations > 0:
        # With normals, Open3D builds the covariances from them (docstring); point-to-plane reads only the target's.
        source_cloud.normals = o3d.utility.Vector3dVector(source.normals[seen])
        plane_criteria = registration.ICPConvergenceCriteria(refine.icp_convergence, refine.icp_convergence,
                                                             config.final.generalized_icp_iterations)
        stages.append((refine.icp_distance, registration.TransformationEstimationForGeneralizedICP()))

    def fit(distance: float, start: np.ndarray, estimation) -> np.ndarray:
        if isinstance(estimation, registration.TransformationEstimationForGeneralizedICP):
            result = registration.registration_generalized_icp(source_cloud, target_cloud, distance, start,
                                                               estimation, plane_criteria)
        else:
            result = registration.registration_icp(source_cloud, target_cloud, distance, start, estimation,
                                                   criteria)
        return np.asarray(result.transformation)

    for distance, estimation in stages:
        moved = upright(fit(distance, T, estimation), pivot)
        if keep_height:
            moved[2, 3] = T[2, 3]
        # ICP can run off on degenerate (flat) overlaps: keep the start if it jumps away.
        if np.linalg.norm(transform_points(moved, pivot) - transform_points(T, pivot)) > 2 * distance:
            break
        T = moved
    return T


def _with_normals(cloud: ObjectCloud) -> o3d.geometry.PointCloud:
    legacy = to_cloud(cloud.points)
    legacy.normals = o3d.utility.Vector3dVector(cloud.normals)
    return legacy
