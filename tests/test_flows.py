"""The flows on a real Prefect server and a real two-node Ray cluster, both on loopback (one of each per module).

Order matters and is fixed by the file: the served backfill (schema, catalog, archive, a corrupt scan), then pairs
discovered from sensor logs (a corrupt log), then the served retraining deployments, then the flow killed mid-run
and rerun, then the Ray worker node killed mid-batch (which leaves the cluster one node short).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from datetime import date
from pathlib import Path

import httpx
import numpy as np
import pytest
import yaml

from flows.reprocess import ReprocessWindow

BIN = Path(sys.executable).parent
ROOT = Path(__file__).resolve().parents[1]
DAY = date(2026, 12, 1)
pytestmark = pytest.mark.slow


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait(pred, timeout: float, what: str, every: float = 0.5):
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        out = pred()
        if out:
            return out
        time.sleep(every)
    raise TimeoutError(f"{what}: not after {timeout:.0f} s")


def _stop(proc: subprocess.Popen, grace: float = 20.0) -> None:
    # Each helper process leads its own process group: end the group (its children with it), by id.
    if proc.poll() is not None:
        return
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(10)


class Stack:
    """A `prefect server start` and a two-node Ray cluster (head + one worker node), all on 127.0.0.1."""

    def __init__(self, root: Path):
        self.root = root
        self.procs: list[subprocess.Popen] = []
        self.api_url = ""
        self.ray_address = ""
        self.worker: subprocess.Popen | None = None
        # Ray 2.61 starts a head only with a token (its default auth mode here is token): one for the whole cluster,
        # as a deployment has, handed to every node and driver. Without it `ray start --head` aborts on a machine
        # that has no ~/.ray/auth_token yet (a fresh CI machine).
        self.ray_token = secrets.token_hex(32)

    def env(self, **extra) -> dict:
        env = dict(os.environ)
        env.update(
            PREFECT_API_URL=self.api_url,
            PREFECT_SERVER_ANALYTICS_ENABLED="false",
            RAY_ADDRESS=self.ray_address,
            RAY_AUTH_MODE="token",
            RAY_AUTH_TOKEN=self.ray_token,
            MEDPNET_WORKDIR=str(self.root / "work"),
            PYTHONUNBUFFERED="1",
        )
        env.update(extra)
        return env

    def spawn(self, args: list[str], log: str, **env) -> subprocess.Popen:
        out = open(self.root / log, "ab")
        proc = subprocess.Popen(
            args, stdout=out, stderr=subprocess.STDOUT, env=self.env(**env), start_new_session=True, cwd=self.root
        )
        self.procs.append(proc)
        return proc

    def start(self) -> None:
        port = _free_port()
        self.api_url = f"http://127.0.0.1:{port}/api"
        home = self.root / "prefect-home"
        self.spawn(
            [str(BIN / "prefect"), "server", "start", "--host", "127.0.0.1", "--port", str(port)],
            "prefect-server.log",
            PREFECT_HOME=str(home),
            PREFECT_API_URL="",
        )
        gcs = _free_port()
        self.ray_address = f"127.0.0.1:{gcs}"
        ray = str(BIN / "ray")
        common = ["--node-ip-address", "127.0.0.1", "--num-cpus", "1", "--disable-usage-stats", "--block"]
        self.spawn(
            [ray, "start", "--head", "--port", str(gcs), "--include-dashboard", "false"]
            + ["--temp-dir", str(self.root / "ray")]
            + common,
            "ray-head.log",
        )
        _wait(self._healthy, 120, "prefect server health")
        _wait(lambda: self._ray_nodes() >= 1, 120, "ray head")
        self.worker = self.spawn([ray, "start", "--address", self.ray_address] + common, "ray-worker.log")
        _wait(lambda: self._ray_nodes() >= 2, 120, "ray worker node")

    def _healthy(self) -> bool:
        try:
            return httpx.get(f"{self.api_url}/health", timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    def _ray_nodes(self) -> int:
        import ray

        if not ray.is_initialized():
            try:
                # This test process joins as a driver: the node-kill test runs its flow from here.
                ray.init(address=self.ray_address, log_to_driver=False, configure_logging=False)
            except Exception:  # the head's GCS is not up yet
                return 0
        return sum(n["Alive"] for n in ray.nodes())

    def kill_worker_node(self) -> None:
        os.killpg(self.worker.pid, signal.SIGKILL)

    def stop(self) -> None:
        import ray

        ray.shutdown()
        for proc in reversed(self.procs):
            _stop(proc)


@pytest.fixture(scope="module")
def stack():
    # Not under pytest's basetemp: another pytest session on the machine prunes old basetemps while this runs.
    root = Path(tempfile.mkdtemp(prefix="medpnet-flows-test-"))
    # Every process of the module reads one frozen pipeline config: the catalog key includes its fingerprint.
    from registration.pipeline import PipelineConfig

    config = root / "medpnet.yaml"
    config.write_text(yaml.safe_dump({"pipeline": PipelineConfig().model_dump(mode="json")}))
    os.environ["MEDPNET_CONFIG"] = str(config)
    s = Stack(root)
    _seed_models(s.root / "work" / "models")
    # This process joins the cluster as a driver too: it needs the cluster's token.
    saved = {k: os.environ.get(k) for k in ("RAY_AUTH_MODE", "RAY_AUTH_TOKEN")}
    os.environ.update(RAY_AUTH_MODE="token", RAY_AUTH_TOKEN=s.ray_token)
    try:
        s.start()
        yield s
    finally:
        s.stop()
        os.environ.pop("MEDPNET_CONFIG", None)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        shutil.rmtree(root, ignore_errors=True)


def _write_day(inbox: Path, day: date, parts: int, seed: int, points: int = 8000) -> list[str]:
    """A production day of `parts` parts, two views each, in the inbox layout; returns the part serials."""
    from storage.datasets import write_inbox_day

    return write_inbox_day(inbox, day, parts, 2, seed, points)


def _seed_models(models_root: Path) -> None:
    """Stand-in champions for a checkout whose trained weights are not shipped yet (the prior still verifies)."""
    from registration.coarse.model import EfficientDCP, NetConfig, save_coarse_model
    from registration.fusion import FEATURE_NAMES, FusionMLP, FusionModel
    from storage.models import ModelRegistry, RegistryError

    registry = ModelRegistry(models_root)
    tmp = models_root.parent / "standin"
    for name in ("coarse", "fusion"):
        try:
            registry.champion(name)
            continue
        except RegistryError:
            pass
        if name == "coarse":
            path = tmp / "edcp-standin.pt"
            save_coarse_model(path, EfficientDCP(NetConfig(emb_dims=64, ff_dims=64, edge_dims=(16, 16, 32, 64))), {})
        else:
            path = FusionModel(
                FusionMLP(len(FEATURE_NAMES), [32, 64, 32]), {"version": "standin", "hidden": [32, 64, 32]}
            ).save(tmp / "fusion-standin.pt")
        registry.promote(name, registry.register(name, path, {"note": "test stand-in"}))


def _catalog(stack: Stack):
    from storage.catalog import Catalog

    return Catalog(stack.root / "work" / "catalog.sqlite")


def _rows(stack: Stack, day: date):
    return _catalog(stack).query(date_from=day, date_to=day)


@pytest.fixture(scope="module")
def api(stack):
    import prefect.settings as ps

    with ps.temporary_settings(updates={ps.PREFECT_API_URL: stack.api_url}):
        os.environ["PREFECT_API_URL"] = stack.api_url
        try:
            yield stack.api_url
        finally:
            os.environ.pop("PREFECT_API_URL", None)


def _deployment(api_url: str, name: str) -> dict | None:
    r = httpx.get(f"{api_url}/deployments/name/{name}", timeout=10)
    return r.json() if r.status_code == 200 else None


def test_served_backfill_form_run_through_the_api_lands_in_catalog_and_archive(stack, api):
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    from prefect.deployments import run_deployment

    from flows.reprocess import ARTIFACT_KEY
    from storage.mcap_archive import read_result_archive

    work = stack.root / "work"
    serials = _write_day(work / "inbox", DAY, parts=3, seed=11)
    bad = work / "inbox" / DAY.isoformat() / serials[2] / "view-1.ply"
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size // 2])  # a scan cut off mid-transfer

    serve = stack.spawn([str(BIN / "medpnet"), "serve", "--workdir", str(work)], "serve.log")
    names = ("reprocess/nightly", "reprocess/backfill", "train-fusion/retrain-fusion", "train-coarse/retrain-coarse")
    deps = _wait(lambda: all(_deployment(api, n) for n in names) and {n: _deployment(api, n) for n in names}, 180,
                 "the four served deployments", every=2)  # fmt: skip
    backfill = deps["reprocess/backfill"]

    # The custom-run form, as the UI reads it: the window's fields with types, defaults and descriptions.
    schema = backfill["parameter_openapi_schema"]
    ref = schema["properties"]["window"]
    name = (ref.get("$ref") or ref["allOf"][0]["$ref"]).rsplit("/", 1)[-1]
    fields = schema["definitions"][name]["properties"]
    assert set(fields) == {"date_from", "date_to", "part_serials", "families", "force"}
    assert all(f.get("description") for f in fields.values())
    assert {"type": "string", "format": "date"} in fields["date_from"]["anyOf"] and fields["date_from"][
        "default"
    ] is None
    assert fields["part_serials"]["type"] == "array" and fields["part_serials"]["items"]["type"] == "string"
    assert fields["force"]["type"] == "boolean" and fields["force"]["default"] is False
    assert backfill["schedules"] == []
    nightly = _deployment(api, "reprocess/nightly")
    assert [s["schedule"]["cron"] for s in nightly["schedules"]] == ["0 2 * * *"] and not nightly["paused"]
    assert _deployment(api, "train-fusion/retrain-fusion")["schedules"]
    assert _deployment(api, "train-coarse/retrain-coarse")["schedules"]

    window = ReprocessWindow(date_from=DAY, date_to=DAY).model_dump(mode="json")
    run = run_deployment("reprocess/backfill", parameters={"window": window}, timeout=600)
    assert run.state.is_completed(), (run.state, (stack.root / "serve.log").read_text()[-6000:])

    rows = {r.pair_id: r for r in _rows(stack, DAY)}
    assert len(rows) == 3 and all(r.status in ("done", "failed") for r in rows.values())
    corrupt = next(r for r in rows.values() if r.part_serial == serials[2])
    assert corrupt.status == "failed" and str(bad) in corrupt.error and "truncated" in corrupt.error
    # Only the corrupt scan's pair fails for its input; the others ran (an alignment the pipeline rejects
    # would be a failure of the method, reported with the fused stage's reason, never a load error).
    others = [r for r in rows.values() if r is not corrupt]
    assert all(r.status == "done" or r.error.startswith("fuse: ") for r in others)
    done = [r for r in others if r.status == "done"]
    assert done, [(r.pair_id, r.error) for r in others]
    for r in done:
        result, _, _, _, attachments = read_result_archive(r.archive_path)
        assert result.stages.keys() >= {"coarse", "icp", "ndt", "fused"}
        # The pair's preview: next to the archive and inside it, the same PNG.
        png = Path(r.metrics["preview_path"]).read_bytes()
        assert png.startswith(b"\x89PNG") and attachments["preview.png"] == png
        assert result.T_target_source == pytest.approx(np.array(r.metrics["T_target_source"]), abs=1e-12)
        assert r.metrics["rotation_error_deg"] < 2.0 and r.metrics["translation_error_mm"] < 5.0
    with get_client(sync_client=True) as client:
        art = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=[ARTIFACT_KEY])))
    text = "\n".join(a.data for a in art)
    assert corrupt.pair_id in text and "truncated" in text
    assert "## Previews" in text and done[0].metrics["preview_path"] in text

    _stop(serve)  # SIGTERM, as a restart does: the schedules must stay active
    assert not _deployment(api, "reprocess/nightly")["paused"]


def test_sensor_logs_in_the_window_run_through_the_flow(stack, api):
    """Scans that reach the archive as sensor logs only (a cell's inbox ingested, then cleaned) are discovered by
    the date window and registered; a corrupt log fails only its own pair."""
    from flows.reprocess import reprocess
    from storage.mcap_archive import read_result_archive
    from storage.mcap_ingest import ingest, sensor_log_path

    day = date(2026, 12, 4)
    work = stack.root / "work"
    cell = stack.root / "cell-inbox"
    serials = _write_day(cell, day, parts=3, seed=44)
    report = ingest(cell, work / "archive")  # the real writer: per-view points and robot poses
    assert len(report.written) == 3 and not report.failed, report
    shutil.rmtree(cell)
    bad = sensor_log_path(work / "archive", day, serials[2])
    bad.write_bytes(bad.read_bytes()[: bad.stat().st_size * 2 // 3])  # a log cut off mid-copy

    summary = reprocess(window=ReprocessWindow(date_from=day), workdir=str(work))
    rows = {r.pair_id: r for r in _rows(stack, day)}
    assert sorted(rows) == sorted(f"{day}/{s}/0-1" for s in serials)
    corrupt = rows[f"{day}/{serials[2]}/0-1"]
    assert corrupt.status == "failed" and str(bad) in corrupt.error and "truncated" in corrupt.error, corrupt.error
    others = [r for r in rows.values() if r is not corrupt]
    assert all(r.status == "done" or r.error.startswith("fuse: ") for r in others), [r.error for r in others]
    done = [r for r in others if r.status == "done"]
    assert done and summary["done"] == len(done) and summary["failed"] == 3 - len(done)
    assert corrupt.pair_id in summary["failures"]
    for r in done:
        result, _, _, _, _ = read_result_archive(r.archive_path)
        assert result.stages.keys() >= {"coarse", "icp", "ndt", "fused"}
        assert Path(r.archive_path).is_relative_to(work / "archive" / "results" / day.isoformat())
        assert r.metrics["rotation_error_deg"] < 2.0 and r.metrics["translation_error_mm"] < 5.0

    # The next night's run of the same window skips what is done (same keys), and retries only the failure.
    again = reprocess(window=ReprocessWindow(date_from=day), workdir=str(work))
    assert again["skipped"] == len(done) and again["done"] == 0 and corrupt.pair_id in again["failures"]


def test_served_retraining_deployments_register_a_challenger_and_promote_only_a_better_one(stack, api):
    """The two scheduled retrainings, run as the UI's "Run" button runs them (a served deployment, tiny budgets):
    each trains on the Ray cluster, registers a challenger with its held-out scores beside the champion's on the same
    data, and promotes it only if it scores lower."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey
    from prefect.deployments import run_deployment

    from flows import train_coarse, train_fusion
    from registration.coarse.model import load_coarse_model
    from registration.fusion import load_fusion_model
    from storage.models import ModelRegistry

    work = stack.root / "work"
    registry = ModelRegistry(work / "models")
    before = {name: (registry.versions(name), registry.champion(name)[0]) for name in ("coarse", "fusion")}
    serve = stack.spawn([str(BIN / "medpnet"), "serve", "--workdir", str(work)], "serve-retrain.log")
    try:
        names = ("train-coarse/retrain-coarse", "train-fusion/retrain-fusion")
        _wait(lambda: all(_deployment(api, n) for n in names), 180, "the served retraining deployments", every=2)
        runs = {
            "coarse": run_deployment(
                "train-coarse/retrain-coarse",
                parameters={"minutes": 0.5, "steps": 10, "train_pairs": 4, "seed": 101},
                timeout=600,
            ),
            "fusion": run_deployment(
                "train-fusion/retrain-fusion",
                parameters={"n_triples": 6, "held_out": 3, "points_per_view": [2000, 4000]},
                timeout=600,
            ),
        }
    finally:
        _stop(serve)
    log = (stack.root / "serve-retrain.log").read_text()[-6000:]
    for name, score, load in (
        ("coarse", lambda m: m["held_out"], load_coarse_model),
        ("fusion", lambda m: m["held_out_vs_champion"], load_fusion_model),
    ):
        assert runs[name].state.is_completed(), (name, runs[name].state, log)
        versions, champion_before = before[name]
        assert len(registry.versions(name)) == len(versions) + 1, (name, registry.versions(name), versions)
        challenger = registry.latest(name)
        load(challenger.weights)  # the registered file loads (weights_only) as the pipeline would load it
        scores = score(challenger.metadata)
        key = "mean_rot_err_deg" if name == "coarse" else "held_out_loss"
        better = scores["challenger"][key] < scores["champion"][key]
        assert challenger.metadata["parent"] == champion_before
        assert registry.champion(name)[0] == (challenger.version if better else champion_before), (name, scores)
    with get_client(sync_client=True) as client:
        keys = [train_coarse.ARTIFACT_KEY, train_fusion.ARTIFACT_KEY]
        art = client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))
    text = "\n".join(a.data for a in art)
    assert "# Coarse retraining: " in text and "# Fusion retraining: " in text and "Promoted: **" in text


def test_flow_killed_mid_run_reruns_only_the_rest(stack, api):
    day = date(2026, 12, 2)
    work = stack.root / "work"
    _write_day(work / "inbox", day, parts=3, seed=22)
    code = (
        "import json, sys; from datetime import date; from flows.reprocess import reprocess, ReprocessWindow;"
        f"s = reprocess(window=ReprocessWindow(date_from=date.fromisoformat('{day}')), workdir=sys.argv[1]);"
        "open(sys.argv[2], 'w').write(json.dumps(s))"
    )
    # Both drivers import one frozen copy of the code: in a checkout that changes under the test, a config
    # default edited between the two runs would change the key (as it should) and redo every pair.
    src = str(stack.root / "src")
    for package in ("registration", "storage", "tasks", "flows", "medpnet"):
        shutil.copytree(ROOT / package, Path(src) / package, ignore=shutil.ignore_patterns("__pycache__"))
    proc = stack.spawn([str(BIN / "python"), "-c", code, str(work), os.devnull], "killed-flow.log", PYTHONPATH=src)
    _wait(lambda: any(r.status == "done" for r in _rows(stack, day)), 400, "a first pair done", every=1)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(10)
    before = {r.pair_id: (r.updated_at, Path(r.archive_path).stat().st_mtime_ns) for r in _rows(stack, day)
              if r.status == "done"}  # fmt: skip
    assert 1 <= len(before) < 3, before

    # The rerun is a fresh process too, as after a real crash, importing the same code as the killed run.
    rerun = stack.spawn(
        [str(BIN / "python"), "-c", code, str(work), str(stack.root / "rerun.json")], "rerun.log", PYTHONPATH=src
    )
    assert rerun.wait(600) == 0, (stack.root / "rerun.log").read_text()[-3000:]
    summary = json.loads((stack.root / "rerun.json").read_text())
    keys = [
        (r.pair_id, r.status, r.key.config_fingerprint, r.key.model_versions, r.key.source_hash[:8])
        for r in _rows(stack, day)
    ]
    assert len(keys) == 3, f"one catalog row per pair (the rerun uses the same keys): {keys}"
    rows = {r.pair_id: r for r in _rows(stack, day)}
    assert len(rows) == 3 and all(r.status == "done" for r in rows.values()), [
        (r.pair_id, r.error) for r in rows.values()
    ]
    assert summary["skipped"] == len(before) and summary["done"] == 3 - len(before)
    for pair_id, (updated, mtime) in before.items():
        assert rows[pair_id].updated_at == updated and Path(rows[pair_id].archive_path).stat().st_mtime_ns == mtime


def test_worker_node_killed_mid_batch_every_pair_done_once(stack, api):
    from flows.reprocess import reprocess

    day = date(2026, 12, 3)
    work = stack.root / "work"
    _write_day(work / "inbox", day, parts=3, seed=33)
    killed = {}

    def killer():
        _wait(lambda: any(r.status == "done" for r in _rows(stack, day)), 400, "a first pair done", every=0.5)
        killed["done_at_kill"] = sum(r.status == "done" for r in _rows(stack, day))
        stack.kill_worker_node()

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    summary = reprocess(window=ReprocessWindow(date_from=day), workdir=str(work))
    thread.join(5)
    assert killed and killed["done_at_kill"] < 3, killed
    rows = _rows(stack, day)
    assert len(rows) == 3 and all(r.status == "done" for r in rows), [(r.pair_id, r.status, r.error) for r in rows]
    assert all(r.attempts == 1 for r in rows), "a lost pair is resubmitted under its claim, not claimed again"
    archives = sorted((work / "archive" / "results" / day.isoformat()).rglob("*.mcap"))
    assert len(archives) == 3 and sorted(r.archive_path for r in rows) == [str(p) for p in archives]
    assert summary["done"] == 3 and summary["failed"] == 0
    print(json.dumps({"killed": killed, "resubmitted": summary.get("resubmitted")}))


def test_ambiguous_coarse_poses_are_listed_for_review_in_the_run_summary():
    # A registered pair whose coarse pose was not unique is done, but the artifact tells the engineer to look.
    from flows.reprocess import summarise, summary_markdown
    from registration.results import RegistrationResult, StageResult
    from tasks.pairs import PairData
    from tasks.stages import pair_metrics

    why = "ransac+flip_mid fits 0.921 against 0.929 at 180 deg from the chosen pose (near-symmetric part?)"
    stages = {
        "coarse": StageResult("coarse", np.eye(4), 0.93, 1.0, True, extra={"ambiguous": why}),
        "fused": StageResult("fused", np.eye(4), 0.99, 0.01, True),
    }
    result = RegistrationResult(np.eye(4), 0.99, 0.01, 1.5, stages)
    pair = PairData(None, np.zeros((3, 3)), np.zeros((3, 3)), None, None)
    flagged = pair_metrics(pair, result)
    assert flagged["coarse_ambiguous"] == why
    stages["coarse"].extra["ambiguous"] = None
    assert "coarse_ambiguous" not in pair_metrics(pair, result)
    outcomes = {"2026-12-01/S1/0-1": ("done", flagged), "2026-12-01/S1/1-2": ("done", pair_metrics(pair, result))}
    s = summarise((date(2026, 12, 1), date(2026, 12, 1)), list(outcomes), [], outcomes, 3.0)
    assert s["done"] == 2 and s["needs_review"] == {"2026-12-01/S1/0-1": f"coarse pose ambiguous: {why}"}
    md = summary_markdown(s)
    assert "to review" in md and "2026-12-01/S1/0-1" in md and "1-2 |" not in md
