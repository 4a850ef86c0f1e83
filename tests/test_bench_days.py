"""`bench days`: generated production days through the nightly path, against the robot pose and the peers from it."""

from __future__ import annotations

import json

import numpy as np

from bench import days


def test_a_day_is_registered_from_the_inbox_and_read_against_the_truth(tmp_path):
    out = tmp_path / "days.json"
    result = days.run(quick=True, out=out, days=1, parts=3, views=2, points=4_000)
    back = json.loads(out.read_text())
    assert back["per_pair"] == json.loads(json.dumps(result["per_pair"]))
    rows = back["per_pair"]
    assert len(rows) == 3 and {r["family"] for r in rows} == {"gearbox_housing", "pump_body", "bracket"}
    assert all(r["pair"].startswith(days.LAST_DAY.isoformat()) for r in rows)
    gt = {m: np.array([r[m]["gt_rmse_mm"] for r in rows]) for m in ("medpnet", *days.PEERS)}
    # The robot reports each view within ~0.25 mm (the generator's noise): registration must do much better.
    assert np.median(gt["medpnet"]) < 0.5 * np.median(gt["robot_prior"])
    med = back["methods"]["medpnet"]
    assert med["within_spec"] == np.mean(gt["medpnet"] <= days.SPEC_MM)
    out_of_spec = np.sum(gt["medpnet"] > days.SPEC_MM)
    assert med["out_of_spec"] == med["out_of_spec_flagged"] + med["out_of_spec_unflagged"] == out_of_spec
    flagged = np.array([bool(r["review"] or r["error"]) for r in rows])
    assert med["flagged"] == flagged.sum() == med["out_of_spec_flagged"] + med["in_spec_flagged"]
    assert med["failed"] == sum(bool(r["error"]) for r in rows) <= med["flagged"]
    assert back["targets"]["every_out_of_spec_pair_flagged"] == (med["out_of_spec_unflagged"] == 0)
    assert sum(f["n"] for f in back["medpnet_by_family"].values()) == 3
    assert back["ratios"]["robot_prior_median_over_medpnet"] > 2.0


def test_the_accuracy_setting_is_what_medpnet_runs_and_records(tmp_path):
    from registration.pipeline import PipelineConfig

    result = days.run(quick=True, out=tmp_path / "days.json", days=1, parts=3, views=2, points=4_000, accuracy=True)
    assert result["protocol"]["setting"] == "accuracy"
    assert result["config_fingerprint"] == PipelineConfig().accuracy().fingerprint() != PipelineConfig().fingerprint()
    gt = {m: np.median([r[m]["gt_rmse_mm"] for r in result["per_pair"]]) for m in ("medpnet", "robot_prior")}
    assert len(result["per_pair"]) == 3 and gt["medpnet"] < 0.5 * gt["robot_prior"]
