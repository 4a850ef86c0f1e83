import numpy as np
import pytest

from registration import metrics, se3


def test_rotation_and_translation_errors_by_hand():
    T_gt = se3.make_T(se3.rot_z(0), [0, 0, 0])
    T_est = se3.make_T(se3.rot_z(3.0), [3.0, 4.0, 0.0])
    assert metrics.rotation_error_deg(T_est, T_gt) == pytest.approx(3.0)
    assert metrics.translation_error_mm(T_est, T_gt) == pytest.approx(5.0)


def test_euler_table_metrics_by_hand():
    # errors: pair 1 z off by 2 deg, t off by (1, 0, 0); pair 2 x off by -4 deg, t exact.
    T_gt = [se3.make_T(se3.matrix_from_euler_zyx(10, 0, 0)), se3.make_T(se3.matrix_from_euler_zyx(0, 0, 20))]
    T_est = [
        se3.make_T(se3.matrix_from_euler_zyx(12, 0, 0), [1, 0, 0]),
        se3.make_T(se3.matrix_from_euler_zyx(0, 0, 16)),
    ]
    m = metrics.euler_table_metrics(T_est, T_gt)
    # 6 rotation components: (2^2 + 4^2) / 6
    assert m["mse_r"] == pytest.approx(20 / 6, abs=1e-9)
    assert m["rmse_r"] == pytest.approx(np.sqrt(20 / 6), abs=1e-9)
    assert m["mae_r"] == pytest.approx(6 / 6, abs=1e-9)
    assert m["mse_t"] == pytest.approx(1 / 6)
    assert m["mae_t"] == pytest.approx(1 / 6)


def test_euler_metrics_wrap_angles():
    T_gt = [se3.make_T(se3.matrix_from_euler_zyx(0, 0, 179))]
    T_est = [se3.make_T(se3.matrix_from_euler_zyx(0, 0, -179))]
    assert metrics.euler_table_metrics(T_est, T_gt)["mae_r"] == pytest.approx(2 / 3, abs=1e-6)


def test_gt_point_rmse_pure_translation():
    pts = np.random.default_rng(0).normal(size=(100, 3)) * 50
    assert metrics.gt_point_rmse_mm(pts, se3.make_T(t=[0, 0, 0.3]), np.eye(4)) == pytest.approx(0.3)


def test_residual_rmse_and_fitness():
    grid = np.stack(np.meshgrid(np.arange(0, 100.0), np.arange(0, 100.0), [0.0]), -1).reshape(-1, 3)
    lifted = grid + [0, 0, 0.5]  # every point 0.5 mm above the plane of target points
    rmse, fit = metrics.residual_rmse_mm(lifted, grid, np.eye(4))
    assert rmse == pytest.approx(0.5) and fit == 1.0
    far = np.vstack([lifted, lifted[:100] + [0, 0, 50]])
    rmse, fit = metrics.residual_rmse_mm(far, grid, np.eye(4), max_distance_mm=2.0)
    assert rmse == pytest.approx(0.5)
    assert fit == pytest.approx(len(lifted) / len(far))


def test_recall():
    r = [0.05, 0.5, 3.0, 20.0]
    t = [0.05, 0.5, 3.0, 1.0]
    assert metrics.registration_recall(r, t, 1.0, 1.0) == 0.5
    curve = metrics.recall_curve(r, t)
    assert curve["r0.1_t0.1"] == 0.25 and curve["r10_t50"] == 0.75
