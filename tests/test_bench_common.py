import json

import numpy as np

from bench.common import machine, wilson_interval, write_results


def test_write_results_is_atomic_json_with_numpy_scalars(tmp_path):
    out = tmp_path / "sub" / "fine.json"
    result = {"rows": [{"method": "multiscale_icp", "rmse_mm": np.float64(0.001), "n_points": np.int64(200000)}]}
    assert write_results(out, result) is result
    back = json.loads(out.read_text())
    assert back["rows"][0]["rmse_mm"] == 0.001 and back["rows"][0]["n_points"] == 200000
    assert '"n_points": 200000\n' in out.read_text()
    assert [p.name for p in out.parent.iterdir()] == ["fine.json"]  # no temp file left


def test_wilson_interval_brackets_the_rate_and_narrows_with_more_pairs():
    # 158 of 160 (bench coarse's scanner row): the interval holds the rate, and 99.5 % is not excluded by it.
    low, high = wilson_interval(158, 160)
    assert 0.955 < low < 158 / 160 < high < 0.997 and high > 0.995
    # No miss on 160 pairs cannot prove 99.5 %; on 1,000 it can.
    assert wilson_interval(160, 160)[0] < 0.98 and wilson_interval(1000, 1000)[0] > 0.995
    assert wilson_interval(155, 160)[1] < 0.995  # 5 misses in 160 do exclude it
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_machine_record_names_the_cores_and_keeps_bench_specific_keys():
    m = machine(note="shared cores")
    assert m["cpus"] >= 1 and m["python"].count(".") == 2 and len(m["load_average"]) == 3
    assert m["note"] == "shared cores"
