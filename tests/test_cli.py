import json
import subprocess
import sys

import yaml
from typer.testing import CliRunner

from medpnet.cli import app
from medpnet.settings import load_settings

runner = CliRunner()


def test_help_lists_commands():
    result = runner.invoke(app, ["--help"])
    assert result.exit_code == 0
    for name in ("config", "demo"):
        assert name in result.output


def test_config_dump_is_loadable_yaml(tmp_path):
    result = runner.invoke(app, ["config", "dump"])
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(result.output)
    assert data["seed"] == 0
    cfg = tmp_path / "cfg.yaml"
    data["seed"] = 7
    cfg.write_text(yaml.safe_dump(data))
    assert load_settings(cfg).seed == 7


def test_env_overrides_file(tmp_path, monkeypatch):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text("seed: 7\n")
    monkeypatch.setenv("MEDPNET_SEED", "11")
    assert load_settings(cfg).seed == 11


def test_console_script_runs():
    out = subprocess.run([sys.executable, "-m", "medpnet.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.startswith("medpnet ")


def test_demo_recovers_ground_truth(tmp_path):
    result = runner.invoke(app, ["demo", "--workdir", str(tmp_path)])
    assert result.exit_code == 0, result.output
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["rotation_error_deg"] < 0.05 and res["gt_point_rmse_mm"] < 0.05
