"""Global registration without a network: FPFH features + RANSAC (or FGR), scaled from the part size and density.

Every length is a multiple of one voxel chosen per pair so the downsampled target has about `target_points`
points: the same settings then work for an 80 mm bracket and an 800 mm housing, dense or sparse scans.
"""

from __future__ import annotations

import time
from typing import Literal

import numpy as np
import open3d as o3d
from pydantic import Field

from registration.config import Config
from registration.results import StageResult

reg = o3d.pipelines.registration


class FallbackConfig(Config):
    """FPFH + RANSAC / FGR settings; lengths are in voxels (see `pair_voxel_mm`)."""

    method: Literal["ransac", "fgr"] = "ransac"
    target_points: int = Field(2500, ge=100, description="downsampled target size that sets the voxel")
    normal_radius_voxels: float = Field(2.5, gt=0)
    feature_radius_voxels: float = Field(6.0, gt=0, description="FPFH radius: large enough to see part features")
    feature_max_nn: int = Field(100, ge=10)
    distance_voxels: float = Field(1.5, gt=0, description="RANSAC inlier distance (and FGR's, halved)")
    ransac_iterations: int = Field(100_000, ge=100)
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    edge_length_ratio: float = Field(0.9, gt=0, lt=1, description="RANSAC's edge-length checker")
    mutual_filter: bool = True
    seed: int = 0


def as_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    """Legacy Open3D cloud over float64 points."""
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


def pair_voxel_mm(target: np.ndarray, target_points: int) -> float:
    """Voxel (mm) that downsamples the target to about target_points: a surface's count scales as 1/voxel^2."""
    cloud = as_cloud(target)
    extent = float(np.linalg.norm(cloud.get_max_bound() - cloud.get_min_bound()))
    voxel = max(extent / 60.0, 1e-6)
    for _ in range(3):
        n = len(cloud.voxel_down_sample(voxel).points)
        if n == 0:
            break
        voxel *= float(np.sqrt(n / target_points))
    return voxel


def fpfh(cloud: o3d.geometry.PointCloud, voxel: float, config: FallbackConfig):
    """Normals then FPFH features of an already downsampled cloud."""
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=config.normal_radius_voxels * voxel, max_nn=30))
    return reg.compute_fpfh_feature(
        cloud,
        o3d.geometry.KDTreeSearchParamHybrid(radius=config.feature_radius_voxels * voxel, max_nn=config.feature_max_nn),
    )


def global_register(
    source: np.ndarray,
    target: np.ndarray,
    config: FallbackConfig | None = None,
    voxel_mm: float | None = None,
    downsampled: bool = False,
) -> StageResult:
    """FPFH + RANSAC (or FGR) of source onto target; T_target_source in mm, fitness/RMSE at the inlier distance.

    `downsampled`: the clouds are already voxel centroids at `voxel_mm` (the coarse stage's cached level), so the
    200k-point clouds are not copied and downsampled a second time.
    """
    config = config or FallbackConfig()
    t0 = time.perf_counter()
    if downsampled and voxel_mm is None:
        raise ValueError("global_register: downsampled clouds need their voxel_mm")
    voxel = voxel_mm or pair_voxel_mm(target, config.target_points)
    src, tgt = as_cloud(source), as_cloud(target)
    if not downsampled:
        src, tgt = src.voxel_down_sample(voxel), tgt.voxel_down_sample(voxel)
    if len(src.points) < 10 or len(tgt.points) < 10:
        return StageResult(config.method, np.eye(4), seconds=time.perf_counter() - t0, message="too few points")
    f_src, f_tgt = fpfh(src, voxel, config), fpfh(tgt, voxel, config)
    dist = config.distance_voxels * voxel
    if config.method == "fgr":
        option = reg.FastGlobalRegistrationOption(maximum_correspondence_distance=0.5 * dist)
        result = reg.registration_fgr_based_on_feature_matching(src, tgt, f_src, f_tgt, option)
    else:
        o3d.utility.random.seed(config.seed)
        result = reg.registration_ransac_based_on_feature_matching(
            src,
            tgt,
            f_src,
            f_tgt,
            config.mutual_filter,
            dist,
            reg.TransformationEstimationPointToPoint(False),
            3,
            [
                reg.CorrespondenceCheckerBasedOnEdgeLength(config.edge_length_ratio),
                reg.CorrespondenceCheckerBasedOnDistance(dist),
            ],
            reg.RANSACConvergenceCriteria(config.ransac_iterations, config.ransac_confidence),
        )
    T = np.asarray(result.transformation, dtype=np.float64).copy()
    return StageResult(
        method=config.method,
        T_target_source=T,
        fitness=float(result.fitness),
        rmse_mm=float(result.inlier_rmse) if result.fitness > 0 else float("inf"),
        converged=bool(result.fitness > 0),
        seconds=time.perf_counter() - t0,
        message=f"{len(src.points)}/{len(tgt.points)} points at voxel {voxel:.2f} mm",
        extra={"voxel_mm": voxel},
    )
