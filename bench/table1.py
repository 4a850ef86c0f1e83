"""`medpnet bench table1`: Efficient DCP against DCP-v2 on enough table 1 pairs to tell them apart.

`bench coarse` runs the networks on 50 table 1 test pairs, beside the slower global methods. On our generator's
pairs the error has a long tail (a few pairs 10-30 deg off, turned about a near-symmetric part's axis), so the
RMSE over 50 pairs depends on how many of those the 50 hold: the first 50 held fewer than the split does. This
bench runs the two networks, one pass and settled, on as many pairs (default 400, the first 50 being bench coarse's),
and reads both issue 5 targets on them: the paper's RMSE(R) <= 2.2 and MAE(R) <= 1.35 deg, and "better than DCP-v2
trained on the same budget", as a paired bootstrap interval of DCP-v2's RMSE and MAE minus Efficient DCP's
(above zero: Efficient DCP better, below: worse, across zero: these pairs cannot tell).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from bench.coarse import PAPER_MAE_R_DEG, PAPER_RMSE_R_DEG, _pairs, _row, _timed, network_predict, networks
from bench.common import BASIN_DEG, machine, now_utc, write_results
from registration.metrics import euler_errors_deg, residual_rmse_mm, rotation_error_deg
from registration.pipeline import point_spacing_mm  # the median nearest-neighbour distance: sparse inputs too

# `_robust_head`: the robust head's fit without the consensus of the pointer's matches, to read what that adds.
METHODS = (
    "efficient_dcp",
    "dcp_v2",
    "efficient_dcp_settled",
    "dcp_v2_settled",
    "efficient_dcp_robust_head",
    "dcp_v2_robust_head",
)


def paired_interval(ours: np.ndarray, baseline: np.ndarray, resamples: int = 4000, seed: int = 0) -> dict:
    """95 % bootstrap intervals (pairs resampled together) of the baseline's RMSE and MAE minus ours."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(ours), (resamples, len(ours)))

    def rmse(e):
        return np.sqrt(np.mean(e**2, axis=(-2, -1)))

    def mae(e):
        return np.mean(e, axis=(-2, -1))

    out = {}
    for name, stat in (("rmse_r", rmse), ("mae_r", mae)):
        diff = stat(baseline[idx]) - stat(ours[idx])
        lo, hi = np.percentile(diff, [2.5, 97.5])
        out[f"baseline_minus_ours_{name}"] = float(stat(baseline) - stat(ours))
        out[f"baseline_minus_ours_{name}_ci95"] = [float(lo), float(hi)]
        out[f"{name}_reading"] = "ours better" if lo > 0 else "baseline better" if hi < 0 else "cannot tell"
    out["pairs_ours_closer"] = int(np.sum(ours.max(axis=1) < baseline.max(axis=1)))
    return out


# Inlier distance of the misses' fit, in point spacings of the cloud they are fitted to (a right pose leaves most
# source points of the overlap within about a spacing of the target; the noise is 0.1 mm).
FIT_GATE_SPACINGS = 1.5
FIT_MARGIN = 0.02  # a pose fits better when this much more of the source lands within the gate


def miss_fits(method: str, model, pairs: list, poses: list, errors: np.ndarray) -> dict:
    """Whether a network's misses (>= BASIN_DEG) are its matching or the points it is given.

    Each miss's pose and the truth are fitted (the fraction of source points within FIT_GATE_SPACINGS of a target
    point) on the network's own input (its subsampled points, drawn as `predict` drew them) and on the whole clouds.
    Where the truth fits the input better the information was there and the matches missed it;
    `rmse_r_if_those_matched` is the RMSE(R) with those misses at the median pair's error: what better matches on the
    same points would buy. Where the miss fits as well, only more points (or a prior) could tell."""
    misses = []
    for k, (p, T) in enumerate(zip(pairs, poses, strict=True)):
        rot = rotation_error_deg(T, p.T_target_source)
        if rot < BASIN_DEG:
            continue
        fits = {}
        for where, (src, tgt) in (("input", model.inputs(p.source, p.target)), ("cloud", (p.source, p.target))):
            gate = FIT_GATE_SPACINGS * point_spacing_mm(tgt)
            for name, pose in (("truth", p.T_target_source), ("network", T)):
                fits[f"{where}_fitness_{name}"] = round(residual_rmse_mm(src, tgt, pose, gate)[1], 4)
        misses.append({"pair": k, "family": p.family, "rot_err_deg": rot, **fits})
    informed = [m["pair"] for m in misses if m["input_fitness_truth"] > m["input_fitness_network"] + FIT_MARGIN]
    matched = errors.copy()
    matched[informed] = np.median(errors, axis=0)
    return {
        "method": method,
        "misses": len(misses),
        "truth_fits_input_better": len(informed),
        "truth_fits_cloud_better": sum(
            m["cloud_fitness_truth"] > m["cloud_fitness_network"] + FIT_MARGIN for m in misses
        ),
        "rmse_r_if_those_matched": float(np.sqrt(np.mean(matched**2))),
        "per_miss": misses,
    }


def run(quick: bool, out: Path, progress=None, pairs: int | None = None) -> dict:
    """The four network rows on `pairs` table 1 test pairs, with the paired readings; write `out`."""
    started, t_start = now_utc(), time.time()
    n = pairs or (6 if quick else 400)
    points = 4000 if quick else 6000
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)  # as bench coarse: one thread is faster than two spinning on these shared cores
    try:
        models = networks()
        poses = {m: [] for m in METHODS}
        seconds = {m: [] for m in METHODS}
        test_pairs = _pairs(n, "per_axis", points, 0, light=True)  # 6k points: 400 light pairs hold ~100 MB
        for p in test_pairs:
            for method in METHODS:
                T, s = _timed(lambda p=p, m=method: network_predict(m, models, p))
                poses[method].append(T)
                seconds[method].append(s)
            if progress:
                progress(1)
    finally:
        torch.set_num_threads(threads_before)
    rows = [_row(m, "table1", poses[m], test_pairs, seconds[m]) for m in METHODS]
    truths = [p.T_target_source for p in test_pairs]
    errors = {m: euler_errors_deg(poses[m], truths) for m in METHODS}
    first = min(50, n)

    def get(method, key):
        return next(r[key] for r in rows if r["method"] == method)

    ratios = {
        "pairs": n,
        "efficient_rmse_r_deg": get("efficient_dcp", "rmse_r"),
        "efficient_mae_r_deg": get("efficient_dcp", "mae_r"),
        "dcp_v2_rmse_r_deg": get("dcp_v2", "rmse_r"),
        "dcp_v2_mae_r_deg": get("dcp_v2", "mae_r"),
        "efficient_rmse_r_target_met": get("efficient_dcp", "rmse_r") <= PAPER_RMSE_R_DEG,
        "efficient_mae_r_target_met": get("efficient_dcp", "mae_r") <= PAPER_MAE_R_DEG,
        "efficient_settled_rmse_r_deg": get("efficient_dcp_settled", "rmse_r"),
        "efficient_settled_mae_r_deg": get("efficient_dcp_settled", "mae_r"),
        "efficient_robust_head_rmse_r_deg": get("efficient_dcp_robust_head", "rmse_r"),
        "efficient_robust_head_mae_r_deg": get("efficient_dcp_robust_head", "mae_r"),
        # bench coarse's 50 pairs, from the same poses: how far they sit from the whole sample
        f"efficient_rmse_r_deg_first_{first}": float(np.sqrt(np.mean(errors["efficient_dcp"][:first] ** 2))),
        f"efficient_mae_r_deg_first_{first}": float(np.mean(errors["efficient_dcp"][:first])),
        "one_pass": paired_interval(errors["efficient_dcp"], errors["dcp_v2"]),
        "settled": paired_interval(errors["efficient_dcp_settled"], errors["dcp_v2_settled"]),
        "miss_fits": [miss_fits(m, models[m], test_pairs, poses[m], errors[m]) for m in ("efficient_dcp", "dcp_v2")],
    }
    result = {
        "bench": "table1",
        "protocol": {"pairs": n, "points_per_view": points, "rotation": "per_axis U[0, 60 deg]", "first_pair": 0},
        "rows": rows,
        "ratios": ratios,
        "models": {m: models[m].version for m in METHODS},
        "quick": quick,
        "seconds": time.time() - t_start,
        "machine": machine(),
        "started": started,
    }
    return write_results(out, result)
