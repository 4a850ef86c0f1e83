"""Dual channel fusion (paper section 3.4): an MLP weights the ICP and NDT transforms, the epsilon filter refines.

The MLP (hidden 32-64-32) reads both channels' diagnostics and predicts the blend weight `alpha` of
`T = interpolate(T_icp, T_ndt, alpha)` (geodesic on SE(3), so the result is always rigid; the paper's
`W1* T1 + W2* T2` is read as W1 = 1 - alpha, W2 = alpha on the manifold). It is trained with the Huber loss
(eq. 5) on the error of the blended transform against ground truth. The epsilon self-updating filter then
iterates candidate corrections `T* = exp(epsilon) T` and keeps, at each step, the candidate with the lowest
residual RMSE to the target (eq. 6, 7); each channel alone is always a candidate, so the fused result is
never worse by that residual than the better channel. Channels closer than the residual can rank (a few um) keep
the MLP's blend, within a tolerance of 0.1 % of that residual.
"""

from __future__ import annotations

import hashlib
import io
import json
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field

from registration import metrics, se3
from registration.config import Config
from registration.icp import polish_point_to_plane, polish_target_normals, symmetric_polish, translate_point_to_plane
from registration.preprocess import KnnIndex, knn_index, nearest, pca_planes, point_spacing_mm, robust_extent_mm
from registration.results import StageResult

WEIGHTS_DIR = Path(__file__).parent / "weights"
DEFAULT_MODEL = WEIGHTS_DIR / "fusion-mlp.pt"

FEATURE_NAMES = (
    "icp_fitness",
    "ndt_fitness",
    "icp_converged",
    "ndt_converged",
    "icp_log_iterations",
    "ndt_log_iterations",
    "icp_log_rmse",  # the channel's own residual over the spacing, log
    "ndt_log_rmse",
    "icp_log_score",  # the filter's residual (same measure for both channels) over the spacing, log
    "ndt_log_score",
    "score_diff",  # (icp - ndt) score over the spacing: which channel fits the target better
    "rel_rot_x",  # log-SE(3) of T_icp^-1 T_ndt: rotation (deg) ...
    "rel_rot_y",
    "rel_rot_z",
    "rel_trans_x",  # ... translation over the spacing
    "rel_trans_y",
    "rel_trans_z",
    "rel_rot_norm",
    "rel_trans_norm",
)


# The accuracy setting (`medpnet register --accuracy`; `bench medpnet` measures it beside the default): the symmetric
# polish on every dense pair, about half the default's GT error for ~2 s more a 200k pair.
ACCURACY_SETTING = {"polish_trigger_mm": 0.0, "polish_symmetric": True}
# The referee's two ends (FusionConfig.referee_points): every source point, its own minimum the answer on noisy
# scans (the default since the seventeenth session), or a 50k-point sample that only picks among the candidates,
# ~0.2-0.4 s less a refereed noisy 200k pair (`bench medpnet` measures it beside the default on the same channels).
ADOPTING_REFEREE = {"referee_points": 1_000_000, "referee_adopt_noise_spacings": 0.2}
PICKING_REFEREE = {"referee_points": 50_000, "referee_adopt_noise_spacings": 0.0}


class FusionConfig(Config):
    """The fusion MLP, its training, and the epsilon filter."""

    hidden: list[int] = Field(default_factory=lambda: [32, 64, 32], description="MLP hidden layers (the paper's)")
    huber_delta_mm: float = Field(0.05, gt=0, description="Huber loss threshold on the 6-vector error (mm)")
    n_triples: int = Field(300, ge=10, description="(ICP, NDT, GT) triples to train on")
    epochs: int = Field(600, ge=1)
    lr: float = Field(3e-3, gt=0)
    weight_decay: float = Field(1e-4, ge=0)
    seed: int = 0
    use_model: bool = Field(True, description="False: equal weights (the ablation without the MLP)")
    model_path: str | None = Field(None, description="fusion weights; None = the shipped registration/weights file")
    # epsilon filter
    epsilon_filter: bool = Field(True, description="refine the blend by the residual-driven epsilon filter")
    alpha_offsets: list[float] = Field(default_factory=lambda: [-0.25, -0.1, 0.1, 0.25])
    n_eval_points: int = Field(3000, ge=100, description="source points the filter's iterations score")
    n_check_points: int = Field(12000, ge=100, description="source points of the final never-worse check")
    # The residual ranks candidates a few um apart only on the dense target: on a 100k subset of a 200k scan its
    # planes (8 neighbours) were wider and noisier and it picked GICP's answer over a better NDT one (2-6 um) on 2
    # of 16 bench pairs (0 of 16 with the whole scan; 6 -> 2 of 16 on 16 other pairs); +0.09 s at 200k.
    max_target_points: int = Field(250_000, ge=1000, description="target points kept for the residual surface")
    normal_k: int = Field(12, ge=5, description="neighbours for the target normals of the point-to-plane residual")
    # cached: 4.2 s -> ~1.1 s of fusion on a 200k pair; same picks within 5 um on 13 bench pairs.
    plane_mode: Literal["query", "cached"] = Field(
        "cached", description="query: a plane per query point; cached: the nearest target point's, fitted once"
    )
    plane_k: int = Field(8, ge=1, description="target points of each query's local plane (1: the nearest's normal)")
    # Off by default: on the bench pairs it cost more than it caught (pairs picked at least as well: 0.85 -> 0.77).
    tangent_weight: float = Field(0.0, ge=0, description="weight of the in-plane offset from the local centroid")
    trunc_spacing: float = Field(3.0, gt=0, description="residual truncation, in target point spacings")
    trunc_min_mm: float = Field(0.3, gt=0, description="residual truncation, at least this (mm)")
    plausible_ratio: float = Field(0.95, ge=0, le=1, description="inlier fraction vs the best's to shape the set")
    # 0 by default: on the bench pairs a margin of 1e-3 or 3e-3 kept worse blends as often as better ones.
    tie_margin: float = Field(
        0.0, ge=0, description="relative residual difference below which the MLP's choice is kept (0: strict)"
    )
    alpha_iterations: int = Field(4, ge=0, description="self-updating weight steps (the step halves each time)")
    alpha_step: float = Field(0.125, gt=0, le=0.5, description="first weight step")
    # Off by default: on sparse scans the residual's own minimum sits off the truth by more than the channels do
    # (bench: GT error 0.0103 -> 0.069 mm on one pair), so free corrections only chase that bias.
    max_iterations: int = Field(0, ge=0, description="free epsilon updates (point-to-plane Gauss-Newton proposals)")
    pattern_rounds: int = Field(0, ge=0, description="rounds of free +-step proposals on the 6 SE(3) axes")
    step_rot_deg: float = Field(0.01, gt=0)
    step_trans_mm: float = Field(0.01, gt=0)
    min_fitness_ratio: float = Field(0.5, ge=0, le=1, description="below this x the better fitness: not converged")
    # The polish: full-resolution point-to-plane ICP from the fused pose, kept only if it scores lower.
    polish: Literal["auto", "always", "never"] = Field(
        "auto", description="auto: only when the channels disagree by more than polish_trigger_mm"
    )
    # 0.05 by default. 0.01 (the accuracy setting, `bench medpnet` measures both) polishes 40 of 64 table 4 pairs for
    # +0.23 s a pair (2.02 s end to end on the bench's 200k pairs against 1.23 s) and fused at least as well as the
    # better channel on 60 of 64 against 59: not enough gain for the 2 s budget (on another seed set, 24 of 32 against
    # 26: the full-resolution minimum is not nearer the truth than the better channel often enough).
    polish_trigger_mm: float = Field(
        0.05, ge=0, description="auto polishes when the channels disagree by more than this (largest point motion, mm)"
    )
    # On sparse scans the residual's own minimum sits off the truth (a 10k-point cover: 0.075 -> 0.104 mm polished),
    # on dense ones the edges hold it (a 200k-point cover: 0.68 -> 0.017 mm). 15k, not 50k (where it stood until the
    # twenty-second session): with ICP's GICP final level and verified start, the filter's residual ranks channels
    # 0.1-0.3 mm apart on a 20k scan (1-3 mm spacing) by noise, and picked NDT over an ICP 5-10x nearer the truth.
    # On 288 `make demo` pairs (20k points; seed 0, and seed 1 held out) fused GT error past 0.05 mm 19 -> 10 and
    # 24 -> 9, past 0.1 mm unmarked 2 -> 0 and 6 -> 2, median 6.4 -> 3.7 and 8.2 -> 4.4 um (164 better, 64 worse
    # by over 0.1 um; of the 10 worse by over 0.02 mm, 7 are marked for review), +0.09 s a pair on one core.
    # The last time 15k was measured (ICP without its final GICP level) a demo gearbox slid 0.005 -> 0.079 mm.
    polish_min_points: int = Field(15_000, ge=0, description="auto polishes only targets of at least this many points")
    # A local refinement: from a pose that fits under half the points (channels run from far off, no overlap) it
    # found nothing and cost 10-50 s at 200k points (the polish's 60 full-resolution iterations).
    polish_min_fitness: float = Field(
        0.5, ge=0, le=1, description="auto polishes only a fused pose with at least this inlier fraction"
    )
    polish_gates_spacings: list[float] = Field(
        [1.5, 0.5], description="the polish's correspondence gates, coarse to fine, in target point spacings"
    )
    # The pose to polish lies between channels that agree to their disagreement: a gate much wider than that only
    # costs a 200k-point association (0.1-0.2 s). A first gate of this x the disagreement, between the listed ones.
    polish_gate_disagreements: float = Field(
        3.0, ge=0, description="first polish gate = this x the channels' disagreement, within polish_gates_spacings"
    )
    polish_max_associations: int = Field(
        4, ge=1, description="nearest-neighbour associations per polish gate (each solved to its minimum)"
    )
    # A slide along a weakly held direction (a manifold's axis, a box along its faces) shrinks by only a fraction per
    # association, under the 0.05-spacing move that used to end a gate after one: the one-way polish stopped 100-300
    # um short on 5 of 192 table 4 pairs. Associating again down to 0.02 spacings (4 associations a gate at most,
    # not 3) and jumping to where two same-way steps' geometric series ends (registration.icp.polish_point_to_plane
    # `extrapolate`) took those 192 pairs' GT RMS (under 1 mm) from 37.0 to 18.5 um, pairs past 0.05 mm 7 -> 3, for
    # +0.09 s a pair on average (the polished ones only).
    polish_reassociate_spacings: float = Field(
        0.02, gt=0, description="the polish associates again while the points moved more than this (spacings)"
    )
    polish_extrapolate: float = Field(
        8.0, ge=0, description="the polish jumps ahead along repeated same-way steps, at most this many (0 = off)"
    )
    # The polish's and the referee's minimum ends with a robust pass (registration.icp.polish_point_to_plane): pairs
    # across an edge pull it along weakly held directions. Re-fusing the cached channels of 320 table 4 pairs at 200k
    # points (five seed sets of 64): fused within 1 um of the better channel 283 -> 292; clean pairs 147 -> 154 of
    # 160 (28 better, none worse; median GT error 1.17 -> 0.75 um), noisy 136 -> 138 (7 better, 2 worse; median
    # 4.11 -> 4.00 um); +0.1 s a fusion. A Tukey kernel from the first gate instead lost 21 pairs: from a start mm
    # off it drops the pairs that would bring it in. The noise limit: with none the noisy pairs went 16 better / 16
    # worse, at 0.2 spacings 12 / 10, at 0.1 7 / 2 (the clean pairs the same at all three).
    polish_robust_sigmas: float = Field(
        3.0, ge=0, description="the polish's last pass: Tukey scale in robust sigmas of the residuals (0 = no pass)"
    )
    polish_robust_floor_gates: float = Field(
        0.1, ge=0, description="that Tukey scale is at least this x the gate (noise-free planes have a zero median)"
    )
    polish_robust_max_noise_spacings: float = Field(
        0.1, gt=0, description="no robust pass where the residuals' robust sigma is past this many target spacings"
    )
    # The symmetric polish (registration.icp.symmetric_polish): both directions' full-resolution minima and their
    # midpoint, about 2.5x the one-way polish's cost (both clouds' normals), on the polish_gates_spacings in full.
    polish_symmetric: bool = Field(
        False, description="polish both ways (source on target, target on source) and keep their geodesic midpoint"
    )
    # Where the channels disagree by mm the two directions can end in different basins (a noisy pair from 1.9 mm apart:
    # forward 0.02 mm GT, the midpoint 0.19): then the midpoint is no better estimate than either, keep the forward.
    polish_symmetric_max_split_spacings: float = Field(
        0.1, gt=0, description="directions further apart than this (RMS, target point spacings): keep the forward one"
    )
    # The polish is the full-resolution point-to-plane minimum over every point; the check scores a 12k-point sample
    # on 8-neighbour planes, noise-limited at a micrometre or two and blind to slides along flat parts, so it is a
    # guard against a polish gone wrong, not a ranking of micrometres: on the 21 table 4 pairs the polish runs on,
    # polished / fused scores were 0.997-1.004 whatever the polish gained, and 1.012 on a cover it took from 0.0146
    # to 0.0045 mm GT (0.5 % rejected that one); a polish in a wrong basin scores worse by far more than 2 %.
    # 5 %, not 2 %: on a noisy flat cover the polish took the fused pose from 0.387 to 0.022 mm GT and scored 2.3 %
    # worse (the check prefers the slid pose); no other pair of 64 changed.
    polish_tolerance: float = Field(
        0.05, ge=0, description="the polish is kept unless it scores worse than the fused pose by more than this"
    )
    # On a clean scan the residual is ~0.01 mm, so 5 % of it is half a micrometre: a clean cover's polish from 0.656
    # to 0.057 mm GT scored 0.0163 against 0.0118 mm (the check prefers the slid pose; the truth scores 0.0122).
    polish_tolerance_spacings: float = Field(
        0.03, ge=0, description="... plus this many target point spacings (the allowance that matters on clean scans)"
    )
    # The referee, where the channels disagree by more than referee_trigger_mm but not enough to polish: the
    # residual ranks candidates a few um apart by how well they fit the residual's own bias (GICP minimises much
    # the same residual, so it wins ties it should lose), while a point-to-plane minimum over a sample of the source
    # against the whole target is an estimate of its own, noisy (~2 um) but unbiased by either channel. The
    # candidate (ICP, NDT or the filter's pick) nearest to it is kept. On 96 table 4 pairs (3 seed sets): 78 -> 87
    # fused at least as well as the better channel (the set held out: 23 -> 27 of 32), +0.1-0.2 s a refereed pair.
    # Below 5 um apart the referee's own noise decides (a bracket 1 um apart went to the worse channel).
    referee: bool = Field(True, description="pick among the channels and the filter's pick by a point-to-plane referee")
    referee_trigger_mm: float = Field(
        0.005, ge=0, description="the referee runs when the channels disagree by more than this (and do not polish)"
    )
    # The referee's two ends (ADOPTING_REFEREE and PICKING_REFEREE, above): every source point with its own minimum
    # adopted where the scan is noisy, the default, or a 50k-point sample that only picks. Over 320 table 4 pairs at
    # 200k points (five seed sets, channels cached, the fusion rerun; two sets new and held out while choosing) the
    # 165 refereed pairs fused within 1 um of the better channel on 164 against 151 at the speed end, all 320 on 305
    # against 292 (0.953 against 0.912; before the polish's robust last pass 299 against 283). The cost is Open3D's
    # normals of the whole target (~0.27 s at 200k points) and the converged minimum: it took the bench's end to end
    # from 1.21 to 1.62 s (1.90-2.17 s in a slow hour) while it was opt-in. The pipeline now estimates those normals on
    # the channel thread NDT frees on noisy dense scans (prefetch_polish_normals), and `bench medpnet` (seventeenth
    # session, two runs) read 1.47 and 1.55 s end to end against the peer's 1.88 and 2.19, 64 of 64 against the speed
    # end's 63 on the same channels, for 0.09 s more fusion a pair. A 50k sample that adopts: 81 of 94 refereed pairs
    # against 83 without adopting.
    referee_points: int = Field(
        1_000_000, ge=1000, description="source points of the referee's point-to-plane minimum (past the scan's: all)"
    )
    referee_associations: int = Field(
        2, ge=1, description="nearest-neighbour associations of the referee's minimum where it only picks"
    )
    # Where the residual is a fifth of a spacing or more the scan's noise, not the target's sampling, limits every
    # estimate, and the minimum over every point averages it best: on the 94 refereed pairs of three seed sets the
    # referee's own minimum was within 1 um of the better channel on 56 of the 61 noisy ones and nearer the truth than
    # the pick on 52, but on clean scans its sampling bias (2-9 um) lost to a channel on 15 of 33. Residual / spacing
    # ran 0.02-0.17 on clean pairs, 0.08-0.70 on noisy ones; 0.14-0.25 gave the same picks.
    referee_adopt_noise_spacings: float = Field(
        0.2, ge=0, description="residual past this many target spacings: the referee's minimum is the answer (0: off)"
    )
    referee_tolerance: float = Field(
        0.05, ge=0, description="the referee's pick is kept unless it scores worse than the filter's by more than this"
    )
    # The polish's finest gate (0.5) until this was measured: over 192 table 4 pairs at 200k points (three seed sets,
    # channels cached, the fusion rerun) fused within 1 um of the better channel on 114 / 117 / 120 / 120 of 128 at
    # 0.3 / 0.5 / 0.75 / 1.0 spacings, 117 at 1.5 and 2.0, and 55 / 55 / 56 of 64 at 0.5 / 0.75 / 1.0 on the third:
    # half a spacing keeps the source points whose nearest target point happens to be close, a selection by the
    # target's sampling that the wider gate does not make; past a spacing the other view's edges come in.
    referee_gate_spacings: float = Field(
        1.0, gt=0, description="the referee's correspondence gate, in target point spacings"
    )
    # Below the referee's trigger nothing but the MLP can rank the channels: on the 64 table 4 pairs of `bench
    # medpnet` the 17 pairs whose channels were under 5 um apart had residuals within 8e-4 of each other (relative:
    # nanometres), so the filter's residual picked by its bias (the worse channel on 2 of them, 1.0-1.5 um behind)
    # while the MLP's blend, trained on the truth, was within 1 um of the better channel on all 17.
    mlp_trust_below_mm: float = Field(
        0.005, ge=0, description="channels closer than this (largest point motion, mm): the MLP's blend is the answer"
    )
    mlp_trust_tolerance: float = Field(
        1e-3, ge=0, description="... unless its residual is worse than the better channel's by more than this fraction"
    )
    # Two channels that end far apart and fit the target alike are two poses the fit cannot tell apart (a near-symmetric
    # part): the pick stands, and the pair is marked for a person's look. Over 320 table 4 pairs at 200k points, of the
    # 36 whose channels ended over 1 mm apart, one fitted within 1 % (0.3 %: a noisy pump body, ICP 139 mm off, the
    # fusion took it); the next were 1.9 % (picked right) and 4 %; of bench coarse's 160 pipeline_prior pairs (200k
    # points, robot prior) one fitted at 1.02 %, picked right (0.039 mm). On a sparse scan the residuals rank less: a
    # `make demo` gearbox housing (20k points, seed 0, 2026-12-16) ended its channels 1.2 mm apart with residuals
    # 1.06 % apart and the pose 0.19 mm off, unmarked at 1 %; at 2 % it is marked and no other of 720 demo pairs
    # (seeds 0-4) is. So a target under polish_review_below_points is held to split_review_sparse_fraction.
    split_review_mm: float = Field(
        1.0, ge=0, description="channels further apart than this (largest point motion, mm) that fit alike: review"
    )
    split_review_fraction: float = Field(
        0.01, ge=0, description="... 'alike': residuals within this fraction of each other (0: never review)"
    )
    split_review_sparse_fraction: float = Field(
        0.02, ge=0, description="... on a target of fewer points than polish_review_below_points (0: never review)"
    )
    # On a sparse scan the polish's full-resolution minimum is biased by the target's sampling: the polished pose and
    # the channels' fusion are two estimates that fit alike (the polish is kept within polish_tolerance), and a move
    # of 0.3 mm RMS between them is 3x the precision a pair needs, so the pose cannot be claimed to it. On 720 `make
    # demo` pairs (20k points, seeds 0-4; before the channels' own level caches) 0.75 left 4 pairs past 0.1 mm GT RMS
    # unmarked, 3 of them polished 0.42-0.62 mm (a bracket ICP had 3 um off, polished to 0.20 mm); at 0.3 those 3 are
    # marked and 5 more (0.009-0.073 mm off: right, but not knowably so), 62 marked in all against 54. On dense scans
    # the edges hold the minimum: on table 4's 64 pairs at 200k points the polish moved a noisy cover 0.69 mm onto
    # the truth (0.67 -> 0.021 mm), so the review stays below polish_review_below_points. 60k is still sparse: on 720
    # `bench days` pairs at 60k points a 50k bound left 10 past 0.1 mm unmarked; 100k marks the 5 of them polished
    # 0.44-3.4 mm, and 13 within spec (66 marked against 48).
    polish_review_mm: float = Field(
        0.3, ge=0, description="a polish moving the pose further than this (RMS, mm) on a sparse scan: review (0: off)"
    )
    polish_review_below_points: int = Field(
        100_000,
        ge=0,
        description="... a target of fewer points than this: where the polish's minimum is biased (also where "
        "split_review_sparse_fraction applies)",
    )


# ---------------------------------------------------------------------------------------------- the MLP


class FusionMLP(torch.nn.Module):
    """Features -> blend weight alpha in (0, 1); standardisation stored with the weights."""

    def __init__(self, n_features: int, hidden: list[int]):
        super().__init__()
        layers: list[torch.nn.Module] = []
        width = n_features
        for h in hidden:
            layers += [torch.nn.Linear(width, h), torch.nn.ReLU()]
            width = h
        last = torch.nn.Linear(width, 1)
        # Start at alpha = 0.5 (equal weights) so training measurably moves away from the baseline.
        torch.nn.init.zeros_(last.weight)
        torch.nn.init.zeros_(last.bias)
        self.net = torch.nn.Sequential(*layers, last)
        self.register_buffer("mean", torch.zeros(n_features, dtype=torch.float64))
        self.register_buffer("std", torch.ones(n_features, dtype=torch.float64))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        z = ((x.double() - self.mean) / self.std).float()
        return torch.sigmoid(self.net(z)).squeeze(-1).double()


@dataclass
class FusionModel:
    """A trained fusion MLP with its metadata (config, data seed, metrics, created) and version."""

    net: FusionMLP
    metadata: dict = field(default_factory=dict)

    @property
    def version(self) -> str:
        return str(self.metadata.get("version", "untrained"))

    def predict_alpha(self, features: np.ndarray) -> np.ndarray:
        """Blend weight toward NDT for each row of features (N, F) (or one row)."""
        x = torch.as_tensor(np.atleast_2d(features), dtype=torch.float64)
        with torch.no_grad():
            return self.net(x).numpy()

    def save(self, path: str | Path) -> Path:
        """Write the weights (.pt, loadable with weights_only=True) and a readable .json of the metadata."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {k: v.detach().clone() for k, v in self.net.state_dict().items()}
        blob = {"state_dict": state, "hidden": list(self.metadata["hidden"]), "metadata": json.dumps(self.metadata)}
        buf = io.BytesIO()
        torch.save(blob, buf)
        tmp = path.with_suffix(".pt.tmp")
        tmp.write_bytes(buf.getvalue())
        tmp.replace(path)
        meta_path = path.with_suffix(".json")
        meta_tmp = meta_path.with_suffix(".json.tmp")
        meta_tmp.write_text(json.dumps(self.metadata, indent=2) + "\n")
        meta_tmp.replace(meta_path)
        return path


def load_fusion_model(path: str | Path | None = None) -> FusionModel:
    """Load fusion weights (default: the shipped registration/weights/fusion-mlp.pt)."""
    path = Path(path) if path is not None else DEFAULT_MODEL
    if not path.is_file():
        raise FileNotFoundError(
            f"{path}: fusion model file not found (train one with `medpnet train fusion --out {path.parent}`)"
        )
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        metadata = json.loads(blob["metadata"])
        net = FusionMLP(len(FEATURE_NAMES), list(blob["hidden"]))
        net.load_state_dict(blob["state_dict"])
    except Exception as e:  # a truncated or foreign file: say which one
        raise ValueError(f"{path}: not a fusion model file ({type(e).__name__}: {e})") from None
    net.eval()
    return FusionModel(net=net, metadata=metadata)


# ----------------------------------------------------------------------------------------- features


def _rel_xi(T_icp: np.ndarray, T_ndt: np.ndarray) -> np.ndarray:
    """Decoupled relative motion of the interpolation: rotation vector of R_icp^T R_ndt, t_ndt - t_icp."""
    w = se3.log_so3(T_icp[:3, :3].T @ T_ndt[:3, :3])
    return np.concatenate([w, T_ndt[:3, 3] - T_icp[:3, 3]])


def fusion_features(
    icp: StageResult, ndt: StageResult, icp_score_mm: float, ndt_score_mm: float, spacing_mm: float
) -> np.ndarray:
    """The MLP's input (FEATURE_NAMES): both channels' diagnostics and the relative transform between them."""
    s = max(float(spacing_mm), 1e-6)

    def log_ratio(v: float) -> float:
        v = float(v)
        return float(np.log(np.clip(v / s, 1e-3, 1e3))) if np.isfinite(v) else float(np.log(1e3))

    xi = _rel_xi(icp.T_target_source, ndt.T_target_source)
    rot_deg, trans = np.degrees(xi[:3]), xi[3:] / s
    trans = np.clip(trans, -1e3, 1e3)
    f = [
        float(icp.fitness),
        float(ndt.fitness),
        float(bool(icp.converged)),
        float(bool(ndt.converged)),
        float(np.log1p(sum(icp.iterations))),
        float(np.log1p(sum(ndt.iterations))),
        log_ratio(icp.rmse_mm),
        log_ratio(ndt.rmse_mm),
        log_ratio(icp_score_mm),
        log_ratio(ndt_score_mm),
        float(np.clip((icp_score_mm - ndt_score_mm) / s, -100, 100)) if np.isfinite(icp_score_mm - ndt_score_mm) else 0,
        *rot_deg.tolist(),
        *trans.tolist(),
        float(np.linalg.norm(rot_deg)),
        float(np.linalg.norm(trans)),
    ]
    return np.nan_to_num(np.asarray(f, dtype=np.float64), nan=0.0, posinf=1e3, neginf=-1e3)


@dataclass
class FusionTriple:
    """One training example: both channels' transforms, the ground truth, and the source's shape moments."""

    features: np.ndarray  # (F,) from fusion_features
    T_icp: np.ndarray
    T_ndt: np.ndarray
    T_gt: np.ndarray
    centroid: np.ndarray  # source centroid (source frame, mm)
    radius_mm: float  # RMS distance of the source points from their centroid


def make_triple(
    source: np.ndarray,
    target: np.ndarray,
    icp: StageResult,
    ndt: StageResult,
    T_gt: np.ndarray,
    config: FusionConfig | None = None,
) -> FusionTriple:
    """A training triple from a real pair run through both channels (features as fuse_transforms sees them)."""
    config = config or FusionConfig()
    surface = residual_surface(target, config)
    check = sample_points(source, config.n_check_points, config.seed)
    valid = {k: st.T_target_source for k, st in (("icp", icp), ("ndt", ndt)) if se3.is_rigid(st.T_target_source, 1e-4)}
    scores, _ = surface.common_scores(check, valid) if valid else ({}, None)
    s_icp, s_ndt = scores.get("icp", float("inf")), scores.get("ndt", float("inf"))
    source = np.asarray(source, dtype=np.float64)
    c = source.mean(axis=0)
    return FusionTriple(
        features=fusion_features(icp, ndt, s_icp, s_ndt, surface.spacing_mm),
        T_icp=np.asarray(icp.T_target_source, dtype=np.float64),
        T_ndt=np.asarray(ndt.T_target_source, dtype=np.float64),
        T_gt=np.asarray(T_gt, dtype=np.float64),
        centroid=c,
        radius_mm=float(np.sqrt(np.mean(np.sum((source - c) ** 2, axis=1)))),
    )


# The noise mix of the fusion's training pairs (sigma, mm): the shipped model's and every retraining's.
TRIPLE_NOISE_LEVELS_MM = (0.0, 0.05, 0.1)


def triple_pair_settings(
    i: int, noise_levels_mm: tuple[float, ...], points_levels: tuple[int, ...] | None
) -> tuple[float, int | None]:
    """(noise_mm, points per view) of training pair i: noise cycles fastest, so every noise meets every density."""
    noise = noise_levels_mm[i % len(noise_levels_mm)]
    if not points_levels:
        return noise, None
    return noise, points_levels[(i // len(noise_levels_mm)) % len(points_levels)]


def generate_triples(
    n: int,
    seed: int = 0,
    pair_overrides: dict | None = None,
    noise_levels_mm: tuple[float, ...] = TRIPLE_NOISE_LEVELS_MM,
    points_levels: tuple[int, ...] | None = None,
    init_max_deg: float = 3.0,
    init_max_mm: float = 3.0,
    icp_config=None,
    ndt_config=None,
    config: FusionConfig | None = None,
    progress=None,
) -> list[FusionTriple]:
    """Training triples: generated pairs (make_pair) through the real channels from a coarse-sized initial error.

    Pair i uses seed `seed + i`, noise noise_levels_mm[i % len] and, with points_levels, points_levels[(i // n_noise)
    % len] points per view (every noise level meets every density); the initial guess is the ground truth off by a
    rotation U[0, init_max_deg] about a random axis through the part and a shift U[-init_max_mm, init_max_mm] per axis.
    """
    from registration.channels import run_channels
    from registration.synthetic import make_pair

    out = []
    for i in range(n):
        s = seed + i
        noise, n_points = triple_pair_settings(i, noise_levels_mm, points_levels)
        overrides = {"noise_mm": noise, **({"n_points": n_points} if n_points else {}), **(pair_overrides or {})}
        pair = make_pair(s, **overrides)
        rng = np.random.default_rng([s, 23])
        R = se3.rotation_about_axis(se3.random_unit_vector(rng), rng.uniform(0, init_max_deg))
        # Rotate about the part (the aligned source centroid), not the sensor origin hundreds of mm away.
        c = se3.apply(pair.T_target_source, pair.source).mean(axis=0)
        off = se3.make_T(R, c - R @ c + rng.uniform(-init_max_mm, init_max_mm, 3))
        init = off @ pair.T_target_source
        icp, ndt = run_channels(pair.source, pair.target, init, icp_config=icp_config, ndt_config=ndt_config)
        out.append(make_triple(pair.source, pair.target, icp, ndt, pair.T_target_source, config))
        if progress is not None:
            progress(1)
    return out


# ---------------------------------------------------------------------------------------- training


def _exp_so3_t(w: torch.Tensor) -> torch.Tensor:
    """Batched Rodrigues (B, 3) -> (B, 3, 3), smooth at zero."""
    theta = torch.linalg.norm(w, dim=-1, keepdim=True).clamp_min(1e-12)
    k = w / theta
    K = torch.zeros(w.shape[0], 3, 3, dtype=w.dtype)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    eye = torch.eye(3, dtype=w.dtype).expand_as(K)
    return eye + s * K + (1 - c) * K @ K


class _Batch:
    """Triples as tensors for the differentiable blend error."""

    def __init__(self, triples: list[FusionTriple]):
        self.x = torch.as_tensor(np.stack([t.features for t in triples]))
        self.R_icp = torch.as_tensor(np.stack([t.T_icp[:3, :3] for t in triples]))
        self.t_icp = torch.as_tensor(np.stack([t.T_icp[:3, 3] for t in triples]))
        self.t_ndt = torch.as_tensor(np.stack([t.T_ndt[:3, 3] for t in triples]))
        self.w_rel = torch.as_tensor(np.stack([_rel_xi(t.T_icp, t.T_ndt)[:3] for t in triples]))
        self.R_gt = torch.as_tensor(np.stack([t.T_gt[:3, :3] for t in triples]))
        self.t_gt = torch.as_tensor(np.stack([t.T_gt[:3, 3] for t in triples]))
        self.c = torch.as_tensor(np.stack([t.centroid for t in triples]))
        self.r = torch.as_tensor(np.array([t.radius_mm for t in triples]))

    def error6(self, alpha: torch.Tensor) -> torch.Tensor:
        """(B, 6) error of interpolate(T_icp, T_ndt, alpha) vs GT in mm: rotation x radius, centroid offset."""
        R_b = self.R_icp @ _exp_so3_t(alpha[:, None] * self.w_rel)
        t_b = (1 - alpha[:, None]) * self.t_icp + alpha[:, None] * self.t_ndt
        E = self.R_gt.transpose(1, 2) @ R_b
        rot = torch.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], dim=1) / 2
        centre = (R_b @ self.c[:, :, None]).squeeze(-1) + t_b - (self.R_gt @ self.c[:, :, None]).squeeze(-1) - self.t_gt
        return torch.cat([rot * self.r[:, None], centre], dim=1)


def huber_loss(error: torch.Tensor, delta: float) -> torch.Tensor:
    """Eq. (5): 0.5 a^2 for |a| <= delta, delta (|a| - delta / 2) beyond; mean over all components."""
    a = error.abs()
    return torch.where(a <= delta, 0.5 * a**2, delta * (a - 0.5 * delta)).mean()


def point_error_mm(batch: _Batch, alpha: np.ndarray | torch.Tensor) -> np.ndarray:
    """Per-triple norm of the 6-vector error (mm): a proxy of the GT point RMSE of the blend."""
    alpha = torch.as_tensor(np.asarray(alpha, dtype=np.float64))
    with torch.no_grad():
        return torch.linalg.norm(batch.error6(alpha), dim=1).numpy()


def oracle_alpha(triple: FusionTriple, grid: int = 101) -> float:
    """The alpha on a grid with the smallest blend error against ground truth (for diagnostics)."""
    b = _Batch([triple] * grid)
    return float(np.linspace(0, 1, grid)[np.argmin(point_error_mm(b, np.linspace(0, 1, grid)))])


def train_fusion(
    triples: list[FusionTriple],
    config: FusionConfig | None = None,
    held_out: list[FusionTriple] | None = None,
    data_info: dict | None = None,
) -> FusionModel:
    """Fit the MLP with Adam on the Huber loss of the blend error; metrics go to the model's metadata."""
    config = config or FusionConfig()
    if len(triples) < 2:
        raise ValueError(f"need at least 2 training triples, got {len(triples)}")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a 32-64-32 MLP on 300 rows: threads only add contention
    try:
        return _train(triples, config, held_out, data_info)
    finally:
        torch.set_num_threads(threads)


def _train(triples, config, held_out, data_info) -> FusionModel:
    torch.manual_seed(config.seed)
    batch = _Batch(triples)
    net = FusionMLP(len(FEATURE_NAMES), config.hidden)
    net.mean.copy_(batch.x.mean(0))
    net.std.copy_(batch.x.std(0).clamp_min(1e-6))
    opt = torch.optim.Adam(net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    losses = []
    t0 = time.perf_counter()
    for _ in range(config.epochs):
        opt.zero_grad()
        loss = huber_loss(batch.error6(net(batch.x)), config.huber_delta_mm)
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    net.eval()
    with torch.no_grad():
        final = float(huber_loss(batch.error6(net(batch.x)), config.huber_delta_mm))
        equal = float(
            huber_loss(batch.error6(torch.full((len(triples),), 0.5, dtype=torch.float64)), config.huber_delta_mm)
        )
    metrics = {
        "train_loss_initial": losses[0],
        "train_loss_final": final,
        "train_loss_equal_weights": equal,
        "train_seconds": time.perf_counter() - t0,
    }
    if held_out:
        metrics.update(evaluate_fusion(FusionModel(net), held_out, config))
    weights_hash = hashlib.sha256(b"".join(p.detach().numpy().tobytes() for p in net.parameters())).hexdigest()[:8]
    created = datetime.now(UTC).isoformat(timespec="seconds")
    metadata = {
        "version": f"fusion-mlp-{created[:10]}-{weights_hash}",
        "created": created,
        "hidden": list(config.hidden),
        "features": list(FEATURE_NAMES),
        "config": config.model_dump(mode="json"),
        "n_train": len(triples),
        "n_held_out": len(held_out or []),
        "data": data_info or {},
        "metrics": metrics,
    }
    return FusionModel(net=net, metadata=metadata)


def evaluate_fusion(model: FusionModel, triples: list[FusionTriple], config: FusionConfig | None = None) -> dict:
    """Held-out Huber loss and mean blend error of the model vs equal weights and vs each channel alone."""
    config = config or FusionConfig()
    batch = _Batch(triples)
    alpha = torch.as_tensor(model.predict_alpha(batch.x.numpy()))
    n = len(triples)

    def loss(a):
        with torch.no_grad():
            return float(huber_loss(batch.error6(a), config.huber_delta_mm))

    half, zero, one = (torch.full((n,), v, dtype=torch.float64) for v in (0.5, 0.0, 1.0))
    return {
        "held_out_loss": loss(alpha),
        "held_out_loss_equal_weights": loss(half),
        "held_out_loss_icp": loss(zero),
        "held_out_loss_ndt": loss(one),
        "held_out_error_mm": float(point_error_mm(batch, alpha).mean()),
        "held_out_error_mm_equal_weights": float(point_error_mm(batch, half).mean()),
        "held_out_error_mm_icp": float(point_error_mm(batch, zero).mean()),
        "held_out_error_mm_ndt": float(point_error_mm(batch, one).mean()),
    }


# ------------------------------------------------------------------------------ residual and filter


class ResidualSurface:
    """The target as a point-to-plane surface for scoring candidate transforms (one kNN index, lazy normals)."""

    def __init__(self, target: np.ndarray, config: FusionConfig, rng: np.random.Generator):
        target = np.asarray(target, dtype=np.float64)
        if len(target) > config.max_target_points:
            target = target[rng.choice(len(target), config.max_target_points, replace=False)]
        self.points = target
        self.k = min(config.normal_k, len(target))
        self.index = knn_index(target)
        self._normals = np.full((len(target), 3), np.nan)
        self._centroids = np.full((len(target), 3), np.nan)
        self._plane_normals = np.full((len(target), 3), np.nan)
        self.plane_mode = config.plane_mode
        probe = target[rng.choice(len(target), min(1000, len(target)), replace=False)]
        _, d2 = self._knn(probe, 2)
        self.spacing_mm = float(np.median(np.sqrt(d2[:, -1]))) if len(target) > 1 else 1.0
        self.trunc_mm = max(config.trunc_spacing * self.spacing_mm, config.trunc_min_mm)
        self.plausible_ratio = config.plausible_ratio
        self.plane_k = min(config.plane_k, len(target))
        self.tangent_weight = config.tangent_weight if self.plane_k > 1 else 0.0
        # The whole target's polish normals ((len, spacing) they were made for, normals): the polish's and the
        # referee's, estimated once, maybe ahead on another thread (`prefetch_polish_normals`), hence the lock.
        self._polish_normals: tuple[tuple[int, float], np.ndarray] | None = None
        self._polish_lock = threading.Lock()
        # The lazy per-point caches below are filled by whichever thread scores first (the prefetch scores NDT's pose
        # while the fusion may start): one thread at a time, so no one reads a row half written.
        self._cache_lock = threading.Lock()

    def polish_normals(self, target: np.ndarray, spacing_mm: float, wait: bool = True) -> np.ndarray | None:
        """The whole target's normals as the polish estimates them at spacing_mm, computed once. `wait` False: only
        if they are there already (None otherwise, and while another thread is computing them)."""
        key = (len(target), float(spacing_mm))
        if not self._polish_lock.acquire(blocking=wait):
            return None
        try:
            if self._polish_normals is None or self._polish_normals[0] != key:
                if not wait:
                    return None
                self._polish_normals = (key, polish_target_normals(np.asarray(target), spacing_mm))
            return self._polish_normals[1]
        finally:
            self._polish_lock.release()

    def whole_target_index(self, target: np.ndarray) -> KnnIndex | None:
        """The surface's kNN index where it holds the whole target (None where the target was past
        max_target_points and the surface keeps a subset): for the full-resolution steps to reuse."""
        return self.index if len(self.points) == len(target) else None

    def _knn(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        return nearest(self.index, q, k)

    def normals(self, idx: np.ndarray) -> np.ndarray:
        """Normals (PCA of k neighbours) of target points idx, computed once each."""
        with self._cache_lock:
            missing = np.unique(idx[np.isnan(self._normals[idx, 0])])
            if len(missing):
                nb, _ = self._knn(self.points[missing], self.k)
                self._normals[missing] = pca_planes(self.points, nb)[1]
            return self._normals[idx]

    def planes(self, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(centroid, normal) of the plane_k-neighbourhood of target points idx, computed once each."""
        with self._cache_lock:
            missing = np.unique(idx[np.isnan(self._centroids[idx, 0])])
            if len(missing):
                nb, _ = self._knn(self.points[missing], self.plane_k)
                self._centroids[missing], self._plane_normals[missing] = pca_planes(self.points, nb)
            return self._centroids[idx], self._plane_normals[idx]

    def residuals(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Residual r to the local target plane, nearest-point distance d, the plane's point y and normal n.

        With plane_k > 1 the plane is fitted to the query's own plane_k nearest target points (through their
        centroid): it averages the target's noise and moves smoothly with the query, so nearby candidates rank
        by their alignment rather than by which target point happens to be nearest.
        """
        k = self.plane_k
        if self.plane_mode == "cached" and k > 1:
            # The plane of the nearest target point's neighbourhood, fitted once per target point: one 1-NN query.
            idx, d2 = self._knn(q, 1)
            i = idx[:, 0]
            y, n = self.planes(i)
            return np.einsum("ij,ij->i", q - y, n), np.sqrt(d2[:, 0]), y, n
        idx, d2 = self._knn(q, k)
        d = np.sqrt(d2[:, 0])
        if k == 1:
            i = idx[:, 0]
            y, n = self.points[i], self.normals(i)
        else:
            y, n = pca_planes(self.points, idx)
        r = np.einsum("ij,ij->i", q - y, n)
        return r, d, y, n

    def _truncated(self, r: np.ndarray, d: np.ndarray) -> np.ndarray:
        return np.where(d <= self.trunc_mm, np.minimum(np.abs(r), self.trunc_mm), self.trunc_mm)

    def errors(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-point error e = sqrt(r^2 + w |t|^2) and nearest distance d.

        r is the offset along the local plane's normal, t the offset within the plane from the neighbours'
        centroid (w = config.tangent_weight). A pure point-to-plane residual is blind to sliding along a flat
        part (a cover slid 0.8 mm in its plane scores the same); the centroid term sees it at edges and holes,
        where a slid point's neighbours all lie on one side.
        """
        r, d, y, n = self.residuals(q)
        if self.tangent_weight > 0:
            t2 = np.maximum(np.einsum("ij,ij->i", q - y, q - y) - r**2, 0.0)
            r = np.sqrt(r**2 + self.tangent_weight * t2)
        return r, d

    def score(self, q: np.ndarray) -> float:
        """Truncated RMSE (mm): points off the surface (no overlap, outliers) count as the truncation distance."""
        e, d = self.errors(q)
        return float(np.sqrt(np.mean(self._truncated(e, d) ** 2)))

    def common_scores(self, points: np.ndarray, transforms: dict[str, np.ndarray]) -> tuple[dict, np.ndarray | None]:
        """Scores of each transform over the points that are inliers under all plausible ones, and that mask.

        A fixed point set makes candidates comparable: over each one's own overlap, a transform that slides the
        source along the part to cover more of the target (or less) would win by the change of overlap alone.
        Plausible: an inlier fraction of at least config.plausible_ratio x the best one's. Falls back to every point
        (mask None) when the common set is under a tenth of them.
        """
        res = {k: self.errors(se3.apply(T, points)) for k, T in transforms.items()}
        inl = {k: d <= self.trunc_mm for k, (_, d) in res.items()}
        # Only plausible transforms shape the set: a diverged channel's few inliers would shrink it to nothing.
        top = max(m.mean() for m in inl.values())
        mask = np.logical_and.reduce([m for m in inl.values() if m.mean() >= self.plausible_ratio * top])
        if mask.sum() < max(20, 0.1 * len(points)):
            mask = None
        sel = slice(None) if mask is None else mask
        scores = {k: float(np.sqrt(np.mean(self._truncated(r[sel], d[sel]) ** 2))) for k, (r, d) in res.items()}
        return scores, mask

    def inlier_stats(self, q: np.ndarray) -> tuple[float, float]:
        """(rmse_mm, fitness) over points within the truncation distance."""
        r, d, _, _ = self.residuals(q)
        inl = d <= self.trunc_mm
        if not inl.any():
            return float("inf"), 0.0
        return float(np.sqrt(np.mean(r[inl] ** 2))), float(inl.mean())


def residual_surface(target: np.ndarray, config: FusionConfig | None = None) -> ResidualSurface:
    """The fusion's residual surface of a target, as `fuse_transforms` builds it (same seed, same subset)."""
    config = config or FusionConfig()
    return ResidualSurface(target, config, np.random.default_rng(config.seed))


def prefetch_polish_normals(
    surface: ResidualSurface,
    source: np.ndarray,
    target: np.ndarray,
    T_ndt: np.ndarray,
    config: FusionConfig | None = None,
) -> bool:
    """Estimate, ahead, the whole target's normals that the polish and the adopting referee use (a 200k target:
    ~0.27 s on one core; Open3D's estimate releases the GIL): the pipeline runs this on the channel thread NDT frees
    while ICP still runs. Only where the fusion will use them whatever ICP ends with, a dense target on a noisy scan
    (NDT's pose scores past 0.8 x referee_adopt_noise_spacings target spacings, the 0.8 leaving room for ICP to score
    lower): 159 of the 160 noisy table 4 pairs of the 320 re-fused were refereed or polished. On clean scans a fifth
    of the pairs (channels within 5 um) use neither, and normals computed ahead cost those ~0.16 s (measured when
    every pair prefetched). False where nothing was done."""
    config = config or FusionConfig()
    target = np.asarray(target, dtype=np.float64)
    if len(target) < config.polish_min_points or config.referee_adopt_noise_spacings <= 0 or not config.referee:
        return False
    if not se3.is_rigid(T_ndt, 1e-4):
        return False
    check = sample_points(source, config.n_check_points, config.seed)
    score = surface.common_scores(check, {"ndt": T_ndt})[0]["ndt"]
    if not score > 0.8 * config.referee_adopt_noise_spacings * surface.spacing_mm:
        return False
    surface.polish_normals(target, point_spacing_mm(target, robust_extent_mm(target)))
    return True


def sample_points(points: np.ndarray, n: int, seed: int) -> np.ndarray:
    """A fixed random subset of n points (all of them if fewer): the same seed gives the same subset."""
    points = np.asarray(points, dtype=np.float64)
    if len(points) <= n:
        return points
    return points[np.random.default_rng(seed).choice(len(points), n, replace=False)]


def _about(c: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """exp(xi) with its rotation about the point c (target frame): a well-conditioned epsilon correction."""
    return se3.compose(se3.make_T(t=c), se3.exp_se3(xi), se3.make_T(t=-c))


def _gauss_newton_epsilon(surface: ResidualSurface, q: np.ndarray, c: np.ndarray) -> np.ndarray:
    """The point-to-plane Gauss-Newton correction xi (about c) from the current residuals (Huber-weighted)."""
    r, d, _, n = surface.residuals(q)
    inl = d <= surface.trunc_mm
    if inl.sum() < 6:
        return np.zeros(6)
    r, n, p = r[inl], n[inl], q[inl] - c
    J = np.hstack([np.cross(p, n), n])
    k = max(1.5 * float(np.median(np.abs(r))), 1e-6)
    w = k / np.maximum(np.abs(r), k)  # Huber weights: 1 inside k, k/|r| beyond
    H = J.T @ (J * w[:, None]) + 1e-9 * np.eye(6)
    return -np.linalg.solve(H, J.T @ (w * r))


def epsilon_filter(
    source: np.ndarray,
    surface: ResidualSurface,
    candidates: dict[str, np.ndarray],
    config: FusionConfig | None = None,
    guard: tuple[str, ...] = ("icp", "ndt"),
    channels: tuple[np.ndarray, np.ndarray] | None = None,
    alphas: dict[str, float] | None = None,
) -> tuple[np.ndarray, dict]:
    """Self-updating filter: start from the best candidate, iterate corrections epsilon, keep the lowest residual.

    Candidates are named transforms (the MLP blend, alpha variants, each channel alone); `alphas` says which lie
    on the geodesic between `channels` (T_icp, T_ndt) and where. From the best of them the weight is updated by
    +-step with the step halving each iteration, keeping whichever scores the lowest truncated residual RMSE on
    a source sample. Optional free corrections follow (config.max_iterations point-to-plane Gauss-Newton steps,
    config.pattern_rounds of +-steps on the six SE(3) axes, each applied as T <- exp(epsilon) T). A final check
    on a larger sample returns the best of the result, the start and the `guard` candidates, so the result is never
    worse by residual than any guarded candidate (the channels). Candidates are compared over the source points
    that are inliers under all of them (`ResidualSurface.common_scores`).
    """
    config = config or FusionConfig()
    candidates = {k: T for k, T in candidates.items() if se3.is_rigid(T, 1e-4)}
    if not candidates:
        raise ValueError("epsilon_filter: no candidate is a finite rigid transform")
    eval_pts = sample_points(source, config.n_eval_points, config.seed + 1)
    check_pts = sample_points(source, config.n_check_points, config.seed)
    scores, mask = surface.common_scores(eval_pts, candidates)
    if mask is not None:
        eval_pts = eval_pts[mask]
    start = min(scores, key=scores.get)
    margin = config.tie_margin
    # Within the residual's resolution the learned blend stands: the residual cannot rank what it cannot see
    # (GICP at 0.0005 mm vs NDT at 0.006 mm on a clean pair score alike), the MLP was trained on the truth.
    if "mlp" in scores and scores["mlp"] <= scores[start] * (1.0 + margin):
        start = "mlp"
    T, best = candidates[start], scores[start]
    history = [best]
    evaluations = len(scores)
    alpha = None
    it_alpha = 0
    if channels is not None and alphas and start in alphas:
        alpha, step = alphas[start], config.alpha_step
        for it_alpha in range(1, config.alpha_iterations + 1):  # noqa: B007 - the count is reported
            for a in (alpha - step, alpha + step):
                if not 0.0 <= a <= 1.0:
                    continue
                T_try = se3.interpolate(channels[0], channels[1], a)
                s = surface.score(se3.apply(T_try, eval_pts))
                evaluations += 1
                if s < best * (1.0 - margin) - 1e-12:
                    T, best, alpha = T_try, s, a
            history.append(best)
            step /= 2
    steps = np.array([np.radians(config.step_rot_deg)] * 3 + [config.step_trans_mm] * 3)
    it_gn = it_pat = 0
    while it_gn < config.max_iterations:
        q = se3.apply(T, eval_pts)
        c = q.mean(axis=0)
        xi = _gauss_newton_epsilon(surface, q, c)
        improved = False
        for scale in (1.0, 0.5):
            T_try = _about(c, scale * xi) @ T
            s = surface.score(se3.apply(T_try, eval_pts))
            evaluations += 1
            if s < best - 1e-9:
                T, best, improved = T_try, s, True
                break
        it_gn += 1
        history.append(best)
        if not improved or np.linalg.norm(xi[3:]) < 1e-5:
            break
    while it_pat < config.pattern_rounds:
        q = se3.apply(T, eval_pts)
        c = q.mean(axis=0)
        improved = False
        for axis in range(6):
            for sign in (1.0, -1.0):
                xi = np.zeros(6)
                xi[axis] = sign * steps[axis]
                T_try = _about(c, xi) @ T
                s = surface.score(se3.apply(T_try, eval_pts))
                evaluations += 1
                if s < best - 1e-9:
                    T, best, improved = T_try, s, True
        it_pat += 1
        history.append(best)
        if not improved:
            steps = steps / 2
    # The never-worse check: the refined transform against the start and the guarded candidates (the channels).
    finals = {"epsilon": T, start: candidates[start], **{g: candidates[g] for g in guard if g in candidates}}
    final_scores, check_mask = surface.common_scores(check_pts, finals)
    pick = min(final_scores, key=final_scores.get)
    if final_scores["epsilon"] <= final_scores[pick] * (1.0 + margin):
        pick = "epsilon"
    T_pick = finals[pick]
    T_pick = se3.make_T(se3.project_to_so3(T_pick[:3, :3]), T_pick[:3, 3])
    start_T = candidates[start]
    eps = se3.log_se3(T_pick @ se3.invert(start_T))
    info = {
        "start": start,
        "picked": pick,
        "scores_mm": {k: float(v) for k, v in final_scores.items()},
        "check_points": int(len(check_pts) if check_mask is None else check_mask.sum()),
        "candidate_scores_mm": {k: float(v) for k, v in scores.items()},
        "history_mm": [float(h) for h in history],
        "evaluations": evaluations,
        "epsilon_rot_deg": float(np.degrees(np.linalg.norm(eps[:3]))),
        "epsilon_trans_mm": float(np.linalg.norm(eps[3:])),
        "alpha": alpha,
        "iterations": it_alpha + it_gn + it_pat,
    }
    return T_pick, info


# ------------------------------------------------------------------------------------------ fusion


def _refine_gates(disagreement: float, spacing: float, config: FusionConfig, n_channels: int) -> list[float]:
    """The polish's gates (target spacings, coarse to fine): the first at polish_gate_disagreements x the channels'
    disagreement, within polish_gates_spacings."""
    gates = list(config.polish_gates_spacings)
    if n_channels == 2 and len(gates) > 1 and config.polish_gate_disagreements > 0:
        first = min(gates[0], config.polish_gate_disagreements * disagreement / spacing)
        gates = [first, *gates[1:]] if first > gates[-1] else gates[-1:]
    return gates


def _sparse(n_target: int, config: FusionConfig) -> bool:
    """A target too sparse for its residuals to rank poses 0.1 mm apart (the reviews' polish_review_below_points)."""
    return n_target < config.polish_review_below_points


def _split_review(scores: dict[str, float], disagreement: float, n_target: int, config: FusionConfig) -> str | None:
    """Why a person should look, where the channels end more than split_review_mm apart and their residuals differ by
    under split_review_fraction (split_review_sparse_fraction on a sparse target): no residual can rank two such
    poses."""
    fraction = config.split_review_sparse_fraction if _sparse(n_target, config) else config.split_review_fraction
    low, high = min(scores.values()), max(scores.values())
    if disagreement <= config.split_review_mm or not low > 0 or fraction <= 0 or high > low * (1.0 + fraction):
        return None
    return (
        f"ICP and NDT ended {disagreement:.1f} mm apart (largest point motion) with residuals within "
        f"{100 * (high / low - 1):.2f} % ({scores['icp']:.4f} / {scores['ndt']:.4f} mm): the fit cannot tell the two "
        "poses apart (a near-symmetric part?)"
    )


def _polish_review(polish_info: dict, n_target: int, spacing_mm: float, config: FusionConfig) -> str | None:
    """Why a person should look, where a kept polish moved the fused pose past polish_review_mm on a sparse target."""
    moved = polish_info.get("moved_mm", 0.0) if polish_info.get("kept") else 0.0
    if config.polish_review_mm <= 0 or not _sparse(n_target, config) or moved <= config.polish_review_mm:
        return None
    return (
        f"the full-resolution polish moved the pose {moved:.2f} mm (RMS) from the channels' fusion on a sparse scan "
        f"({n_target} points, {spacing_mm:.2f} mm spacing): the two estimates disagree, its position may be off"
    )


def _trust_mlp(surface: ResidualSurface, check, blend: np.ndarray, channels: dict, config, disagreement: float):
    """The filter's info for keeping the MLP's blend as it is, or None where the filter should rank: the channels
    are further apart than mlp_trust_below_mm, or the blend's residual is worse than the better channel's by more than
    mlp_trust_tolerance (a resolution no residual has between poses micrometres apart, so a blend that far off is not
    the MLP's to keep)."""
    if not config.use_model or disagreement > config.mlp_trust_below_mm:
        return None
    scores, _ = surface.common_scores(check, {"mlp": blend, **channels})
    best = min(v for k, v in scores.items() if k != "mlp")
    if scores["mlp"] > best * (1.0 + config.mlp_trust_tolerance):
        return None
    return {"start": "mlp", "picked": "mlp", "trusted_mlp": True, "scores_mm": {k: float(v) for k, v in scores.items()}}


def _referee(
    source, target, T: np.ndarray, channels: dict, surface: ResidualSurface, check, config, disagreement, extent,
    residual_mm: float = 0.0,
):  # fmt: skip
    """(T, info): where the channels disagree by more than referee_trigger_mm and the polish will not run, a
    point-to-plane minimum over (a sample of) the source against the whole target decides. Where the residual
    (`residual_mm`, the better channel's score) is past referee_adopt_noise_spacings target spacings, the scan's noise
    outweighs the target's sampling and that minimum, run to convergence, is the answer; below, it only picks the
    candidate (the filter's pick, ICP, NDT) nearest to it."""
    polishes = config.polish == "always" or (config.polish == "auto" and disagreement > config.polish_trigger_mm)
    if (
        not config.referee
        or len(channels) < 2
        or disagreement <= config.referee_trigger_mm
        or (polishes and len(target) >= config.polish_min_points)
        or len(target) < config.polish_min_points
    ):
        return T, {"ran": False}
    t0 = time.perf_counter()
    index = surface.whole_target_index(target)
    spacing = point_spacing_mm(np.asarray(target), extent)
    noise_limit = config.referee_adopt_noise_spacings * surface.spacing_mm
    adopt = config.referee_adopt_noise_spacings > 0 and residual_mm > noise_limit
    sample = sample_points(source, config.referee_points, config.seed + 1)
    # An answer must be converged (a slide along a weak direction: the polish's re-association and extrapolation); a
    # pick needs only the direction, and on a clean manifold the converged 1-spacing minimum slid 2 -> 15 um.
    converge = (
        {"max_associations": config.polish_max_associations, "reassociate_spacings": config.polish_reassociate_spacings,
         "extrapolate": config.polish_extrapolate}
        if adopt else {"max_associations": config.referee_associations}
    )  # fmt: skip
    # One gate: the start is within the disagreement (< 0.05 mm). Normals only for the target points touched where a
    # sample touches a small part of the target, unless the whole target's are there already (estimated ahead); for
    # a whole 200k scan Open3D's for all were cheaper (0.5 s, not 0.8).
    touched = 2 * len(sample) < len(target)
    normals = surface.polish_normals(target, spacing, wait=not touched)
    T_ref = polish_point_to_plane(
        sample, target, T, spacing, gates_spacings=(config.referee_gate_spacings,), target_index=index,
        target_normals=normals, normals="touched", **_robust(config), **converge,
    )  # fmt: skip
    candidates = {"filter": T, **channels}
    distances = {k: metrics.gt_point_rmse_mm(check, C, T_ref) for k, C in candidates.items()}
    if adopt:
        candidates["referee"] = T_ref
        pick = "referee"
    else:
        pick = min(distances, key=distances.get)
    info = {"ran": True, "picked": pick, "adopted": adopt, "distances_mm": distances, "seconds": 0.0}
    if pick != "filter":
        scores, _ = surface.common_scores(check, {"filter": T, pick: candidates[pick]})
        info["scores_mm"] = scores
        if scores[pick] > scores["filter"] * (1.0 + config.referee_tolerance):
            info["picked"] = pick = "filter"  # the guard: a referee gone wrong fits worse by far more
    info["seconds"] = time.perf_counter() - t0
    return candidates[pick], info


def _robust(config: FusionConfig) -> dict:
    """The polish's robust last pass, as polish_point_to_plane takes it."""
    return {"robust_sigmas": config.polish_robust_sigmas, "robust_floor_gates": config.polish_robust_floor_gates,
            "robust_max_noise_spacings": config.polish_robust_max_noise_spacings}  # fmt: skip


def _polish(
    source, target, T: np.ndarray, channels: dict, surface: ResidualSurface, check, config, disagreement, extent,
    both_ways: bool = False,
):  # fmt: skip
    """(T, info): the full-resolution polish of T when asked (or when the channels disagree), if it scores lower.

    "Scores lower" within polish_tolerance: the polish is the better estimate, the check only guards against a bad one.
    """
    if config.polish == "never":
        return T, {"ran": False}
    if config.polish == "auto" and (disagreement <= config.polish_trigger_mm or len(target) < config.polish_min_points):
        return T, {"ran": False, "disagreement_mm": disagreement}
    fitness = surface.inlier_stats(se3.apply(T, check))[1]
    if config.polish == "auto" and fitness < config.polish_min_fitness:
        return T, {"ran": False, "disagreement_mm": disagreement, "fitness": fitness}
    t0 = time.perf_counter()
    spacing = point_spacing_mm(np.asarray(target), extent)
    index = surface.whole_target_index(target)
    if both_ways:
        # The gates in full: a first gate of 3x a few-um disagreement (half a spacing) left noisy pairs near the start.
        gates = list(config.polish_gates_spacings)
        T_pol, T_fwd, T_rev = symmetric_polish(
            source, target, T, point_spacing_mm(np.asarray(source)), spacing, gates_spacings=tuple(gates),
            max_associations=config.polish_max_associations, target_index=index,
            reassociate_spacings=config.polish_reassociate_spacings, extrapolate=config.polish_extrapolate,
            **_robust(config),
        )  # fmt: skip
        split = metrics.gt_point_rmse_mm(check, T_fwd, T_rev)
        kept_midpoint = bool(split <= config.polish_symmetric_max_split_spacings * spacing)
        symmetric = {"split_mm": split, "kept_midpoint": kept_midpoint}
        if not kept_midpoint:
            T_pol = T_fwd
    else:
        symmetric = None
        gates = _refine_gates(disagreement, spacing, config, len(channels))
        T_pol = polish_point_to_plane(
            source, target, T, spacing, gates_spacings=tuple(gates), max_associations=config.polish_max_associations,
            reassociate_spacings=config.polish_reassociate_spacings, extrapolate=config.polish_extrapolate,
            target_index=index, target_normals=surface.polish_normals(target, spacing), **_robust(config),
        )  # fmt: skip
    scores, _ = surface.common_scores(check, {"fused": T, "polished": T_pol})
    # RMS motion of the check points: a pose change, not a corner's swing.
    moved = metrics.gt_point_rmse_mm(check, T_pol, T) if se3.is_rigid(T_pol, 1e-4) else float("inf")
    limit = scores["fused"] * (1.0 + config.polish_tolerance) + config.polish_tolerance_spacings * surface.spacing_mm
    kept = bool(np.isfinite(moved) and scores["polished"] <= limit)
    info = {"ran": True, "kept": kept, "disagreement_mm": disagreement, "scores_mm": scores, "moved_mm": moved,
            "gates_spacings": gates, "seconds": time.perf_counter() - t0}  # fmt: skip
    if symmetric is not None:
        info["symmetric"] = symmetric
    return (T_pol if kept else T), info


def _held(
    source, target, T_held: np.ndarray, surface: ResidualSurface, check: np.ndarray, ruled_out: dict, t0: float
) -> StageResult:
    """The fused result at a held pose where every channel was ruled out (see fuse_transforms), marked for review:
    its rotation as held, its translation fitted to the scan (`translate_point_to_plane`) unless that fits worse."""
    T_held = np.asarray(T_held, dtype=np.float64)
    spacing = point_spacing_mm(np.asarray(target), robust_extent_mm(np.asarray(target)))
    index = surface.whole_target_index(target)
    T_fit = translate_point_to_plane(
        source, target, T_held, spacing, target_index=index, target_normals=surface.polish_normals(target, spacing)
    )
    scores, _ = surface.common_scores(check, {"held": T_held, "translated": T_fit})
    kept = bool(scores["translated"] <= scores["held"])
    T = T_fit if kept else T_held.copy()
    rmse, fitness = surface.inlier_stats(se3.apply(T, check))
    why = "; ".join(f"{k} {v}" for k, v in ruled_out.items())
    review = (
        f"every fine channel turned off the robot pose ({why}), a turn the geometry does not hold on this scan: the "
        "robot's rotation is returned"
        + (", its translation fitted to the scan" if kept else ", the pose unrefined")
        + " (to the robot's precision, not the scan's)"
    )
    translation = {"kept": kept, "moved_mm": float(np.linalg.norm(T_fit[:3, 3] - T_held[:3, 3])), "scores_mm": scores}
    return StageResult(
        method="fused", T_target_source=T, fitness=fitness, rmse_mm=rmse, converged=bool(fitness > 0),
        seconds=time.perf_counter() - t0, message="held the robot pose's rotation: " + why,
        extra={"held": True, "held_review": review, "held_translation": translation, "ruled_out": dict(ruled_out),
               "spacing_mm": surface.spacing_mm, "trunc_mm": surface.trunc_mm, "weights": {}},
    )  # fmt: skip


def fuse_transforms(
    source: np.ndarray,
    target: np.ndarray,
    icp: StageResult,
    ndt: StageResult,
    config: FusionConfig | None = None,
    model: FusionModel | None = None,
    surface: ResidualSurface | None = None,
    target_is_scan: bool = True,
    ruled_out: dict[str, str] | None = None,
    held_T_target_source: np.ndarray | None = None,
) -> StageResult:
    """Fuse the ICP and NDT channels: MLP weight, geodesic blend on SE(3), then the epsilon filter.

    `ruled_out` names channels to leave out, with why (`registration.pipeline.prior_walk_offs`: one that turned
    away from a kept robot-pose prior); the fusion goes on with the other, as with one that returned no transform.
    `held_T_target_source`: where every channel is ruled out, the pose to return instead, marked for review
    (`held_review`), its rotation as given and its translation fitted: the robot pose the coarse stage held against
    a turn (`registration.pipeline.held_robot_pose`).

    `surface` (from `residual_surface(target, config)`) may be built ahead, e.g. while a channel still runs.
    `target_is_scan` False (a CAD model's sample): the polish runs one way whatever `config.polish_symmetric` says.
    """
    t0 = time.perf_counter()
    config = config or FusionConfig()
    surface = surface or residual_surface(target, config)
    check = sample_points(source, config.n_check_points, config.seed)
    channels = {"icp": icp.T_target_source, "ndt": ndt.T_target_source}
    ruled_out = ruled_out or {}
    valid = {k: T for k, T in channels.items() if se3.is_rigid(T, 1e-4) and k not in ruled_out}
    if not valid and held_T_target_source is not None and ruled_out:
        return _held(source, target, held_T_target_source, surface, check, ruled_out, t0)
    if not valid:
        return StageResult("fused", np.eye(4), message="fusion: neither channel returned a finite rigid transform")
    ch_scores, _ = surface.common_scores(check, valid)
    if len(valid) == 1:
        alpha = 1.0 if "ndt" in valid else 0.0
    elif config.use_model:
        if model is None:
            model = load_fusion_model(config.model_path)
        feats = fusion_features(icp, ndt, ch_scores["icp"], ch_scores["ndt"], surface.spacing_mm)
        alpha = float(model.predict_alpha(feats)[0])
    else:
        alpha = 0.5
    on_geodesic = None
    if len(valid) == 2:
        blend = se3.interpolate(valid["icp"], valid["ndt"], alpha)
        candidates = {"mlp": blend, **valid}
        on_geodesic = {"mlp": alpha, "icp": 0.0, "ndt": 1.0}
        for off in config.alpha_offsets:
            a = float(np.clip(alpha + off, 0.0, 1.0))
            candidates[f"alpha{a:.2f}"] = se3.interpolate(valid["icp"], valid["ndt"], a)
            on_geodesic[f"alpha{a:.2f}"] = a
        pair = (valid["icp"], valid["ndt"])
    else:
        blend = next(iter(valid.values()))
        candidates, on_geodesic, pair = dict(valid), None, None
    # How far apart the channels are decides who ranks them: the MLP alone, the filter, the referee, the polish (one
    # channel left: nothing to disagree with); the target's extent also gives the referee and polish their spacing.
    extent = robust_extent_mm(np.asarray(target))
    disagreement = se3.max_motion_mm(valid["icp"], valid["ndt"], extent) if len(valid) == 2 else 0.0
    split_review = _split_review(ch_scores, disagreement, len(target), config) if len(valid) == 2 else None
    trusted = _trust_mlp(surface, check, blend, valid, config, disagreement) if pair is not None else None
    if trusted is not None:
        T, info = blend, trusted
    elif config.epsilon_filter:
        T, info = epsilon_filter(source, surface, candidates, config, channels=pair, alphas=on_geodesic)
    else:
        T, info = blend, {"picked": "mlp"}
    T, referee_info = _referee(
        source, target, T, valid, surface, check, config, disagreement, extent, min(ch_scores.values())
    )
    # A CAD model's sample is exact, so the scan on the model's planes is the unbiased direction and the model on the
    # scan's noisy planes only adds that noise's bias: on four 200k-point scans against their meshes the one-way
    # polish ended 0.0010-0.0020 mm from the truth, the symmetric one 0.0012-0.0035.
    both_ways = config.polish_symmetric and target_is_scan
    T, polish_info = _polish(source, target, T, valid, surface, check, config, disagreement, extent, both_ways)
    polish_review = _polish_review(polish_info, len(target), surface.spacing_mm, config)
    rmse, fitness = surface.inlier_stats(se3.apply(T, check))
    best_fit = max(float(icp.fitness), float(ndt.fitness))
    converged = bool(
        (icp.converged or ndt.converged) and fitness > 0 and fitness >= config.min_fitness_ratio * min(best_fit, 1.0)
    )
    # The weight actually applied: where on the ICP-NDT geodesic the filter's pick lies.
    picked = info.get("picked")
    if referee_info.get("picked") in ("icp", "ndt"):
        picked = f"{referee_info['picked']} (referee)"
        final_alpha = 0.0 if referee_info["picked"] == "icp" else 1.0
    elif on_geodesic is None:
        final_alpha = alpha
    elif picked == "epsilon":
        final_alpha = info["alpha"] if info.get("alpha") is not None else on_geodesic.get(info.get("start"), alpha)
    else:
        final_alpha = on_geodesic.get(picked, alpha)
    if referee_info.get("picked") == "referee":
        picked = "the referee's minimum"  # off the ICP-NDT geodesic: final_alpha is that of the pose it started from
    msg = f"mlp alpha={alpha:.3f}, final alpha={final_alpha:.3f}, picked {picked}"
    msg += "".join(f"; {k} left out: {why}" for k, why in ruled_out.items())
    if not converged:
        msg += "; not converged: " + (
            "neither channel converged" if not (icp.converged or ndt.converged) else "low fitness"
        )
    return StageResult(
        method="fused",
        T_target_source=T,
        fitness=fitness,
        rmse_mm=rmse,
        converged=converged,
        seconds=time.perf_counter() - t0,
        iterations=[int(info.get("iterations", 0))],
        message=msg,
        extra={
            "weights": {"icp": 1.0 - final_alpha, "ndt": final_alpha},
            "alpha": alpha,  # the MLP's (0.5 without it)
            "final_alpha": final_alpha,
            "channel_scores_mm": {k: float(v) for k, v in ch_scores.items()},
            "spacing_mm": surface.spacing_mm,
            "trunc_mm": surface.trunc_mm,
            "model_version": model.version if model is not None else ("equal-weights" if not config.use_model else ""),
            "filter": info,
            "referee": referee_info,
            "polish": polish_info,
            "ruled_out": dict(ruled_out),
            **({"channels_review": split_review} if split_review else {}),
            **({"polish_review": polish_review} if polish_review else {}),
        },
    )
