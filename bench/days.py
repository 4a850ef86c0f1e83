"""`medpnet bench days`: generated production days through the nightly path, read as a quality engineer reads a
night: how many pairs land within the 0.1 mm spec, and whether the review flag catches every one that does not.

Each day is what `make demo` generates (3 parts x 3 views of 20k points, the robot's reported poses beside the
scans) for the days up to `LAST_DAY`; the pairs are discovered and read from the inbox as the flow reads them, and
registered by `registration.pipeline.register` with the robot-pose prior (the work of the flow's stage tasks, one
process). The peers get the same prior: the robot pose alone (what the cell knows before any registration), and
Open3D point-to-plane ICP and small_gicp GICP started from it (what a plant would do without medpnet).
Errors are against the generator's true sensor poses: GT point RMSE over the source scan (mm) and rotation (deg).
"""

from __future__ import annotations

import shutil
import tempfile
import time
from datetime import date, timedelta
from pathlib import Path

import numpy as np

from bench.common import machine, now_utc, write_results
from bench.peers import Scale, open3d_icp, small_gicp_peer
from registration import metrics

LAST_DAY = date(2026, 11, 30)
SPEC_MM = 0.1  # what the users ask of a pair (GT point RMSE)
SEED = 1  # the demo's seed is 0: by default this bench's days are other parts than `make demo` shows
PEERS = {"robot_prior": None, "prior_open3d_icp": open3d_icp, "prior_small_gicp": small_gicp_peer}


def _summary(gt: np.ndarray, rot: np.ndarray, secs: np.ndarray) -> dict:
    return {
        "n": len(gt),
        "within_spec": float(np.mean(gt <= SPEC_MM)),
        "gt_rmse_median_mm": float(np.median(gt)),
        "gt_rmse_p90_mm": float(np.quantile(gt, 0.9)),
        "gt_rmse_max_mm": float(np.max(gt)),
        "rotation_median_deg": float(np.median(rot)),
        "seconds_mean": float(np.mean(secs)),
    }


def _review_stats(gt: np.ndarray, flagged: np.ndarray, failed: np.ndarray) -> dict:
    """What the review flag does for a user: out-of-spec pairs it caught, in-spec pairs it sent to review anyway,
    and the worst pair that reached the catalog unflagged. A failed pair (an error: the flow reports it failed,
    its pose archived but not trusted) counts as flagged."""
    out = gt > SPEC_MM
    flagged = flagged | failed
    clear = ~flagged
    return {
        "failed": int(failed.sum()),
        "flagged": int(flagged.sum()),
        "out_of_spec": int(out.sum()),
        "out_of_spec_flagged": int((out & flagged).sum()),
        "out_of_spec_unflagged": int((out & clear).sum()),
        "in_spec_flagged": int((~out & flagged).sum()),
        "unflagged_within_spec": float(np.mean(gt[clear] <= SPEC_MM)) if clear.any() else None,
        "unflagged_gt_rmse_max_mm": float(gt[clear].max()) if clear.any() else None,
    }


def run(
    quick: bool,
    out: Path,
    days: int | None = None,
    parts: int = 3,
    views: int = 3,
    points: int | None = None,
    seed: int = SEED,
    accuracy: bool = False,
    progress=None,
) -> dict:
    """Register `days` generated production days (default 30; 1 with --quick) with medpnet and the peers;
    `accuracy`: medpnet with the fusion's accuracy setting (`medpnet register --accuracy`)."""
    from registration.pipeline import PipelineConfig, load_models, register
    from storage.datasets import write_inbox_day
    from tasks.pairs import discover_pairs, load_pair

    days = days or (1 if quick else 30)
    points = points or (8_000 if quick else 20_000)
    first = LAST_DAY - timedelta(days=days - 1)
    config = PipelineConfig().accuracy() if accuracy else PipelineConfig()
    models = load_models(config)
    started, load0 = now_utc(), machine()["load_average"]
    workdir = Path(tempfile.mkdtemp(prefix="medpnet-bench-days-"))
    rows = []
    try:
        for k in range(days):
            write_inbox_day(workdir, first + timedelta(days=k), parts, views, seed, points)
        for ref in discover_pairs(workdir, first, LAST_DAY):
            pair = load_pair(ref)
            T_gt = pair.gt_T_target_source
            row = {"pair": ref.pair_id, "family": ref.family}
            t0 = time.perf_counter()
            res = register(pair.source, pair.target, config, models, prior_T_target_source=pair.prior_T_target_source)
            estimates = {"medpnet": (res.T_target_source, time.perf_counter() - t0)}
            row["review"], row["error"] = res.review, res.error
            scale, prior = Scale.of(pair.target), pair.prior_T_target_source
            for name, peer in PEERS.items():
                t0 = time.perf_counter()
                T = prior if peer is None else peer(pair.source, pair.target, prior, scale)
                estimates[name] = (np.asarray(T), time.perf_counter() - t0)
            for name, (T, s) in estimates.items():
                row[name] = {
                    "gt_rmse_mm": metrics.gt_point_rmse_mm(pair.source, T, T_gt),
                    "rot_deg": metrics.rotation_error_deg(T, T_gt),
                    "seconds": s,
                }
            rows.append(row)
            if progress:
                progress(1)
    finally:
        shutil.rmtree(workdir, ignore_errors=True)

    def column(name: str, key: str) -> np.ndarray:
        return np.array([r[name][key] for r in rows])

    methods = {
        name: _summary(column(name, "gt_rmse_mm"), column(name, "rot_deg"), column(name, "seconds"))
        for name in ("medpnet", *PEERS)
    }
    gt, flagged = column("medpnet", "gt_rmse_mm"), np.array([bool(r["review"]) for r in rows])
    failed = np.array([bool(r["error"]) for r in rows])
    methods["medpnet"].update(_review_stats(gt, flagged, failed))
    families = sorted({r["family"] for r in rows})
    by_family = {}
    for fam in families:
        sel = np.array([r["family"] == fam for r in rows])
        by_family[fam] = {
            **_summary(gt[sel], column("medpnet", "rot_deg")[sel], column("medpnet", "seconds")[sel]),
            **_review_stats(gt[sel], flagged[sel], failed[sel]),
        }
    med = methods["medpnet"]
    ratios = {
        "medpnet_within_spec": med["within_spec"],
        "medpnet_out_of_spec_unflagged": med["out_of_spec_unflagged"],
        **{f"{p}_within_spec": methods[p]["within_spec"] for p in PEERS},
        **{f"{p}_median_over_medpnet": methods[p]["gt_rmse_median_mm"] / med["gt_rmse_median_mm"] for p in PEERS},
        **{
            f"{p}_time_over_medpnet": methods[p]["seconds_mean"] / med["seconds_mean"]
            for p in PEERS
            if PEERS[p] is not None
        },
    }
    result = {
        "bench": "days",
        "quick": quick,
        "started": started,
        "protocol": {
            "days": [first.isoformat(), LAST_DAY.isoformat()],
            "parts_per_day": parts,
            "views_per_part": views,
            "points_per_view": points,
            "seed": seed,
            "setting": "accuracy" if accuracy else "default",
            "spec_mm": SPEC_MM,
            "prior": "the robot's reported poses (the inbox's pose files), as the nightly flow passes them",
        },
        "model_versions": models.versions,
        "config_fingerprint": config.fingerprint(),
        "methods": methods,
        "medpnet_by_family": by_family,
        "ratios": ratios,
        "targets": {"every_out_of_spec_pair_flagged": med["out_of_spec_unflagged"] == 0},
        "per_pair": rows,
        "machine": machine(load_average_before=load0),
    }
    return write_results(out, result)
