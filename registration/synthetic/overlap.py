"""Overlap of two scans: the fraction of one cloud that lies on the other, measured in point spacings."""

from __future__ import annotations

import numpy as np
import open3d as o3d

# Overlap is a statistic, not a registration: the target is strided to at most 50k points and the fraction is
# estimated from 5k evenly strided source points (standard error under 0.5 %).
_TARGET_POINTS = 50_000
_SOURCE_POINTS = 5_000
_SPACING_SAMPLES = 1_000


def _strided(points: np.ndarray, n: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def _spacing(pcd: o3d.geometry.PointCloud, tree: o3d.geometry.KDTreeFlann) -> float:
    pts = np.asarray(pcd.points)
    if len(pts) < 2:
        return float("inf")
    d = []
    for p in _strided(pts, _SPACING_SAMPLES):
        _, _, d2 = tree.search_knn_vector_3d(p, 2)  # the first neighbour is the point itself
        d.append(d2[1])
    return float(np.sqrt(np.median(d)))


def point_spacing_mm(points: np.ndarray) -> float:
    """Median nearest-neighbour distance (over up to 1000 evenly strided points): the scan's sampling pitch."""
    pcd = _pcd(points)
    return _spacing(pcd, o3d.geometry.KDTreeFlann(pcd))


def overlap_fraction(source_in_target: np.ndarray, target: np.ndarray, spacings: float = 2.0) -> float:
    """Fraction of source points (already in the target frame) within `spacings` point spacings of the target.

    The spacing is the target's median nearest-neighbour distance, measured on the (strided) target that is
    compared, so the threshold follows its density.
    """
    if len(source_in_target) == 0 or len(target) == 0:
        return 0.0
    tgt = _pcd(_strided(target, _TARGET_POINTS))
    radius = spacings * _spacing(tgt, o3d.geometry.KDTreeFlann(tgt))
    d = np.asarray(_pcd(_strided(source_in_target, _SOURCE_POINTS)).compute_point_cloud_distance(tgt))
    return float(np.mean(d <= radius))
