"""Multi-scale ICP against ground truth on generated scan pairs (real Open3D, no mocks)."""

from __future__ import annotations

import numpy as np
import pytest

from registration import metrics, se3
from registration.icp import ICPConfig, multiscale_icp, polish_point_to_plane
from registration.results import weakly_held
from registration.synthetic import make_pair

OFFSET = {"rotation": "fixed", "rotation_deg": 10.0, "translation": "fixed", "translation_mm": 50.0}


def _pair(family, seed=3, **kw):
    return make_pair(seed, family=family, size_mm=200.0, n_points=20_000, **OFFSET, **kw)


def non_overlapping(pair):
    """Two disjoint halves of one scan, 20 mm apart along its longest axis: no common surface at all."""
    pts = pair.target
    axis = int(np.argmax(np.ptp(pts, axis=0)))
    mid = np.median(pts[:, axis])
    return pts[pts[:, axis] < mid - 10.0], pts[pts[:, axis] > mid + 10.0]


@pytest.mark.parametrize("family", ["bracket", "manifold", "gearbox_housing"])
def test_recovers_offset_clean(family):
    p = _pair(family)
    r = multiscale_icp(p.source, p.target, np.eye(4))
    assert r.converged, r.message
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 0.05
    assert metrics.translation_error_mm(r.T_target_source, p.T_target_source) < 0.1
    assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 0.05
    assert r.fitness > 0.8 and np.isfinite(r.rmse_mm)
    assert len(r.iterations) == len(r.extra["levels"]) >= 3 and all(n >= 1 for n in r.iterations)
    assert se3.is_rigid(r.T_target_source)


def test_noise_and_stray_returns_do_not_break_it():
    p = _pair("bracket", noise_mm=0.1, outlier_fraction=0.02)
    r = multiscale_icp(p.source, p.target, np.eye(4))
    assert r.converged, r.message
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 0.05
    assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 0.1
    assert sum(r.extra["stray_removed"]) > 0


def test_gicp_variant():
    p = _pair("manifold")
    r = multiscale_icp(p.source, p.target, np.eye(4), ICPConfig(method="gicp"))
    assert r.converged, r.message
    assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 0.1


def test_non_overlapping_pair_is_not_trusted():
    src, tgt = non_overlapping(_pair("bracket"))
    r = multiscale_icp(src, tgt, np.eye(4))
    assert not r.converged
    assert r.fitness < 0.5
    assert r.message


def test_bad_input_names_it():
    good = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(ValueError, match="source"):
        multiscale_icp(np.zeros((5, 2)), good, np.eye(4))
    with pytest.raises(ValueError, match="target"):
        multiscale_icp(good, np.full((100, 3), np.nan), np.eye(4))
    with pytest.raises(ValueError, match="init_T_target_source"):
        multiscale_icp(good, good, np.ones((4, 4)))


def test_the_numpy_final_gicp_is_open3ds_iteration():
    # The final level's GICP in numpy (closed-form plane whitening) must be Open3D's algorithm, only quicker.
    p = _pair("bracket", noise_mm=0.05)
    runs = {
        b: multiscale_icp(p.source, p.target, np.eye(4), ICPConfig(final_gicp_backend=b)) for b in ("open3d", "numpy")
    }
    a, b = runs["open3d"], runs["numpy"]
    assert a.iterations == b.iterations
    assert metrics.gt_point_rmse_mm(p.clean_source, a.T_target_source, b.T_target_source) < 1e-5
    assert abs(a.fitness - b.fitness) < 1e-9 and abs(a.rmse_mm - b.rmse_mm) < 1e-6
    assert metrics.gt_point_rmse_mm(p.clean_source, b.T_target_source, p.T_target_source) < 0.05


def test_a_verified_start_begins_the_pyramid_at_its_voxel():
    # With verified_start_voxels (0.5, the default) a pose verified at voxel v starts the pyramid at v / 2 with the fine
    # levels' estimator instead of a part-scale point-to-point level, and still lands on the truth.
    from registration.icp import align_prepared
    from registration.preprocess import prepare

    p = _pair("manifold")
    init = se3.compose(se3.make_T(se3.rotation_about_axis([0.2, 1.0, -0.4], 1.0), [1.0, -0.5, 0.8]), p.T_target_source)
    prepared = prepare(p.source, p.target, None)
    cfg = ICPConfig(verified_start_voxels=0.5)
    verified = align_prepared(prepared.with_init(init, init_voxel_mm=6.0), cfg)
    plain = align_prepared(prepared.with_init(init), cfg)
    assert verified.extra["verified_start"] and not plain.extra["verified_start"]
    assert verified.extra["voxels_mm"][0] <= 3.0 + 1e-9
    assert plain.extra["voxels_mm"][0] == pytest.approx(0.04 * prepared.extent_mm)
    assert len(verified.extra["levels"]) < len(plain.extra["levels"])
    for r in (verified, plain):
        assert r.converged, r.message
        assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 0.05


def test_the_polish_extrapolates_a_slide_along_a_weakly_held_axis():
    # `bench medpnet`'s noisy pair 20 (a manifold, 200k points a view), slid 0.3 mm along its long axis: only the
    # flanges hold that direction, so each association takes back a fraction of the slide and the gate ends after a
    # few (91 um left). Jumping to where the same-way steps' geometric series ends leaves 19 um.
    from registration.preprocess import prepare

    p = make_pair(20_020, n_points=200_000, noise_mm=0.1, rotation="per_axis", max_rotation_deg=60.0,
                  translation="uniform", max_translation_mm=150.0)  # fmt: skip
    spacing = prepare(p.source, p.target, None).spacing_mm
    centred = p.target[::20] - p.target.mean(axis=0)
    long_axis = np.linalg.eigh(np.cov(centred.T))[1][:, 2]
    start = se3.make_T(t=0.3 * long_axis) @ p.T_target_source

    def gt_um(T):
        return 1000.0 * metrics.gt_point_rmse_mm(p.clean_source, T, p.T_target_source)

    plain = polish_point_to_plane(p.source, p.target, start, spacing, reassociate_spacings=0.05, max_associations=3)
    jumped = polish_point_to_plane(p.source, p.target, start, spacing, reassociate_spacings=0.02, max_associations=4,
                                   extrapolate=8.0)  # fmt: skip
    assert gt_um(jumped) < 40.0 and gt_um(plain) > 2.0 * gt_um(jumped)


def test_a_point_to_plane_level_leaves_what_the_overlap_does_not_hold_where_it_starts(gearbox_pair_on_one_face):
    # Started at the exact truth, the coarse stage's tight verification (point-to-plane at 3.2 and 1.6 mm, gates of
    # two voxels) turned this pair 45 deg and lost every correspondence: the wrong pairings of a coarse gate push
    # along the two directions the face leaves free (relative eigenvalues ~1e-5), and an undamped step follows.
    from registration.icp import align_prepared
    from registration.preprocess import prepare

    source, target, truth, _ = gearbox_pair_on_one_face
    prepared = prepare(source, target, truth)
    cfg = ICPConfig(method="point_to_plane", final_method="same", coarse_point_to_point=0, voxels_mm=[3.2, 1.6],
                    final_level=False, coarse_correspondence_factor=2.0, correspondence_factor=2.0)  # fmt: skip
    held = align_prepared(prepared, cfg)
    free = align_prepared(prepared, cfg.model_copy(update={"degenerate_eigen_ratio": 0.0}))
    assert any(level["degenerate"] for level in held.extra["levels"])
    assert held.fitness > 0.75 and metrics.rotation_error_deg(held.T_target_source, truth) < 0.5
    # Without it the same levels walk off: the mechanism, not a lucky start.
    assert free.fitness < 0.5 or metrics.rotation_error_deg(free.T_target_source, truth) > 5.0
    # A well-held pair never switches: Open3D's iterations run unchanged.
    p = _pair("manifold")
    r = multiscale_icp(p.source, p.target, np.eye(4))
    assert not any(level["degenerate"] for level in r.extra["levels"])
    # What a user reads (RegistrationResult.review): the weakly held one named with its level, the other not at all.
    assert "overlap weakly held" in weakly_held(held) and weakly_held(r) is None
    tested = [level["eigen_ratio"] for level in r.extra["levels"] if level["eigen_ratio"] is not None]
    assert tested and min(tested) >= cfg.review_eigen_ratio  # point-to-plane levels tested; GICP's are not
    # Marked without being regularised: the review's threshold stands on its own.
    marked = align_prepared(prepared, cfg.model_copy(update={"degenerate_eigen_ratio": 1e-9}))
    assert not any(level["degenerate"] for level in marked.extra["levels"])
    assert "overlap weakly held" in weakly_held(marked)
    unmarked = align_prepared(
        prepared, cfg.model_copy(update={"degenerate_eigen_ratio": 1e-9, "review_eigen_ratio": 0})
    )
    assert weakly_held(unmarked) is None


def test_the_polish_robust_pass_removes_the_pull_of_pairs_across_edges():
    # A noise-free manifold (table 4 protocol, seed 14,012, 50k points a view): every point lies on its facet, so the
    # truth is the exact minimum of a polish that pairs only like with like. Started at the truth, the plain gates
    # pair points past the other view's edges with normals of another face and slide ~40 um; the robust pass after
    # them drops those pairs and comes back to ~3 um.
    from registration.preprocess import prepare

    p = make_pair(14_012, n_points=50_000, noise_mm=0.0, rotation="per_axis", max_rotation_deg=60.0,
                  translation="uniform", max_translation_mm=150.0)  # fmt: skip
    spacing = prepare(p.source, p.target, None).spacing_mm
    robust = {"robust_sigmas": 3.0, "robust_floor_gates": 0.1}

    def gt_um(T):
        return 1000.0 * metrics.gt_point_rmse_mm(p.clean_source, T, p.T_target_source)

    plain = polish_point_to_plane(p.source, p.target, p.T_target_source, spacing)
    passed = polish_point_to_plane(p.source, p.target, p.T_target_source, spacing, **robust)
    assert gt_um(plain) > 20.0 and gt_um(passed) < 5.0
    # Past its noise limit the pass does not run: the plain gates' pose comes back unchanged.
    skipped = polish_point_to_plane(
        p.source, p.target, p.T_target_source, spacing, robust_max_noise_spacings=0.0, **robust
    )
    np.testing.assert_array_equal(skipped, plain)


def test_translate_point_to_plane_fits_the_translation_and_keeps_the_rotation():
    # A pump body 1.5 mm off in translation with its rotation exact: the fit brings the translation in, and a
    # rotation held 0.2 deg off stays exactly as held (the fit only moves the translation).
    from registration.icp import translate_point_to_plane
    from registration.preprocess import prepare

    p = make_pair(7, family="pump_body", size_mm=200.0, n_points=20_000, noise_mm=0.05)
    spacing = prepare(p.source, p.target, None).spacing_mm
    off = se3.make_T(t=[1.0, -0.8, 0.7]) @ p.T_target_source
    T = translate_point_to_plane(p.source, p.target, off, spacing)
    assert (
        metrics.translation_error_mm(T, p.T_target_source) < 0.05 < metrics.translation_error_mm(off, p.T_target_source)
    )
    np.testing.assert_allclose(T[:3, :3], off[:3, :3], atol=1e-12)
    tilted = se3.make_T(se3.rotation_about_axis([0.3, 1.0, 0.2], 0.2)) @ off
    T = translate_point_to_plane(p.source, p.target, tilted, spacing)
    np.testing.assert_allclose(T[:3, :3], tilted[:3, :3], atol=1e-12)
    assert metrics.gt_point_rmse_mm(p.clean_source, T, p.T_target_source) < metrics.gt_point_rmse_mm(
        p.clean_source, tilted, p.T_target_source
    )
