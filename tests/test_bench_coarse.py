"""`bench coarse`'s scanner-density condition: the coarse misses go through the whole pipeline and are counted."""

from __future__ import annotations

import numpy as np

from bench.coarse import _pairs, _pipeline, _pipeline_on_misses, _pipeline_with_prior, _row, _target_reading
from bench.common import wilson_interval
from registration import se3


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


def test_a_table_row_breaks_the_rotation_error_down_by_part_family():
    pairs = _pairs(3, "per_axis", 2_000, 0, light=True)
    off = se3.make_T(se3.rotation_about_axis(np.array([0.0, 0.0, 1.0]), 5.0), np.zeros(3))
    T_est = [pairs[0].T_target_source, off @ pairs[1].T_target_source, pairs[2].T_target_source]
    row = _row("efficient_dcp", "table1", T_est, pairs, [0.1, 0.1, 0.1])
    by = row["mean_rot_err_deg_by_family"]
    assert set(by) == {p.family for p in pairs}
    for f, err in by.items():
        errs = [5.0 if i == 1 else 0.0 for i, p in enumerate(pairs) if p.family == f]
        assert abs(err - np.mean(errs)) < 1e-6, (f, err)


def test_a_rate_is_read_against_its_interval():
    pairs = _pairs(3, "per_axis", 2_000, 0, light=True)
    flip = se3.make_T(se3.rotation_about_axis(np.array([0.0, 0.0, 1.0]), 90.0), np.zeros(3))
    T_est = [pairs[0].T_target_source, pairs[1].T_target_source, flip @ pairs[2].T_target_source]
    row = _row("coarse_stage", "uniform_so3", T_est, pairs, [0.1] * 3)
    low, high = row["within_10deg_ci95"]
    assert row["within_10deg"] == 2 / 3 and low < 2 / 3 < high
    assert _target_reading((low, high), 0.995) == "not met"  # one miss in 3 already excludes 99.5 %
    assert _target_reading(wilson_interval(3, 3), 0.995) == "undecided"  # none in 3 says nothing
    assert _target_reading((0.9555, 0.9966), 0.995) == "undecided"
    assert _target_reading((0.929, 0.9866), 0.995) == "not met"
    assert _target_reading((0.9961, 1.0), 0.995) == "met"
