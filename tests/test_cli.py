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


def test_demo_options():
    # The demo itself is the nightly flow on embedded defaults; tests/test_flows.py runs that flow for real.
    result = runner.invoke(app, ["demo", "--help"])
    assert result.exit_code == 0 and "--workdir" in result.output
