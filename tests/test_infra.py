"""infra/ files parse and agree with the project's pins and the code's settings (no Docker engine or cluster here)."""

from __future__ import annotations

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
INFRA = ROOT / "infra"


def _pins() -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements.lock").read_text().splitlines():
        name, sep, version = line.strip().partition("==")
        if sep:
            pins[name.lower()] = version
    return pins


def test_compose_has_the_four_roles_on_one_image_with_consistent_ports_and_env():
    compose = yaml.safe_load((INFRA / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"postgres", "prefect-server", "ray-head", "ray-worker", "medpnet-serve"} <= set(services)
    images = {name: s["image"] for name, s in services.items() if name != "postgres"}
    assert len(set(images.values())) == 1, f"one worker image for every role, got {images}"
    image = next(iter(images.values()))
    assert image.endswith(":0.1.0"), "the image tag is the package version"
    assert image.split(":")[1] == re.search(r'version = "([^"]+)"', (ROOT / "pyproject.toml").read_text()).group(1)

    server = services["prefect-server"]
    assert server["command"][:3] == ["prefect", "server", "start"]
    port = server["command"][server["command"].index("--port") + 1]
    assert "4200:4200" in server["ports"]
    db_url = server["environment"]["PREFECT_API_DATABASE_CONNECTION_URL"]
    assert db_url.startswith("postgresql+asyncpg://") and "@postgres:5432/" in db_url
    assert "asyncpg" in _pins(), "the Prefect server on PostgreSQL needs asyncpg in the lock"

    head = services["ray-head"]["command"]
    assert head[:3] == ["ray", "start", "--head"]
    gcs = head[head.index("--port") + 1]
    worker = services["ray-worker"]["command"]
    assert worker[worker.index("--address") + 1] == f"ray-head:{gcs}"

    serve = services["medpnet-serve"]
    env = serve["environment"]
    assert env["PREFECT_API_URL"] == f"http://prefect-server:{port}/api"
    assert env["RAY_ADDRESS"] == f"ray-head:{gcs}"
    assert serve["command"][:2] == ["medpnet", "serve"]
    assert env["PREFECT_SERVER_ANALYTICS_ENABLED"] == "false"
    # Every Ray node and the driver see the data at the same path (the settings' workdir).
    for name in ("ray-head", "ray-worker", "medpnet-serve"):
        assert services[name]["environment"]["MEDPNET_WORKDIR"] == "/data"
        # Ray 2.61's cluster takes a token: one, from the environment compose runs in, on every node and the driver.
        assert services[name]["environment"]["RAY_AUTH_MODE"] == "token"
        assert services[name]["environment"]["RAY_AUTH_TOKEN"].startswith("${RAY_AUTH_TOKEN:?")
        assert any(v.endswith(":/data") for v in services[name]["volumes"])


def test_kuberay_cluster_pins_ray_and_shares_the_image_and_env():
    cluster = yaml.safe_load((INFRA / "kuberay-raycluster.yaml").read_text())
    assert cluster["apiVersion"] == "ray.io/v1" and cluster["kind"] == "RayCluster"
    assert cluster["spec"]["rayVersion"] == _pins()["ray"]
    assert cluster["spec"]["authOptions"] == {"mode": "token", "secretName": "medpnet-ray-token"}
    head = cluster["spec"]["headGroupSpec"]["template"]["spec"]["containers"][0]
    workers = cluster["spec"]["workerGroupSpecs"]
    assert workers and workers[0]["minReplicas"] <= workers[0]["replicas"] <= workers[0]["maxReplicas"]
    worker = workers[0]["template"]["spec"]["containers"][0]
    assert head["image"] == worker["image"] == "medpnet-worker:0.1.0"
    for c in (head, worker):
        env = {e["name"]: e["value"] for e in c["env"]}
        assert env["PREFECT_API_URL"].endswith(":4200/api")
        assert env["MEDPNET_WORKDIR"] == "/data"
        assert any(m["mountPath"] == "/data" for m in c["volumeMounts"])
    # A pair's ICP and NDT run at once: a worker pod holds at least the two CPUs they reserve.
    assert float(worker["resources"]["requests"]["cpu"]) >= 2
    ports = {p["name"]: p["containerPort"] for p in head["ports"]}
    assert ports["client"] == 10001 and ports["gcs"] == 6379


def test_worker_image_uses_the_project_python_and_the_lock():
    text = (INFRA / "Dockerfile.worker").read_text()
    base = re.search(r"^FROM python:(\d+\.\d+)", text, re.M)
    assert base, "the worker image starts from an official python image"
    requires = re.search(r'requires-python = ">=(\d+\.\d+)', (ROOT / "pyproject.toml").read_text()).group(1)
    assert base.group(1) == requires
    assert "-c requirements.lock" in text, "installs with the lock's exact pins (same Ray and Prefect as the driver)"
    assert f"torch=={_pins()['torch']}" in text
    for package in ("registration", "storage", "tasks", "flows", "medpnet"):
        assert f"COPY {package} " in text
