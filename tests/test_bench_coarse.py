"""`bench coarse`'s scanner-density condition: the coarse misses go through the whole pipeline and are counted."""

from __future__ import annotations

from bench.coarse import _pairs, _pipeline, _pipeline_on_misses, _pipeline_with_prior


def test_pipeline_on_misses_registers_each_listed_pair_and_counts_the_wrong_and_the_unflagged():
    pairs = _pairs(2, "per_axis", 20_000, 0, light=True)
    assert all(p.clean_source is None and p.target_normals is None for p in pairs)  # light: what the stage reads
    # Pair 1 listed as a coarse miss: the pipeline registers it end to end (a table 1 pose it recovers).
    out = _pipeline_on_misses(pairs, {"failures_detail": [{"pair": 1}]}, _pipeline())
    (o,) = out["pipeline_on_coarse_misses"]
    assert o["pair"] == 1 and o["family"] == pairs[1].family and o["error"] is None
    assert o["rot_err_deg"] < 1.0
    assert out["pipeline_misses"] == 0 and out["pipeline_unflagged_misses"] == 0
    assert out["pipeline_within_10deg"] == 1.0
    # No misses listed: nothing run, every pair counts as within 10 deg.
    none = _pipeline_on_misses(pairs, {}, _pipeline())
    assert none["pipeline_on_coarse_misses"] == [] and none["pipeline_within_10deg"] == 1.0


def test_pipeline_with_prior_registers_every_pair_from_its_robot_pose():
    pairs = _pairs(2, "uniform", 20_000, 10_000, light=True)
    row = _pipeline_with_prior(pairs, _pipeline())
    assert row["method"] == "pipeline_prior" and row["pairs"] == 2
    # Both uniform-SO(3) pairs registered from the robot pose: recall counts rotation <= 1 deg and GT <= 1 mm.
    assert row["recall"] == 1.0 and row["misses"] == 0 and row["within_10deg"] == 1.0
    assert row["gt_rmse_median_mm"] < 0.1 and row["unflagged_over_0_1_mm"] == 0
