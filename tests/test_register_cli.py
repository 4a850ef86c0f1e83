"""`medpnet register`: the JSON contract, every bad-input case, and the --pairs mode with one bad pair."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from medpnet.cli import app
from registration import metrics, se3
from registration.results import RegistrationResult
from registration.synthetic import make_pair
from storage import clouds
from storage.mcap_archive import read_result_archive

runner = CliRunner()


@pytest.fixture(autouse=True)
def _coarse_weights(monkeypatch):
    from registration.coarse.model import shipped_weights_path

    if not shipped_weights_path().is_file():  # until the coarse weights ship: FPFH + RANSAC hypotheses only
        monkeypatch.setenv("MEDPNET_PIPELINE__COARSE__USE_NETWORK", "false")


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("pairs")
    pairs = {}
    for i, seed in enumerate((21, 22)):
        p = make_pair(seed, n_points=8000, max_rotation_deg=45.0)
        clouds.write_points(d / f"s{i}.ply", p.source)
        clouds.write_points(d / f"t{i}.ply", p.target)
        pairs[i] = p
    return d, pairs


def _invoke(*args):
    return runner.invoke(app, ["register", *map(str, args)])


def test_register_one_pair_writes_the_contract_json(pair_files, tmp_path):
    d, pairs = pair_files
    out, archive = tmp_path / "result.json", tmp_path / "pair.mcap"
    r = _invoke(d / "s0.ply", d / "t0.ply", "--out", out, "--archive", archive)
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert {"T_target_source", "fitness", "rmse_mm", "seconds", "stages"} <= set(data)
    assert set(data["stages"]) == {"coarse", "icp", "ndt", "fused"}
    T = np.array(data["T_target_source"])
    assert T.shape == (4, 4) and se3.is_rigid(T)
    assert metrics.rotation_error_deg(T, pairs[0].T_target_source) < 0.1
    assert "fitness" in r.output and "weights icp" in r.output
    # One measure for both channels next to their own: the fusion's residual on the target surface.
    assert "on the target surface: icp " in r.output and "referee " in r.output and "polish " in r.output
    RegistrationResult.from_json(data)
    back = read_result_archive(archive)  # the MCAP holds the same result and every stage's transform
    np.testing.assert_allclose(back.result.T_target_source, T)
    assert {"coarse", "icp", "ndt", "fused"} <= set(back.stage_transforms)


def test_config_file_from_config_dump_is_used(pair_files, tmp_path):
    d, _ = pair_files
    dump = runner.invoke(app, ["config", "dump"])
    cfg = yaml.safe_load(dump.output)
    cfg["pipeline"]["fusion"]["use_model"] = False  # the ablation without the MLP: equal weights
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = tmp_path / "r.json"
    r = _invoke(d / "s1.ply", d / "t1.ply", "--config", path, "--out", out)
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    assert data["stages"]["fused"]["extra"]["alpha"] == 0.5
    assert "fusion" not in data["model_versions"]


def test_accuracy_flag_runs_the_symmetric_polish(tmp_path):
    # Dense enough for the polish (polish_min_points, 50k); the default leaves a pair whose channels agree unpolished.
    p = make_pair(23, n_points=60_000, max_rotation_deg=30.0)
    src, tgt = tmp_path / "s.npy", tmp_path / "t.npy"
    np.save(src, p.source)
    np.save(tgt, p.target)
    out = tmp_path / "r.json"
    r = _invoke(src, tgt, "--accuracy", "--out", out)
    assert r.exit_code == 0, r.output
    data = json.loads(out.read_text())
    polish = data["stages"]["fused"]["extra"]["polish"]
    assert polish["ran"] and "symmetric" in polish and "symmetric, directions" in r.output
    assert metrics.gt_point_rmse_mm(p.source, np.array(data["T_target_source"]), p.T_target_source) < 0.05


def _bad_files(tmp_path, good_target):
    """Every kind of bad source file, each with the phrase its error must contain."""
    corrupt = tmp_path / "corrupt.ply"
    corrupt.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\n")
    empty = tmp_path / "empty.xyz"
    empty.write_text("")
    zero_pts = tmp_path / "zero.npy"
    np.save(zero_pts, np.zeros((0, 3)))
    nan = tmp_path / "nan.xyz"
    pts = np.random.default_rng(0).normal(size=(200, 3))
    pts[5] = np.nan
    np.savetxt(nan, pts)
    far = tmp_path / "far.npy"
    lo, hi = good_target.min(axis=0), good_target.max(axis=0)
    np.save(far, np.random.default_rng(1).uniform(lo, hi, (600, 3)) + 5000.0)
    return {
        "missing": (tmp_path / "missing.ply", "no such file"),
        "corrupt": (corrupt, ""),
        "empty": (empty, "empty"),
        "zero points": (zero_pts, "zero points"),
        "nan": (nan, "NaN"),
        "no overlap": (far, "overlap"),
    }


def test_every_bad_input_is_one_line_naming_the_file(pair_files, tmp_path):
    d, pairs = pair_files
    for kind, (path, phrase) in _bad_files(tmp_path, pairs[0].target).items():
        r = runner.invoke(app, ["register", str(path), str(d / "t0.ply")])
        assert r.exit_code != 0, kind
        err_lines = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
        assert len(err_lines) == 1, (kind, r.stderr)
        assert str(path) in err_lines[0] and phrase in err_lines[0], (kind, err_lines[0])
        assert "Traceback" not in r.output, kind
    # The target side is named too.
    r = runner.invoke(app, ["register", str(d / "s0.ply"), str(tmp_path / "missing.ply")])
    assert r.exit_code != 0 and "missing.ply" in r.stderr


def test_debug_shows_the_traceback(tmp_path, pair_files):
    d, _ = pair_files
    r = runner.invoke(app, ["register", str(tmp_path / "nope.ply"), str(d / "t0.ply"), "--debug"])
    assert r.exit_code != 0 and r.exception is not None


def test_pairs_mode_one_bad_pair_among_good_ones(pair_files, tmp_path):
    d, pairs = pair_files
    manifest = [
        {"id": "a", "source": str(d / "s0.ply"), "target": str(d / "t0.ply")},  # absolute
        {"id": "bad", "source": "missing.ply", "target": str(d / "t0.ply")},  # relative to the manifest
        {"id": "b", "source": str(d / "s1.ply"), "target": str(d / "t1.ply")},
    ]
    mf = tmp_path / "pairs.json"
    mf.write_text(json.dumps(manifest))
    out = tmp_path / "results.json"
    r = runner.invoke(app, ["register", "--pairs", str(mf), "--out", str(out)])
    assert r.exit_code != 0
    rows = {row["id"]: row for row in json.loads(out.read_text())}
    assert list(rows) == ["a", "bad", "b"]
    assert str(tmp_path / "missing.ply") in rows["bad"]["error"] and "no such file" in rows["bad"]["error"]
    for pid, i in (("a", 0), ("b", 1)):
        assert rows[pid].get("error") is None
        T = np.array(rows[pid]["T_target_source"])
        assert metrics.rotation_error_deg(T, pairs[i].T_target_source) < 0.1
    assert "registered 2 of 3 pairs" in r.stdout


def test_pairs_file_problems_are_usage_errors(tmp_path):
    bad = tmp_path / "pairs.json"
    bad.write_text('{"not": "a list"}')
    r = runner.invoke(app, ["register", "--pairs", str(bad), "--out", str(tmp_path / "o.json")])
    assert r.exit_code == 2 and "pairs.json" in r.stderr
    r = runner.invoke(app, ["register"])
    assert r.exit_code == 2 and "SOURCE and TARGET" in r.stderr


def test_the_summary_warns_when_the_coarse_pose_is_ambiguous():
    from medpnet.commands.register import _summary
    from registration.results import StageResult

    why = "pca-1-1 fits 0.923 against 0.879 at 180 deg from the chosen pose (near-symmetric part?): pass a prior"
    stages = {"coarse": StageResult("coarse", np.eye(4), 0.9, 1.0, True, extra={"ambiguous": why}),
              "fused": StageResult("fused", np.eye(4), 0.99, 0.01, True)}  # fmt: skip
    text = _summary("a -> b", RegistrationResult(np.eye(4), 0.99, 0.01, 1.2, stages))
    assert text.splitlines()[-1] == f"  warning: coarse pose ambiguous: {why}"
    stages["coarse"].extra["ambiguous"] = None
    assert "warning" not in _summary("a -> b", RegistrationResult(np.eye(4), 0.99, 0.01, 1.2, stages))


def test_a_robot_pose_prior_from_pose_files_or_a_prior_file_seeds_the_pair(tmp_path):
    # An inbox part as the scanner cell delivers it: view-<k>.ply in the sensor frame and view-<k>.pose.json with
    # the robot's T_world_tcp and the hand-eye T_tcp_sensor (robot noise 0.25 mm / 0.02 deg).
    from registration.synthetic.config import ScannerConfig, SynthConfig
    from registration.synthetic.dataset import synth_part
    from storage.datasets import write_inbox_part

    sp = synth_part(SynthConfig(parts=1, views=2, seed=5, scanner=ScannerConfig(n_points=8000)), 0)
    d = write_inbox_part(tmp_path / "inbox", "2026-12-14", sp, "cell-1")
    truth = sp.pairs[0].T_target_source  # view 1 onto view 0
    src, tgt = d / "view-1.ply", d / "view-0.ply"
    out = tmp_path / "r.json"
    poses = ("--source-pose", d / "view-1.pose.json", "--target-pose", d / "view-0.pose.json")
    r = _invoke(src, tgt, *poses, "--out", out)
    assert r.exit_code == 0, r.output
    res = RegistrationResult.from_json(json.loads(out.read_text()))
    assert "prior" in [h["name"] for h in res.stages["coarse"].extra["hypotheses"]]
    # The robot pose decides this 8000-point gearbox housing, whose overlap is mostly one face: every fine start ends
    # 0.07-0.15 deg and 0.9-2.8 mm off along it (README, known limits), so the bound is the prior's, not the fine
    # stage's 0.1 deg.
    assert res.stages["coarse"].extra["chosen"] == "prior"
    assert metrics.rotation_error_deg(res.T_target_source, truth) < 0.25
    assert "coarse:" in r.stdout  # the summary says which hypothesis won
    # The same prior as a file (here: that result), and in a pairs file next to a pair whose pose file is missing.
    r = _invoke(src, tgt, "--prior", out, "--out", tmp_path / "r2.json")
    assert r.exit_code == 0, r.output
    pairs = tmp_path / "pairs.json"
    pairs.write_text(json.dumps([
        {"id": "posed", "source": str(src), "target": str(tgt),
         "source_pose": str(d / "view-1.pose.json"), "target_pose": str(d / "view-0.pose.json")},
        {"id": "no-pose", "source": str(src), "target": str(tgt),
         "source_pose": str(d / "view-9.pose.json"), "target_pose": str(d / "view-0.pose.json")},
        {"id": "inline", "source": str(src), "target": str(tgt), "prior": se3.as_list(res.T_target_source)},
        {"id": "not-rigid", "source": str(src), "target": str(tgt), "prior": [[2, 0, 0, 0], [0, 1, 0, 0],
                                                                              [0, 0, 1, 0], [0, 0, 0, 1]]},
    ]))  # fmt: skip
    r = _invoke("--pairs", pairs, "--out", tmp_path / "rows.json", "--quiet")
    rows = {row["id"]: row for row in json.loads((tmp_path / "rows.json").read_text())}
    assert r.exit_code == 1 and "T_target_source" in rows["posed"] and "T_target_source" in rows["inline"]
    assert "not a rigid transform" in rows["not-rigid"]["error"]
    assert "view-9.pose.json" in rows["no-pose"]["error"] and "no such pose file" in rows["no-pose"]["error"]
    # Bad prior input: one line naming the file; half a pose pair is a usage error.
    bad = tmp_path / "bad.json"
    bad.write_text("[[1, 0], [0, 1]]")
    r = _invoke(src, tgt, "--prior", bad)
    assert r.exit_code == 1 and str(bad) in r.stderr and "4x4" in r.stderr and "Traceback" not in r.output
    r = _invoke(src, tgt, "--source-pose", d / "view-1.pose.json")
    assert r.exit_code == 2 and "go together" in r.stderr
