import json

import numpy as np

from bench.common import write_results


def test_write_results_is_atomic_json_with_numpy_scalars(tmp_path):
    out = tmp_path / "sub" / "fine.json"
    result = {"rows": [{"method": "multiscale_icp", "rmse_mm": np.float64(0.001), "n_points": np.int64(200000)}]}
    assert write_results(out, result) is result
    back = json.loads(out.read_text())
    assert back["rows"][0]["rmse_mm"] == 0.001 and back["rows"][0]["n_points"] == 200000
    assert '"n_points": 200000\n' in out.read_text()
    assert [p.name for p in out.parent.iterdir()] == ["fine.json"]  # no temp file left
