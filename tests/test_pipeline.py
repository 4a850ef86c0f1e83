"""The whole pipeline on generated pairs: ground truth recovered end to end, a CAD-mesh target, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from registration import metrics, se3
from registration.pipeline import PipelineConfig, load_models, register
from registration.results import STAGES, RegistrationResult, weakly_held
from registration.synthetic import ScannerConfig, make_pair, make_part, scan_views
from registration.visibility import VisibilityConfig

LIMIT = VisibilityConfig().max_violation


@pytest.fixture(scope="module")
def config():
    from registration.coarse.model import shipped_weights_path

    if not shipped_weights_path().is_file():  # until the coarse weights ship: FPFH + RANSAC hypotheses only
        return PipelineConfig(coarse={"use_network": False})
    return PipelineConfig()


@pytest.fixture(scope="module")
def models(config):
    return load_models(config)


def _gt_rmse(pair, T):
    pts = pair.clean_source if pair.clean_source is not None else pair.source
    return metrics.gt_point_rmse_mm(pts, T, pair.T_target_source)


@pytest.mark.parametrize("seed,noise", [(12, 0.0), (12, 0.1)])
def test_register_recovers_ground_truth_end_to_end(config, models, seed, noise):
    # Table 1 protocol: up to 60 deg per axis and 150 mm per axis off.
    pair = make_pair(seed, n_points=10000, noise_mm=noise, max_rotation_deg=60.0, max_translation_mm=150.0)
    res = register(pair.source, pair.target, config, models)
    assert res.error is None, res.error
    assert set(res.stages) == set(STAGES)
    assert metrics.rotation_error_deg(res.T_target_source, pair.T_target_source) < 0.1
    # Noisy flat cover: the fusion residual cannot see NDT sliding 0.2 mm in-plane (README, Table 4), hence 0.2.
    assert _gt_rmse(pair, res.T_target_source) < (0.1 if noise == 0 else 0.2)
    assert se3.is_rigid(res.T_target_source)
    # The target's sensor allows the right pose: no review.
    assert res.review is None and res.stages["fused"].extra["visibility_violation"] < LIMIT
    w = res.fusion_weights
    assert abs(w["icp"] + w["ndt"] - 1) < 1e-9 and 0 <= w["ndt"] <= 1
    assert "fusion" in res.model_versions and ("coarse" in res.model_versions) == config.coarse.use_network
    assert res.config_fingerprint == config.fingerprint() and res.seconds > 0
    back = RegistrationResult.from_json(res.to_json())
    np.testing.assert_allclose(back.T_target_source, res.T_target_source)


def test_an_overlap_that_is_mostly_one_face_is_marked_for_review(config, models, gearbox_pair_on_one_face):
    # `make demo`'s gearbox housing, views 2 -> 1 (tests/test_icp.py builds the same pair): the overlap is mostly one
    # face, an ICP level finds its point-to-plane normal equations rank deficient, and the final position along the
    # face rests on few points (the flow ended this pair 0.15 mm off). A user must hear of it.
    source, target, truth, prior = gearbox_pair_on_one_face
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    assert metrics.rotation_error_deg(res.T_target_source, truth) < 1.0  # registered, not flipped
    assert any(level["degenerate"] for level in res.stages["icp"].extra["levels"])
    assert res.review is not None and "overlap weakly held" in res.review, res.review
    assert RegistrationResult.from_json(res.to_json()).review == res.review  # the archived JSON says it too


def test_a_prior_the_verification_slides_along_a_face_stands_as_given_and_the_pair_is_marked(
    config, models, gearbox_pair_the_verifier_slides
):
    # Before CoarseConfig.prior_keep_margin the coarse stage left this pair 14.5 mm GT RMS off (the robot pose, 0.73
    # mm off, verified to dense fitness 0.745 against its own 0.906), and the final pose was NDT's by luck.
    source, target, truth, prior = gearbox_pair_the_verifier_slides
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    coarse = res.stages["coarse"]
    h = next(h for h in coarse.extra["hypotheses"] if h["name"] == "prior")
    assert h.get("kept_as_given") and h["given_dense_fitness"] > h["verified_dense_fitness"] + 0.1
    assert metrics.gt_point_rmse_mm(source, coarse.T_target_source, truth) < 0.5
    assert metrics.rotation_error_deg(res.T_target_source, truth) < 0.5
    # Its ICP level tests 1.2e-4, above the regularising ratio and below the review's: a person hears of it (the
    # final GICP level slides ~1 mm along the face, and no fit residual shows it).
    levels = res.stages["icp"].extra["levels"]
    assert not any(lv["degenerate"] for lv in levels) and any(lv["weakly_held"] for lv in levels)
    assert res.review is not None and "overlap weakly held" in res.review, res.review


def test_a_kept_prior_the_finer_rescore_slides_along_a_face_stands_as_given_there_too(
    config, models, gearbox_pair_the_rescore_slides
):
    # The verification kept this robot pose as given (0.32 mm GT RMS off); the finalists' finer re-score then slid it
    # 6.5 mm along the overlap's face (dense fitness 0.90 -> 0.79, 5.5 % of the source in the target's free space),
    # the fine channels followed and the pair ended 5.5 mm off, marked only by the visibility review. `bench days`
    # found it (2026-11-23/SYN139943-00000/1-2).
    source, target, truth, prior = gearbox_pair_the_rescore_slides
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    coarse = res.stages["coarse"]
    assert coarse.extra["chosen"] == "prior" and coarse.extra["timings"].get("prior_rescore_kept") == 1
    np.testing.assert_allclose(coarse.T_target_source, prior, atol=1e-9)
    assert metrics.gt_point_rmse_mm(source, res.T_target_source, truth) < 0.2


def test_a_kept_prior_that_pairs_more_raw_points_beats_a_stalled_slide(
    config, models, bracket_pair_a_slide_outfits_at_the_voxel
):
    # The robot pose (0.68 mm GT RMS off) verified at 0.41 against 0.68 for the network's pose slid 20 mm along a face,
    # below the finalist margin, yet fits better at a point spacing (0.446 against 0.374); the slide agreed with the
    # robot in rotation, the channels started 20 mm off and the pair ended there (`bench days`, seed 0:
    # 2026-11-23/SYN39943-00002/0-1). It is still reported failed: neither channel converges on this small overlap.
    source, target, truth, prior = bracket_pair_a_slide_outfits_at_the_voxel
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is not None or res.review is not None
    coarse = res.stages["coarse"]
    assert coarse.extra["chosen"] == "prior" and coarse.extra["timings"].get("prior_over_stalled_leader") == 1
    assert metrics.gt_point_rmse_mm(source, coarse.T_target_source, truth) < 1.0
    assert metrics.gt_point_rmse_mm(source, res.T_target_source, truth) < 1.0


def test_a_pose_that_fits_where_neither_channel_converged_is_kept_for_review(
    config, models, bracket_pair_neither_channel_calls_converged
):
    # ICP's final residual (0.66 mm) is past 0.4 of its 1.6 mm gate and NDT's fitness (0.36) under 0.5, on poses 0.003
    # and 0.006 mm off: the pair was reported failed, "the clouds may not overlap", though the fused pose pairs 94 %.
    source, target, truth, prior = bracket_pair_neither_channel_calls_converged
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert not res.stages["icp"].converged and not res.stages["ndt"].converged
    assert res.error is None, res.error
    assert res.review is not None and "neither fine channel met its convergence test" in res.review, res.review
    assert metrics.gt_point_rmse_mm(source, res.T_target_source, truth) < 0.1
    assert RegistrationResult.from_json(res.to_json()).review == res.review  # the archive says it too


def test_a_robot_pose_its_verification_turns_about_the_bore_stands_as_given(
    config, models, pump_pair_whose_prior_verification_turns
):
    # A held-out `make demo` day (seed 2, 2026-12-03: SYN239953-00001, a pump body, views 1 -> 0). The robot pose is
    # 0.05 deg off; the coarse verifier's short ICP turns it 25 deg about the bore, to a pose that pairs about as much
    # of the target at a point spacing (keeping that slid prior once left the pair 48 mm GT RMS off). A robot errs by a
    # degree or two, not 25: the pose stands as given (prior_max_turn_deg) and the pair registers.
    source, target, truth, prior = pump_pair_whose_prior_verification_turns
    assert metrics.rotation_error_deg(prior, truth) < 0.1
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    h = next(h for h in res.stages["coarse"].extra["hypotheses"] if h["name"] == "prior")
    assert h["kept_as_given"] and h["kept_as_given_why"].startswith("turned"), h.get("kept_as_given_why")
    assert metrics.rotation_error_deg(se3.from_list(h["fine_T_target_source"]), truth) < 0.5
    assert metrics.gt_point_rmse_mm(source, res.T_target_source, truth) < 0.05
    assert res.review is None, res.review


def test_a_robot_pose_held_as_given_beats_a_rescue_a_turn_away(config, models, pump_pair_a_rescue_turns_away):
    # `bench days` (seed 0, 2026-11-04/SYN39924-00001/1-2): the robot pose, 0.07 deg off, verified 25 deg about the
    # bore; the stage's rescue then found a pose 60 deg off that paired more still, the prior's slid pose lost to it and
    # the pair ended 55 mm GT RMS off, marked "pass a robot-pose prior" though one was passed.
    source, target, truth, prior = pump_pair_a_rescue_turns_away
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    coarse = res.stages["coarse"]
    assert coarse.extra["chosen"] == "prior", coarse.message
    assert metrics.rotation_error_deg(coarse.T_target_source, truth) < 0.5
    assert metrics.gt_point_rmse_mm(source, res.T_target_source, truth) < 0.05


def test_where_every_channel_turns_off_a_held_robot_pose_that_pose_is_returned_marked(
    config, models, pump_pair_both_channels_turn_off_the_robot_pose
):
    # `bench days` (seed 0, 2026-11-15/SYN39935-00001/1-2): on this sparse pump body the geometry pairs more turned
    # about the bore than where the views are; the coarse stage held the robot pose (0.06 deg off) as given, then both
    # fine channels turned 11-14 deg from it and the fused pose ended 77 mm GT RMS off (135 mm before the hold). Held,
    # the pose keeps the robot's rotation (0.06 deg off) with a translation fitted to the scan.
    source, target, truth, prior = pump_pair_both_channels_turn_off_the_robot_pose
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    fused = res.stages["fused"]
    assert fused.extra.get("held") and set(fused.extra["ruled_out"]) == {"icp", "ndt"}, fused.message
    for name in ("icp", "ndt"):  # the channels did walk: the hold is what keeps the pose
        assert metrics.rotation_error_deg(res.stages[name].T_target_source, truth) > 5.0
    np.testing.assert_allclose(res.T_target_source[:3, :3], prior[:3, :3], atol=1e-9)  # the robot's rotation
    assert fused.extra["held_translation"]["kept"]  # and a translation fitted to the scan: 0.68 -> 0.27 mm
    assert metrics.gt_point_rmse_mm(source, res.T_target_source, truth) < 0.5 * metrics.gt_point_rmse_mm(
        source, prior, truth
    )
    assert res.review is not None and "every fine channel turned off the robot pose" in res.review, res.review


def test_an_icp_whose_finest_level_still_slides_marks_the_pair(config, models, gearbox_pair_icp_slides_unsettled):
    # No level tests below the review's eigenvalue ratio, yet the finest level is still moving at its last iteration:
    # where the fit is flat along a face, where it stops is not where the data put it. Without the polish (as below
    # 15k points) the fusion keeps ICP's pose (0.17 mm GT RMS), so the mark must say so.
    source, target, truth, prior = gearbox_pair_icp_slides_unsettled
    unpolished = config.model_copy(update={"fusion": config.fusion.model_copy(update={"polish_min_points": 50_000})})
    res = register(source, target, unpolished, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    icp = res.stages["icp"]
    assert icp.converged and not icp.extra["levels"][-1]["converged"]
    assert not any(lv["weakly_held"] for lv in icp.extra["levels"])
    assert metrics.rotation_error_deg(res.T_target_source, truth) < 0.5  # registered, not flipped
    assert res.review is not None and "was still moving" in res.review, res.review
    # Had the fusion taken NDT's pose, ICP's slide would not be in the result: no mark for it.
    ndt = res.stages["ndt"]
    assert weakly_held(icp, fused=ndt, ndt=ndt) is None
    assert "was still moving" in weakly_held(icp, fused=icp, ndt=ndt)


def test_the_polish_brings_an_unsettled_icp_in_on_a_20k_scan(config, models, gearbox_pair_icp_slides_unsettled):
    # The same pair with the defaults: ICP and NDT end 0.1-0.2 mm apart at residuals the filter cannot rank, and the
    # full-resolution minimum (polish or referee, from 15k points) lands nearer the truth than either channel.
    source, target, truth, prior = gearbox_pair_icp_slides_unsettled
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    fused = res.stages["fused"].extra
    assert fused["polish"].get("ran") or fused["referee"].get("ran")
    gt = {k: metrics.gt_point_rmse_mm(source, res.stages[k].T_target_source, truth) for k in ("icp", "ndt")}
    final = metrics.gt_point_rmse_mm(source, res.T_target_source, truth)
    assert final < 0.1 and final < min(gt.values()), (final, gt)
    assert "polish moved" not in (res.review or "")  # it moved the pose 0.2 mm, onto the truth


def test_a_polish_that_moves_a_sparse_pose_far_marks_the_pair(config, models, gearbox_pair_the_polish_moves_far):
    # A held-out demo gearbox housing (20k points, 3.3 mm spacing): ICP 0.36 mm off, NDT 1.18 mm, and the polish moves
    # the fused pose 2.4 mm to 1.2 mm off, with no other reason to look. On a sparse scan the polish's minimum and
    # the channels that far apart are two estimates that disagree: the pair must not pass silently.
    source, target, truth, prior = gearbox_pair_the_polish_moves_far
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    polish = res.stages["fused"].extra["polish"]
    assert polish["ran"] and polish["kept"] and polish["moved_mm"] > config.fusion.polish_review_mm
    assert res.review is not None and "the full-resolution polish moved the pose" in res.review, res.review
    # The same move on a dense scan (the edges hold the minimum there) or with the review off: no mark.
    from registration.fusion import _polish_review

    assert _polish_review(polish, 200_000, 0.3, config.fusion) is None
    assert _polish_review(polish, len(target), 3.3, config.fusion.model_copy(update={"polish_review_mm": 0})) is None
    # 60k points a view is still sparse (bench days at 60k: a 50k bound left 10 past spec unmarked, 5 polished far).
    assert "polish moved the pose" in (_polish_review(polish, 60_000, 1.0, config.fusion) or "")


def test_a_sparse_pose_polished_past_three_times_the_precision_is_marked(
    config, models, bracket_pair_the_polish_moves_off_icp
):
    # A held-out demo bracket (20k points): ICP ends 3 um off, NDT 0.22 mm, with residuals 0.6 % apart, and the polish
    # moves the fused pose 0.42 mm (RMS) to about 0.2 mm off, scoring within its tolerance of the fused pose. No score
    # ranks the two, so the pose cannot be claimed to 0.1 mm and the pair must not pass unmarked.
    source, target, truth, prior = bracket_pair_the_polish_moves_off_icp
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    polish = res.stages["fused"].extra["polish"]
    assert polish["ran"] and polish["kept"] and config.fusion.polish_review_mm < polish["moved_mm"] < 0.75
    gt = {k: metrics.gt_point_rmse_mm(source, res.stages[k].T_target_source, truth) for k in ("icp", "ndt")}
    assert gt["icp"] < 0.01 < 0.1 < gt["ndt"], gt  # the channels are as described: one right, one not
    assert res.review is not None and "the full-resolution polish moved the pose" in res.review, res.review


def test_channels_a_millimetre_apart_whose_residuals_differ_by_under_two_percent_are_marked(
    config, models, gearbox_pair_whose_channels_fit_alike
):
    # A demo gearbox housing (20k points): ICP ends 0.025 mm off, NDT 0.64 mm, 1.2 mm apart, and their residuals are
    # 1.06 % apart: past the 1 % that dense scans are held to, but on a scan this sparse no ranking. The pose ended
    # 0.19 mm off and must not pass unmarked.
    source, target, truth, prior = gearbox_pair_whose_channels_fit_alike
    res = register(source, target, config, models, prior_T_target_source=prior)
    assert res.error is None, res.error
    gt = {k: metrics.gt_point_rmse_mm(source, res.stages[k].T_target_source, truth) for k in ("icp", "ndt")}
    assert gt["icp"] < 0.05 and gt["ndt"] > 0.5, gt
    scores = res.stages["fused"].extra["channel_scores_mm"]
    ratio = max(scores.values()) / min(scores.values())
    assert 1.0 + config.fusion.split_review_fraction < ratio < 1.0 + config.fusion.split_review_sparse_fraction, scores
    assert res.review is not None and "ICP and NDT ended 1.2 mm apart" in res.review, res.review


def test_a_channel_that_turns_away_from_a_kept_prior_is_left_out_and_icp_starts_at_the_verified_voxel(config, models):
    # `bench coarse`'s uniform-SO(3) pair 87 at 200k points a view (a pump body), the robot pose 2 deg off: from the
    # verified voxel (the default) ICP holds the truth; with its wide first level instead (0.04 of the diagonal,
    # point-to-point, the start for an unverified pose) it turns the part 61 deg about its bore, where the fusion's
    # residual cannot tell that pose from the truth. A channel that far from a kept prior takes no part.
    from bench.coarse import robot_prior, so3_pair
    from registration.icp import align_prepared
    from registration.pipeline import coarse_stage, fine_start
    from registration.preprocess import prepare

    pair = so3_pair(87)
    prior = robot_prior(pair, 87)
    res = register(pair.source, pair.target, config, models, prior_T_target_source=prior)
    assert res.stages["coarse"].extra["chosen"] == "prior" and res.error is None
    assert metrics.rotation_error_deg(res.stages["coarse"].T_target_source, pair.T_target_source) < 1.0
    assert res.stages["icp"].extra["verified_start"]
    assert metrics.rotation_error_deg(res.stages["icp"].T_target_source, pair.T_target_source) < 0.1
    assert metrics.rotation_error_deg(res.T_target_source, pair.T_target_source) < 0.1

    wide = config.model_copy(update={"icp": config.icp.model_copy(update={"verified_start_voxels": 0.0})})
    res = register(pair.source, pair.target, wide, models, prior_T_target_source=prior)
    assert metrics.rotation_error_deg(res.stages["icp"].T_target_source, pair.T_target_source) > 45.0
    fused = res.stages["fused"]
    assert set(fused.extra["ruled_out"]) == {"icp"} and "icp left out: turned" in fused.message
    assert fused.extra["weights"]["ndt"] == 1.0
    assert metrics.rotation_error_deg(res.T_target_source, pair.T_target_source) < 10.0
    # The start `register` and the flow's ICP task take: the verified voxel travels with the coarse pose, and
    # prior_start_voxels sets ICP's start there from a kept prior where ICPConfig leaves it off.
    p = prepare(pair.source, pair.target, None)
    coarse = coarse_stage(pair.source, pair.target, config, models, prior, p)
    start, icp = fine_start(p, coarse, wide)
    assert start.init_voxel_mm == coarse.extra["voxel_mm"] and icp.verified_start_voxels == 0.0
    at_voxel = wide.model_copy(update={"prior_start_voxels": 1.0})
    start, icp = fine_start(p, coarse, at_voxel)
    assert icp.verified_start_voxels == 1.0
    held = align_prepared(start, icp)
    assert metrics.rotation_error_deg(held.T_target_source, pair.T_target_source) < 0.1


def test_prior_walk_offs_leaves_out_only_a_channel_that_turned_away_from_a_kept_prior():
    from registration.pipeline import prior_walk_offs
    from registration.results import StageResult

    T = se3.make_T(se3.rotation_about_axis([0, 0, 1], 20.0), [1.0, 0.0, 0.0])
    near = StageResult("icp", se3.make_T(se3.rotation_about_axis([0, 0, 1], 3.0)) @ T)
    far = StageResult("ndt", se3.make_T(se3.rotation_about_axis([1, 0, 0], 40.0)) @ T)
    kept = StageResult("coarse", T, extra={"chosen": "prior"})
    cfg = PipelineConfig()
    out = prior_walk_offs(kept, {"icp": near, "ndt": far}, cfg)
    assert set(out) == {"ndt"} and "turned 40 deg" in out["ndt"]
    assert prior_walk_offs(kept, {"icp": far, "ndt": far}, cfg) == {}  # both walked off: none is preferred
    assert prior_walk_offs(StageResult("coarse", T, extra={"chosen": "ransac"}), {"icp": near, "ndt": far}, cfg) == {}
    assert (
        prior_walk_offs(kept, {"icp": near, "ndt": far}, cfg.model_copy(update={"prior_max_rotation_deg": None})) == {}
    )


def test_from_a_robot_pose_held_against_a_turn_every_channel_past_its_turn_is_left_out_and_the_pose_held():
    from registration.pipeline import prior_fusion_args
    from registration.results import StageResult

    T = se3.make_T(se3.rotation_about_axis([0, 0, 1], 20.0), [1.0, 0.0, 0.0])
    prior = {"name": "prior", "T_initial": se3.as_list(T), "kept_as_given_why": "turned 24 deg"}
    held = StageResult("coarse", T, extra={"chosen": "prior", "hypotheses": [prior]})
    seven = StageResult("icp", se3.make_T(se3.rotation_about_axis([0, 0, 1], 7.0)) @ T)
    three = StageResult("icp", se3.make_T(se3.rotation_about_axis([0, 0, 1], 3.0)) @ T)
    far = StageResult("ndt", se3.make_T(se3.rotation_about_axis([1, 0, 0], 40.0)) @ T)
    cfg = PipelineConfig()
    out = prior_fusion_args(held, {"icp": seven, "ndt": far}, cfg)  # the coarse stage's 5 deg, not 10
    assert set(out["ruled_out"]) == {"icp", "ndt"} and "held as given" in out["ruled_out"]["icp"]
    np.testing.assert_array_equal(out["held_T_target_source"], T)
    assert set(prior_fusion_args(held, {"icp": three, "ndt": far}, cfg)["ruled_out"]) == {"ndt"}
    # A prior kept because it fits better (a slide along a face), not against a turn: the usual 10 deg, nothing held.
    slid = StageResult(
        "coarse", T, extra={"chosen": "prior", "hypotheses": [{**prior, "kept_as_given_why": "fits better"}]}
    )
    out = prior_fusion_args(slid, {"icp": seven, "ndt": far}, cfg)
    assert set(out["ruled_out"]) == {"ndt"} and out["held_T_target_source"] is None


def test_scan_registers_to_its_cad_mesh(config, models):
    part = make_part("gearbox_housing", seed=5)
    rng = np.random.default_rng(5)
    view = scan_views(part, 1, ScannerConfig(n_points=5000, noise_mm=0.0, outlier_fraction=0.0), rng)[0]
    T_gt = view.T_world_sensor
    # A one-sided scan fits a near-symmetric housing flipped too (verified fitness 0.97 at 180 deg): against a
    # whole CAD model the robot pose, a few degrees and millimetres off, is what tells the two apart.
    prior = se3.make_T(se3.rotation_about_axis([1, 2, 3], 5.0), [5.0, -5.0, 5.0]) @ T_gt
    cfg = config.model_copy(update={"mesh_max_points": 60_000})
    res = register(view.points, part, cfg, models, prior_T_target_source=prior)  # the mesh is sampled
    assert res.error is None, res.error
    assert metrics.rotation_error_deg(res.T_target_source, T_gt) < 0.1
    assert metrics.gt_point_rmse_mm(view.points, res.T_target_source, T_gt) < 0.1


def test_accuracy_setting_polishes_a_scan_one_way_against_its_cad_mesh(config, models):
    part = make_part("pump_body", seed=6)
    rng = np.random.default_rng(6)
    view = scan_views(part, 1, ScannerConfig(n_points=60_000, noise_mm=0.1), rng)[0]
    T_gt = view.T_world_sensor
    prior = se3.make_T(se3.rotation_about_axis([1, 2, 3], 3.0), [3.0, -3.0, 3.0]) @ T_gt
    cfg = config.accuracy().model_copy(update={"mesh_max_points": 60_000})
    res = register(view.points, part, cfg, models, prior_T_target_source=prior)
    polish = res.stages["fused"].extra["polish"]
    # The model's sample is exact: the scan on its planes, not the model on the scan's noisy ones.
    assert polish["ran"] and "symmetric" not in polish
    assert metrics.gt_point_rmse_mm(view.points, res.T_target_source, T_gt) < 0.05


@pytest.mark.parametrize(
    "which,cloud,match",
    [
        ("source", np.zeros((0, 3)), "source: the cloud is empty"),
        ("target", np.full((100, 3), np.nan), "target: 100 of 100 points have NaN"),
        ("source", np.zeros((10, 2)), r"source: expected an \(N, 3\)"),
    ],
)
def test_bad_input_names_the_cloud(config, models, which, cloud, match):
    good = np.random.default_rng(0).normal(size=(500, 3))
    args = (cloud, good) if which == "source" else (good, cloud)
    with pytest.raises(ValueError, match=match):
        register(*args, config, models)


def test_no_overlap_is_an_error_not_a_confident_answer(config, models):
    pair = make_pair(3, n_points=3000)
    rng = np.random.default_rng(1)
    lo, hi = pair.target.min(axis=0), pair.target.max(axis=0)
    blob = rng.uniform(lo, hi, size=(600, 3)) + 5000.0  # a volume of stray points, no surface in common
    res = register(blob, pair.target, config, models)
    assert res.error is not None and "overlap" in res.error
    assert not res.stages["fused"].converged


def _so3_pump_body():
    # A bench SO(3) pair (coarse test split, pair 57): a quarter turn of the pump body out-fits the truth at 6k points.
    from registration.coarse.train import SPLIT_SEEDS

    return make_pair(SPLIT_SEEDS["test"] + 10_057, n_points=6000, noise_mm=0.1, rotation="uniform",
                     scale_range=(0.95, 1.05))  # fmt: skip


def test_a_robot_prior_outvotes_a_symmetry_of_the_part(config, models):
    from registration.pipeline import coarse_stage

    pair = _so3_pump_body()
    rng = np.random.default_rng(0)
    # A robot reports the view pose to a couple of degrees and millimetres.
    prior = se3.make_T(se3.rotation_about_axis(rng.normal(size=3), 2.0), rng.normal(0, 3.0, 3)) @ pair.T_target_source
    geometry = coarse_stage(pair.source, pair.target, config, models)
    assert metrics.rotation_error_deg(geometry.T_target_source, pair.T_target_source) > 45.0  # the symmetry wins
    trusted = coarse_stage(pair.source, pair.target, config, models, prior)
    # Re-scored among the finalists at the fine voxel the prior fits as well as the quarter turn (0.909 against
    # 0.902): kept within the slack, before the symmetry rule (a winner > 10 deg from a prior that verified in place).
    assert trusted.extra["chosen"] == "prior" and "kept the prior instead" in trusted.message
    assert metrics.rotation_error_deg(trusted.T_target_source, pair.T_target_source) < 2.0


def test_a_wrong_robot_prior_does_not_outvote_the_geometry(config, models):
    from registration.pipeline import coarse_stage

    pair = make_pair(3_500_010, family="bracket", n_points=6000, noise_mm=0.1, rotation="uniform")
    wrong = se3.make_T(se3.rotation_about_axis([0.3, -1.0, 0.5], 90.0), [20.0, 0.0, -10.0]) @ pair.T_target_source
    r = coarse_stage(pair.source, pair.target, config, models, wrong)
    assert r.extra["chosen"] != "prior"
    assert metrics.rotation_error_deg(r.T_target_source, pair.T_target_source) < 10.0


def test_a_slid_pose_the_target_sensor_rules_out_is_marked_for_review(config, models):
    # A table 4 gearbox housing (seed 30,011, clean, 200k points a view) on which every coarse finalist slid along
    # its faces and the fine channels kept the slide (6 mm off): the fits cannot tell, the target's sensor can (8 %
    # of the source lies where its beams went through). The pair is registered and marked for review.
    pair = make_pair(
        30_011, n_points=200_000, noise_mm=0.0, rotation="per_axis", max_rotation_deg=60.0,
        translation="uniform", max_translation_mm=150.0,
    )  # fmt: skip
    res = register(pair.source, pair.target, config, models)
    assert res.error is None
    fused = res.stages["fused"]
    # The known miss (README: known failures); when a stage learns to find the truth here, this pair moves to the
    # recovered tests and the review must go away with it.
    assert _gt_rmse(pair, res.T_target_source) > 1.0
    assert fused.extra["visibility_violation"] > LIMIT
    assert res.review and "sensor saw through" in res.review
    assert res.to_json()["review"] == res.review


def test_a_prior_that_agrees_with_the_chosen_pose_settles_its_ambiguity_and_one_that_does_not_says_why():
    from registration.pipeline import _prefer_prior
    from registration.results import StageResult

    T_win = se3.make_T(se3.rotation_about_axis([0, 0, 1], 30.0), [1.0, 2.0, 3.0])
    T_prior = se3.make_T(se3.rotation_about_axis([0, 0, 1], 33.0), [1.0, 2.0, 3.0])  # 3 deg off the winner

    def coarse(prior_fitness, T_p=T_prior):
        prior = {"name": "prior", "fitness": prior_fitness, "rmse_mm": 1.0, "T_target_source": se3.as_list(T_p),
                 "T_initial": se3.as_list(T_p)}  # fmt: skip
        extra = {"hypotheses": [prior], "chosen": "ransac", "ambiguous": "turn fits as well"}
        return StageResult("coarse", T_win.copy(), fitness=0.95, rmse_mm=1.0, message="chose ransac", extra=extra)

    agrees = coarse(0.5)  # fits far worse, but where the winner is: the robot confirms the geometry's choice
    _prefer_prior(agrees, PipelineConfig())
    assert agrees.extra["chosen"] == "ransac" and agrees.extra["ambiguous"] is None and "agrees" in agrees.message
    np.testing.assert_allclose(agrees.T_target_source, T_win)
    # 90 deg away and fitting far worse (a wrong pose reported): the winner stays flagged, with the prior's numbers.
    T_far = se3.make_T(se3.rotation_about_axis([0, 0, 1], 120.0), [1.0, 2.0, 3.0])
    far = coarse(0.3, T_far)
    _prefer_prior(far, PipelineConfig())
    assert far.extra["chosen"] == "ransac" and "the prior given was not kept" in far.extra["ambiguous"]
    # Fitting worse but within prior_min_fitness_ratio, verified in place, the winner 90 deg away: a symmetry.
    symmetric = coarse(0.75, T_far)
    _prefer_prior(symmetric, PipelineConfig())
    assert symmetric.extra["chosen"] == "prior" and "a symmetry" in symmetric.message
    # Within the fitness slack: the prior is kept, at its finest pose where the stage re-scored it.
    kept = coarse(0.94, T_far)
    _prefer_prior(kept, PipelineConfig())
    assert kept.extra["chosen"] == "prior" and kept.extra["ambiguous"] is None
    np.testing.assert_allclose(kept.T_target_source, T_far)
    rescored = coarse(0.5, T_far)
    T_fine = se3.make_T(se3.rotation_about_axis([0, 0, 1], 119.0), [1.0, 2.0, 3.0])
    prior = rescored.extra["hypotheses"][0]
    prior.update({"fine_T_target_source": se3.as_list(T_fine), "fine_fitness": 0.94, "fine_rmse_mm": 0.5})
    _prefer_prior(rescored, PipelineConfig())
    assert rescored.extra["chosen"] == "prior" and rescored.fitness == 0.94 and rescored.rmse_mm == 0.5
    np.testing.assert_allclose(rescored.T_target_source, T_fine)


def test_a_flat_bracket_verified_in_place_stays_there(tmp_path, config, models):
    # `make demo`'s 2026-12-18 bracket (part 2, views 1-2; 20k points, sigma 0.05 mm): the coarse stage kept the robot
    # pose, verified 0.065 mm GT RMS off. ICP's wide first level (point-to-point, 0.04 of the diagonal) slid it 2-5 mm
    # along the plate, NDT ended 0.8 mm off and the fusion blended them to 0.31-1.57 mm, unflagged. From the verified
    # voxel ICP holds it (0.03 mm). The polish (from 15k points) then ends 0.26 mm off: the full-resolution minimum
    # of this flat plate at 1.1 mm spacing lies there (0.14-0.35 mm with 1-4 associations or 0.5-1.5 spacing gates),
    # where ICP's finest level still moved after 60 iterations; so the pair must be marked, not passed silently.
    from datetime import date

    from registration.synthetic.config import ScannerConfig as Scanner
    from registration.synthetic.config import SynthConfig
    from registration.synthetic.dataset import synth_part
    from storage.datasets import stamp_base_ns, write_inbox_part
    from tasks.pairs import discover_pairs, load_pair

    day = date(2026, 12, 18)
    cfg = SynthConfig(parts=3, views=3, seed=day.toordinal() % 100_000, scanner=Scanner(n_points=20_000, noise_mm=0.05))
    sp = synth_part(cfg, 2, base_stamp_ns=stamp_base_ns(day))
    write_inbox_part(tmp_path, day, sp, station=cfg.station)
    ref = next(r for r in discover_pairs(tmp_path, day, day) if r.pair_id.endswith("/1-2"))
    assert ref.family == "bracket"
    pair = load_pair(ref)
    res = register(pair.source, pair.target, config, models, prior_T_target_source=pair.prior_T_target_source)
    assert res.error is None and res.stages["icp"].extra["verified_start"]
    gt = pair.gt_T_target_source
    assert metrics.gt_point_rmse_mm(pair.source, res.stages["coarse"].T_target_source, gt) < 0.1
    assert metrics.gt_point_rmse_mm(pair.source, res.stages["icp"].T_target_source, gt) < 0.1
    final = metrics.gt_point_rmse_mm(pair.source, res.T_target_source, gt)
    assert final < 0.5
    assert final < 0.1 or (res.review is not None and "weakly held" in res.review), (final, res.review)


def test_fine_start_passes_the_verified_voxel_only_for_a_pose_the_coarse_stage_pinned_down():
    from registration.pipeline import fine_start
    from registration.preprocess import prepare
    from registration.results import StageResult

    pair = make_pair(7, n_points=3000)
    p = prepare(pair.source, pair.target, None)
    cfg = PipelineConfig()
    verified = StageResult("coarse", pair.T_target_source, converged=True, extra={"voxel_mm": 4.0})
    start, icp = fine_start(p, verified, cfg)
    assert start.init_voxel_mm == 4.0 and icp.verified_start_voxels == 0.5
    assert np.allclose(start.init_T_target_source, pair.T_target_source)
    # Another pose fitted nearly as well: ICP's wide level searches again.
    ambiguous = StageResult("coarse", pair.T_target_source, converged=True, extra={"voxel_mm": 4.0, "ambiguous": "x"})
    assert fine_start(p, ambiguous, cfg)[0].init_voxel_mm is None
    unverified = StageResult("coarse", pair.T_target_source, extra={"voxel_mm": 4.0})
    assert fine_start(p, unverified, cfg)[0].init_voxel_mm is None
    # Against a CAD model's sample the wide level stays whatever the start.
    assert fine_start(p, verified, cfg, target_is_scan=False)[1].verified_start_voxels == 0.0


def test_the_flows_tasks_register_a_pair_to_the_pose_register_gives(config, models, tmp_path):
    # A nightly run, a backfill from the UI and `medpnet register` must agree on a pair. The flow runs each stage as
    # its own Ray task on a copy of the pair (each channel with only the load task's caches), `register` runs the
    # stages in one process, the channels in two threads. On this held-out demo gearbox housing (20k points, weakly
    # held), while both channels shared the cache the coarse stage had filled, NDT's voxel levels depended on what it
    # held: the flow's NDT pose ended 0.17 mm from `register`'s, and `register`'s fused pose 0.09 or 0.56 mm off from
    # run to run, with which thread built a level first.
    import pickle
    from datetime import date

    from storage.datasets import write_inbox_day
    from tasks.pairs import discover_pairs
    from tasks.stages import RunSpec, coarse_task, fuse_task, icp_task, load_pair_task, ndt_task

    day = date(2026, 11, 30)
    write_inbox_day(tmp_path, day, 1, 3, 1, 20_000)
    ref = next(r for r in discover_pairs(tmp_path, day, day) if r.pair_id == "2026-11-30/SYN139950-00000/1-2")
    spec = RunSpec(
        pipeline_config=config.model_dump(mode="json"), config_fingerprint=config.fingerprint(),
        model_versions=models.versions, catalog_path=str(tmp_path / "catalog.db"), archive_root=str(tmp_path),
    )  # fmt: skip

    def wire(x):  # what Ray's object store does between two tasks
        return pickle.loads(pickle.dumps(x))

    pair = wire(load_pair_task.fn(ref, spec))
    # The load task's range image travels with the pair: the coarse and fuse tasks read it, not one of their own.
    visibility = config.coarse.visibility
    assert pair.prepared.cached_clouds(("range_image", visibility.pixel_spacings), lambda: None) is not None
    coarse = wire(coarse_task.fn(wire(pair), spec))
    channels = {"icp": wire(icp_task.fn(wire(pair), coarse, spec)), "ndt": wire(ndt_task.fn(wire(pair), coarse, spec))}
    fused = fuse_task.fn(wire(pair), channels["icp"], channels["ndt"], spec, coarse=coarse)
    res = register(pair.source, pair.target, config, models, prior_T_target_source=pair.prior_T_target_source)
    for name, stage in {"coarse": coarse, **channels, "fused": fused}.items():
        np.testing.assert_allclose(stage.T_target_source, res.stages[name].T_target_source, atol=1e-9, err_msg=name)
    assert (fused.extra.get("polish_review") is None) == (res.stages["fused"].extra.get("polish_review") is None)


def test_a_channel_that_turns_away_from_a_winner_the_robot_agrees_with_is_left_out():
    # The coarse stage's winner need not be the prior hypothesis itself: where it lies within prior_agree_deg of the
    # robot pose as given, the robot vouches for it as well, and a channel that then turns past prior_max_rotation_deg
    # walked along a symmetry (a held-out demo pump body: NDT 20 deg about the bore, 30 mm off, ICP 0.017 mm).
    from registration.pipeline import prior_walk_offs
    from registration.results import StageResult

    config = PipelineConfig()
    robot = se3.make_T(se3.rotation_about_axis([0, 0, 1], 30.0), [10.0, 0.0, 0.0])

    def stage(T, **extra):
        return StageResult("x", T, extra=extra)

    def coarse_at(T):
        return stage(T, chosen="network", hypotheses=[{"name": "prior", "T_initial": se3.as_list(robot)}])

    near = se3.make_T(se3.rotation_about_axis([1, 0, 0], 2.0), [0, 0, 0]) @ robot  # 2 deg from the robot pose
    walked = se3.make_T(se3.rotation_about_axis([0, 0, 1], 20.0), [0, 0, 0]) @ near
    channels = {"icp": stage(near), "ndt": stage(walked)}
    out = prior_walk_offs(coarse_at(near), channels, config)
    assert list(out) == ["ndt"] and "20 deg from the coarse pose the robot pose agrees with" in out["ndt"]
    # A winner the robot does not vouch for (30 deg from its pose), or no robot pose at all: nothing is left out.
    far = se3.make_T(se3.rotation_about_axis([1, 0, 0], 30.0), [0, 0, 0]) @ robot
    assert prior_walk_offs(coarse_at(far), {"icp": stage(far), "ndt": stage(walked)}, config) == {}
    assert prior_walk_offs(stage(near, chosen="network", hypotheses=[]), channels, config) == {}
    # Both channels walked off: nothing to prefer.
    assert prior_walk_offs(coarse_at(near), {"icp": stage(walked), "ndt": stage(walked)}, config) == {}


def test_the_accuracy_config_changes_only_the_fusion_setting_it_names():
    from registration.fusion import ACCURACY_SETTING

    base = PipelineConfig()
    acc = base.accuracy()
    assert {k: getattr(acc.fusion, k) for k in ACCURACY_SETTING} == ACCURACY_SETTING
    assert acc.fusion.model_copy(update={k: getattr(base.fusion, k) for k in ACCURACY_SETTING}) == base.fusion
    assert acc.model_copy(update={"fusion": base.fusion}) == base and base.fusion.polish_symmetric is False
