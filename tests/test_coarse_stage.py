"""Coarse stage: FPFH + RANSAC fallback and hypothesis verification on generated die-cast pairs (real Open3D)."""

import numpy as np
import pytest
import torch

from registration import metrics, se3
from registration.coarse import CoarseConfig, CoarseModel, EfficientDCP, NetConfig, coarse_align, global_register
from registration.synthetic import make_pair
from registration.visibility import VisibilityConfig

LIMIT = VisibilityConfig().max_violation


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
    assert names[4:8] == ["pca+1+1", "pca+1-1", "pca-1+1", "pca-1-1"]  # with the fallback: principal frames
    assert all("+flip_" in n for n in names[8:11])  # the leader's principal-axis flips
    assert all("+turn_" in n for n in names[11:])  # and turns about a near-round axis, if the target has one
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
    # Distinct poses near the top fitness are screened by their dense fitness: the flips of a bracket fall there...
    wide = cfg.model_copy(update={"symmetry_flips": True, "finalist_margin": 1.0})
    screened = coarse_align(p.source, p.target, wide)
    assert "dense_screen" in screened.extra["timings"] and "fine_rescore_runs" not in screened.extra["timings"]
    assert metrics.rotation_error_deg(screened.T_target_source, p.T_target_source) < 1.0
    # ... and those that pass it are re-scored at the finer voxel.
    flipped = coarse_align(p.source, p.target, wide.model_copy(update={"dense_screen_margin": 1.0}))
    assert flipped.extra["timings"]["fine_rescore_runs"] >= 2
    assert metrics.rotation_error_deg(flipped.T_target_source, p.T_target_source) < 1.0


def test_one_principal_frame_alignment_is_near_the_truth():
    # Whole-part clouds: the principal frames agree, and one of the 4 axis-sign choices is the rotation.
    from registration.coarse.stage import _principal_alignments

    p = make_pair(3_500_003, family="bracket", n_points=4000, noise_mm=0.05, rotation="uniform")
    target = p.clean_target
    T_gt = se3.make_T(se3.rotation_about_axis([0.3, -1.0, 0.5], 130.0), [40.0, -25.0, 10.0])
    source = se3.apply(se3.invert(T_gt), target)
    errors = [metrics.rotation_error_deg(T, T_gt) for _, T in _principal_alignments(source, target)]
    assert len(errors) == 4 and min(errors) < 1.0, errors
    assert sorted(errors)[1] > 90.0  # the other three are the sign flips: 180 deg off


def test_a_symmetric_part_is_flagged_ambiguous_and_an_asymmetric_one_is_not():
    # A closed box has three 180 deg symmetries: its flips fit exactly as well as the truth, so the stage must say
    # the pose is ambiguous rather than hand a coin toss on unflagged.
    rng = np.random.default_rng(7)
    half = np.array([60.0, 35.0, 20.0])
    area = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]])

    def box_surface(n):  # even density: the flips fit as well
        pts = rng.uniform(-half, half, size=(n, 3))
        face = rng.choice(3, size=n, p=area / area.sum())
        pts[np.arange(n), face] = half[face] * rng.choice([-1.0, 1.0], size=n)
        return pts

    pts = box_surface(6000)
    T_gt = se3.make_T(se3.rotation_about_axis([1.0, 2.0, 0.5], 25.0), [5.0, -3.0, 2.0])
    # A second scan samples the surface afresh: the same points moved would fit the truth alone to the last point.
    source = se3.apply(se3.invert(T_gt), box_surface(6000)) + rng.normal(0, 0.05, (6000, 3))
    cfg = CoarseConfig(use_network=False)
    r = coarse_align(source, pts, cfg)
    assert r.extra["ambiguous"] and "prior" in r.extra["ambiguous"], r.extra["hypotheses"]

    p = make_pair(3_500_002, family="bracket", n_points=6000, noise_mm=0.05, rotation="fixed", rotation_deg=20.0)
    clear = coarse_align(p.source, p.target, cfg)
    assert metrics.rotation_error_deg(clear.T_target_source, p.T_target_source) < 2.0
    assert clear.extra["ambiguous"] is None, clear.extra["hypotheses"]


def test_turns_only_about_a_near_round_axis():
    from registration.coarse.stage import _round_axis_turns

    rng = np.random.default_rng(3)
    phi, z = rng.uniform(0, 2 * np.pi, 4000), rng.uniform(-80, 80, 4000)
    tube = np.c_[30 * np.cos(phi), 30 * np.sin(phi), z] + [10.0, 0.0, 5.0]  # a bore along z
    turns = _round_axis_turns(tube, 0.8, (90.0,))
    assert [name for name, _ in turns] == ["turn_major+90"]
    T = turns[0][1]
    assert abs(abs(T[2, 2]) - 1.0) < 1e-3 and metrics.rotation_error_deg(T, np.eye(4)) == pytest.approx(90.0, abs=0.1)
    assert np.allclose(se3.apply(T, np.array([[10.0, 0.0, 5.0]])), [[10.0, 0.0, 5.0]], atol=1.0)  # about the axis
    box = rng.uniform([-60, -30, -10], [60, 30, 10], size=(4000, 3))
    assert _round_axis_turns(box, 0.8, (90.0,)) == []


def test_a_turn_about_a_bore_is_weakly_constrained_and_a_bracket_is_not():
    from registration.coarse.stage import _weak_rotation
    from registration.preprocess import prepare

    rng = np.random.default_rng(5)
    phi, z = rng.uniform(0, 2 * np.pi, 6000), rng.uniform(-60, 60, 6000)
    tube = np.c_[25 * np.cos(phi), 25 * np.sin(phi), z]
    T = se3.make_T(se3.rotation_about_axis([1.0, 0.0, 0.0], 30.0), [3.0, 1.0, -2.0])
    source = se3.apply(se3.invert(T), tube) + rng.normal(0, 0.05, tube.shape)
    why = _weak_rotation(prepare(source, tube, None), T, 2.0, CoarseConfig())
    assert why is not None and "weakly constrained" in why
    axis = np.array([float(a) for a in why.split("(")[1].split(")")[0].split(",")])
    assert abs(axis[2]) > 0.99  # the tube's own axis

    p = make_pair(3_500_002, family="bracket", n_points=6000, noise_mm=0.05)
    assert _weak_rotation(prepare(p.source, p.target, None), p.T_target_source, 2.0, CoarseConfig()) is None


def _table4_pair(seed: int, noise_mm: float = 0.0):
    """A pair of `bench medpnet`'s protocol (bench.medpnet._pairs): 60 deg per axis, 150 mm, 200k points."""
    return make_pair(
        seed, n_points=200_000, noise_mm=noise_mm, rotation="per_axis", max_rotation_deg=60.0,
        translation="uniform", max_translation_mm=150.0,
    )  # fmt: skip


def test_the_dense_fitness_keeps_the_truth_a_quarter_turn_out_fits_at_the_verification_voxel():
    # A table 4 pair (seed 30,000: a manifold, 200k points a view): at ~2,500 target points a quarter turn verifies
    # at 0.943 and the truth at 0.829, so the verified fitness alone handed the fine stage a pose 75 mm off. At about
    # a point spacing the truth pairs 0.95 of the raw points and the quarter turn under 0.85.
    p = _table4_pair(30_000)
    r = coarse_align(p.source, p.target, CoarseConfig())
    hyps = r.extra["hypotheses"]
    chosen = next(h for h in hyps if h["name"] == r.extra["chosen"])
    assert max(h["fitness"] for h in hyps) - chosen["fitness"] > 0.05, "the verified fitness alone picks another pose"
    assert metrics.gt_point_rmse_mm(p.clean_source, r.T_target_source, p.T_target_source) < 1.0
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0


def test_a_finalist_that_stopped_short_is_refined_or_ranked_by_fine_fitness_and_flagged():
    # A table 4 flat cover (seed 10,022, 200k points): the truth's hypotheses verify to a pose 8.7 deg off that fits
    # 0.82 at the fine voxel but 0.33 at a point spacing, its clean 180 deg flip 0.78 and 0.83. Refined at a point
    # spacing the stalled pose comes to 1.5 deg and out-pairs the flip (0.866 against 0.828, close enough to be
    # flagged); refined on what the target's sensor could see as well (the default), to 0.04 deg and 0.917, and the
    # flip is no rival. (The weak-rotation check may still flag this flat cover: it sits at its threshold.)
    p = _table4_pair(10_022)
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert r.extra["timings"]["stalled_refines"] >= 1 and r.extra["timings"]["seen_refines_kept"] >= 1
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 0.5
    assert "flip" not in (r.extra["ambiguous"] or "")
    stalled_only = coarse_align(p.source, p.target, CoarseConfig(seen_refine=False))
    assert metrics.rotation_error_deg(stalled_only.T_target_source, p.T_target_source) < 3.0
    assert stalled_only.extra["ambiguous"] and "flip" in stalled_only.extra["ambiguous"]
    # Without either refinement the dense fitness cannot rank a pose that has not converged: the fine fitness does,
    # and the pose is flagged for review (the fine channels take this one to the truth).
    stalled = coarse_align(p.source, p.target, CoarseConfig(stalled_refine_spacings=0, seen_refine=False))
    assert metrics.rotation_error_deg(stalled.T_target_source, p.T_target_source) < 10.0
    assert stalled.extra["ambiguous"] and "could not be ranked" in stalled.extra["ambiguous"]


def test_a_quarter_turn_that_out_fits_the_truth_is_ruled_out_by_the_target_sensor():
    # `bench medpnet`'s noisy pair 26 (seed 20,026, a pump body, 200k points): RANSAC's quarter turn about the bore
    # pairs more raw points than the truth (0.921 against 0.896) and fits tighter, but puts 3 % of the source
    # outside the part's silhouette as the target's sensor saw it; the truth puts none there.
    p = _table4_pair(20_026, noise_mm=0.1)
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    assert not r.extra["ambiguous"]
    assert r.extra["visibility_violation"] < LIMIT
    hyps = r.extra["hypotheses"]
    rival = max((h for h in hyps if "dense_fitness" in h), key=lambda h: h["dense_fitness"])
    assert rival["dense_fitness"] > max(h.get("dense_fitness", 0) for h in hyps if h["name"] == r.extra["chosen"])
    assert rival["visibility_violation"] > LIMIT
    # Without the test (a target that is not a raw scan in its sensor frame) the quarter turn wins, flagged.
    off = coarse_align(p.source, p.target, CoarseConfig(visibility={"enabled": False}))
    assert metrics.rotation_error_deg(off.T_target_source, p.T_target_source) > 45.0
    assert off.extra["ambiguous"] and off.extra["visibility_violation"] is None


def test_a_robot_pose_prior_is_verified_in_place_where_the_wide_first_level_turns_it():
    # `bench coarse`'s uniform-SO(3) pair 43 at the scanner's density (a pump body, 200k points a view), the robot
    # pose 2 deg off: the verification's point-to-point first level with a 10-voxel gate pulls it about the bore to
    # 18 deg; point-to-plane within 2 voxels at both levels keeps it where the robot put it. (On a 6k-point pump
    # body it went the other way round: the default runs both and keeps the better fit unless it turned much more.)
    from bench.coarse import robot_prior, so3_pair

    p = so3_pair(43)
    prior = robot_prior(p, 43)
    cfg = CoarseConfig(use_network=False, use_fallback="never", include_identity=False, include_centroid=False,
                       symmetry_flips=False)  # fmt: skip
    tight = coarse_align(p.source, p.target, cfg.model_copy(update={"prior_verification": "tight"}),
                         prior_T_target_source=prior)  # fmt: skip
    both = coarse_align(p.source, p.target, cfg, prior_T_target_source=prior)  # the default: the 18 deg turn loses
    np.testing.assert_allclose(both.T_target_source, tight.T_target_source, atol=1e-12)
    wide = coarse_align(p.source, p.target, cfg.model_copy(update={"prior_verification": "wide"}),
                        prior_T_target_source=prior)  # fmt: skip
    assert tight.extra["chosen"] == wide.extra["chosen"] == "prior"
    assert metrics.rotation_error_deg(tight.T_target_source, p.T_target_source) < 1.0
    assert metrics.rotation_error_deg(wide.T_target_source, p.T_target_source) > 10.0


def test_a_stalled_pose_is_refined_at_a_point_spacing_before_it_is_ranked():
    # `bench coarse`'s uniform-SO(3) pair 45 at the scanner's density (a flat cover, 200k points a view): every
    # hypothesis verifies to one pose 5 deg off whose short ICP stalled (dense fitness 0.52 against 0.70 at the fine
    # voxel), and its 180 deg flip pairs more raw points (0.75). Taken on at 1.5 point spacings the stalled pose
    # converges (dense 0.88) and wins unflagged; the flip puts source points in the target's free space.
    from bench.coarse import so3_pair

    p = so3_pair(45)
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert r.extra["timings"]["stalled_refines"] >= 1
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 2.0
    # Ranked: no "could not be ranked". The weak-rotation check, a separate one, sits at its threshold on this flat
    # cover: a 10 deg turn moved the fit by 0.84 voxels (threshold 0.9) on one machine and unflagged it on another.
    assert "could not be ranked" not in (r.extra["ambiguous"] or "")
    # The seen refinement alone (next tests) takes it to the truth too, 0.03 deg off. Without either, the stalled pose
    # is ranked by its fine fitness and flagged (the fine stage takes it from 5 deg); at converged_dense_ratio 0.7 as
    # well, the flip came back unflagged.
    seen = coarse_align(p.source, p.target, CoarseConfig(stalled_refine_spacings=0))
    assert metrics.rotation_error_deg(seen.T_target_source, p.T_target_source) < 0.5 and not seen.extra["ambiguous"]
    neither = CoarseConfig(stalled_refine_spacings=0, seen_refine=False)
    stalled = coarse_align(p.source, p.target, neither)
    assert metrics.rotation_error_deg(stalled.T_target_source, p.T_target_source) < 10.0
    assert stalled.extra["ambiguous"] and "could not be ranked" in stalled.extra["ambiguous"]
    flip = coarse_align(p.source, p.target, neither.model_copy(update={"converged_dense_ratio": 0.7}))
    assert metrics.rotation_error_deg(flip.T_target_source, p.T_target_source) > 170.0 and not flip.extra["ambiguous"]


def test_the_finalists_are_rescored_in_place():
    # `bench coarse`'s uniform-SO(3) pair 105 at the scanner's density (a 682 mm gearbox housing, 200k points a view):
    # the hypotheses' short ICP, even from the exact truth, ends 29 mm (4 % of the part) along its height. The finer
    # re-score's wide point-to-point first level (a 5-voxel gate) then walked it a further 130 mm, to dense fitness
    # 0.34, and the 180 deg flip (0.74) won unflagged in a run where RANSAC's pose was the flip (its thread timing
    # decides); refined in place (point-to-plane within 2 fine voxels) the truth's finalist keeps 0.63.
    from bench.coarse import so3_pair
    from registration.coarse.stage import fine_score

    p = so3_pair(105)
    # Without the seen refinement (next test), which takes both to the truth's 0.87.
    in_place, _ = fine_score(p.source, p.target, p.T_target_source, CoarseConfig(seen_refine=False))
    walked, _ = fine_score(p.source, p.target, p.T_target_source,
                           CoarseConfig(rescore_verification="wide", seen_refine=False))  # fmt: skip
    assert in_place > 0.55 and walked < 0.45, (in_place, walked)


def test_a_finalist_is_refined_on_what_the_target_could_see():
    # `bench coarse`'s uniform-SO(3) pairs 95 (a 156 mm gearbox housing) and 39 (a manifold) at the scanner's density.
    # The verification's ICP slides the truth 6.5 mm along the housing's height (dense fitness 0.59 against the
    # truth's 0.855): the source points the target's sensor could not see pair with the nearest target points and
    # pull, and the fine re-score stays there. Refined pairing only what the target's range image could have
    # returned, it ends at the truth's dense fitness. On the manifold the truth's slid finalist lost to its 180 deg
    # flip (0.82); refined, it wins (0.886).
    from bench.coarse import so3_pair
    from registration.coarse.stage import fine_score

    p = so3_pair(95)
    slid, _ = fine_score(p.source, p.target, p.T_target_source, CoarseConfig(seen_refine=False))
    seen, _ = fine_score(p.source, p.target, p.T_target_source)
    assert slid < 0.65 and seen > 0.84, (slid, seen)

    p = so3_pair(39)
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 2.0
    assert r.extra["timings"]["seen_refines_kept"] >= 1
    flip = coarse_align(p.source, p.target, CoarseConfig(seen_refine=False))
    assert metrics.rotation_error_deg(flip.T_target_source, p.T_target_source) > 170.0


def test_an_ambiguous_pick_is_rescued_by_the_network_from_quarter_turn_starts():
    # `bench coarse`'s uniform-SO(3) pair 19 at the scanner's density (a pump body, 200k points a view): the network's
    # pose verifies best (0.80, tied with RANSAC's) but 90 deg off, outside the fine stage's basin, and is flagged (a
    # turn about a near-round axis barely moves the fit). The network run again from the source's quarter turns lands
    # one start within its 60 deg training range: that pose verifies best, unflagged, and it is the truth. (With the
    # v4 weights this was pair 71, whose first guess v6 gets right; v6 misses pair 19's first guess as v3 did.)
    from bench.coarse import so3_pair

    p = so3_pair(19)
    off = coarse_align(p.source, p.target, CoarseConfig(rescue_passes=0))
    assert metrics.rotation_error_deg(off.T_target_source, p.T_target_source) > 10.0
    assert off.extra["ambiguous"] and "rescue" not in off.extra["timings"]
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert "rescue" in r.extra["timings"] and r.extra["chosen"].startswith("network@q")
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    assert not r.extra["ambiguous"]


def test_a_pick_still_ruled_out_after_the_rescue_is_decided_again_on_poses_verified_in_place():
    # `bench coarse`'s uniform-SO(3) pair 43 at the scanner's density (a pump body). Every finalist, the rescue's
    # included, is 108-130 deg off and puts 0.4-0.5 % of the source in the target's free space. The network from
    # three quarter-turn starts lands within 8 deg of the truth, but the wide verifier slides those poses (and the
    # exact truth) to 18 deg at fitness 0.49, and in place the truth verifies 0.69 against the finalists' 0.87, below
    # the finalist margin. Verified again in place and re-scored within `ruled_out_margin`, the truth wins.
    from bench.coarse import so3_pair

    p = so3_pair(43)
    off = coarse_align(p.source, p.target, CoarseConfig(ruled_out_margin=0))
    assert metrics.rotation_error_deg(off.T_target_source, p.T_target_source) > 90.0
    assert off.extra["visibility_violation"] > LIMIT and off.extra["ambiguous"]
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert "ruled_out_rescue" in r.extra["timings"] and r.extra["chosen"].endswith("+in_place")
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    assert r.extra["visibility_violation"] <= LIMIT


def test_a_raw_source_is_also_tested_against_its_own_sensor():
    # `bench coarse`'s uniform-SO(3) pair 57 at 6k points with the source kept a raw scan (turned about its own
    # sensor, `pivot="sensor"`), a pump body: the pick, 104 deg off, fits as well as the truth and puts nothing in
    # the target's free space, but 2.4 % of the target in the source's. With `source_is_scan` the truth wins.
    from bench.coarse import TEST_SEED
    from registration.preprocess import prepare
    from registration.visibility import pose_violations

    p = make_pair(TEST_SEED + 10_057, n_points=6000, noise_mm=0.1, rotation="uniform", scale_range=(0.95, 1.05),
                  pivot="sensor")  # fmt: skip
    off = coarse_align(p.source, p.target, CoarseConfig())
    assert metrics.rotation_error_deg(off.T_target_source, p.T_target_source) > 90.0 and off.extra["ambiguous"]
    both = VisibilityConfig(source_is_scan=True)
    prepared = prepare(p.source, p.target, None)
    forward, reverse = pose_violations(prepared, off.T_target_source, both)
    assert forward <= LIMIT < reverse, (forward, reverse)
    assert max(pose_violations(prepared, p.T_target_source, both)) <= LIMIT
    r = coarse_align(p.source, p.target, CoarseConfig(visibility=both))
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0


def test_a_lone_pose_the_target_sensor_rules_out_is_rescued():
    # `bench so3`'s pair 402, a flat cover: the leader (a principal-frame pose flipped 180 deg) was the only pose past
    # the dense screen, so nothing was re-scored and the sensor was never asked, and the flip came back unmarked (the
    # fine stage slid it under the final review's limit). Asked now, it puts 0.9 % of the source in the target's free
    # space: ruled out, it starts the rescues, which find the truth.
    from bench.coarse import so3_pair

    p = so3_pair(402)
    off = coarse_align(p.source, p.target, CoarseConfig(rescue_passes=0, ruled_out_margin=0))
    assert metrics.rotation_error_deg(off.T_target_source, p.T_target_source) > 170.0
    assert off.extra["visibility_violation"] > LIMIT
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    assert r.extra["visibility_violation"] <= LIMIT


def test_the_leaders_flip_is_screened_densely_even_where_it_verifies_far_below_the_leader():
    # `bench so3`'s pair 409, a gearbox housing: the truth, the leader's minor-axis flip, verified 0.80 against the
    # leader's 0.98 (its 180 deg flip), below the finalist margin, so it was never re-scored and the flip came back
    # unmarked. In the dense screen it is level (0.864 against 0.869) and fits tighter: it wins, marked ambiguous.
    from bench.coarse import so3_pair

    p = so3_pair(409)
    off = coarse_align(p.source, p.target, CoarseConfig(screen_symmetric=False))
    assert metrics.rotation_error_deg(off.T_target_source, p.T_target_source) > 170.0 and not off.extra["ambiguous"]
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    assert r.extra["ambiguous"] and "180 deg" in r.extra["ambiguous"]


def test_a_robot_poses_flip_is_not_screened_past_the_finalist_margin():
    # `bench coarse`'s 200k-point SO(3) pair 105 with its robot prior (a gearbox housing): the prior verifies 0.96,
    # its major-axis flip 0.67. Screened whatever its fitness (as the leader's flips are without a prior) the flip
    # won, 180 deg off; a robot pose's flips compete only within the finalist margin, and the prior stands.
    from bench.coarse import robot_prior, so3_pair

    p = so3_pair(105)
    r = coarse_align(p.source, p.target, CoarseConfig(), prior_T_target_source=robot_prior(p, 105))
    assert r.extra["chosen"] == "prior", r.message
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 2.0


def test_quarter_turns_are_the_24_proper_rotations_of_the_cube():
    from registration.coarse.stage import _quarter_turns

    turns = _quarter_turns()
    assert len(turns) == 24 and np.allclose(turns[0], np.eye(3))
    for R in turns:
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.isclose(np.linalg.det(R), 1.0)
    assert len({tuple(np.round(R, 6).ravel()) for R in turns}) == 24


def test_every_finalist_carries_the_violation_of_its_own_fine_pose():
    # `bench so3`'s 200k-point pair 122 (a manifold). The rescues decide more than once, and hypotheses re-scored
    # earlier join groups whose fine pose another member carries. The truth's group once kept a violation read at a
    # slid pose (2.0 %, against 0.0 at its own 0.05 deg / 0.1 mm pose): all ruled out, a 180 deg flip (1.7 %) won.
    from bench.coarse import so3_pair
    from registration.preprocess import prepare
    from registration.visibility import pose_violation

    p = so3_pair(122, light=True)
    r = coarse_align(p.source, p.target, CoarseConfig())
    assert metrics.rotation_error_deg(r.T_target_source, p.T_target_source) < 1.0
    assert r.extra["visibility_violation"] <= LIMIT
    prepared = prepare(p.source, p.target, None)
    scored = [h for h in r.extra["hypotheses"] if "visibility_violation" in h and "fine_T_target_source" in h]
    assert len(scored) >= 2
    for h in scored:
        read = pose_violation(prepared, se3.from_list(h["fine_T_target_source"]), VisibilityConfig())
        assert h["visibility_violation"] == pytest.approx(read, abs=1e-9), h["name"]
