"""Fusion MLP + epsilon filter: rigid output, training beats equal weights, never worse than the better channel."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from registration import metrics, se3
from registration.fusion import (
    ADOPTING_REFEREE,
    DEFAULT_MODEL,
    PICKING_REFEREE,
    FusionConfig,
    FusionTriple,
    ResidualSurface,
    _referee,
    evaluate_fusion,
    fuse_transforms,
    fusion_features,
    load_fusion_model,
    make_triple,
    prefetch_polish_normals,
    residual_surface,
    sample_points,
    train_fusion,
    triple_pair_settings,
)
from registration.icp import polish_point_to_plane, symmetric_polish
from registration.preprocess import estimate_normals, knn_index, normals_at, point_spacing_mm, robust_extent_mm
from registration.results import RegistrationResult, StageResult


@pytest.fixture(scope="module")
def views():
    """Two overlapping views of a box-with-boss part (mm) and the ground truth between them."""
    body = o3d.geometry.TriangleMesh.create_box(200.0, 120.0, 60.0)
    boss = o3d.geometry.TriangleMesh.create_cylinder(25.0, 50.0).translate((60.0, 60.0, 80.0))
    o3d.utility.random.seed(3)
    pts = np.asarray((body + boss).sample_points_uniformly(40000).points)
    rng = np.random.default_rng(3)
    T_gt = se3.make_T(se3.random_rotation_per_axis(rng, 20.0), rng.uniform(-50, 50, 3))
    target = pts[pts[:, 0] < 160.0]
    source = se3.apply(se3.invert(T_gt), pts[pts[:, 0] > 40.0])
    return source, target, T_gt


def _perturb(T: np.ndarray, rng: np.random.Generator, rot_deg: float, trans_mm: float) -> np.ndarray:
    xi = np.concatenate([np.radians(rng.normal(0, rot_deg, 3)), rng.normal(0, trans_mm, 3)])
    return se3.exp_se3(xi) @ T


def _stage(name: str, T: np.ndarray, fitness=0.8, rmse=0.3, converged=True, iters=(10, 5)) -> StageResult:
    return StageResult(name, T, fitness, rmse, converged, 0.1, list(iters))


def _synthetic_triples(n: int, seed: int) -> list[FusionTriple]:
    """Channel-like errors whose size shows in the diagnostics, as with real channels: worse fit, larger residual."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T_gt = se3.make_T(se3.random_rotation_uniform(rng), rng.uniform(-200, 200, 3))
        s_icp, s_ndt = np.exp(rng.uniform(np.log(0.005), np.log(0.5), 2))
        T_icp = _perturb(T_gt, rng, s_icp / 100 * 57.3, s_icp)
        T_ndt = _perturb(T_gt, rng, s_ndt / 100 * 57.3, s_ndt)
        score = [np.sqrt(0.05**2 + (2 * s) ** 2) * rng.uniform(0.9, 1.1) for s in (s_icp, s_ndt)]
        icp = _stage("icp", T_icp, rmse=score[0] * 1.2, iters=(10, int(rng.integers(3, 30))))
        ndt = _stage("ndt", T_ndt, rmse=score[1] * 1.2, iters=(8, int(rng.integers(3, 30))))
        out.append(
            FusionTriple(
                features=fusion_features(icp, ndt, score[0], score[1], spacing_mm=0.5),
                T_icp=T_icp,
                T_ndt=T_ndt,
                T_gt=T_gt,
                centroid=rng.uniform(-50, 50, 3),
                radius_mm=100.0,
            )
        )
    return out


@pytest.fixture(scope="module")
def trained():
    config = FusionConfig(epochs=300)
    return train_fusion(_synthetic_triples(300, seed=0), config, held_out=_synthetic_triples(100, seed=1)), config


def test_training_reduces_loss_and_beats_equal_weights_held_out(trained):
    model, config = trained
    m = model.metadata["metrics"]
    assert m["train_loss_final"] < 0.5 * m["train_loss_initial"]
    held = evaluate_fusion(model, _synthetic_triples(100, seed=2), config)
    assert held["held_out_loss"] < 0.7 * held["held_out_loss_equal_weights"]
    assert held["held_out_error_mm"] < 0.8 * held["held_out_error_mm_equal_weights"]
    assert held["held_out_error_mm"] < min(held["held_out_error_mm_icp"], held["held_out_error_mm_ndt"])


def test_model_round_trip_with_weights_only(trained, tmp_path):
    model, _ = trained
    path = model.save(tmp_path / "fusion-test.pt")
    torch.load(path, weights_only=True)  # the file holds tensors and plain data only
    back = load_fusion_model(path)
    x = np.stack([t.features for t in _synthetic_triples(5, seed=4)])
    np.testing.assert_allclose(back.predict_alpha(x), model.predict_alpha(x), atol=1e-12)
    assert back.version == model.version and back.version.startswith("fusion-mlp-")
    assert (tmp_path / "fusion-test.json").is_file()


def test_missing_or_corrupt_model_file_names_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_fusion_model(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="bad.pt"):
        load_fusion_model(bad)


def test_shipped_model_loads_by_default():
    if not DEFAULT_MODEL.is_file():
        pytest.skip(f"{DEFAULT_MODEL} not trained yet")
    model = load_fusion_model()
    assert model.version.startswith("fusion-mlp-")
    assert {"config", "data", "metrics", "created"} <= set(model.metadata)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    seed=st.integers(0, 10_000),
    rot_deg=st.floats(0.0, 30.0),
    trans_mm=st.floats(0.0, 50.0),
    alpha_model=st.booleans(),
)
def test_fused_transform_is_always_rigid(views, trained, seed, rot_deg, trans_mm, alpha_model):
    source, target, T_gt = views
    rng = np.random.default_rng(seed)
    icp = _stage("icp", _perturb(T_gt, rng, rot_deg, trans_mm))
    ndt = _stage("ndt", _perturb(T_gt, rng, rot_deg, trans_mm))
    config = FusionConfig(use_model=alpha_model, n_eval_points=500, n_check_points=1000, max_iterations=2)
    fused = fuse_transforms(source, target, icp, ndt, config, model=trained[0])
    assert se3.is_rigid(fused.T_target_source, 1e-9)
    w = fused.extra["weights"]
    assert 0.0 <= w["ndt"] <= 1.0 and abs(w["icp"] + w["ndt"] - 1.0) < 1e-12


@pytest.mark.parametrize("seed", range(4))
def test_epsilon_filter_never_worse_than_better_channel(views, seed):
    source, target, T_gt = views
    rng = np.random.default_rng(seed)
    icp = _stage("icp", _perturb(T_gt, rng, 0.2, 0.3))
    ndt = _stage("ndt", _perturb(T_gt, rng, 0.05 * (seed + 1), 0.5))
    config = FusionConfig(use_model=False, n_check_points=len(source))  # the check covers every source point
    fused = fuse_transforms(source, target, icp, ndt, config)
    flt = fused.extra["filter"]
    assert flt["scores_mm"][flt["picked"]] <= min(flt["scores_mm"]["icp"], flt["scores_mm"]["ndt"])
    # Recomputed independently over every source point, on the points all three fit.
    surface = ResidualSurface(target, config, np.random.default_rng(config.seed))
    pts = sample_points(source, config.n_check_points, config.seed)
    score, _ = surface.common_scores(
        pts, {"icp": icp.T_target_source, "ndt": ndt.T_target_source, "f": fused.T_target_source}
    )
    assert score["f"] <= min(score["icp"], score["ndt"]) + 1e-12
    # On the geodesic between the channels, it is never worse than the worse one against the truth either.
    err = {k: metrics.gt_point_rmse_mm(source, s.T_target_source, T_gt) for k, s in (("icp", icp), ("ndt", ndt))}
    assert metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt) <= max(err.values()) + 1e-9
    assert fused.converged and fused.method == "fused"


def test_channels_closer_than_the_residual_resolves_keep_the_mlp_blend(views):
    source, target, T_gt = views
    model = load_fusion_model()
    # 2 um apart: nothing but the MLP can rank them, its blend stands (on the geodesic between the two).
    icp = _stage("icp", se3.make_T(None, [0.001, 0.0, 0.0]) @ T_gt)
    ndt = _stage("ndt", se3.make_T(None, [-0.001, 0.0, 0.0]) @ T_gt)
    config = FusionConfig(polish_min_points=1000)
    fused = fuse_transforms(source, target, icp, ndt, config, model=model)
    flt = fused.extra["filter"]
    assert flt["trusted_mlp"] and flt["picked"] == "mlp" and not fused.extra["referee"]["ran"]
    blend = se3.interpolate(icp.T_target_source, ndt.T_target_source, fused.extra["alpha"])
    np.testing.assert_allclose(fused.T_target_source, blend, atol=1e-12)
    assert fused.extra["final_alpha"] == fused.extra["alpha"]
    # Its residual is within the tolerance of the better channel's, over the same points.
    sc = flt["scores_mm"]
    assert sc["mlp"] <= min(sc["icp"], sc["ndt"]) * (1.0 + config.mlp_trust_tolerance)
    # Trusted from further apart, a blend that fits worse than a channel by more than the tolerance is not kept:
    # the filter ranks, and the right channel (ICP, NDT 0.4 mm off) wins.
    ndt_off = _stage("ndt", se3.make_T(None, [0.0, 0.4, 0.0]) @ T_gt)
    wide = FusionConfig(mlp_trust_below_mm=10.0, polish="never", referee=False)
    fused = fuse_transforms(source, target, icp, ndt_off, wide, model=model)
    assert "trusted_mlp" not in fused.extra["filter"]
    assert metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt) < 0.01
    # Without the model there is nothing to trust: the filter ranks.
    fused = fuse_transforms(source, target, icp, ndt, FusionConfig(use_model=False, polish_min_points=1000))
    assert "trusted_mlp" not in fused.extra["filter"]


def test_free_epsilon_corrections_close_the_gap_to_the_truth(views):
    source, target, T_gt = views
    rng = np.random.default_rng(11)
    icp, ndt = _stage("icp", _perturb(T_gt, rng, 0.2, 0.3)), _stage("ndt", _perturb(T_gt, rng, 0.2, 0.3))
    config = FusionConfig(use_model=False, max_iterations=10, pattern_rounds=2)
    fused = fuse_transforms(source, target, icp, ndt, config)
    err = {k: metrics.gt_point_rmse_mm(source, s.T_target_source, T_gt) for k, s in (("icp", icp), ("ndt", ndt))}
    # Dense, clean views: here the residual's minimum is the truth, so Gauss-Newton epsilon steps reach it.
    assert metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt) < 0.3 * min(err.values())


def test_one_broken_channel_falls_back_and_both_broken_is_not_converged(views):
    source, target, T_gt = views
    rng = np.random.default_rng(7)
    good = _stage("icp", _perturb(T_gt, rng, 0.05, 0.05))
    broken = _stage("ndt", np.full((4, 4), np.nan), converged=False)
    fused = fuse_transforms(source, target, good, broken, FusionConfig(use_model=False))
    assert se3.is_rigid(fused.T_target_source) and fused.extra["weights"]["ndt"] == 0.0
    np.testing.assert_allclose(fused.T_target_source, good.T_target_source, atol=1e-9)
    none = fuse_transforms(source, target, broken, broken, FusionConfig(use_model=False))
    assert not none.converged and se3.is_rigid(none.T_target_source)


def test_a_ruled_out_channel_takes_no_part(views):
    source, target, T_gt = views
    rng = np.random.default_rng(8)
    icp, ndt = _stage("icp", _perturb(T_gt, rng, 0.05, 0.05)), _stage("ndt", _perturb(T_gt, rng, 0.05, 0.05))
    fused = fuse_transforms(source, target, icp, ndt, FusionConfig(use_model=False), ruled_out={"ndt": "walked off"})
    np.testing.assert_allclose(fused.T_target_source, icp.T_target_source, atol=1e-9)
    assert fused.extra["weights"]["ndt"] == 0.0 and fused.extra["ruled_out"] == {"ndt": "walked off"}
    assert "ndt left out: walked off" in fused.message and fused.converged


def test_polish_pulls_a_slid_pose_back_to_the_truth(views):
    source, target, T_gt = views
    # 0.6 mm along the box's long axis and 0.05 deg: the in-plane slide the pyramid's subsets can leave on flat parts.
    T0 = se3.make_T(se3.rot_z(0.05), [0.6, 0.0, 0.0]) @ T_gt
    spacing = point_spacing_mm(target)
    T = polish_point_to_plane(source, target, T0, spacing)
    assert metrics.gt_point_rmse_mm(source, T0, T_gt) > 0.5
    assert metrics.gt_point_rmse_mm(source, T, T_gt) < 0.02
    assert se3.is_rigid(T)


def test_symmetric_polish_is_the_midpoint_of_both_directions_and_pulls_a_slid_pose_back(views):
    source, target, T_gt = views
    T0 = se3.make_T(se3.rot_z(0.05), [0.6, 0.0, 0.0]) @ T_gt
    T_mid, T_fwd, T_rev = symmetric_polish(source, target, T0, point_spacing_mm(source), point_spacing_mm(target))
    err = {k: metrics.gt_point_rmse_mm(source, T, T_gt) for k, T in (("mid", T_mid), ("fwd", T_fwd), ("rev", T_rev))}
    assert max(err.values()) < 0.02, err
    assert err["mid"] <= max(err["fwd"], err["rev"]) + 1e-9
    np.testing.assert_allclose(T_mid, se3.interpolate(T_fwd, T_rev, 0.5), atol=1e-12)
    # The forward half is the one-way polish itself.
    np.testing.assert_allclose(T_fwd, polish_point_to_plane(source, target, T0, point_spacing_mm(target)), atol=1e-9)
    # Without the robust last pass, as T_fwd above was polished (with it both directions end on the same pose here).
    config = FusionConfig(
        use_model=False, polish="always", polish_symmetric=True, polish_min_points=1000, polish_robust_sigmas=0.0
    )
    fused = fuse_transforms(source, target, _stage("icp", T0), _stage("ndt", T0), config)
    assert fused.extra["polish"]["kept"] and fused.extra["polish"]["symmetric"]["kept_midpoint"]
    assert metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt) < 0.02
    # Directions further apart than the allowed split: the forward minimum, as the one-way polish gives.
    split = config.model_copy(update={"polish_symmetric_max_split_spacings": 1e-9})
    one_way = fuse_transforms(source, target, _stage("icp", T0), _stage("ndt", T0), split)
    assert not one_way.extra["polish"]["symmetric"]["kept_midpoint"]
    np.testing.assert_allclose(one_way.T_target_source, T_fwd, atol=1e-9)


def test_auto_polish_runs_only_when_the_channels_disagree_and_never_scores_worse(views):
    source, target, T_gt = views
    rng = np.random.default_rng(5)
    config = FusionConfig(use_model=False, polish_min_points=1000)  # these views are dense at 32k points
    close = _perturb(T_gt, rng, 0.0002, 0.002)
    agree = fuse_transforms(source, target, _stage("icp", close), _stage("ndt", close), config)
    assert agree.extra["polish"]["ran"] is False
    icp, ndt = _stage("icp", _perturb(T_gt, rng, 0.2, 0.4)), _stage("ndt", _perturb(T_gt, rng, 0.2, 0.4))
    fused = fuse_transforms(source, target, icp, ndt, config)
    pol = fused.extra["polish"]
    assert pol["ran"] and pol["disagreement_mm"] > config.polish_trigger_mm
    allowance = config.polish_tolerance_spacings * residual_surface(target, config).spacing_mm
    limit = pol["scores_mm"]["fused"] * (1 + config.polish_tolerance) + allowance
    assert pol["kept"] == (pol["scores_mm"]["polished"] <= limit)
    never = fuse_transforms(source, target, icp, ndt, config.model_copy(update={"polish": "never"}))
    err = {k: metrics.gt_point_rmse_mm(source, s.T_target_source, T_gt) for k, s in (("p", fused), ("n", never))}
    assert err["p"] <= err["n"] + 1e-9  # dense clean views: the polish only moves towards the truth here
    assert "T" not in pol  # the extra stays JSON


def test_make_triple_features_match_fusion(views):
    source, target, T_gt = views
    rng = np.random.default_rng(5)
    icp, ndt = _stage("icp", _perturb(T_gt, rng, 0.1, 0.1)), _stage("ndt", _perturb(T_gt, rng, 0.1, 0.1))
    triple = make_triple(source, target, icp, ndt, T_gt)
    assert triple.features.shape == (len(fusion_features(icp, ndt, 1.0, 1.0, 1.0)),)
    assert np.all(np.isfinite(triple.features)) and 10.0 < triple.radius_mm < 200.0


def test_a_surface_built_ahead_gives_the_same_fusion(views):
    # The pipeline builds the residual surface on a channel thread while ICP still runs: it must be the same one.
    source, target, T_gt = views
    rng = np.random.default_rng(8)
    icp, ndt = _stage("icp", _perturb(T_gt, rng, 0.05, 0.05)), _stage("ndt", _perturb(T_gt, rng, 0.05, 0.05))
    config = FusionConfig(use_model=False)
    plain = fuse_transforms(source, target, icp, ndt, config)
    ahead = fuse_transforms(source, target, icp, ndt, config, surface=residual_surface(target, config))
    np.testing.assert_array_equal(plain.T_target_source, ahead.T_target_source)
    assert plain.extra["filter"]["scores_mm"] == ahead.extra["filter"]["scores_mm"]


def test_the_residual_surface_keeps_a_scanner_dense_target_whole():
    # A 200k-point scan is scored on all its points (subsampling it cost picks a few um apart, see FusionConfig).
    target = np.random.default_rng(0).uniform(0, 100, (200_000, 3))
    assert len(residual_surface(target).points) == 200_000
    assert len(residual_surface(target, FusionConfig(max_target_points=50_000)).points) == 50_000


def test_triple_mix_meets_every_noise_level_at_every_density():
    noise, points = (0.0, 0.05, 0.1), (20_000, 60_000, 200_000)
    combos = [triple_pair_settings(i, noise, points) for i in range(9)]
    assert sorted(combos) == sorted((n, p) for n in noise for p in points)
    assert triple_pair_settings(4, noise, None) == (0.05, None)  # no mix: the generator's own default


def test_the_polish_is_kept_within_its_tolerance_and_only_then(views):
    source, target, T_gt = views
    rng = np.random.default_rng(5)
    icp, ndt = _stage("icp", _perturb(T_gt, rng, 0.2, 0.4)), _stage("ndt", _perturb(T_gt, rng, 0.2, 0.4))
    base = FusionConfig(use_model=False, polish="always", polish_min_points=1000)
    strict = fuse_transforms(
        source, target, icp, ndt, base.model_copy(update={"polish_tolerance": 0.0, "polish_tolerance_spacings": 0.0})
    )
    loose = fuse_transforms(source, target, icp, ndt, base.model_copy(update={"polish_tolerance": 10.0}))
    sp, lp = strict.extra["polish"], loose.extra["polish"]
    assert lp["kept"] and lp["moved_mm"] > 0
    assert sp["kept"] == (sp["scores_mm"]["polished"] <= sp["scores_mm"]["fused"])
    np.testing.assert_allclose(lp["scores_mm"]["polished"], sp["scores_mm"]["polished"])
    # Kept, the polish is the fused answer, and from 0.2-0.4 mm off on dense clean views it lands near the truth.
    assert metrics.gt_point_rmse_mm(source, loose.T_target_source, T_gt) < 0.02


def test_auto_polish_skips_a_fused_pose_that_does_not_fit(views):
    # Both channels far off (no coarse stage, or no overlap): the local polish would only burn time.
    source, target, T_gt = views
    config = FusionConfig(use_model=False, polish_min_points=1000)
    off = [se3.make_T(None, v) @ T_gt for v in ((90.0, 0.0, 0.0), (0.0, 95.0, 0.0))]
    fused = fuse_transforms(source, target, _stage("icp", off[0]), _stage("ndt", off[1]), config)
    pol = fused.extra["polish"]
    assert pol["ran"] is False and pol["disagreement_mm"] > config.polish_trigger_mm
    assert pol["fitness"] < config.polish_min_fitness


def test_the_retraining_flow_uses_the_cli_training_mix():
    from tasks.training import triple_pair_config

    configs = [triple_pair_config(i, (0.0, 0.1), (2000, 4000)) for i in range(4)]
    assert sorted((c["noise_mm"], c["n_points"]) for c in configs) == [
        (0.0, 2000),
        (0.0, 4000),
        (0.1, 2000),
        (0.1, 4000),
    ]
    assert all(c["rotation"] == "none" and c["translation"] == "none" for c in configs)


def test_the_polish_gate_follows_the_channels_disagreement(views):
    source, target, T_gt = views
    rng = np.random.default_rng(11)
    config = FusionConfig(use_model=False, polish="always", polish_min_points=1000)
    spacing = point_spacing_mm(target)
    near = _perturb(T_gt, rng, 0.002, 0.01)
    # Channels a few um apart: the pose is within the final half-spacing gate, the wide one would only cost time.
    close = fuse_transforms(source, target, _stage("icp", T_gt), _stage("ndt", near), config).extra["polish"]
    assert close["gates_spacings"] == [config.polish_gates_spacings[-1]]
    far = _perturb(T_gt, rng, 0.3, 0.5)
    wide = fuse_transforms(source, target, _stage("icp", T_gt), _stage("ndt", far), config).extra["polish"]
    first = wide["gates_spacings"][0]
    assert len(wide["gates_spacings"]) == 2 and config.polish_gates_spacings[-1] < first
    assert first == pytest.approx(min(config.polish_gates_spacings[0], 3.0 * wide["disagreement_mm"] / spacing))


def test_the_polish_on_a_prebuilt_index_is_the_same_polish(views):
    source, target, T_gt = views
    T0 = se3.make_T(se3.rot_z(0.02), [0.1, 0.05, 0.0]) @ T_gt
    spacing = point_spacing_mm(target)
    index = residual_surface(target).index
    own = polish_point_to_plane(source, target, T0, spacing)
    shared = polish_point_to_plane(source, target, T0, spacing, target_index=index)
    np.testing.assert_allclose(own, shared, atol=1e-12)
    assert metrics.gt_point_rmse_mm(source, shared, T_gt) < 0.01 < metrics.gt_point_rmse_mm(source, T0, T_gt)


def test_normals_at_are_open3ds_normals_for_the_points_asked(views):
    _, target, _ = views
    target = np.vstack([target, [[1e4, 1e4, 1e4]]])  # an isolated point: no plane
    spacing = point_spacing_mm(target)
    idx = np.append(np.arange(0, len(target) - 1, 7), len(target) - 1)
    ours = normals_at(knn_index(target), target, idx, 2.5 * spacing, 20)
    theirs = estimate_normals(target, 2.5 * spacing, 20)[idx]
    both = np.isfinite(ours).all(axis=1)
    assert both.mean() > 0.99 and not both[-1]
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", ours[both], theirs[both])), 1.0, atol=1e-9)


def test_the_polish_on_touched_normals_is_the_same_polish(views):
    source, target, T_gt = views
    T0 = se3.make_T(se3.rot_z(0.02), [0.1, 0.05, 0.0]) @ T_gt
    spacing = point_spacing_mm(target)
    every = polish_point_to_plane(source, target, T0, spacing)
    touched = polish_point_to_plane(source, target, T0, spacing, normals="touched")
    np.testing.assert_allclose(touched, every, atol=1e-9)


def test_the_referee_keeps_the_channel_nearest_the_point_to_plane_minimum(views):
    source, target, T_gt = views
    config = FusionConfig(use_model=False, polish_min_points=1000)
    # ICP slid 20 um along the box, NDT 2 um off: apart by more than the referee's trigger, less than the polish's.
    icp = _stage("icp", se3.make_T(se3.rot_z(0.003), [0.02, 0.0, 0.0]) @ T_gt)
    ndt = _stage("ndt", se3.make_T(None, [0.0, 0.002, 0.0]) @ T_gt)
    fused = fuse_transforms(source, target, icp, ndt, config)
    ref = fused.extra["referee"]
    assert ref["ran"] and not fused.extra["polish"]["ran"]
    assert config.referee_trigger_mm < fused.extra["polish"]["disagreement_mm"] <= config.polish_trigger_mm
    err = {k: metrics.gt_point_rmse_mm(source, s.T_target_source, T_gt) for k, s in (("icp", icp), ("ndt", ndt))}
    assert metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt) <= min(err.values()) + 1e-3
    # Handed the worse channel as the filter's pick, the referee moves to the better one.
    surface = residual_surface(target, config)
    check = sample_points(source, config.n_check_points, config.seed)
    channels = {"icp": icp.T_target_source, "ndt": ndt.T_target_source}
    extent = robust_extent_mm(target)
    T, info = _referee(source, target, icp.T_target_source, channels, surface, check, config, 0.02, extent)
    assert info["picked"] == "ndt" and info["distances_mm"]["ndt"] < info["distances_mm"]["icp"]
    np.testing.assert_array_equal(T, ndt.T_target_source)
    # Channels closer than the trigger, or far enough apart to polish: no referee.
    for disagreement in (0.5 * config.referee_trigger_mm, 2.0 * config.polish_trigger_mm):
        assert _referee(source, target, T, channels, surface, check, config, disagreement, extent)[1] == {"ran": False}


@pytest.fixture(scope="module")
def noisy_views(views):
    """The views with sigma 0.2 mm on both (the residual is ~0.3 of the ~0.8 mm point spacing, past
    referee_adopt_noise_spacings), and two channels 0.012-0.018 mm off the truth: (noisy source, noisy target, icp,
    ndt)."""
    source, target, T_gt = views
    rng = np.random.default_rng(5)
    noisy_target = target + rng.normal(0.0, 0.2, target.shape)
    noisy_source = source + rng.normal(0.0, 0.2, source.shape)
    icp = _stage("icp", se3.make_T(se3.rot_z(0.003), [0.02, 0.0, 0.0]) @ T_gt)
    ndt = _stage("ndt", se3.make_T(None, [0.0, 0.012, 0.0]) @ T_gt)
    return noisy_source, noisy_target, icp, ndt


def test_on_a_noisy_scan_the_referee_answers_with_its_own_minimum(views, noisy_views):
    source, target, T_gt = views
    noisy_source, noisy_target, icp, ndt = noisy_views
    better = min(metrics.gt_point_rmse_mm(source, s.T_target_source, T_gt) for s in (icp, ndt))
    config = FusionConfig(use_model=False, polish_min_points=1000, **ADOPTING_REFEREE)
    fused = fuse_transforms(noisy_source, noisy_target, icp, ndt, config)
    ref = fused.extra["referee"]
    assert ref["ran"] and ref["adopted"] and ref["picked"] == "referee" and "referee's minimum" in fused.message
    assert se3.is_rigid(fused.T_target_source, 1e-9)
    adopted = metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt)
    assert adopted < 0.5 * better  # 0.004 mm against the channels' 0.012 and 0.018
    # At its speed end the referee can only hand back one of the candidates, no nearer than the better channel.
    off_config = config.model_copy(update=PICKING_REFEREE)
    off = fuse_transforms(noisy_source, noisy_target, icp, ndt, off_config)
    assert not off.extra["referee"]["adopted"]
    assert metrics.gt_point_rmse_mm(source, off.T_target_source, T_gt) > adopted


def test_normals_estimated_ahead_on_a_noisy_scan_leave_the_fusion_as_it_was(views, noisy_views):
    source, target, T_gt = views
    noisy_source, noisy_target, icp, ndt = noisy_views
    config = FusionConfig(use_model=False, polish_min_points=1000)
    ahead = residual_surface(noisy_target, config)
    assert prefetch_polish_normals(ahead, noisy_source, noisy_target, ndt.T_target_source, config)
    spacing = point_spacing_mm(noisy_target, robust_extent_mm(noisy_target))
    normals = ahead.polish_normals(noisy_target, spacing, wait=False)
    assert normals is not None and normals.shape == noisy_target.shape
    with_ahead = fuse_transforms(noisy_source, noisy_target, icp, ndt, config, surface=ahead)
    without = fuse_transforms(noisy_source, noisy_target, icp, ndt, config)
    assert with_ahead.extra["referee"]["adopted"] and without.extra["referee"]["adopted"]
    np.testing.assert_allclose(with_ahead.T_target_source, without.T_target_source, atol=1e-9)
    assert metrics.gt_point_rmse_mm(source, with_ahead.T_target_source, T_gt) < 0.01
    # A clean scan gets none ahead: a fifth of clean dense pairs neither polish nor are refereed.
    clean = residual_surface(target, config)
    assert not prefetch_polish_normals(clean, source, target, ndt.T_target_source, config)
    assert clean.polish_normals(target, point_spacing_mm(target, robust_extent_mm(target)), wait=False) is None


def test_channels_far_apart_that_fit_alike_are_marked_for_review(views):
    # A plain box is the same after a half turn about its axis: ICP at the truth, NDT turned, both fit the target.
    box = o3d.geometry.TriangleMesh.create_box(200.0, 120.0, 60.0)
    o3d.utility.random.seed(11)
    target = np.asarray(box.sample_points_uniformly(30000).points)
    o3d.utility.random.seed(12)
    part = np.asarray(box.sample_points_uniformly(30000).points)
    T_gt = se3.make_T(se3.rot_z(20.0), [10.0, -5.0, 2.0])
    source = se3.apply(se3.invert(T_gt), part)
    centre = se3.apply(se3.invert(T_gt), np.array([[100.0, 60.0, 30.0]]))[0]
    half_turn = se3.make_T(t=centre) @ se3.make_T(se3.rot_z(180.0)) @ se3.make_T(t=-centre)
    icp, ndt = _stage("icp", T_gt), _stage("ndt", T_gt @ half_turn)
    # Two samplings of the box score 2-3 % apart at either pose (their edges differ); a scan's noise evens that out
    # (the noisy pump body of the table 4 pairs: 0.3 %), so this test allows 5 %.
    config = FusionConfig(use_model=False, split_review_fraction=0.05, split_review_sparse_fraction=0.05)
    fused = fuse_transforms(source, target, icp, ndt, config)
    scores = fused.extra["channel_scores_mm"]
    assert max(scores.values()) < 1.05 * min(scores.values())
    why = fused.extra["channels_review"]
    assert "mm apart" in why and "cannot tell" in why
    result = RegistrationResult(fused.T_target_source, fused.fitness, fused.rmse_mm, 0.1, {"fused": fused})
    assert result.review.startswith("fusion: ICP and NDT ended") and result.to_json()["review"] == result.review
    # The part with its boss is not symmetric: the turned pose fits far worse, nothing to review.
    source, target, T_gt = views
    centre = source.mean(axis=0)
    half_turn = se3.make_T(t=centre) @ se3.make_T(se3.rot_z(180.0)) @ se3.make_T(t=-centre)
    fused = fuse_transforms(source, target, _stage("icp", T_gt), _stage("ndt", T_gt @ half_turn), config)
    assert "channels_review" not in fused.extra
    scores = fused.extra["channel_scores_mm"]
    assert scores["ndt"] > 2.0 * scores["icp"]
    assert metrics.gt_point_rmse_mm(source, fused.T_target_source, T_gt) < 0.01
