"""`bench table1`: the two networks on many table 1 pairs, read against the targets and against each other."""

from __future__ import annotations

import json

import numpy as np

from bench import table1
from bench.coarse import _pairs, _row
from registration import se3


def test_euler_errors_wrap_and_average_as_table_1_does():
    # 359 deg against 1 deg about z is 2 deg off, not 358; the mean and RMS of these errors are bench coarse's.
    truth = [se3.make_T(se3.matrix_from_euler_zyx(1.0, 10.0, -20.0), None)]
    est = [se3.make_T(se3.matrix_from_euler_zyx(-1.0, 13.0, -24.0), None)]
    e = table1.euler_errors_deg(est, truth)
    np.testing.assert_allclose(e, [[2.0, 3.0, 4.0]], atol=1e-9)
    pair = _pairs(1, "per_axis", 500, 0, light=True)[0]
    posed = se3.make_T(se3.rotation_about_axis([1.0, 2.0, 3.0], 4.0), None) @ pair.T_target_source
    row = _row("x", "table1", [posed], [pair], [0.0])
    errors = table1.euler_errors_deg([posed], [pair.T_target_source])
    assert np.isclose(row["mae_r"], errors.mean()) and np.isclose(row["rmse_r"], np.sqrt(np.mean(errors**2)))


def test_the_paired_interval_says_better_worse_or_cannot_tell():
    rng = np.random.default_rng(0)
    ours = np.abs(rng.normal(0.0, 1.0, (300, 3)))
    worse = ours + np.abs(rng.normal(0.5, 0.2, (300, 3)))  # every pair 0.5 deg further off
    shuffled = rng.permutation(ours)  # the same errors on other pairs: no better and no worse
    assert table1.paired_interval(ours, worse)["rmse_r_reading"] == "ours better"
    assert table1.paired_interval(worse, ours)["mae_r_reading"] == "baseline better"
    tie = table1.paired_interval(ours, shuffled)
    low, high = tie["baseline_minus_ours_mae_r_ci95"]
    assert tie["mae_r_reading"] == "cannot tell" and low < tie["baseline_minus_ours_mae_r"] < high


def test_the_run_writes_four_network_rows_and_both_readings(tmp_path):
    out = tmp_path / "table1.json"
    result = table1.run(quick=True, out=out, pairs=3)
    back = json.loads(out.read_text())
    assert [r["method"] for r in back["rows"]] == list(table1.METHODS) and all(r["pairs"] == 3 for r in back["rows"])
    r = back["ratios"]
    assert r["efficient_rmse_r_deg"] == back["rows"][0]["rmse_r"] and r["pairs"] == 3
    assert r["efficient_rmse_r_target_met"] == (r["efficient_rmse_r_deg"] <= 2.2)
    for kind in ("one_pass", "settled"):
        assert r[kind]["rmse_r_reading"] in ("ours better", "baseline better", "cannot tell")
    assert back["models"]["efficient_dcp"].startswith("edcp") and result["protocol"]["pairs"] == 3


def test_a_miss_the_network_inputs_could_have_told_is_counted_and_its_matched_rmse_read():
    from registration.coarse import load_coarse_model

    pairs = _pairs(3, "per_axis", 2000, 0, light=True)
    turn = se3.make_T(se3.rotation_about_axis([0.0, 0.0, 1.0], 30.0), None)
    c = pairs[2].target.mean(axis=0)
    turned = se3.make_T(None, c) @ turn @ se3.make_T(None, -c) @ pairs[2].T_target_source
    poses = [pairs[0].T_target_source, pairs[1].T_target_source, turned]
    errors = table1.euler_errors_deg(poses, [p.T_target_source for p in pairs])
    fits = table1.miss_fits("efficient_dcp", load_coarse_model(), pairs, poses, errors)
    assert fits["misses"] == 1 and fits["per_miss"][0]["pair"] == 2
    miss = fits["per_miss"][0]
    # 30 deg about the target's centroid: the truth lands far more of the source on the target, sparse or dense.
    assert miss["input_fitness_truth"] > miss["input_fitness_network"] + 0.1
    assert miss["cloud_fitness_truth"] > miss["cloud_fitness_network"] + 0.1
    assert fits["truth_fits_input_better"] == 1 and fits["truth_fits_cloud_better"] == 1
    assert fits["rmse_r_if_those_matched"] < 1e-6 < np.sqrt(np.mean(errors**2))  # the median pair is exact here
