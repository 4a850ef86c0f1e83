"""Where a flow runs: one Prefect API for the driver and every Ray worker, and a Ray task runner.

Embedded default: no server is started by hand. Prefect's ephemeral mode would start a temporary
server in every Ray worker (measured: 21-28 s and +1.6 GB for 8 tasks), so the driver starts one
`SubprocessASGIServer` and exports `PREFECT_API_URL` before Ray starts; workers inherit it.
Scale-out: `PREFECT_API_URL` (or `flows.prefect_api_url`) names a real server, `RAY_ADDRESS`
(or `flows.ray_address`, `--ray-address`) a Ray cluster.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import socket
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from prefect.context import SettingsContext
from prefect_ray import RayTaskRunner as _PrefectRayTaskRunner
from pydantic import PrivateAttr

from flows.config import FlowsConfig

# The server's telemetry call fails without network and logs an error; nothing here needs it.
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def configured_api_url(config: FlowsConfig | None = None) -> str | None:
    """The Prefect API the user configured (settings, then PREFECT_API_URL), or None for embedded."""
    config = config or FlowsConfig()
    return config.prefect_api_url or os.environ.get("PREFECT_API_URL") or None


def drain_prefect_logs() -> None:
    """Flush logs and events queued for the API, so stopping a server loses nothing and logs no errors."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    for worker in (APILogWorker, EventsWorker):
        try:
            worker.drain_all(timeout=10)
        except Exception:  # a worker that never started has nothing to drain
            pass


@contextmanager
def prefect_api(config: FlowsConfig | None = None, database: Path | None = None) -> Iterator[str]:
    """Yield the Prefect API URL to use, starting a local server for the block when none is configured.

    `database`: SQLite file for the local server (default: Prefect's own under PREFECT_HOME).
    """
    import prefect.settings as ps

    url = configured_api_url(config)
    if url:
        with ps.temporary_settings(updates={ps.PREFECT_API_URL: url}), _environ(PREFECT_API_URL=url):
            yield url
        return

    from prefect.server.api.server import SubprocessASGIServer

    updates = {ps.PREFECT_SERVER_ANALYTICS_ENABLED: False}
    if database is not None:
        database.parent.mkdir(parents=True, exist_ok=True)
        updates[ps.PREFECT_SERVER_DATABASE_CONNECTION_URL] = f"sqlite+aiosqlite:///{database.resolve()}"
    with ps.temporary_settings(updates=updates):
        server = SubprocessASGIServer(port=_free_port())
        server.start(timeout=60)
    try:
        with (
            ps.temporary_settings(updates={ps.PREFECT_API_URL: server.api_url}),
            _environ(PREFECT_API_URL=server.api_url),
        ):
            try:
                yield server.api_url
            finally:
                drain_prefect_logs()
    finally:
        server.stop()


@contextmanager
def _environ(**values: str) -> Iterator[None]:
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def ray_address(config: FlowsConfig | None = None, address: str | None = None) -> str | None:
    """The Ray cluster to join: the argument, then settings, then RAY_ADDRESS; None = start a local Ray."""
    config = config or FlowsConfig()
    return address or config.ray_address or os.environ.get("RAY_ADDRESS") or None


def ray_task_runner(config: FlowsConfig | None = None, address: str | None = None, num_cpus: int | None = None):
    """A prefect_ray RayTaskRunner for a local Ray (sized by num_cpus) or an existing cluster."""
    config = config or FlowsConfig()
    address = ray_address(config, address)
    env_vars = {"PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    if os.environ.get("PREFECT_API_URL"):
        # Workers on other nodes do not inherit the driver's environment: hand them the API URL.
        env_vars["PREFECT_API_URL"] = os.environ["PREFECT_API_URL"]
    init_kwargs: dict = {
        "runtime_env": {"env_vars": env_vars},
        "include_dashboard": False,
        "log_to_driver": True,
        "configure_logging": False,
    }
    if address is None:
        cpus = num_cpus or config.ray_num_cpus
        if cpus:
            init_kwargs["num_cpus"] = cpus
    return RayTaskRunner(address=address, init_kwargs=init_kwargs)


class _SerializedOnce(SettingsContext):
    """The run's Prefect settings, serialized once: they do not change while the flow submits its tasks."""

    _serialized: dict = PrivateAttr(default_factory=dict)

    def serialize(self, include_secrets: bool = True) -> dict[str, Any]:
        if include_secrets not in self._serialized:
            self._serialized[include_secrets] = super().serialize(include_secrets=include_secrets)
        return self._serialized[include_secrets]


# Per worker process: each distinct serialized settings, hydrated once.
_HYDRATED: dict[bytes, SettingsContext] = {}


class RayTaskRunner(_PrefectRayTaskRunner):
    """prefect_ray's RayTaskRunner, with Prefect's settings sent once per run and hydrated once per worker.

    Every submission carries the flow's serialized context, and Prefect serializes its whole settings tree
    into it (driver) and validates it back into a Settings model (worker): measured 0.08 s + 0.08 s of CPU
    per task run, most of a bare task's cost and about 1 s per pair of six tasks. The settings are the same
    for every task of a run, so the driver serializes them once and each worker hydrates each distinct
    copy once; everything else (task run, states, events, results) goes through prefect_ray unchanged.
    """

    def submit(self, task, parameters, wait_for=None, dependencies=None):
        current = SettingsContext.get()
        if current is not None and not isinstance(current, _SerializedOnce):
            if getattr(self, "_settings_for", None) is not current:
                self._settings_for = current
                self._settings_once = _SerializedOnce.model_construct(
                    profile=current.profile, settings=current.settings
                )
            token = SettingsContext.__var__.set(self._settings_once)
            try:
                return super().submit(task, parameters, wait_for=wait_for, dependencies=dependencies)
            finally:
                SettingsContext.__var__.reset(token)
        return super().submit(task, parameters, wait_for=wait_for, dependencies=dependencies)

    @staticmethod
    def _run_prefect_task(*upstream_ray_obj_refs, task, task_run_id, context, parameters, wait_for=None,
                          dependencies=None):  # fmt: skip
        run = functools.partial(
            _PrefectRayTaskRunner._run_prefect_task, *upstream_ray_obj_refs, task=task, task_run_id=task_run_id,
            parameters=parameters, wait_for=wait_for, dependencies=dependencies,
        )  # fmt: skip
        serialized = context.get("settings_context")
        if not serialized:
            return run(context=context)
        key = hashlib.sha256(pickle.dumps(serialized)).digest()
        if key not in _HYDRATED:
            _HYDRATED[key] = SettingsContext(**serialized)
        token = SettingsContext.__var__.set(_HYDRATED[key])
        try:
            # An empty settings context: prefect's hydration keeps the one set here instead of building another.
            return run(context={**context, "settings_context": {}})
        finally:
            SettingsContext.__var__.reset(token)


class SettingsRayTaskRunner(RayTaskRunner):
    """A RayTaskRunner that reads the Ray address and worker env from the settings when the flow starts.

    Module-level flows use it, so a served deployment (whose runner re-imports the flow) still gets
    the configured cluster and the current PREFECT_API_URL rather than those seen at import.
    """

    def __enter__(self):
        if not self.address and not self.init_kwargs.get("runtime_env"):
            from medpnet.settings import load_settings

            fresh = ray_task_runner(load_settings(os.environ.get("MEDPNET_CONFIG") or None).flows)
            self.address, self.init_kwargs = fresh.address, fresh.init_kwargs
        return super().__enter__()


def settings_task_runner():
    """The default task runner of the project's flows (see SettingsRayTaskRunner)."""
    return SettingsRayTaskRunner()
