import json
import re

import matplotlib.image
import numpy as np
import pytest
from typer.testing import CliRunner

from bench import report
from medpnet.cli import app

MACHINE = {"cpu": "test cpu", "cores": 2}
STARTED = "2026-12-13T14:00:00+00:00"


def _fine() -> dict:
    rows = []
    for method, scale in (("multiscale_icp", 1.0), ("multiscale_ndt", 2.0), ("open3d_icp", 3.0)):
        for cond, err in (
            ("table2_clean", 0.01),
            ("table2_noisy_0.1mm", 0.03),
            ("table2_noisy_0.5mm_outliers", 0.12),
            ("table3_rot10_clean", 0.002),
            ("table3_rot20_clean", 0.004),
            ("table3_rot30_clean", 0.008),
            ("table3_trans100_clean", 0.002),
            ("table3_trans500_clean", 0.003),
            ("table3_trans1000_clean", 0.004),
        ):
            rows.append(
                dict(
                    method=method,
                    condition=cond,
                    n_points=20000,
                    rmse_mm=err * scale,
                    rot_err_deg=err,
                    trans_err_mm=err,
                    seconds=0.5 * scale,
                    peak_mb=50.0,
                )
            )
        for n in (10_000, 100_000, 1_000_000):
            rows.append(
                dict(
                    method=method,
                    condition=f"scale_{n:.0e}_clean",
                    n_points=n,
                    rmse_mm=0.01,
                    seconds=scale * n / 1e5,
                    peak_mb=n / 1e4,
                )
            )
    rows.append(dict(method="pcl_ndt", condition="table2_clean", rmse_mm=None, seconds=None))  # a failed peer
    return {"rows": rows, "ratios": {"icp_time_vs_open3d_icp": 0.33}, "machine": MACHINE, "started": STARTED}


def _coarse() -> dict:
    rows = [
        dict(
            method=m,
            condition="table1_1024",
            mse_r=v**2,
            rmse_r=v,
            mae_r=v / 2,
            mse_t=1.0,
            rmse_t=1.0,
            mae_t=0.8,
            seconds=0.2,
        )
        for m, v in (("efficient_dcp", 2.5), ("dcp_v2", 3.0), ("fpfh_ransac", 9.0))
    ]
    # The shape bench/coarse.py writes: attention alone and the whole network, efficient vs dot.
    attention = [
        {
            "what": what,
            "kind": kind,
            "points": n,
            "width": 512,
            "heads": 4,
            "seconds": n * k / 1e4,
            "peak_mib": n**p / 1e3,
        }
        for what in ("attention", "network")
        for kind, k, p in (("efficient", 1.0, 1), ("dot", 2.0, 2))
        for n in (1024, 2048, 4096)
    ]
    return {
        "rows": rows,
        "attention": attention,
        "ratios": {"memory_dot_vs_efficient_4096": 10.0},
        "machine": "laptop",
        "started": STARTED,
    }


def _medpnet() -> dict:
    rows = [
        dict(
            method=m, condition=c, rot_rmse_deg=v * (2 if c == "noisy" else 1), rmse_mm=v / 10, recall=0.9, seconds=1.5
        )
        for m, v in (("efficient_dcp", 2.0), ("icp", 0.5), ("ndt", 0.6), ("mdr", 0.4), ("medpnet", 0.05))
        for c in ("clean", "noisy")
    ]
    rng = np.random.default_rng(0)
    ablation = []
    for i in range(12):
        icp, ndt = rng.uniform(0.01, 0.1, 2)
        ablation.append({"pair": i, "icp_rmse_mm": icp, "ndt_rmse_mm": ndt, "fused_rmse_mm": min(icp, ndt) * 0.9})
    return {"rows": rows, "ablation": ablation, "machine": MACHINE, "started": STARTED}


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    (d / "fine.json").write_text(json.dumps(_fine()))
    (d / "coarse.json").write_text(json.dumps(_coarse()))
    (d / "medpnet.json").write_text(json.dumps(_medpnet()))
    (d / "flow.json").write_text("{ not json")  # a broken file is reported, not fatal
    return d


@pytest.fixture(scope="module")
def built(bench_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("report")
    return out, report.build_report(bench_dir, out)


def test_report_has_the_paper_tables_next_to_the_measured_rows(built):
    out, paths = built
    md = (out / "report.md").read_text()
    for paper_figure in ("2.196129", "1.350260", "0.092", "25.92", "0.148", "4.33", "12.47", "1.17245", "1.32954"):
        assert paper_figure in md
    # Measured rows with their ratio to the paper's row: ICP clean 0.01 mm vs 0.153 mm, MEDPNet 0.05 vs 1.17245 deg.
    icp_row = next(line for line in md.splitlines() if line.startswith("| multiscale_icp | here") and "0.01 " in line)
    assert "0.0654x" in icp_row
    medpnet_row = next(line for line in md.splitlines() if line.startswith("| medpnet | here"))
    assert "0.0426x" in medpnet_row
    assert "efficient_dcp" in md and "1.14x" in md  # 2.5 / 2.196129 deg
    # Provenance and the tolerant parts.
    assert "test cpu" in md and STARTED in md
    assert re.search(r"flow\.json.*not measured: unreadable", md)
    assert "| pcl_ndt | here | not measured |" in md
    assert "memory_dot_vs_efficient_4096" in md and "icp_time_vs_open3d_icp" in md


def test_report_plots_are_real_pictures(built):
    out, paths = built
    names = (
        "error_vs_initial_pose.png",
        "error_vs_noise.png",
        "scale.png",
        "fused_vs_channels.png",
        "attention_cost.png",
    )
    for name in names:
        img = matplotlib.image.imread(paths[name])[..., :3]
        assert img.shape[0] > 300 and img.shape[1] > 500
        assert (np.abs(img - 1.0) > 0.1).any(axis=2).mean() > 0.02  # something drawn on the white page
        assert f"figures/{name}" in (out / "report.md").read_text()
    page = (out / "report.html").read_text()
    assert page.count("<table>") >= 4
    # Self-contained: every figure embedded as a PNG data URI.
    srcs = re.findall(r'<img src="([^"]+)"', page)
    assert len(srcs) == len(names) and all(src.startswith("data:image/png;base64,iVBOR") for src in srcs)


def test_report_from_an_empty_folder_says_not_measured(tmp_path):
    (tmp_path / "bench").mkdir()
    (tmp_path / "bench" / "medpnet.json").write_text(
        json.dumps({"rows": [{"method": "medpnet"}, "junk"], "ablation": 3})
    )
    paths = report.build_report(tmp_path / "bench", tmp_path / "out")
    md = paths["report.md"].read_text()
    assert md.count("not measured") > 10
    assert "1.17245" in md  # the paper's side is always there
    assert not list((tmp_path / "out" / "figures").glob("*.png"))
    with pytest.raises(FileNotFoundError, match="nowhere"):
        report.build_report(tmp_path / "nowhere", tmp_path / "out")


def test_report_command(bench_dir, tmp_path):
    result = CliRunner().invoke(app, ["report", str(bench_dir), "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "r" / "report.html").is_file() and "report.md" in result.output


def test_report_reads_table_shaped_bench_files(tmp_path):
    # bench/medpnet.py writes {condition: {method: {metrics}}} and per-condition ablation lists.
    table4 = {
        cond: {
            m: {"n": 8, "rotation_rmse_deg": v * k, "gt_point_rmse_mm": v / 10, "recall": 1.0, "seconds_mean": 2.0}
            for m, v in (("medpnet", 0.05), ("icp", 0.5), ("open3d_fpfh_ransac_icp", 1.0))
        }
        for cond, k in (("clean", 1), ("noisy", 2))
    }
    pairs = {
        c: [{"pair": i, "icp_mm": 0.02 + i / 100, "ndt_mm": 0.03, "fused_mm": 0.02} for i in range(4)] for c in table4
    }
    data = {
        "created": STARTED,
        "machine": {"cpus": 2, "platform": "Linux"},
        "table4": table4,
        "ablation": {"fused_ge_better_fraction": 1.0, "pairs": pairs},
        "ratios": {"peer_time_over_medpnet_clean": 1.5},
        "targets": {"rotation_rmse_clean_le_0.1deg": True},
    }
    (tmp_path / "medpnet.json").write_text(json.dumps(data))
    paths = report.build_report(tmp_path, tmp_path / "out")
    md = paths["report.md"].read_text()
    row = next(line for line in md.splitlines() if line.startswith("| medpnet | here"))
    assert "| 0.05 | 0.005 | 1 | 2 | 0.1 |" in row and "0.0426x" in row
    assert "cpus 2" in md and STARTED in md
    assert "rotation_rmse_clean_le_0.1deg | True" in md and "ablation: fused_ge_better_fraction" not in md
    assert "fused_ge_better_fraction" in md
    assert "fused_vs_channels.png" in paths


def test_no_bench_file_shape_makes_the_report_fail(tmp_path):
    # Wrong types everywhere a value is expected: the report still builds ("never a crash").
    rng = np.random.default_rng(1)
    odd = [None, -1, float("nan"), "x", [], {}, {"a": [1]}, True, [1, 2], 1e7]
    keys = ["method", "condition", "n_points", "rmse_mm", "seconds", "peak_mb", "rmse_r", "rot_rmse_deg", "icp_mm"]
    for i in range(3):
        d = tmp_path / f"b{i}"
        d.mkdir()
        for name in ("fine", "coarse", "medpnet", "flow"):
            rows = [{k: odd[rng.integers(len(odd))] for k in keys} for _ in range(8)]
            for r in rows[:4]:
                r.update(method="multiscale_icp", condition="table3_rot10_clean", rmse_mm=0.01, n_points=1e4)
            data = {
                "rows": rows if i % 3 else odd[i],
                "ablation": {"pairs": {"clean": rows}},
                "attention": rows,
                "table4": {"clean": {"medpnet": odd[i]}},
                "machine": odd[i],
                "started": odd[(i + 1) % len(odd)],
                "ratios": {"r": odd[i]},
            }
            (d / f"{name}.json").write_text(json.dumps(data) if (i, name) != (2, "flow") else "[1, 2")
        paths = report.build_report(d, d / "out")
        assert "1.17245" in paths["report.md"].read_text()


def test_table_1_adds_bench_table1s_rows_on_more_pairs_beside_bench_coarses(tmp_path):
    (tmp_path / "coarse.json").write_text(json.dumps(_coarse()))
    more = {
        "rows": [dict(_coarse()["rows"][0], condition="table1", rmse_r=2.86, mse_r=2.86**2, pairs=400)],
        "machine": MACHINE,
        "started": "2026-12-24T14:07:45+00:00",
    }
    (tmp_path / "table1.json").write_text(json.dumps(more))
    report.build_report(tmp_path, tmp_path / "out")
    md = (tmp_path / "out" / "report.md").read_text()
    table = md.split("## Table 1")[1].split("## Table 2")[0]
    row = next(line for line in table.splitlines() if "(table1.json)" in line)
    assert row.startswith("| efficient_dcp | here: table1, 400 pairs (table1.json) |") and "1.3x" in row  # 2.86 / 2.196
    assert "| efficient_dcp | here: table1_1024 |" in table and "2026-12-24T14:07:45" in table
    assert "table1: rows" not in md  # shown in table 1, not again under everything else
