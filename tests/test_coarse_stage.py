"""Coarse stage: FPFH + RANSAC fallback and hypothesis verification on generated die-cast pairs (real Open3D)."""

import numpy as np
import pytest
import torch

from registration import metrics, se3
from registration.coarse import CoarseConfig, CoarseModel, EfficientDCP, NetConfig, coarse_align, global_register
from registration.synthetic import make_pair


@pytest.fixture(scope="module")
def big_rotation_pair():
    # 150 deg about a random axis: far outside the network's 60 deg-per-axis training range.
    return make_pair(3_500_000, family="bracket", n_points=6000, noise_mm=0.1, rotation="fixed", rotation_deg=150.0)


def _untrained_model() -> CoarseModel:
    torch.manual_seed(0)
    net = EfficientDCP(NetConfig(k=8, edge_dims=(16, 16, 32, 32), emb_dims=32, heads=2, ff_dims=64, groups=4))
    return CoarseModel(net, "edcp-untrained", {"n_points": 128})


def test_fpfh_ransac_recovers_a_large_rotation(big_rotation_pair):
    p = big_rotation_pair
    r = global_register(p.source, p.target)
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 10.0
    assert r.fitness > 0.5 and r.extra["voxel_mm"] > 0


def test_a_wrong_network_guess_is_caught_by_the_fallback(big_rotation_pair):
    p = big_rotation_pair
    r = coarse_align(p.source, p.target, CoarseConfig(network_iterations=1), model=_untrained_model())
    names = [h["name"] for h in r.extra["hypotheses"]]
    assert names[:4] == ["network", "identity", "centroid", "ransac"]
    assert all("+flip_" in n for n in names[4:]) and len(names) == 7  # the leader's principal-axis flips
    assert r.extra["chosen"].startswith("ransac"), r.extra["hypotheses"]
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 3.0
    assert r.converged and r.method == "coarse" and se3.is_rigid(r.T_target_source)
    for h in r.extra["hypotheses"]:
        assert set(h) >= {"name", "fitness", "rmse_mm", "T_target_source"} and np.shape(h["T_target_source"]) == (4, 4)
    assert r.extra["hypotheses"][0]["model_version"] == "edcp-untrained"


def test_a_robot_pose_prior_is_a_hypothesis():
    p = make_pair(3_500_001, family="pump_body", n_points=5000, noise_mm=0.1, rotation="uniform")
    prior = p.T_target_source @ se3.make_T(se3.rotation_about_axis([1.0, 1.0, 0.0], 4.0), [2.0, -1.0, 0.5])
    cfg = CoarseConfig(use_network=False, use_fallback="never", include_centroid=False, symmetry_flips=False)
    r = coarse_align(p.source, p.target, cfg, prior_T_target_source=prior)
    assert [h["name"] for h in r.extra["hypotheses"]] == ["prior", "identity"]
    assert r.extra["chosen"] == "prior"
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0  # the short ICP refined it


def test_bad_input_names_the_cloud():
    good = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(ValueError, match="target"):
        coarse_align(good, np.zeros((5, 2)), CoarseConfig(use_network=False))
    with pytest.raises(ValueError, match="source"):
        coarse_align(np.full((50, 3), np.nan), good, CoarseConfig(use_network=False))


def test_fallback_on_the_cached_level_clouds_recovers_a_large_rotation(big_rotation_pair):
    # The coarse stage hands RANSAC its verifier's voxel level instead of downsampling the scans again.
    from registration.coarse.fallback import pair_voxel_mm
    from registration.preprocess import prepare

    p = big_rotation_pair
    pp = prepare(p.source, p.target, None)
    v = pair_voxel_mm(pp.target, 2500)
    r = global_register(pp.level("source", v)[0], pp.level("target", v)[0], voxel_mm=v, downsampled=True)
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 10.0
    with pytest.raises(ValueError, match="voxel_mm"):
        global_register(p.source, p.target, downsampled=True)


def test_finalists_that_verified_to_one_pose_are_not_rescored():
    # A small rotation: identity and the centroid guess both verify to the truth; nothing is left to decide.
    p = make_pair(
        3_500_002, family="bracket", n_points=6000, noise_mm=0.05, rotation="fixed", rotation_deg=4.0,
        translation="uniform", max_translation_mm=2.0,
    )  # fmt: skip
    cfg = CoarseConfig(use_network=False, use_fallback="never", symmetry_flips=False)
    r = coarse_align(p.source, p.target, cfg)
    hyps = {h["name"]: h for h in r.extra["hypotheses"]}
    assert set(hyps) == {"identity", "centroid"}
    assert se3.max_motion_mm(se3.from_list(hyps["identity"]["T_target_source"]),
                             se3.from_list(hyps["centroid"]["T_target_source"]), 100.0) < 0.05  # fmt: skip
    assert "fine_rescore_runs" not in r.extra["timings"]
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    # Two distinct poses near the top fitness are still re-scored at the finer voxel.
    flipped = coarse_align(p.source, p.target, cfg.model_copy(update={"symmetry_flips": True, "finalist_margin": 1.0}))
    assert flipped.extra["timings"]["fine_rescore_runs"] >= 2
    assert metrics.rotation_error_deg(flipped.T_target_source, p.T_target_source) < 1.0
