"""Multi-scale NDT against ground truth on generated scan pairs."""

from __future__ import annotations

import numpy as np
import pytest

from registration import metrics, se3
from registration.ndt import NDTConfig, build_grids, multiscale_ndt
from registration.synthetic import make_pair

OFFSET = {"rotation": "fixed", "rotation_deg": 10.0, "translation": "fixed", "translation_mm": 50.0}


def non_overlapping(pair):
    """Two disjoint halves of one scan, 20 mm apart along its longest axis: no common surface at all."""
    pts = pair.target
    axis = int(np.argmax(np.ptp(pts, axis=0)))
    mid = np.median(pts[:, axis])
    return pts[pts[:, axis] < mid - 10.0], pts[pts[:, axis] > mid + 10.0]


def _pair(family, seed=3, **kw):
    return make_pair(seed, family=family, size_mm=200.0, n_points=20_000, **OFFSET, **kw)


@pytest.mark.parametrize("family", ["bracket", "manifold", "gearbox_housing"])
def test_recovers_offset_clean(family):
    p = _pair(family)
    init = se3.make_T(None, p.target.mean(0) - p.source.mean(0))  # centroid alignment, as the benchmark starts
    r = multiscale_ndt(p.source, p.target, init)
    assert r.converged, r.message
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 0.05
    assert metrics.translation_error_mm(r.T_target_source, p.T_target_source) < 0.15
    assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 0.05
    assert r.fitness > 0.7 and np.isfinite(r.rmse_mm)
    assert len(r.iterations) == len(r.extra["levels"]) >= 3
    assert se3.is_rigid(r.T_target_source)


def test_noise_and_stray_returns_do_not_break_it():
    p = _pair("bracket", noise_mm=0.1, outlier_fraction=0.02)
    init = se3.make_T(None, p.target.mean(0) - p.source.mean(0))
    r = multiscale_ndt(p.source, p.target, init)
    assert r.converged, r.message
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 0.05
    assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 0.1


def test_coarse_cells_are_exact_sums_of_fine_cells():
    pts = np.random.default_rng(1).uniform(0, 40, size=(5000, 3))
    cfg = NDTConfig(min_points_per_cell=4, eigen_ratio=1e-6, coarse_eigen_ratio=1e-6, in_plane_inflation=1.0)
    summed = build_grids(pts, [16.0, 8.0, 4.0], cfg)[0]
    direct = build_grids(pts, [16.0], cfg)[0]
    np.testing.assert_array_equal(summed.keys, direct.keys)
    np.testing.assert_allclose(summed.mean, direct.mean, atol=1e-9)
    np.testing.assert_allclose(summed.inv_cov, direct.inv_cov, rtol=1e-6, atol=1e-9)


def test_non_overlapping_pair_is_not_trusted():
    src, tgt = non_overlapping(_pair("bracket"))
    r = multiscale_ndt(src, tgt, np.eye(4))
    assert not r.converged
    assert r.fitness < 0.5
