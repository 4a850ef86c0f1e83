"""Registration metrics: the paper's Euler-angle statistics, geodesic errors, point RMSEs, recall.

Rotations in degrees, translations and distances in millimetres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from registration import se3
from registration.preprocess import knn_index, nearest


def rotation_error_deg(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Geodesic angle between the two rotations (deg)."""
    return se3.geodesic_rotation_error_deg(T_est[:3, :3], T_gt[:3, :3])


def translation_error_mm(T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """Euclidean distance between the two translations (mm)."""
    return float(np.linalg.norm(np.asarray(T_est)[:3, 3] - np.asarray(T_gt)[:3, 3]))


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def euler_errors_deg(T_est: Sequence[np.ndarray], T_gt: Sequence[np.ndarray]) -> np.ndarray:
    """(N, 3) absolute (z, y, x) Euler angle errors in degrees, wrapped into [0, 180]: what table 1 averages."""
    e_est = np.array([se3.euler_zyx_from_matrix(T[:3, :3]) for T in T_est])
    e_gt = np.array([se3.euler_zyx_from_matrix(T[:3, :3]) for T in T_gt])
    return np.abs(_wrap_deg(e_est - e_gt))


def euler_table_metrics(T_est: Sequence[np.ndarray], T_gt: Sequence[np.ndarray]) -> dict[str, float]:
    """Table 1 metrics as DCP computes them: over all (z, y, x) Euler components and all t components.

    mse_r, rmse_r, mae_r in degrees (squared degrees for MSE); mse_t, rmse_t, mae_t in mm (mm^2).
    """
    if len(T_est) != len(T_gt) or len(T_est) == 0:
        raise ValueError("need the same non-zero number of estimated and ground-truth transforms")
    d_r = euler_errors_deg(T_est, T_gt)
    d_t = np.array([T[:3, 3] for T in T_est]) - np.array([T[:3, 3] for T in T_gt])
    mse_r, mse_t = float(np.mean(d_r**2)), float(np.mean(d_t**2))
    return {
        "mse_r": mse_r,
        "rmse_r": float(np.sqrt(mse_r)),
        "mae_r": float(np.mean(d_r)),  # euler_errors_deg are absolute already
        "mse_t": mse_t,
        "rmse_t": float(np.sqrt(mse_t)),
        "mae_t": float(np.mean(np.abs(d_t))),
    }


def gt_point_rmse_mm(source_points: np.ndarray, T_est: np.ndarray, T_gt: np.ndarray) -> float:
    """RMSE (mm) between the source mapped by the estimate and by the ground truth: no correspondences needed."""
    d = se3.apply(T_est, source_points) - se3.apply(T_gt, source_points)
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def nearest_distances_mm(points: np.ndarray, target_points: np.ndarray) -> np.ndarray:
    """Distance from each point to its nearest neighbour in the target (mm)."""
    _, d2 = nearest(knn_index(target_points), np.asarray(points, dtype=np.float64))
    return np.sqrt(d2[:, 0])


def residual_rmse_mm(
    source_points: np.ndarray,
    target_points: np.ndarray,
    T_target_source: np.ndarray,
    max_distance_mm: float | None = None,
) -> tuple[float, float]:
    """(rmse_mm, fitness) of the aligned source against the target surface (nearest-point distances).

    With `max_distance_mm`, only inliers count toward the RMSE and fitness is the inlier fraction;
    without it every point counts and fitness is 1.
    """
    d = nearest_distances_mm(se3.apply(T_target_source, source_points), target_points)
    if max_distance_mm is None:
        return float(np.sqrt(np.mean(d**2))), 1.0
    inliers = d <= max_distance_mm
    if not inliers.any():
        return float("inf"), 0.0
    return float(np.sqrt(np.mean(d[inliers] ** 2))), float(inliers.mean())


def registration_recall(
    rot_errors_deg: Sequence[float],
    trans_errors_mm: Sequence[float],
    max_rot_deg: float,
    max_trans_mm: float,
) -> float:
    """Fraction of pairs with both errors under their thresholds."""
    r, t = np.asarray(rot_errors_deg), np.asarray(trans_errors_mm)
    if r.size == 0:
        return 0.0
    return float(np.mean((r <= max_rot_deg) & (t <= max_trans_mm)))


def recall_curve(
    rot_errors_deg: Sequence[float],
    trans_errors_mm: Sequence[float],
    thresholds: Sequence[tuple[float, float]] = ((0.1, 0.1), (1.0, 1.0), (5.0, 10.0), (10.0, 50.0)),
) -> dict[str, float]:
    """Recall at several (deg, mm) thresholds, keyed 'r{deg}_t{mm}'."""
    return {f"r{r:g}_t{t:g}": registration_recall(rot_errors_deg, trans_errors_mm, r, t) for r, t in thresholds}
