"""`bench so3`: the coarse stage on many uniform-SO(3) pairs, bench coarse's pairs first, the rate read with its
interval."""

from __future__ import annotations

import json

import numpy as np

from bench import so3
from bench.coarse import _pairs


def test_pair_k_is_bench_coarse_pair_k_wherever_a_chunk_starts():
    # The so3 run generates in chunks from an offset; pair 5 must be the pair bench coarse calls 5.
    whole = _pairs(6, "uniform", 2_000, so3.SO3_OFFSET, light=True)
    (alone,) = _pairs(1, "uniform", 2_000, so3.SO3_OFFSET + 5, light=True)
    assert np.allclose(alone.T_target_source, whole[5].T_target_source) and alone.family == whole[5].family


def test_the_run_counts_each_pair_once_across_chunks_and_reads_the_rate(tmp_path, monkeypatch):
    monkeypatch.setattr(so3, "CHUNK", 2)  # 3 pairs from pair 1: chunks [1, 2] and [3]
    out = tmp_path / "so3.json"
    result = so3.run(quick=True, out=out, pairs=3, first=1, points=4_000)
    back = json.loads(out.read_text())
    assert [p["pair"] for p in back["per_pair"]] == [1, 2, 3]
    r = back["ratios"]
    errs = np.array([p["rot_err_deg"] for p in back["per_pair"]])
    assert r["within_10deg"] == np.mean(errs < 10.0) and r["misses"] == int(np.sum(errs >= 10.0)) == len(back["misses"])
    low, high = r["within_10deg_ci95"]
    assert low <= r["within_10deg"] <= high
    assert r["target_reading"] == ("not met" if r["misses"] else "undecided")  # 3 pairs cannot prove 99.5 %
    assert back["machine"]["cpus"] >= 1 and back["started"] and result["model"] == back["model"]


def test_a_miss_is_scored_and_registered_end_to_end(tmp_path):
    # Pair 87, a pump body whose quarter turn about the bore fits as well as the truth (README, bench so3): the
    # coarse stage misses it at 4k points too; the miss is listed under its own index, scored, and the whole
    # pipeline marks it for review rather than archiving it unmarked.
    result = so3.run(quick=True, out=tmp_path / "so3.json", pairs=1, first=87, points=4_000)
    (miss,) = result["misses"]
    assert miss["pair"] == 87 and miss["family"] == "pump_body" and miss["rot_err_deg"] >= 10.0
    assert miss["truth_dense_fitness"] <= miss["dense_fitness"] + 0.01  # the truth fits no better
    (o,) = result["pipeline_on_coarse_misses"]
    assert o["pair"] == 87 and o["review"] and o["error"] is None
    assert result["ratios"]["pipeline_misses"] == 1 and result["ratios"]["pipeline_unflagged_misses"] == 0
