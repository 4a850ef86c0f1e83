"""Overlap of two scans: the fraction of one cloud that lies on the other, measured in point spacings."""

from __future__ import annotations

import numpy as np
import open3d as o3d

# Overlap is measured on at most this many points a cloud (evenly strided): it is a statistic, not a registration.
_OVERLAP_POINTS = 20_000


def _strided(points: np.ndarray, n: int) -> np.ndarray:
    if len(points) <= n:
        return points
    return points[np.linspace(0, len(points) - 1, n).astype(np.int64)]


def _pcd(points: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(points, dtype=np.float64)))


def point_spacing_mm(points: np.ndarray) -> float:
    """Median nearest-neighbour distance: the scan's sampling pitch."""
    d = np.asarray(_pcd(points).compute_nearest_neighbor_distance())
    return float(np.median(d)) if len(d) else float("inf")


def overlap_fraction(source_in_target: np.ndarray, target: np.ndarray, spacings: float = 2.0) -> float:
    """Fraction of source points (already in the target frame) within `spacings` point spacings of the target.

    Both clouds are evenly strided down to 20k points first; the spacing is measured on the strided target, so
    the threshold follows the density that is actually compared.
    """
    if len(source_in_target) == 0 or len(target) == 0:
        return 0.0
    src, tgt = _strided(source_in_target, _OVERLAP_POINTS), _strided(target, _OVERLAP_POINTS)
    radius = spacings * point_spacing_mm(tgt)
    d = np.asarray(_pcd(src).compute_point_cloud_distance(_pcd(tgt)))
    return float(np.mean(d <= radius))
