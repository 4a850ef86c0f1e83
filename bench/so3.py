"""`medpnet bench so3`: how often the coarse stage lands in the fine stage's basin (rotation error < 10 deg) for any
rotation, without a robot-pose prior, on enough pairs to read issue 5's 99.5 % target.

`bench coarse` runs 160 uniform-SO(3) pairs a density; a miss there is 0.6 %, and 160 pairs without one bound the
rate only to >= 97.7 % (95 % Wilson interval), so they cannot show 99.5 %. This bench runs the coarse stage alone on
the same test-split pairs at the scanner's density (pair k is `bench coarse`'s `uniform_so3_scanner` pair k, so the
first 160 are its pairs), as many as asked, generated and dropped in chunks so that memory stays flat, and reports the
rate with its interval, and every miss scored the way `bench coarse` scores them (flagged, the truth's fitness) and
registered end to end (whether the whole pipeline mends it, marks it for review, or returns it unmarked).
"""

from __future__ import annotations

import time
from pathlib import Path

from bench.coarse import (
    SCANNER_SO3,
    SO3_OFFSET,
    _failure_analysis,
    _pairs,
    _pipeline,
    _pipeline_on_misses,
    _target_reading,
    _timed,
    so3_pair,
)
from bench.common import BASIN_DEG, machine, now_utc, wilson_interval, write_results
from registration import metrics
from registration.coarse import CoarseConfig, coarse_align
from registration.coarse.model import load_coarse_model

CHUNK = 40  # light 200k-point pairs are ~10 MB each: 40 at a time keep the run under 1 GB


def run(
    quick: bool,
    out: Path,
    progress=None,
    pairs: int | None = None,
    first: int = 0,
    points: int | None = None,
    target: float = 0.995,
) -> dict:
    """Run the coarse stage on pairs first .. first+pairs-1 of the uniform-SO(3) test sequence; write `out`."""
    started, t_start = now_utc(), time.time()
    n = pairs or (4 if quick else 640)
    points = points or (20_000 if quick else 200_000)
    model = load_coarse_model()
    per_pair, misses, truth_no_better, part_symmetric, indistinguishable = [], [], 0, 0, 0
    for start in range(first, first + n, CHUNK):
        chunk = _pairs(min(CHUNK, first + n - start), "uniform", points, SO3_OFFSET + start, light=True)
        Ts, errs, flags = [], [], []
        for k, pair in enumerate(chunk):
            res, seconds = _timed(lambda p=pair: coarse_align(p.source, p.target, CoarseConfig(), model=model))
            err = metrics.rotation_error_deg(res.T_target_source, pair.T_target_source)
            flag = res.extra.get("ambiguous")
            Ts.append(res.T_target_source)
            errs.append(err)
            flags.append(flag)
            per_pair.append({"pair": start + k, "family": pair.family, "rot_err_deg": float(err),
                             "flagged": bool(flag), "visibility_violation": res.extra.get("visibility_violation"),
                             "seconds": seconds})  # fmt: skip
            if progress:
                progress(1)
        analysis = _failure_analysis(errs, chunk, Ts, flags)
        misses += [{**m, "pair": start + m["pair"]} for m in analysis["failures_detail"]]
        truth_no_better += analysis["failures_truth_fits_no_better"]
        part_symmetric += analysis["failures_part_symmetric"]
        indistinguishable += analysis["failures_indistinguishable"]
        del chunk
    # What a user gets for each miss: the whole pipeline (fine stage, fusion, the final visibility review) on it,
    # the missed pairs generated again (a dozen, not the whole run).
    miss_pairs = [so3_pair(m["pair"], points, light=True) for m in misses]
    ends = {"pipeline_on_coarse_misses": [], "pipeline_misses": 0, "pipeline_unflagged_misses": 0}
    if misses:
        listed = {"failures_detail": [{"pair": i} for i in range(len(misses))]}
        ends = _pipeline_on_misses(miss_pairs, listed, _pipeline())
    outcomes = [{**o, "pair": m["pair"]} for o, m in zip(ends["pipeline_on_coarse_misses"], misses, strict=True)]
    within = sum(p["rot_err_deg"] < BASIN_DEG for p in per_pair)
    ci95 = wilson_interval(within, len(per_pair))
    result = {
        "bench": "so3",
        "condition": SCANNER_SO3 if points == 200_000 else f"uniform_so3_{points}",
        "protocol": {
            "pairs": len(per_pair),
            "first_pair": first,
            "points_per_view": points,
            "rotation": "uniform SO(3)",
            "prior": None,
            "test_split_offset": SO3_OFFSET,
        },
        "ratios": {
            "within_10deg": within / max(len(per_pair), 1),
            "within_10deg_ci95": ci95,
            "misses": len(per_pair) - within,
            "misses_flagged": sum(m["flagged"] for m in misses),
            "misses_truth_fits_no_better": truth_no_better,
            "misses_part_symmetric": part_symmetric,
            # Misses the two scans fit as well as the truth: counted right, the rate no two-view method could beat
            # on these pairs without luck (a reading beside the target, not the target).
            "misses_indistinguishable": indistinguishable,
            "within_10deg_or_indistinguishable": (within + indistinguishable) / max(len(per_pair), 1),
            "flagged_ambiguous": sum(p["flagged"] for p in per_pair) / max(len(per_pair), 1),
            "target": target,
            "target_reading": _target_reading(ci95, target),
            "seconds_mean": sum(p["seconds"] for p in per_pair) / max(len(per_pair), 1),
            "pipeline_within_10deg": 1.0 - ends["pipeline_misses"] / max(len(per_pair), 1),
            "pipeline_misses": ends["pipeline_misses"],
            "pipeline_unflagged_misses": ends["pipeline_unflagged_misses"],
        },
        "misses": misses,
        "pipeline_on_coarse_misses": outcomes,
        "per_pair": per_pair,
        "quick": quick,
        "seconds": time.time() - t_start,
        "model": model.version,
        "machine": machine(),
        "started": started,
    }
    return write_results(out, result)
