import json
import multiprocessing as mp
import threading

import numpy as np
import pytest

from storage import models as models_mod
from storage.models import SHIPPED_VERSION, ModelRegistry, RegistryError


@pytest.fixture
def shipped(tmp_path):
    d = tmp_path / "shipped"
    d.mkdir()
    (d / "fusion-mlp.pt").write_bytes(b"shipped fusion weights")
    return d


def _weights(tmp_path, name, content):
    p = tmp_path / name
    p.write_bytes(content)
    return p


def test_register_promote_and_fallback(tmp_path, shipped):
    reg = ModelRegistry(tmp_path / "models", shipped_dir=shipped)
    # empty registry: the shipped weights
    assert reg.champion("fusion") == (SHIPPED_VERSION, shipped / "fusion-mlp.pt")
    with pytest.raises(RegistryError, match="coarse.*no champion and no shipped weights"):
        reg.champion("coarse")

    w1 = _weights(tmp_path, "fusion-a.pt", b"weights one")
    (tmp_path / "fusion-a.json").write_text('{"net": "32-64-32"}')  # the trainer's sidecar travels along
    v1 = reg.register("fusion", w1, {"metrics": {"rmse_mm": 0.031}, "training_data": {"pairs": 300, "seed": 7}})
    assert v1 == "v1"
    assert reg.champion("fusion")[0] == SHIPPED_VERSION  # registered is a challenger, not yet the champion
    mv = reg.get("fusion", "v1")
    assert mv.weights.read_bytes() == b"weights one" and (mv.weights.parent / "fusion-a.json").is_file()
    assert mv.metadata["metrics"] == {"rmse_mm": 0.031} and mv.metadata["training_data"]["pairs"] == 300
    assert (
        mv.metadata["parent"] is None
        and mv.metadata["created"].endswith("Z")
        and len(mv.metadata["weights_sha256"]) == 64
    )

    reg.promote("fusion", "v1", reason="first")
    assert reg.champion("fusion") == ("v1", tmp_path / "models" / "fusion" / "v1" / "fusion-a.pt")
    meta2 = {"metrics": {"rmse_mm": np.float32(0.029)}, "version": "fusion-mlp-2026-12-13-abcd"}
    v2 = reg.register("fusion", _weights(tmp_path, "fusion-b.pt", b"weights two"), meta2)
    assert v2 == "v2" and reg.get("fusion", "v2").metadata["parent"] == "v1"
    assert reg.get("fusion", "v2").metadata["model_version"] == "fusion-mlp-2026-12-13-abcd"
    assert reg.get("fusion", "v2").metadata["metrics"]["rmse_mm"] == pytest.approx(0.029)
    assert reg.latest("fusion").version == "v2"
    reg.promote("fusion", "v2")
    assert reg.champion("fusion")[0] == "v2" and reg.get("fusion", "v2").champion
    reg.promote("fusion", "v1", reason="rollback")
    assert [h["version"] for h in reg.history("fusion")] == ["v1", "v2", "v1"]
    assert reg.history("fusion")[-1]["previous"] == "v2"
    assert reg.names() == ["fusion"] and reg.versions("fusion") == ["v1", "v2"]
    with pytest.raises(RegistryError, match="no version 'v9'.*v1, v2"):
        reg.promote("fusion", "v9")
    with pytest.raises(ValueError, match="model name"):
        reg.register("../evil", w1)
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        reg.register("fusion", tmp_path / "nope.pt")


def test_failed_promotion_keeps_the_old_champion(tmp_path, shipped, monkeypatch):
    reg = ModelRegistry(tmp_path / "models", shipped_dir=shipped)
    for i in range(2):
        reg.register("fusion", _weights(tmp_path, f"w{i}.pt", bytes([i]) * 10))
    reg.promote("fusion", "v1")

    def boom(fd):
        raise OSError("disk full")

    monkeypatch.setattr(models_mod.os, "fsync", boom)  # dies after writing the temp file, before the rename
    with pytest.raises(OSError, match="disk full"):
        reg.promote("fusion", "v2")
    monkeypatch.undo()
    assert reg.champion("fusion")[0] == "v1"
    assert sorted(p.name for p in (tmp_path / "models" / "fusion").iterdir()) == [
        "champion.json",
        "history.jsonl",
        "v1",
        "v2",
    ]


def test_readers_never_see_a_half_promotion(tmp_path, shipped):
    reg = ModelRegistry(tmp_path / "models", shipped_dir=shipped)
    for i in range(3):
        reg.register("coarse", _weights(tmp_path, f"c{i}.pt", bytes([i]) * 100))
    reg.promote("coarse", "v1")
    seen, errors, stop = set(), [], threading.Event()

    def reader():
        r = ModelRegistry(tmp_path / "models", shipped_dir=shipped)
        while not stop.is_set():
            try:
                version, path = r.champion("coarse")
                assert path.is_file()
                seen.add(version)
            except Exception as e:  # a torn champion.json would land here
                errors.append(repr(e))

    threads = [threading.Thread(target=reader) for _ in range(2)]
    for t in threads:
        t.start()
    for i in range(60):
        reg.promote("coarse", f"v{1 + i % 3}")
    stop.set()
    for t in threads:
        t.join()
    assert errors == [] and seen <= {"v1", "v2", "v3"} and len(seen) >= 2


def _register_many(root: str, shipped: str, wid: int, n: int, out) -> None:
    from pathlib import Path

    reg = ModelRegistry(root, shipped_dir=shipped)
    got = []
    for i in range(n):
        w = Path(root).parent / f"w-{wid}-{i}.pt"
        w.write_bytes(f"{wid}-{i}".encode())
        got.append((reg.register("fusion", w, {"worker": wid, "i": i}), wid, i))
    out.put(got)


def test_concurrent_registration_gives_distinct_versions(tmp_path, shipped):
    ctx = mp.get_context("fork")
    out = ctx.Queue()
    procs = [
        ctx.Process(target=_register_many, args=(str(tmp_path / "models"), str(shipped), w, 8, out)) for w in range(3)
    ]
    for p in procs:
        p.start()
    got = [g for _ in procs for g in out.get(timeout=60)]
    for p in procs:
        p.join()
        assert p.exitcode == 0
    reg = ModelRegistry(tmp_path / "models", shipped_dir=shipped)
    assert sorted(v for v, _, _ in got) == sorted(reg.versions("fusion")) and len(reg.versions("fusion")) == 24
    for version, wid, i in got:  # each version holds exactly the weights its writer registered
        mv = reg.get("fusion", version)
        assert (mv.metadata["worker"], mv.metadata["i"]) == (wid, i)
        assert mv.weights.read_bytes() == f"{wid}-{i}".encode()
    assert not [p for p in (tmp_path / "models" / "fusion").iterdir() if p.name.startswith(".")]


def test_models_command(tmp_path, shipped, monkeypatch):
    from typer.testing import CliRunner

    from medpnet.cli import app

    monkeypatch.setattr(models_mod, "SHIPPED_DIR", shipped)
    root = str(tmp_path / "models")
    run = CliRunner()
    w = _weights(tmp_path, "f.pt", b"abc")
    res = run.invoke(
        app, ["models", "register", "fusion", str(w), "--metadata", '{"metrics": {"rmse_mm": 0.03}}', "--root", root]
    )
    assert res.exit_code == 0 and "registered v1" in res.output
    res = run.invoke(app, ["models", "promote", "fusion", "v1", "--root", root])
    assert res.exit_code == 0 and "champion shipped -> v1" in res.output
    res = run.invoke(app, ["models", "list", "--root", root, "--json"])
    rows = json.loads(res.output)
    assert {(r["name"], r["version"], r["champion"]) for r in rows} >= {("fusion", "v1", True)}
    res = run.invoke(app, ["models", "show", "fusion", "--root", root])
    assert json.loads(res.output)["version"] == "v1" and json.loads(res.output)["metrics"] == {"rmse_mm": 0.03}
    res = run.invoke(app, ["models", "promote", "fusion", "v7", "--root", root])
    assert res.exit_code == 2 and "no version 'v7'" in res.output


def test_the_registry_falls_back_to_the_files_registration_loads_by_default():
    # Two places name the shipped weights; a new version must change both, or the registry serves the old one.
    from registration.coarse.model import shipped_weights_path
    from registration.fusion import DEFAULT_MODEL
    from storage.models import SHIPPED_DIR, SHIPPED_WEIGHTS

    assert (SHIPPED_DIR / SHIPPED_WEIGHTS["coarse"]).resolve() == shipped_weights_path().resolve()
    assert (SHIPPED_DIR / SHIPPED_WEIGHTS["fusion"]).resolve() == DEFAULT_MODEL.resolve()
    assert shipped_weights_path().is_file() and DEFAULT_MODEL.is_file()
