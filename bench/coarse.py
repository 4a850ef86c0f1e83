"""`medpnet bench coarse`: table 1 (Efficient DCP vs DCP-v2 vs FPFH+RANSAC vs FGR vs the coarse stage) and the
attention cost (time and peak memory of the attention alone and of the whole network, efficient vs dot).

Pairs come from the test split of `registration.synthetic.make_pair` (seeds never used in training or validation).
Conditions: `table1` (each Euler angle U[0, 60 deg], translation U[-150, 150] mm, scale 0.95-1.05, noise) and
`uniform_so3` (any rotation), where the coarse stage's fallback and verification must catch the network;
`coarse_stage_prior` is the pipeline's coarse stage given a robot-pose prior (the truth 2 deg about a random axis
and N(0, 3 mm) per axis off), as the nightly flow gets one from the robot's reported view poses.
Peak memory is the resident-set growth during the call, sampled every millisecond, with glibc told to return
every large block to the OS (so freed tensors do not hide later peaks).
"""

from __future__ import annotations

import ctypes
import dataclasses
import gc
import threading
import time
from pathlib import Path

import numpy as np
import torch

from bench.common import BASIN_DEG, RECALL_RMSE_MM, RECALL_ROT_DEG, machine, now_utc, wilson_interval, write_results
from registration import metrics, se3
from registration.coarse import CoarseConfig, EfficientDCP, FallbackConfig, NetConfig, coarse_align, global_register
from registration.coarse.attention import ATTENTIONS
from registration.coarse.model import (
    BASELINE_NAME,
    DCP_HEAD,
    NO_CONSENSUS,
    SETTLED_PASSES,
    ConsensusConfig,
    HeadConfig,
    load_coarse_model,
    shipped_weights_path,
)
from registration.coarse.stage import fine_score
from registration.coarse.train import SPLIT_SEEDS
from registration.preprocess import prepare
from registration.visibility import VisibilityConfig, pose_violation

TEST_SEED = SPLIT_SEEDS["test"]


def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


def _limit_malloc_caching() -> None:
    try:  # M_MMAP_THRESHOLD = -3: blocks above 64 KiB come from mmap and go back to the OS when freed
        ctypes.CDLL("libc.so.6").mallopt(-3, 64 * 1024)
    except OSError:
        pass


def measure(fn, repeats: int = 2) -> tuple[float, float]:
    """(best seconds, peak RSS growth in MiB) of fn()."""
    best, peak = float("inf"), 0
    for _ in range(repeats):
        gc.collect()
        base = _rss_bytes()
        top = [base]
        stop = threading.Event()

        def sample(stop=stop, top=top) -> None:
            while not stop.is_set():
                top[0] = max(top[0], _rss_bytes())
                time.sleep(0.001)

        th = threading.Thread(target=sample, daemon=True)
        th.start()
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
        stop.set()
        th.join()
        top[0] = max(top[0], _rss_bytes())
        peak = max(peak, top[0] - base)
    return best, peak / 2**20


def attention_costs(sizes, quick: bool, net_cfg: NetConfig) -> list[dict]:
    """Attention alone (paper width 512 and the shipped width) and the whole network, efficient vs dot."""
    rows = []
    torch.manual_seed(0)
    with torch.no_grad():
        for width, heads in sorted({(512, 4), (net_cfg.emb_dims, net_cfg.heads)}, reverse=True):
            for n in sizes:
                for kind, kernel in ATTENTIONS.items():
                    q, k, v = (torch.randn(1, heads, n, width // heads) for _ in range(3))
                    s, mem = measure(lambda kernel=kernel, q=q, k=k, v=v: kernel(q, k, v))
                    rows.append({"what": "attention", "kind": kind, "points": n, "width": width, "heads": heads,
                                 "seconds": s, "peak_mib": mem})  # fmt: skip
        for n in sizes if not quick else sizes[:1] + sizes[-1:]:
            for kind in ATTENTIONS:
                net = EfficientDCP(net_cfg.model_copy(update={"attention": kind})).eval()
                src, tgt = torch.randn(1, 3, n), torch.randn(1, 3, n)
                s, mem = measure(lambda net=net, src=src, tgt=tgt: net(src, tgt), repeats=1 if quick else 2)
                rows.append({"what": "network", "kind": kind, "points": n, "width": net_cfg.emb_dims,
                             "heads": net_cfg.heads, "seconds": s, "peak_mib": mem})  # fmt: skip
    return rows


def _pairs(n: int, rotation: str, points: int, offset: int, light: bool = False, pivot: str = "centroid"):
    """The test split's pairs; `light` keeps only what the coarse stage and its scoring read (a 200k-point pair
    carries ~30 MB of clean copies, normals and masks; 160 of them would hold ~5 GB). `pivot="sensor"`: the source
    stays a raw scan (see `PairConfig.pivot`)."""
    from registration.synthetic import make_pair

    pairs = []
    for i in range(n):
        seed = TEST_SEED + offset + i
        p = make_pair(seed, n_points=points, noise_mm=0.1, rotation=rotation, scale_range=(0.95, 1.05), pivot=pivot)
        if light:
            p = dataclasses.replace(
                p, clean_source=None, clean_target=None, source_outlier=None, target_outlier=None, target_normals=None
            )
        pairs.append(p)
    return pairs


def robot_prior(pair, k: int, rotation_deg: float = 2.0, translation_mm: float = 3.0) -> np.ndarray:
    """The pair's truth as a robot would report it: rotation_deg about a random axis, N(0, translation_mm) per axis."""
    rng = np.random.default_rng([TEST_SEED, k])
    R = se3.rotation_about_axis(rng.normal(size=3), rotation_deg)
    return se3.make_T(R, rng.normal(0.0, translation_mm, 3)) @ pair.T_target_source


def _row(method: str, condition: str, T_est: list, pairs: list, seconds: list, flags: list | None = None) -> dict:
    T_gt = [p.T_target_source for p in pairs]
    rot = [metrics.rotation_error_deg(a, b) for a, b in zip(T_est, T_gt, strict=True)]
    row = {
        "method": method,
        "condition": condition,
        **metrics.euler_table_metrics(T_est, T_gt),
        "seconds": float(np.mean(seconds)),
        "pairs": len(pairs),
        "median_rot_err_deg": float(np.median(rot)),
        "within_10deg": float(np.mean(np.array(rot) < BASIN_DEG)),
        # What the count says of the true rate: a 99.5 % target needs ~770 pairs without a miss to be proved.
        "within_10deg_ci95": wilson_interval(int(np.sum(np.array(rot) < BASIN_DEG)), len(rot)),
        # Where the error is: pump bodies turn about their bore with little to tell the turn by.
        "mean_rot_err_deg_by_family": {
            f: float(np.mean([r for r, p in zip(rot, pairs, strict=True) if p.family == f]))
            for f in sorted({p.family for p in pairs})
        },
    }
    if flags is not None:
        row.update(_failure_analysis(rot, pairs, T_est, flags))
    return row


# A miss whose pose leaves at most 0.1 % of the source off the part's surface and in the target's sight (20 of the
# 20,000 tested points: the noise a right pose leaves) is one the two scans cannot tell from the truth.
INDISTINGUISHABLE = 0.999


def _failure_analysis(rot: list, pairs: list, T_est: list, flags: list) -> dict:
    """How the coarse stage's misses (>= 10 deg) look: flagged ambiguous, and whether the truth fitted better.

    `failures_truth_fits_no_better`: the stage's pose scores at least as well as the truth (dense fitness, the
    stage's ranking score, within 0.01): the geometry cannot tell them apart there (a near-symmetric part), only a
    prior can. `part_symmetry` (registration.synthetic.pairs): how much of the generated part's surface the miss's
    error maps onto the surface; `failures_part_symmetric` counts those at >= 0.99, symmetries of the part itself,
    which no scan from any side could tell from the truth. `two_view_consistency`: how much of the source the miss
    puts on the part's surface or where the target's sensor could not see; `failures_indistinguishable` counts those
    at >= 0.999, which the two scans fit as well as the truth (no method given only them could tell), a superset of
    the part's symmetries.
    """
    from registration.synthetic.pairs import part_symmetry, two_view_consistency

    misses = []
    for k, (err, pair, T, flag) in enumerate(zip(rot, pairs, T_est, flags, strict=True)):
        if err < BASIN_DEG:
            continue
        fit_est, _ = fine_score(pair.source, pair.target, T)
        fit_gt, _ = fine_score(pair.source, pair.target, pair.T_target_source)
        # And what the target's sensor says of each (the stage's own test; None if it does not apply).
        prepared = prepare(pair.source, pair.target, None)
        vis_est, vis_gt = (pose_violation(prepared, X, VisibilityConfig()) for X in (T, pair.T_target_source))
        misses.append({"pair": k, "family": pair.family, "rot_err_deg": float(err), "flagged": bool(flag),
                       "dense_fitness": fit_est, "truth_dense_fitness": fit_gt,
                       "visibility_violation": vis_est, "truth_visibility_violation": vis_gt,
                       "part_symmetry": part_symmetry(pair, T),
                       "two_view_consistency": two_view_consistency(pair, T)})  # fmt: skip
    return {
        "flagged_ambiguous": float(np.mean([bool(f) for f in flags])),
        "failures": len(misses),
        "failures_flagged": sum(m["flagged"] for m in misses),
        "failures_truth_fits_no_better": sum(m["truth_dense_fitness"] <= m["dense_fitness"] + 0.01 for m in misses),
        "failures_part_symmetric": sum(m["part_symmetry"] >= 0.99 for m in misses),
        "failures_indistinguishable": sum(m["two_view_consistency"] >= INDISTINGUISHABLE for m in misses),
        "failures_detail": misses,
    }


SCANNER_SO3 = "uniform_so3_scanner"
SO3_OFFSET = 10_000  # where the uniform-SO(3) pairs start in the test split (table 1's start at 0)
RAW_SO3 = "uniform_so3_raw_source"


def so3_pair(k: int, points: int = 200_000, light: bool = False):
    """The uniform-SO(3) test sequence's pair k (`uniform_so3_scanner`'s at 200k points, `bench so3`'s)."""
    return _pairs(1, "uniform", points, SO3_OFFSET + k, light=light)[0]


def _pipeline_on_misses(pairs: list, row: dict, pipeline: tuple) -> dict:
    """The whole pipeline (coarse, ICP || NDT, fusion, the final visibility review) on the coarse stage's misses:
    what a user gets for them. A pair the stage landed within 10 deg the fine stage takes to the truth (the
    table 4 protocol), so only the misses are rerun. `pipeline`: (PipelineConfig, Models) from `_pipeline`."""
    from registration.pipeline import register

    config, models = pipeline
    outcomes = []
    for miss in row.get("failures_detail", []):
        pair = pairs[miss["pair"]]
        res = register(pair.source, pair.target, config, models)
        err = metrics.rotation_error_deg(res.T_target_source, pair.T_target_source)
        outcomes.append({"pair": miss["pair"], "family": pair.family, "rot_err_deg": float(err),
                         "review": res.review, "error": res.error})  # fmt: skip
    wrong = [o for o in outcomes if o["rot_err_deg"] >= BASIN_DEG]
    return {
        "pipeline_within_10deg": 1.0 - len(wrong) / max(len(pairs), 1),
        "pipeline_within_10deg_ci95": wilson_interval(len(pairs) - len(wrong), len(pairs)),
        "pipeline_misses": len(wrong),
        "pipeline_unflagged_misses": sum(not (o["review"] or o["error"]) for o in wrong),
        "pipeline_on_coarse_misses": outcomes,
    }


def _pipeline_with_prior(pairs: list, pipeline: tuple, progress=None) -> dict:
    """The whole pipeline with the robot-pose prior, as the nightly flow registers each pair: where the pose ends,
    how many are registered (rotation <= 1 deg, GT point RMSE <= 1 mm), flagged, or wrong without a flag."""
    from registration.pipeline import register

    config, models = pipeline
    Ts, secs, flags, gt = [], [], [], []
    for k, pair in enumerate(pairs):
        res, s = _timed(lambda p=pair, k=k: register(p.source, p.target, config, models, robot_prior(p, k)))
        Ts.append(res.T_target_source)
        secs.append(s)
        flags.append(bool(res.review or res.error))
        # The clean rows are dropped from these pairs; the point RMSE of two transforms needs no clean rows.
        gt.append(metrics.gt_point_rmse_mm(pair.source, res.T_target_source, pair.T_target_source))
        if progress:
            progress(1)
    row = _row("pipeline_prior", SCANNER_SO3, Ts, pairs, secs)
    rot = np.array([metrics.rotation_error_deg(T, p.T_target_source) for T, p in zip(Ts, pairs, strict=True)])
    gt, flags = np.array(gt), np.array(flags)
    wrong = (rot > RECALL_ROT_DEG) | (gt > RECALL_RMSE_MM)
    row.update({
        "recall": float(np.mean(~wrong)),
        "gt_rmse_median_mm": float(np.median(gt)),
        "flagged": float(np.mean(flags)),
        "misses": int(wrong.sum()),
        "misses_flagged": int((wrong & flags).sum()),
        "unflagged_over_0_1_mm": int(((gt > 0.1) & ~flags).sum()),
        # Which pairs: a silent 0.1 mm result is the one a nightly run would archive unnoticed.
        "unflagged_over_0_1_mm_detail": [
            {"pair": int(k), "family": pairs[k].family, "gt_rmse_mm": float(gt[k]), "rot_err_deg": float(rot[k])}
            for k in np.flatnonzero((gt > 0.1) & ~flags)
        ],
    })  # fmt: skip
    return row


def _pipeline() -> tuple:
    """The default PipelineConfig and its loaded models, once for the scanner-density rows."""
    from registration.pipeline import PipelineConfig, load_models

    config = PipelineConfig()
    return config, load_models(config)


def _timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t0


# Issue 5's table 1 targets for Efficient DCP alone: the paper's RMSE(R) and MAE(R), degrees.
PAPER_RMSE_R_DEG, PAPER_MAE_R_DEG = 2.2, 1.35

# `_dcp_head` = the same weights through DCP's own head (every soft match, equal weights); `_robust_head` = the
# robust head's fit without the consensus of the pointer's matches (`ConsensusConfig`): each head's gain.
# `_settled` = three passes, the first pass's pose where the third still turned it by more than 2 deg
# (`SETTLED_PASSES`, chosen on the validation split).
NETWORKS = (
    "efficient_dcp",
    "dcp_v2",
    "efficient_dcp_2pass",
    "dcp_v2_2pass",
    "efficient_dcp_settled",
    "dcp_v2_settled",
    "efficient_dcp_dcp_head",
    "dcp_v2_dcp_head",
    "efficient_dcp_robust_head",
    "dcp_v2_robust_head",
)


def networks() -> dict:
    """The network rows' models by method name: the shipped Efficient DCP and its DCP-v2 baseline."""
    weights = shipped_weights_path().parent
    models = {"efficient_dcp": load_coarse_model(), "dcp_v2": load_coarse_model(weights / BASELINE_NAME)}
    for suffix in ("_2pass", "_settled", "_dcp_head", "_robust_head"):
        models["efficient_dcp" + suffix], models["dcp_v2" + suffix] = models["efficient_dcp"], models["dcp_v2"]
    return models


def network_predict(method: str, models: dict, pair) -> np.ndarray:
    """A network row's pose: one pass, `_2pass` (run again on its own output), `_settled`, `_dcp_head` or
    `_robust_head` (the last two without the consensus)."""
    passes = {"iterations": 2 if method.endswith("_2pass") else 1}
    if method.endswith("_settled"):
        passes = SETTLED_PASSES
    head = DCP_HEAD if method.endswith("_dcp_head") else HeadConfig()
    consensus = NO_CONSENSUS if method.endswith(("_dcp_head", "_robust_head")) else ConsensusConfig()
    return models[method].predict(pair.source, pair.target, head=head, consensus=consensus, **passes)


def table_rows(condition: str, pairs: list, models: dict, methods: list[str], n_slow: int, progress=None) -> list[dict]:
    """One row per method: the networks on every pair, the slower global methods on the first n_slow."""
    rows = []
    for method in methods:
        Ts, secs, flags = [], [], []
        subset = pairs if method in NETWORKS else pairs[:n_slow]
        for p in subset:
            if method in models:
                T, s = _timed(lambda p=p, m=method: network_predict(m, models, p))
            elif method in ("fpfh_ransac", "fgr"):
                cfg = FallbackConfig(method="ransac" if method == "fpfh_ransac" else "fgr")
                r, s = _timed(lambda p=p, cfg=cfg: global_register(p.source, p.target, cfg))
                T = r.T_target_source
            elif method == "coarse_stage_prior":
                from registration.pipeline import Models, PipelineConfig, coarse_stage

                m = Models(coarse=models["efficient_dcp"], fusion=None)
                pr = robot_prior(p, len(Ts))
                r, s = _timed(lambda p=p, m=m, pr=pr: coarse_stage(p.source, p.target, PipelineConfig(), m, pr))
                T = r.T_target_source
                flags.append(r.extra.get("ambiguous"))
            else:  # coarse_stage, coarse_stage_both_sensors (the source's sensor asked too: a raw source)
                vis = VisibilityConfig(source_is_scan=method == "coarse_stage_both_sensors")
                r, s = _timed(
                    lambda p=p, vis=vis: coarse_align(
                        p.source, p.target, CoarseConfig(visibility=vis), model=models["efficient_dcp"]
                    )
                )
                T = r.T_target_source
                flags.append(r.extra.get("ambiguous"))
            Ts.append(T)
            secs.append(s)
            if progress:
                progress(1)
        rows.append(_row(method, condition, Ts, subset, secs, flags if method.startswith("coarse_stage") else None))
    return rows


def _target_reading(ci95: tuple[float, float], target: float) -> str:
    """ "met", "not met" or "undecided": a rate target read against the 95 % interval of its measured rate."""
    low, high = ci95
    return "met" if low >= target else "not met" if high < target else "undecided"


def run(quick: bool, out: Path, progress=None, so3_pairs: int | None = None) -> dict:
    """Write the table 1 rows, the attention costs and the headline ratios to `out`; return them."""
    _limit_malloc_caching()
    started = now_utc()
    # One thread: on these shared cores two OpenMP threads spin-wait and were measured 30x slower.
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    t_start = time.time()
    models = networks()
    # Under load on 2 shared cores the coarse stage takes 10-30 s a pair: the slow methods get fewer pairs.
    # 160 SO(3) pairs: one miss is 0.6 %, so the 99.5 % target is at least resolvable to a miss or two.
    n_t1, n_slow, n_so3, points = (10, 5, 5, 4000) if quick else (50, 15, 160, 6000)
    n_so3 = so3_pairs or n_so3

    rows = table_rows(
        "table1",
        _pairs(n_t1, "per_axis", points, 0),
        models,
        [*NETWORKS, "fpfh_ransac", "fgr", "coarse_stage"],
        n_slow,
        progress,
    )
    rows += table_rows(
        "uniform_so3",
        _pairs(n_so3, "uniform", points, SO3_OFFSET),
        models,
        ["efficient_dcp", "coarse_stage", "coarse_stage_prior"],
        n_so3,
        progress,
    )
    # The same parts, views and rotations with the source kept a raw scan (turned about its own sensor, not its
    # centroid): as a scan comes off the scanner, so its sensor can be asked too (`source_is_scan`).
    rows += table_rows(
        RAW_SO3,
        _pairs(n_so3, "uniform", points, SO3_OFFSET, pivot="sensor"),
        models,
        ["coarse_stage", "coarse_stage_both_sensors"],
        n_so3,
        progress,
    )
    # The same rotations at the scanner's density (200k points a view, what the nightly flow registers): the
    # verification voxel is set by a point count (2500), but the dense fitness and the visibility test read the
    # raw points, so density changes what the stage can tell apart. Its misses then go through the whole pipeline:
    # whether the fine stage mends them, flags them for review, or returns a wrong pose unflagged.
    n_dense, dense_points = (2, 20_000) if quick else (n_so3, 200_000)
    dense_pairs = _pairs(n_dense, "uniform", dense_points, SO3_OFFSET, light=True)
    dense_rows = table_rows(SCANNER_SO3, dense_pairs, models, ["coarse_stage", "coarse_stage_prior"], n_dense, progress)
    pipeline = _pipeline()
    dense_rows[0].update(_pipeline_on_misses(dense_pairs, dense_rows[0], pipeline))
    rows += dense_rows
    rows.append(_pipeline_with_prior(dense_pairs, pipeline, progress))
    attention = attention_costs([1024, 2048, 4096], quick, models["efficient_dcp"].net.cfg)

    def get(method, condition, key):
        return next(r[key] for r in rows if r["method"] == method and r["condition"] == condition)

    def mem(what, kind, n, width=None):
        return next(
            a["peak_mib"]
            for a in attention
            if a["what"] == what and a["kind"] == kind and a["points"] == n and (width is None or a["width"] == width)
        )

    ratios = {
        "rmse_r_dcp_v2_over_efficient": get("dcp_v2", "table1", "rmse_r") / get("efficient_dcp", "table1", "rmse_r"),
        "mae_r_dcp_v2_over_efficient": get("dcp_v2", "table1", "mae_r") / get("efficient_dcp", "table1", "mae_r"),
        "efficient_rmse_r_deg": get("efficient_dcp", "table1", "rmse_r"),
        "efficient_rmse_r_dcp_head_over_robust_head": get("efficient_dcp_dcp_head", "table1", "rmse_r")
        / get("efficient_dcp", "table1", "rmse_r"),
        "efficient_rmse_r_robust_head_over_consensus": get("efficient_dcp_robust_head", "table1", "rmse_r")
        / get("efficient_dcp", "table1", "rmse_r"),
        "efficient_mae_r_robust_head_over_consensus": get("efficient_dcp_robust_head", "table1", "mae_r")
        / get("efficient_dcp", "table1", "mae_r"),
        "efficient_mae_r_deg": get("efficient_dcp", "table1", "mae_r"),
        "efficient_rmse_r_target_met": get("efficient_dcp", "table1", "rmse_r") <= PAPER_RMSE_R_DEG,
        "efficient_settled_rmse_r_deg": get("efficient_dcp_settled", "table1", "rmse_r"),
        "efficient_settled_mae_r_deg": get("efficient_dcp_settled", "table1", "mae_r"),
        "rmse_r_dcp_v2_settled_over_efficient_settled": get("dcp_v2_settled", "table1", "rmse_r")
        / get("efficient_dcp_settled", "table1", "rmse_r"),
        "efficient_mae_r_target_met": get("efficient_dcp", "table1", "mae_r") <= PAPER_MAE_R_DEG,
        "attention_memory_dot_over_efficient_4096_width512": mem("attention", "dot", 4096, 512)
        / max(mem("attention", "efficient", 4096, 512), 1e-3),
        "attention_time_dot_over_efficient_4096_width512": next(
            a["seconds"] for a in attention if a["what"] == "attention" and a["kind"] == "dot" and a["points"] == 4096
        )
        / next(
            a["seconds"]
            for a in attention
            if a["what"] == "attention" and a["kind"] == "efficient" and a["points"] == 4096
        ),
        "network_memory_dot_over_efficient_4096": mem("network", "dot", 4096)
        / max(mem("network", "efficient", 4096), 1e-3),
        "coarse_stage_within_10deg_uniform_so3": get("coarse_stage", "uniform_so3", "within_10deg"),
        "coarse_stage_prior_within_10deg_uniform_so3": get("coarse_stage_prior", "uniform_so3", "within_10deg"),
        "coarse_stage_within_10deg_table1": get("coarse_stage", "table1", "within_10deg"),
        "coarse_stage_failures_uniform_so3": get("coarse_stage", "uniform_so3", "failures"),
        "coarse_stage_failures_flagged_uniform_so3": get("coarse_stage", "uniform_so3", "failures_flagged"),
        "coarse_stage_failures_truth_fits_no_better_uniform_so3": get(
            "coarse_stage", "uniform_so3", "failures_truth_fits_no_better"
        ),
        "coarse_stage_flagged_ambiguous_uniform_so3": get("coarse_stage", "uniform_so3", "flagged_ambiguous"),
        "coarse_stage_within_10deg_uniform_so3_raw_source": get("coarse_stage", RAW_SO3, "within_10deg"),
        "coarse_stage_both_sensors_within_10deg_uniform_so3_raw_source": get(
            "coarse_stage_both_sensors", RAW_SO3, "within_10deg"
        ),
        "coarse_stage_within_10deg_uniform_so3_scanner": get("coarse_stage", SCANNER_SO3, "within_10deg"),
        "coarse_stage_within_10deg_uniform_so3_ci95": get("coarse_stage", "uniform_so3", "within_10deg_ci95"),
        "coarse_stage_within_10deg_uniform_so3_scanner_ci95": get("coarse_stage", SCANNER_SO3, "within_10deg_ci95"),
        # The 99.5 % SO(3) target, read with the count's uncertainty: met when the interval's lower end clears it,
        # excluded when its upper end falls short, else this many pairs cannot tell.
        "so3_target_0_995": _target_reading(get("coarse_stage", SCANNER_SO3, "within_10deg_ci95"), 0.995),
        "coarse_stage_prior_within_10deg_uniform_so3_scanner": get("coarse_stage_prior", SCANNER_SO3, "within_10deg"),
        "pipeline_within_10deg_uniform_so3_scanner": get("coarse_stage", SCANNER_SO3, "pipeline_within_10deg"),
        "pipeline_unflagged_misses_uniform_so3_scanner": get("coarse_stage", SCANNER_SO3, "pipeline_unflagged_misses"),
        "pipeline_prior_within_10deg_uniform_so3_scanner": get("pipeline_prior", SCANNER_SO3, "within_10deg"),
        "pipeline_prior_recall_uniform_so3_scanner": get("pipeline_prior", SCANNER_SO3, "recall"),
        "pipeline_prior_unflagged_misses_uniform_so3_scanner": get("pipeline_prior", SCANNER_SO3, "misses")
        - get("pipeline_prior", SCANNER_SO3, "misses_flagged"),
    }
    result = {
        "rows": rows,
        "attention": attention,
        "ratios": ratios,
        "models": {k: v.version for k, v in models.items()},
        "quick": quick,
        "seconds": time.time() - t_start,
        "torch_threads": torch.get_num_threads(),
        "machine": machine(),
        "started": started,
    }
    torch.set_num_threads(threads_before)
    return write_results(out, result)
