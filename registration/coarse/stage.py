"""The coarse stage: every hypothesis (network, FPFH + RANSAC, robot-pose prior, identity, centroid) is verified
with a short ICP and the one that fits best is kept, so a wrong network guess (an unseen shape, a rotation
beyond the training range) is caught by the global fallback instead of being handed to the fine stage.
"""

from __future__ import annotations

import itertools
import time
from typing import Literal

import numpy as np
from pydantic import Field

from registration import se3
from registration.coarse.fallback import FallbackConfig, global_register, pair_voxel_mm
from registration.coarse.model import CoarseModel, ConsensusConfig, HeadConfig, load_coarse_model
from registration.config import Config
from registration.icp import ICPConfig, align_prepared, seen_point_to_plane
from registration.preprocess import Prepared, estimate_normals, knn_index, nearest, prepare
from registration.results import StageResult
from registration.visibility import VisibilityConfig, pose_violation, scan_view


class CoarseConfig(Config):
    """Coarse stage: which hypotheses to try and how to verify them."""

    model_path: str | None = Field(None, description="coarse network weights; None = the shipped Efficient DCP")
    use_network: bool = True
    n_points: int | None = Field(None, ge=16, description="points per cloud for the network; None = its training N")
    network_iterations: int = Field(2, ge=1, description="network passes, each on the re-posed source")
    sampling: Literal["random", "fps"] | None = Field(
        None, description="how the network's points are drawn; None = as the network was trained (its metadata)"
    )
    head: HeadConfig = Field(default_factory=HeadConfig, description="how the network's pointer becomes a pose")
    consensus: ConsensusConfig = Field(
        default_factory=ConsensusConfig, description="the pose most of the pointer's matches agree on (trials 0: off)"
    )
    torch_threads: int = Field(1, ge=0, description="threads for the network (0 = torch's default); see predict")
    fallback: FallbackConfig = Field(default_factory=FallbackConfig)
    # auto at 0.9: on 80 uniform-SO(3) pairs the same 5 failures as always (at 0.8: 7), RANSAC ran on 59 of them
    # and on 2-3 of 16 table 4 pairs; the stage 0.85 -> 0.69 s (6k points), ~0.8 -> 0.6 s (200k points).
    use_fallback: Literal["always", "auto", "never"] = Field(
        "auto", description="auto: run FPFH+RANSAC only when no hypothesis verifies with accept_fitness"
    )
    accept_fitness: float = Field(0.9, ge=0, le=1, description="verified fitness that makes the fallback unneeded")
    include_identity: bool = True
    include_centroid: bool = True
    verify_points: int = Field(2500, ge=100, description="downsampled target size for verification (sets the voxel)")
    verify_iterations: int = Field(15, ge=1, description="ICP iterations per verification level (two levels)")
    # The hypotheses' verification stays short at both levels: 60 at its last level (what it inherited from the
    # channels' ICPConfig.final_max_iterations from 56829c5 on) walked a 200k gearbox housing's robot pose, 2 deg off,
    # 38 deg along what the overlap leaves free, and its flip won. The finer re-score of the finalists keeps a longer
    # last level: at 15 it slid the demo gearbox housing's kept robot pose (2026-12-18, views 1-2) from 0.73 to 6.1 mm.
    rescore_final_iterations: int = Field(
        60, ge=1, description="ICP iterations at the last level of the finalists' finer re-score"
    )
    # The finalists are already verified: their finer re-score refines them in place. Its wide first level (the
    # hypotheses', a 5-voxel point-to-point gate) walked a 682 mm gearbox housing's truth a further 130 mm (bench
    # coarse's 200k pair 105), and its 180 deg flip won unflagged. A robot pose keeps the wide re-score: in place, the
    # demo gearbox housing's kept prior (2026-12-18, views 1-2) ended 1.6 mm off, where the wide re-score takes it to
    # 0.16 mm; the dense fitness, along the face that overlap leaves free, cannot tell the two apart.
    rescore_verification: Literal["wide", "tight"] = Field(
        "tight",
        description="the finer re-score's and the stalled refinement's ICP: the hypotheses' (a wide first level) or "
        "point-to-plane only",
    )
    verify_distance_voxels: float = Field(2.0, gt=0, description="inlier distance of the verified fitness (voxels)")
    min_fitness: float = Field(0.3, ge=0, le=1, description="below this the stage reports not converged")
    # A robot pose is a degree or two and a few mm off, and about a near-round part's bore the geometry barely holds
    # the turn, so a short ICP can walk it off: the wide point-to-point first level (there for network guesses 10-20
    # deg off) pulled two 200k-point pump bodies' priors 2 deg off to 10 and 18 deg, where point-to-plane within 2
    # voxels at both levels ("tight") kept them at 0.2-0.5 deg; on a 6k-point pump body it was the other way round
    # (tight 15 deg, wide 0.3), and from a prior 5 deg off a CAD model's tight result stopped short (5.6 mm).
    # "both" runs the two and keeps the better fit unless it turned the pose prior_turn_margin_deg more than the other.
    prior_verification: Literal["wide", "tight", "both"] = Field(
        "both", description="how a robot-pose prior is verified: the hypotheses' ICP, point-to-plane only, or both"
    )
    prior_turn_margin_deg: float = Field(
        5.0, ge=0, description='"both": the better fit is kept unless it turned the prior this much more than the other'
    )
    # Where an overlap is mostly one face the short ICP's coarse gate (2 voxels) slides a pose along it: on `make
    # demo`'s gearbox housing of 2026-12-18 (views 1-2) it took the robot pose, 0.73 mm GT RMS off, and the truth
    # itself, to 14.5 mm (dense fitness 0.745 against the prior's 0.906). Such a verification fits worse at a point
    # spacing than the pose it was given: the robot pose then stands as it came, scored at the verifier's voxel.
    # Over 144 demo pairs it fired on 5 and took the coarse poses past 1 mm from 10 to 6 (README, "How the prior is
    # used"); a prior 2 deg off, as bench coarse's, fits worse than its verification and is left to it.
    prior_keep_margin: float = Field(
        0.02, ge=0, description="the prior as given stands when its dense fitness beats its verified pose's by this"
    )
    # A robot reports the view to a degree or two, so a verification (or the finer re-score) that turns its pose much
    # further walked along a turn the geometry does not hold: about a pump body's bore two partial views pair more of
    # each other turned onto the same arc than where they are. On `bench days` (seeds 0 and 3) six demo pump bodies'
    # robot poses, 0.02-0.1 deg off, verified 20-25 deg about the bore (dense fitness 0.81-0.87 -> 0.91-0.97) and the
    # pairs ended 16-241 mm off. Such a turn is the prior's walk, not its correction, while the pose as given still
    # pairs a fair share of what the turn pairs (a wrong robot pose, another fixture, pairs far less).
    prior_max_turn_deg: float = Field(
        5.0, gt=0, description="a verification turning the prior further than this leaves it as given, when it fits"
    )
    prior_turn_min_fitness_ratio: float = Field(
        0.7, ge=0, le=1, description="... 'fits': its dense fitness at least this x the turned pose's"
    )
    symmetry_flips: bool = Field(True, description="also verify 180 deg flips of the leader about principal axes")
    round_axis_ratio: float = Field(0.8, gt=0, le=1, description="two principal spreads this close: a round axis")
    # Pump bodies carry stubs on quarter azimuths and bolt circles of 6: a quarter or a sixth turn of the leader
    # about the bore found the truth on 2 of 160 SO(3) pairs (6 more verifications, ~0.1 s at 200k points).
    round_axis_turns_deg: tuple[float, ...] = Field(
        (-120.0, -90.0, -60.0, 60.0, 90.0, 120.0), description="turns of the leader about a near-round axis"
    )
    principal_axes: bool = Field(True, description="with the fallback, also verify the 4 principal-frame alignments")
    refine_fallback_below: float = Field(
        0.7, ge=0, le=1, description="best verified fitness below which a second RANSAC runs at half the voxel"
    )
    # 0.06 left out the truth on 2 of 96 table 4 pairs (a manifold 0.114 below a quarter turn, a gearbox housing 0.063
    # below its 180 deg flip): at the verification voxel a near-symmetric wrong pose often overlaps more.
    finalist_margin: float = Field(0.15, ge=0, description="hypotheses this close to the top fitness are re-scored")
    # The finalists' fine poses are ranked by the fraction of raw source points within about a point spacing of a raw
    # target point: voxel fitness at 2 fine voxels chose a symmetric wrong pose on 5 of 96 table 4 pairs, this dense
    # fitness on 2 (on one no hypothesis was near the truth); the truth scored 0.02-0.12 higher on the other 3.
    dense_points: int = Field(20_000, ge=100, description="raw source points of the finalists' dense fitness")
    dense_gate_spacings: float = Field(1.2, gt=0, description="the dense fitness's inlier distance (point spacings)")
    # 0.8, not 0.7: a 200k-point flat cover's hypotheses all verified to one pose 5 deg off whose short ICP stalled
    # (0.52 dense against 0.70 fine; the truth 0.89 dense), and its 180 deg flip out-scored it by dense fitness: the
    # flip came back unflagged. At 0.8 the stalled pose is ranked by its fine fitness and flagged (the fine stage takes
    # it from 5 deg); no other coarse pose or flag changed on 160 + 160 uniform-SO(3) pairs (6k, 200k) and 184 table 4.
    converged_dense_ratio: float = Field(
        0.8, ge=0, le=1, description="dense / fine fitness below which the fine leader is unconverged (fine ranks)"
    )
    stalled_refine_spacings: float = Field(
        1.5, ge=0, description="a stalled finalist is refined at this voxel (point spacings) and re-scored; 0 = off"
    )
    # A finalist's short ICP slides along what its overlap leaves free: the source points the target's sensor could
    # not see (its far side, past the target's edge) pair with the nearest target points within the gate and pull.
    # From the exact truth the verification ended 6.5 mm (a 156 mm gearbox housing, 200k points a view) and 29 mm
    # (682 mm) off along the part's height, dense fitness 0.59 and 0.50 against the truth's 0.86 and 0.87, and the
    # fine re-score stays there whatever its kernel. Pairing only the source points the target's range image could
    # have returned takes both from there to 0.05 and 0.7 mm (dense 0.86, 0.88). Kept only where it fits densest.
    seen_refine: bool = Field(
        True, description="without a robot pose, refine each finalist pairing only what the target's sensor could see"
    )
    seen_depth_voxels: float = Field(
        0.5, gt=0, description="a point further behind the target's range image than this (voxels) is unseen"
    )
    seen_iterations: int = Field(30, ge=1, description="the seen refinement's iterations per fine voxel level")
    # At the verification voxel a symmetric pose can verify far below the leader and still be the truth: a
    # uniform-SO(3) gearbox housing's truth, the leader's flip, verified 0.80 against the leader's 0.98 (more overlap
    # where coarse voxels blur the bosses), then 0.864 against 0.869 in the dense screen, and lower in residual.
    screen_symmetric: bool = Field(
        True, description="the leader's flips and turns reach the dense screen whatever their verified fitness"
    )
    dense_screen_margin: float = Field(
        0.1, ge=0, description="finalists this far below the best dense fitness at their verified poses are dropped"
    )
    # The one wrong pick of 96 (a noisy manifold's flip) won by 0.036; the truth won by 0.02-0.12 where it was picked.
    ambiguity_margin: float = Field(0.04, ge=0, description="a distinct finalist this close in dense fitness: flagged")
    ambiguity_deg: float = Field(10.0, gt=0, description="finalists further apart than this are distinct poses")
    weak_rotation_voxels: float = Field(
        0.9, ge=0, description="ambiguous when an ambiguity_deg turn moves the fit less (RMS, fine voxels); 0 = off"
    )
    fine_factor: float = Field(2.5, ge=1, description="finer re-scoring voxel = verification voxel / this (1 = off)")
    # Raw scans come off the scanner in its frame: a finalist that puts source points where the target's beams went
    # through (free space) or hit nothing (beyond the part's silhouette) is wrong, however well it overlaps.
    visibility: VisibilityConfig = Field(default_factory=VisibilityConfig)
    visibility_tie_margin: float = Field(
        0.0005, ge=0, description="finalists tied by dense fitness: those this much more ruled out than the least lose"
    )
    rescue_passes: int = Field(
        1,
        ge=0,
        description="when the pick is ambiguous or ruled out: network passes from 23 quarter-turn starts (0 = off)",
    )
    # A pick that overlaps little at the verification voxel may be the best of poses that are all wrong: on a 6k-point
    # uniform-SO(3) cover every first hypothesis verified to 0.69-0.74 and was a quarter turn or a flip off, the flip
    # (0.648) was picked unflagged, and the network from a quarter-turn start found the truth (0.880). Every right
    # pick of 160 at 6k that the rescue did not decide verified at 0.671 or more (5 % of them below 0.85).
    rescue_below_fitness: float = Field(
        0.7, ge=0, le=1, description="the rescue also runs when the pick verified below this fitness"
    )
    # A pick the target's sensor still rules out after the rescue says the verified fitness put the wrong poses
    # first. On a 200k-point uniform-SO(3) pump body the verifier's wide point-to-point level slid even the exact
    # truth to 18 deg (fitness 0.49), and verified in place the truth scores 0.69 against the ruled-out poses' 0.87:
    # the voxel fitness counts the source's sparse grazing walls, which only its own sensor saw, as much as its faces
    # (the truth's dense fitness at a point spacing is 0.94). The network from three quarter-turn starts had landed
    # within 8 deg of it.
    ruled_out_margin: float = Field(
        0.3,
        ge=0,
        le=1,
        description="when the sensor rules out the pick after the rescue: every hypothesis is verified again in "
        "place, and those within this of the top fitness are re-scored (0 = off)",
    )


def _centroid_T(source: np.ndarray, target: np.ndarray) -> np.ndarray:
    return se3.make_T(None, np.asarray(target).mean(axis=0) - np.asarray(source).mean(axis=0))


class _Verifier:
    """A short, cheap `multiscale_icp` (two voxel levels, no raw final level) that refines and scores a hypothesis.

    Every hypothesis shares one prepared pair, so the voxel levels and their normals are built once, not per guess.
    """

    def __init__(
        self,
        prepared: Prepared,
        config: CoarseConfig,
        voxel: float | None = None,
        tight: bool = False,
        final_iterations: int | None = None,
    ):
        """`final_iterations`: the last level's ICP iterations (None = config.verify_iterations, as the first)."""
        self.voxel = voxel or pair_voxel_mm(prepared.target, config.verify_points)
        self.prepared = prepared
        self.icp = ICPConfig(
            method="point_to_plane",
            final_method="same",
            # The wider basin first (a hypothesis may be 10-20 deg off), unless it is a pose known to be close.
            coarse_point_to_point=0 if tight else 1,
            voxels_mm=[2.0 * self.voxel, self.voxel],
            final_level=False,
            coarse_correspondence_factor=config.verify_distance_voxels if tight else 5.0,
            correspondence_factor=config.verify_distance_voxels,
            max_iterations=config.verify_iterations,
            final_max_iterations=final_iterations or config.verify_iterations,
            min_fitness=config.min_fitness,
        )

    def __call__(self, T: np.ndarray) -> tuple[np.ndarray, float, float]:
        r = align_prepared(self.prepared.with_init(T), self.icp)
        return r.T_target_source, float(r.fitness), float(r.rmse_mm)


class _BothWays:
    """Verify a robot pose with both verifiers and keep the better fit, unless it turned the pose `margin_deg` more
    than the other did (see CoarseConfig.prior_verification): for a pose known to a degree or two, the larger turn is
    a walk along a direction the geometry does not hold, not a correction."""

    def __init__(self, wide: _Verifier, tight: _Verifier, margin_deg: float):
        self.verifiers, self.margin_deg = (wide, tight), margin_deg

    def __call__(self, T: np.ndarray) -> tuple[np.ndarray, float, float]:
        results = sorted((v(T) for v in self.verifiers), key=lambda r: -r[1])  # best fit first

        def turn(r) -> float:
            return se3.geodesic_rotation_error_deg(r[0][:3, :3], T[:3, :3])

        best, other = results
        return other if turn(other) + self.margin_deg < turn(best) else best


def _prior_verifier(p: Prepared, config: CoarseConfig, wide: _Verifier):
    """The verifier of a robot-pose prior (CoarseConfig.prior_verification), at the hypotheses' voxel."""
    if config.prior_verification == "wide":
        return wide
    tight = _Verifier(p, config, wide.voxel, tight=True)
    return tight if config.prior_verification == "tight" else _BothWays(wide, tight, config.prior_turn_margin_deg)


def _level_knn(p: Prepared, voxel: float):
    """The target level's kNN index at this voxel, once per pair (the prior check and the weak-rotation test)."""
    return p.cached_clouds(("level_knn", round(voxel, 9)), lambda: knn_index(p.level("target", voxel)[0]))


def _voxel_score(p: Prepared, T_target_source: np.ndarray, voxel: float, gate_mm: float) -> tuple[float, float]:
    """(fitness, rmse_mm) of a pose as it stands at a voxel level: what the verifier's ICP reports, without moving."""
    src = p.level("source", voxel)[0]
    _, d2 = nearest(_level_knn(p, voxel), se3.apply(T_target_source, src))
    inliers = d2[:, 0] <= gate_mm**2
    if not inliers.any():
        return 0.0, float("inf")
    return float(inliers.mean()), float(np.sqrt(d2[inliers, 0].mean()))


def _as_given(p: Prepared, h: dict, config: CoarseConfig, voxel: float) -> tuple[np.ndarray, float, float]:
    """The prior hypothesis `h` at the pose the robot gave, with its (fitness, rmse_mm) as it stands at `voxel`."""
    T0 = se3.from_list(h["T_initial"])
    return T0, *_voxel_score(p, T0, voxel, config.verify_distance_voxels * voxel)


def _prior_walked(h: dict, T: np.ndarray, dense: float, config: CoarseConfig) -> str | None:
    """Why the prior hypothesis `h` should stand as given rather than at T (dense fitness `dense`), or None: the pose
    as given pairs more raw points (prior_keep_margin), or T turned it past prior_max_turn_deg while the pose as
    given still fits (prior_turn_min_fitness_ratio)."""
    given = h["given_dense_fitness"]
    if given > dense + config.prior_keep_margin:
        return "fits better"
    turn = se3.geodesic_rotation_error_deg(T[:3, :3], se3.from_list(h["T_initial"])[:3, :3])
    if turn > config.prior_max_turn_deg and given >= config.prior_turn_min_fitness_ratio * dense:
        return f"turned {turn:.0f} deg"
    return None


def _keep_prior_if_verification_slid(p: Prepared, h: dict, config: CoarseConfig, voxel: float) -> None:
    """The prior hypothesis `h` back at the pose it was given when that fits better at a point spacing than where
    its verification took it, or its verification turned it further than a robot errs (see
    CoarseConfig.prior_keep_margin, prior_max_turn_deg); both dense fitnesses go into `h`."""
    gate = config.dense_gate_spacings * p.spacing_mm
    given = p.dense_fitness(se3.from_list(h["T_initial"]), gate, config.dense_points)
    T_verified = se3.from_list(h["T_target_source"])
    verified = p.dense_fitness(T_verified, gate, config.dense_points)
    h.update(given_dense_fitness=given, verified_dense_fitness=verified)
    why = _prior_walked(h, T_verified, verified, config)
    if why is not None:
        h["kept_as_given_why"] = why
        T0, fitness, rmse = _as_given(p, h, config, voxel)
        h.update(T_target_source=se3.as_list(T0), fitness=fitness, rmse_mm=rmse, kept_as_given=True)


def _leader(hypotheses: list[dict]) -> dict:
    """Highest verified fitness; within 0.01 of it, the lower residual."""
    top = max(h["fitness"] for h in hypotheses)
    return min((h for h in hypotheses if h["fitness"] >= top - 0.01), key=lambda h: h["rmse_mm"])


def _principal_flips(target: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """180 deg rotations about the target's three principal axes through its centroid."""
    c, _, vecs = _principal_frame(target)
    flips = []
    for i, name in enumerate(("minor", "mid", "major")):
        R = se3.rotation_about_axis(vecs[:, i], 180.0)
        flips.append((name, se3.make_T(R, c - R @ c)))
    return flips


def fine_score(
    source: np.ndarray, target: np.ndarray, T_target_source: np.ndarray, config: CoarseConfig | None = None
) -> tuple[float, float]:
    """(dense fitness, rmse_mm) the stage's re-scoring gives one pose: its short ICP, the finer voxel's, then the
    fraction of raw source points near the raw target that ranks the finalists.

    For diagnostics: the truth scored this way against the stage's answer says whether the geometry could have told
    them apart (a symmetric part's wrong pose that fits as well cannot be caught by any score of this kind)."""
    config = config or CoarseConfig()
    p = prepare(source, target, None)
    verify = _Verifier(p, config)
    T, _, _ = verify(np.asarray(T_target_source, dtype=np.float64))
    gate = config.dense_gate_spacings * p.spacing_mm
    fine_voxel = verify.voxel / config.fine_factor
    scores = _rescorer(p, config, fine_voxel, gate, _in_place(config))(T)
    seen = _seen_refiner(p, config, verify.voxel)
    if seen is not None:
        scores = _denser(p, config, seen(scores[0]), fine_voxel, gate, scores)
    return scores[3], scores[2]


def _verified_fitness(h: dict) -> float:
    """A hypothesis's fitness as the verification scored it (the decision's pick carries its fine fitness there)."""
    return h.get("verified_fitness", h["fitness"])


def _violation(h: dict) -> float:
    """A finalist's visibility violation, 0 where the test did not run or does not apply."""
    return h.get("visibility_violation") or 0.0


def _ruled_out(h: dict, config: CoarseConfig) -> bool:
    """The target's sensor says this finalist's pose cannot be (see `registration.visibility`)."""
    return _violation(h) > config.visibility.max_violation


def _ambiguous(best: dict, finalists: list[dict], config: CoarseConfig) -> str | None:
    """Why the chosen pose is not unique, or None: another finalist, more than `ambiguity_deg` away, re-scored
    within `ambiguity_margin` of its dense fitness. A near-symmetric part (a pump body, a gearbox housing) can fit
    a wrong pose as well as the truth or better; no geometric score can choose there, only a prior can."""
    T_best = se3.from_list(best["T_target_source"])
    fit = best.get("dense_fitness", best["fitness"])
    allowed = not _ruled_out(best, config)
    for h in finalists:
        if h.get("dense_fitness") is None or h["dense_fitness"] < fit - config.ambiguity_margin:
            continue
        if allowed and _ruled_out(h, config):
            continue  # the target's sensor rules it out: it is no rival
        angle = se3.geodesic_rotation_error_deg(se3.from_list(h["fine_T_target_source"])[:3, :3], T_best[:3, :3])
        if angle > config.ambiguity_deg:
            return (
                f"{h['name']} fits {h['dense_fitness']:.3f} against {fit:.3f} at {angle:.0f} deg from the chosen pose "
                "(near-symmetric part?): pass a robot-pose prior"
            )
    return None


def _weak_rotation(p: Prepared, T_target_source: np.ndarray, voxel: float, config: CoarseConfig) -> str | None:
    """Why the pose's rotation is weakly constrained, or None.

    The point-to-plane fit's Hessian at the pose, translation eliminated (its Schur complement), gives how far the
    fit moves for a turn about each axis: about a round part's bore a 10 deg turn may move it by less than a voxel
    (RMS), and the verification cannot tell 15 or 35 deg from the truth there (3 of 8 misses on 160 SO(3) pairs).
    """
    src, tgt = p.level("source", voxel)[0], p.level("target", voxel)[0]
    if len(src) < 10 or len(tgt) < 10:
        return None
    normals = estimate_normals(tgt, 3.0 * voxel, 20)
    q = se3.apply(T_target_source, src)
    idx, d2 = nearest(_level_knn(p, voxel), q)
    # A target point with too few neighbours for a plane has no usable normal: it takes no part.
    keep = (d2[:, 0] <= (2.0 * voxel) ** 2) & np.isfinite(normals[idx[:, 0]]).all(axis=1)
    if keep.sum() < 10:
        return None
    q, n = q[keep], normals[idx[keep, 0]]
    J = np.hstack([np.cross(q - q.mean(axis=0), n), n])
    H = J.T @ J / len(J)
    S = H[:3, :3] - H[:3, 3:] @ np.linalg.solve(H[3:, 3:] + 1e-9 * np.eye(3), H[3:, :3])
    w, V = np.linalg.eigh(S)
    motion = float(np.sqrt(max(w[0], 0.0)) * np.deg2rad(config.ambiguity_deg))
    if motion >= config.weak_rotation_voxels * voxel:
        return None
    axis = ", ".join(f"{a:+.2f}" for a in V[:, 0])
    return (
        f"a {config.ambiguity_deg:.0f} deg turn about ({axis}) moves the fit by {motion:.2f} mm RMS, "
        f"{motion / voxel:.2f} voxels (near-round part?): the rotation about it is weakly constrained; pass a prior"
    )


def _principal_frame(points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centroid, principal spreads (ascending) and axes (columns) of a cloud, from at most ~20k of its points."""
    pts = np.asarray(points)[:: max(1, len(points) // 20000)]
    c = pts.mean(axis=0)
    lam, vecs = np.linalg.eigh(np.cov((pts - c).T))
    return c, lam, vecs


def _principal_alignments(source: np.ndarray, target: np.ndarray) -> list[tuple[str, np.ndarray]]:
    """The 4 proper rotations taking the source's principal frame onto the target's (axis signs are unknown)."""
    c_s, _, V_s = _principal_frame(source)
    c_t, _, V_t = _principal_frame(target)
    out = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        S = np.diag([sx, sy, sx * sy * np.linalg.det(V_s) * np.linalg.det(V_t)])
        R = V_t @ S @ V_s.T
        out.append((f"pca{sx:+d}{sy:+d}", se3.make_T(R, c_t - R @ c_s)))
    return out


def _round_axis_turns(
    target: np.ndarray, roundness: float, angles_deg: tuple[float, ...]
) -> list[tuple[str, np.ndarray]]:
    """Turns about the target's near-round principal axis (the other two spreads within `roundness` of each other,
    as in a pump body's bore or a flange), through its centroid; none when no axis is near-round."""
    c, lam, vecs = _principal_frame(target)
    axes = []
    if lam[0] >= roundness * lam[1]:
        axes.append(("major", vecs[:, 2]))
    if lam[1] >= roundness * lam[2]:
        axes.append(("minor", vecs[:, 0]))
    turns = []
    for name, axis in axes:
        for deg in angles_deg:
            R = se3.rotation_about_axis(axis, deg)
            turns.append((f"turn_{name}{deg:+.0f}", se3.make_T(R, c - R @ c)))
    return turns


def _quarter_turns() -> list[np.ndarray]:
    """The 24 rotations of the cube (identity first): every rotation is within 63 deg of one of them."""
    turns = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            R = np.zeros((3, 3))
            R[range(3), perm] = signs
            if np.linalg.det(R) > 0:
                turns.append(R)
    return sorted(turns, key=lambda R: -np.trace(R))


def _decide(
    p: Prepared, hypotheses: list[dict], config: CoarseConfig, voxel: float, target_is_scan: bool, timings: dict
) -> tuple[dict, str | None]:
    """The chosen hypothesis (at its re-scored pose) and why it is ambiguous, or None.

    Finalists (verified fitness near the top) are re-scored at a finer voxel, where small features (holes, bosses,
    ribs) break the near-symmetries; among the poses the target's sensor allows the highest dense fitness wins, ties
    to the least ruled out, then the lower residual. A hypothesis already re-scored (the rescue decides a second
    time over more hypotheses) keeps its scores.
    """
    top = max(h["fitness"] for h in hypotheses)
    # Not a robot pose's flips: on bench coarse's 200k-point SO(3) pair 105 with a prior (a gearbox housing) the
    # prior's flip, verified 0.29 below it, reached the screen and won, 180 deg off.
    # Nor a robot pose kept as given (prior_keep_margin): its fitness is read at the verifier's coarse voxel, where a
    # pose slid along the overlap pairs more points. A held-out demo bracket's prior, 0.68 mm GT RMS off, scored 0.41
    # there against 0.68 for the network's pose 20 mm along the face, yet 0.446 against 0.374 at a point spacing; it
    # never reached the re-score, and the fine channels started and ended 20 mm off.
    finalists = [
        h for h in hypotheses
        if h["fitness"] >= top - config.finalist_margin
        or (config.screen_symmetric and h.get("symmetric_to") not in (None, "prior"))
        or h.get("kept_as_given")
    ]  # fmt: skip
    fine_voxel = voxel / config.fine_factor
    # Hypotheses that verified to the same pose (identity, centroid and the network often do) are one candidate:
    # when all finalists are one pose there is nothing to decide (0.13-0.16 s of the 200k-point budget saved).
    groups: list[tuple[np.ndarray, list[dict]]] = []
    for h in finalists:
        T_h = se3.from_list(h["T_target_source"])
        group = next((g for g in groups if se3.max_motion_mm(g[0], T_h, p.extent_mm) < 0.1 * fine_voxel), None)
        if group is None:
            groups.append((T_h, [h]))
        else:
            group[1].append(h)
    gate = config.dense_gate_spacings * p.spacing_mm
    if len(groups) > 1 and config.fine_factor > 1:
        t = time.perf_counter()
        # Screened first at their verified poses (a kNN query each): a flip 0.1 below the best there was never the
        # truth on 96 table 4 pairs (the truth screened 0.04-0.07 below a wrong pose at most), and each fine
        # verification it saves costs 0.1-0.2 s at 200k points. The leader (top verified fitness) is never dropped:
        # a flat cover's truth verified 8 mm off screened 0.31 against its flip's 0.79, and its fine pose wins.
        screen = [_group_score(g[1], "screen_dense_fitness", lambda T=g[0]: p.dense_fitness(T, gate,
                                                                                            config.dense_points // 4))
                  for g in groups]  # fmt: skip
        lead = _leader(finalists)
        groups = [
            g for g, d in zip(groups, screen, strict=True)
            if d >= max(screen) - config.dense_screen_margin or any(h is lead for h in g[1])
        ]  # fmt: skip
        timings["dense_screen"] = timings.get("dense_screen", 0.0) + time.perf_counter() - t
    if len(groups) > 1 and config.fine_factor > 1:
        fine = _rescorer(p, config, fine_voxel, gate, tight=_in_place(config))
        fine_prior = _rescorer(p, config, fine_voxel, gate, tight=False)
        # Not with a robot pose: it settles what a slide leaves open, and on `make demo`'s pairs (20k points, all with
        # one) refining the finalists out-scored a kept prior with other finalists (a rescue, 3 -> 10 s a pair) and
        # moved a kept prior's start so the fine stage ended 16 um off instead of 2.
        with_prior = any(h["name"] == "prior" for h in hypotheses)
        seen = _seen_refiner(p, config, voxel) if target_is_scan and not with_prior else None
        t = time.perf_counter()
        runs = 0
        for T_g, members in groups:
            done = next((h for h in members if "dense_fitness" in h), None)
            if done is None:
                rescore = fine_prior if any(h["name"] == "prior" for h in members) else fine
                T_f, f_fit, f_rmse, dense = rescore(T_g)
                if dense < config.converged_dense_ratio * f_fit and config.stalled_refine_spacings > 0:
                    T_f, f_fit, f_rmse, dense = _refine_stalled(
                        p, config, fine_voxel, T_f, (f_fit, f_rmse, dense), gate
                    )
                    timings["stalled_refines"] = timings.get("stalled_refines", 0) + 1
                prior = next((h for h in members if h["name"] == "prior" and "given_dense_fitness" in h), None)
                walked = _prior_walked(prior, T_f, dense, config) if prior is not None else None
                if walked is not None:
                    # The finer re-score slides a robot pose along a face (prior_keep_margin) or turns it about a bore
                    # (prior_max_turn_deg) as the verification can:
                    # a demo gearbox housing's prior, 0.32 mm GT RMS off and kept as given, went 6.5 mm along its
                    # overlap's one face (dense fitness 0.90 -> 0.79, 5.5 % of the source in the target's free
                    # space). Then it stands as it came here too.
                    T_f, f_fit, f_rmse = _as_given(p, prior, config, fine_voxel)
                    dense, prior["rescore_kept_why"] = prior["given_dense_fitness"], walked
                    timings["prior_rescore_kept"] = timings.get("prior_rescore_kept", 0) + 1
                if seen is not None:
                    t_seen, scores = time.perf_counter(), (T_f, f_fit, f_rmse, dense)
                    T_f, f_fit, f_rmse, dense = _denser(p, config, seen(T_f), fine_voxel, gate, scores)
                    timings["seen_refines_kept"] = timings.get("seen_refines_kept", 0) + (T_f is not scores[0])
                    timings["seen_refine"] = timings.get("seen_refine", 0.0) + time.perf_counter() - t_seen
                done = {"fine_fitness": f_fit, "fine_rmse_mm": f_rmse, "fine_T_target_source": se3.as_list(T_f),
                        "dense_fitness": dense}  # fmt: skip
                runs += 1
            keys = ("fine_fitness", "fine_rmse_mm", "fine_T_target_source", "dense_fitness")
            for h in members:
                h.update({k: done[k] for k in keys})
                # The sensor's word belongs to the pose it was read at: a member re-scored by an earlier decision
                # can carry the violation of another fine pose. Kept, on bench so3's 200k-point manifold 122 the
                # truth (0.05 deg, 0.1 mm off) read 2.0 % from a slid pose of its group and lost to a 180 deg flip.
                if "visibility_violation" in done:
                    h["visibility_violation"] = done["visibility_violation"]
                else:
                    h.pop("visibility_violation", None)
        timings["fine_rescore_runs"] = timings.get("fine_rescore_runs", 0) + runs
        timings["fine_rescore"] = timings.get("fine_rescore", 0.0) + time.perf_counter() - t
        rescored = [h for h in finalists if "dense_fitness" in h]
        top_f = max(h["fine_fitness"] for h in rescored)
        fine_lead = min((h for h in rescored if h["fine_fitness"] >= top_f - 0.01), key=lambda h: h["fine_rmse_mm"])
        # The dense fitness ranks converged poses. A best-fitting finalist that scores far lower at a point spacing
        # than at two fine voxels stopped short (a flat cover 8.7 deg off, 0.33 against 0.82: the fine channels
        # take it to the truth from there, its clean 180 deg flip scored 0.83): then the fine fitness ranks, flagged.
        unconverged = fine_lead["dense_fitness"] < config.converged_dense_ratio * fine_lead["fine_fitness"]
        # Unless a robot pose kept as given pairs more raw points than that stalled leader and is converged itself: a
        # held-out demo bracket's leader had slid 20 mm along a face (fine 0.51, dense 0.37), the prior 0.68 mm off
        # held 0.45 dense; ranked by fine fitness the slide won, its flag cleared as it agrees with the robot in turn.
        kept = [
            h for h in rescored
            if h.get("kept_as_given") and h["dense_fitness"] >= config.converged_dense_ratio * h["fine_fitness"]
            and h["dense_fitness"] > fine_lead["dense_fitness"] + config.prior_keep_margin
        ]  # fmt: skip
        if unconverged and kept:
            best, unconverged = kept[0], False
            timings["prior_over_stalled_leader"] = 1
        elif unconverged:
            best = fine_lead
        else:
            if target_is_scan:
                t = time.perf_counter()
                for _, members in groups:
                    T_f = se3.from_list(members[0]["fine_T_target_source"])
                    _group_score(members, "visibility_violation", lambda T=T_f: pose_violation(p, T, config.visibility))
                timings["visibility"] = timings.get("visibility", 0.0) + time.perf_counter() - t
            # A pose the target's sensor rules out does not compete while one it allows remains. When it rules out
            # all of them, the least ruled out competes: on a uniform-SO(3) pump body RANSAC's pose 0.8 deg off (0.5 %)
            # lost by dense fitness to a principal-frame pose 14 deg off (1.9 %); on 128 table 4 pairs where all were
            # ruled out (slid poses, one 4.7 deg off) the least ruled out was also the densest.
            ranked = [h for h in rescored if not _ruled_out(h, config)]
            if not ranked:
                least = min(_violation(h) for h in rescored)
                ranked = [h for h in rescored if _violation(h) <= least]
            top_d = max(h["dense_fitness"] for h in ranked)
            # Within 0.01 dense fitness is a tie (a gearbox housing's 180 deg flip: 0.876 against the truth's 0.871).
            tied = [h for h in ranked if h["dense_fitness"] >= top_d - 0.01]
            # Among those, the sensor's word first: a 200k-point pump body's wrong pose (0.924 dense, 0.1 % of it in
            # the target's free space) tied with the truth (0.920, none).
            least = min(_violation(h) for h in tied)
            tied = [h for h in tied if _violation(h) <= least + config.visibility_tie_margin]
            best = min(tied, key=lambda h: h["fine_rmse_mm"])
        best = {**best, "verified_fitness": best["fitness"], "fitness": best["fine_fitness"],
                "rmse_mm": best["fine_rmse_mm"], "T_target_source": best["fine_T_target_source"]}  # fmt: skip
    else:
        best, unconverged = _leader(hypotheses), False  # the screen never drops the leader's pose
        if target_is_scan and "visibility_violation" not in best:
            # A lone pose is tested too (2 ms: the pipeline's final review builds the same range image), so that a
            # ruled-out one starts the rescues: a uniform-SO(3) cover's flip, the only pose past the screen, put 0.9 %
            # of the source in free space; rescued, the truth won. On 640 such pairs 15 poses within 1.4 deg were
            # ruled out here too (most slid 3-24 mm, which the fine stage mends; a manifold 0.2 mm off at 2.2 %): their
            # rescues cost 2-6 s a pair and changed none of them.
            t = time.perf_counter()
            best["visibility_violation"] = pose_violation(p, se3.from_list(best["T_target_source"]), config.visibility)
            timings["visibility"] = timings.get("visibility", 0.0) + time.perf_counter() - t
    ambiguous = None
    if best["name"] != "prior" and unconverged:
        ambiguous = (
            f"{best['name']} fits {best['fine_fitness']:.3f} at the fine voxel but only {best['dense_fitness']:.3f} "
            "at a point spacing: the finalists could not be ranked at full resolution; pass a robot-pose prior"
        )
    elif best["name"] != "prior":  # a verified robot pose settles what the geometry cannot
        ambiguous = _ambiguous(best, finalists, config)
        if ambiguous is None and config.weak_rotation_voxels > 0:
            t = time.perf_counter()
            ambiguous = _weak_rotation(p, se3.from_list(best["T_target_source"]), fine_voxel, config)
            timings["weak_rotation"] = timings.get("weak_rotation", 0.0) + time.perf_counter() - t
    return best, ambiguous


def _in_place(config: CoarseConfig) -> bool:
    return config.rescore_verification == "tight"


def _rescorer(p: Prepared, config: CoarseConfig, fine_voxel: float, gate: float, tight: bool):
    """The finalists' finer re-score: pose -> (pose, fitness, rmse_mm, dense fitness)."""
    fine = _Verifier(p, config, voxel=fine_voxel, tight=tight, final_iterations=config.rescore_final_iterations)

    def rescore(T: np.ndarray) -> tuple[np.ndarray, float, float, float]:
        T_f, fitness, rmse = fine(T)
        return T_f, fitness, rmse, p.dense_fitness(T_f, gate, config.dense_points)

    return rescore


def _seen_refiner(p: Prepared, config: CoarseConfig, voxel: float):
    """pose -> the pose refined at the fine voxels pairing only the source points the target's range image could
    have returned (CoarseConfig.seen_refine); None when off or the target is not a raw scan in its sensor frame."""
    view = scan_view(p, config.visibility) if config.seen_refine else None
    if view is None:
        return None
    image, tol, fine_voxel = view[0], config.seen_depth_voxels * voxel, voxel / config.fine_factor
    levels = [2.0 * fine_voxel, fine_voxel]

    def refine(T: np.ndarray) -> np.ndarray:
        return seen_point_to_plane(p, T, levels, lambda q: image.seen(q, tol), config.verify_distance_voxels,
                                   config.seen_iterations)  # fmt: skip

    return refine


def _denser(p: Prepared, config: CoarseConfig, T: np.ndarray, fine_voxel: float, gate: float, scores: tuple) -> tuple:
    """(pose, fine fitness, fine rmse_mm, dense fitness) of T where it pairs more raw points than `scores` (the same
    four of the pose it was refined from), else `scores`."""
    dense = p.dense_fitness(T, gate, config.dense_points)
    if dense <= scores[3]:
        return scores
    return (T, *_voxel_score(p, T, fine_voxel, config.verify_distance_voxels * fine_voxel), dense)


def _refine_stalled(p: Prepared, config: CoarseConfig, fine_voxel: float, T_f: np.ndarray, scores: tuple, gate: float):
    """A finalist whose short ICP stalled (dense fitness far below its fine fitness), taken on at about a point
    spacing and scored again at the fine voxel; its first scores stand unless that pairs more raw points.

    A flat cover's truth stalls 5-7 deg off at the fine voxel (dense 0.50 against 0.79 fine), where its 180 deg
    flip converges and wins by dense fitness; 30 iterations at 1.5 spacings take it to 0.01 deg (dense 0.91).
    ~1 s at 200k points, on 3 of 224 pairs (uniform SO(3) and 60 deg per axis).
    """
    deep = _Verifier(p, config.model_copy(update={"verify_iterations": 2 * config.verify_iterations}),
                     voxel=config.stalled_refine_spacings * p.spacing_mm, tight=_in_place(config),
                     final_iterations=config.rescore_final_iterations)  # fmt: skip
    T_d, _, _ = deep(T_f)
    # Scored in place (point-to-plane within 2 fine voxels), whatever rescore_verification says: a wide first level
    # walks it back.
    T_d, fit_d, rmse_d = _Verifier(p, config, voxel=fine_voxel, tight=True,
                                   final_iterations=config.rescore_final_iterations)(T_d)  # fmt: skip
    dense_d = p.dense_fitness(T_d, gate, config.dense_points)
    return (T_d, fit_d, rmse_d, dense_d) if dense_d > scores[2] else (T_f, *scores)


def _group_score(members: list[dict], key: str, score) -> float:
    """A group's `key`: the value one of its members already has, else score() given to all of them."""
    known = [h[key] for h in members if key in h]
    value = known[0] if known else score()
    for h in members:
        h[key] = value
    return value


def coarse_align(
    source: np.ndarray,
    target: np.ndarray,
    config: CoarseConfig | None = None,
    model: CoarseModel | None = None,
    prior_T_target_source: np.ndarray | None = None,
    prepared: Prepared | None = None,
    target_is_scan: bool = True,
) -> StageResult:
    """Coarse T_target_source: the best-verified of the network, fallback, prior, identity and centroid guesses.

    `prepared` (from `registration.preprocess.prepare` on the same clouds) skips a second preparation; the
    pipeline passes the one its fine channels reuse. `target_is_scan` False (a CAD model's sample): no visibility
    test, whatever `config.visibility` says.
    """
    config = config or CoarseConfig()
    t0 = time.perf_counter()
    p = prepared if prepared is not None else prepare(source, target, None)
    source, target = p.source, p.target
    verify = _Verifier(p, config)
    hypotheses: list[dict] = []
    timings: dict[str, float] = {}

    verify_prior = _prior_verifier(p, config, verify) if prior_T_target_source is not None else verify

    def add(name: str, T: np.ndarray, **info) -> None:
        t = time.perf_counter()
        T_ref, fitness, rmse = (verify_prior if name == "prior" else verify)(T)
        timings[f"verify_{name}"] = time.perf_counter() - t
        hypotheses.append(
            {"name": name, "fitness": fitness, "rmse_mm": rmse, "T_target_source": se3.as_list(T_ref),
             "T_initial": se3.as_list(T), **info}
        )  # fmt: skip

    if prior_T_target_source is not None:
        add("prior", np.asarray(prior_T_target_source, dtype=np.float64))
        t = time.perf_counter()
        _keep_prior_if_verification_slid(p, hypotheses[-1], config, verify.voxel)
        timings["prior_check"] = time.perf_counter() - t

    def network(iterations: int, T_init: np.ndarray | None = None) -> np.ndarray:
        return model.predict(source, target, n_points=config.n_points, iterations=iterations,
                             sampling=config.sampling, threads=config.torch_threads, T_init=T_init,
                             head=config.head, consensus=config.consensus)  # fmt: skip

    if config.use_network:
        model = model or load_coarse_model(config.model_path)
        t = time.perf_counter()
        T_net = network(config.network_iterations)
        timings["network"] = time.perf_counter() - t
        add("network", T_net, model_version=model.version)
    if config.include_identity:
        add("identity", np.eye(4))
    if config.include_centroid:
        add("centroid", _centroid_T(source, target))
    verified = max((h["fitness"] for h in hypotheses), default=0.0)
    if config.use_fallback == "always" or (config.use_fallback == "auto" and verified < config.accept_fitness):
        if config.fallback.target_points == config.verify_points:
            # The verifier's voxel and its cached level clouds are the fallback's: no second scan of 200k points.
            v = verify.voxel
            g = global_register(p.level("source", v)[0], p.level("target", v)[0], config.fallback, v, downsampled=True)
        else:
            g = global_register(source, target, config.fallback)
        timings[config.fallback.method] = g.seconds
        add(config.fallback.method, g.T_target_source, raw_fitness=g.fitness)
        if config.principal_axes:
            # Cheap and independent of features: on 160 uniform-SO(3) pairs they found the truth on 2 where
            # RANSAC and the network did not (a bracket, a pump body), and on 1 won with a pump body's pose 15 deg
            # off that fits as well as the truth.
            for name, T in _principal_alignments(source, target):
                add(name, T)
        if max(h["fitness"] for h in hypotheses) < config.refine_fallback_below:
            # Thin parts at 2500 points can leave FPFH too few distinct features (a bracket: verified 0.48); at
            # half the voxel RANSAC found it (0.96) with either seed. Rare (3 of 160 pairs): its 0.3 s is rarely paid.
            v = verify.voxel / 2.0
            g2 = global_register(p.level("source", v)[0], p.level("target", v)[0], config.fallback, v, downsampled=True)
            timings[f"{config.fallback.method}_fine"] = g2.seconds
            add(f"{config.fallback.method}_fine", g2.T_target_source, raw_fitness=g2.fitness)

    if config.symmetry_flips:
        # Die castings are often nearly symmetric at the verification voxel: a 180 deg flip about a principal
        # axis verifies almost as well as the truth and RANSAC may return it. Try the flips of the leader too.
        lead = _leader(hypotheses)
        T_lead = se3.from_list(lead["T_target_source"])
        for axis_name, F in _principal_flips(target):
            add(f"{lead['name']}+flip_{axis_name}", F @ T_lead, symmetric_to=lead["name"])
        for turn_name, F in _round_axis_turns(target, config.round_axis_ratio, config.round_axis_turns_deg):
            add(f"{lead['name']}+{turn_name}", F @ T_lead, symmetric_to=lead["name"])
    best, ambiguous = _decide(p, hypotheses, config, verify.voxel, target_is_scan, timings)
    if (
        config.rescue_passes
        and config.use_network
        and best["name"] != "prior"
        and (ambiguous or _ruled_out(best, config) or _verified_fitness(best) < config.rescue_below_fitness)
    ):
        # The network is trained to 60 deg; from the 23 other quarter-turn starts of the source it covers SO(3)
        # (no rotation is more than 63 deg from one). RANSAC and the principal frames give the same few poses
        # on a near-symmetric part; the network from these starts found the truth within 20 deg on 7 of 9 misses.
        t = time.perf_counter()
        model = model or load_coarse_model(config.model_path)
        c = source.mean(axis=0)
        for k, R in enumerate(_quarter_turns()[1:], start=1):
            add(f"network@q{k}", network(config.rescue_passes, se3.make_T(R, c - R @ c)), model_version=model.version)
        timings["rescue"] = time.perf_counter() - t
        best, ambiguous = _decide(p, hypotheses, config, verify.voxel, target_is_scan, timings)
    if config.ruled_out_margin > 0 and target_is_scan and best["name"] != "prior" and _ruled_out(best, config):
        t = time.perf_counter()
        in_place = _Verifier(p, config, verify.voxel, tight=True)
        for h in list(hypotheses):
            T_ref, fitness, rmse = in_place(se3.from_list(h["T_initial"]))
            hypotheses.append({**{k: v for k, v in h.items() if k in ("T_initial", "model_version")},
                               "name": f"{h['name']}+in_place", "fitness": fitness, "rmse_mm": rmse,
                               "T_target_source": se3.as_list(T_ref)})  # fmt: skip
        timings["ruled_out_rescue"] = time.perf_counter() - t
        wide = config.model_copy(update={"finalist_margin": max(config.finalist_margin, config.ruled_out_margin)})
        best, ambiguous = _decide(p, hypotheses, wide, verify.voxel, target_is_scan, timings)
    converged = best["fitness"] >= config.min_fitness
    return StageResult(
        method="coarse",
        T_target_source=se3.from_list(best["T_target_source"]),
        fitness=best["fitness"],
        rmse_mm=best["rmse_mm"],
        converged=converged,
        seconds=time.perf_counter() - t0,
        iterations=[config.verify_iterations, config.verify_iterations],
        message=f"chose {best['name']} (fitness {best['fitness']:.3f})"
        + ("" if converged else f": below min_fitness {config.min_fitness}"),
        extra={
            "hypotheses": hypotheses,
            "chosen": best["name"],
            "voxel_mm": verify.voxel,
            "timings": timings,
            "ambiguous": ambiguous,
            "visibility_violation": best.get("visibility_violation"),
        },
    )
