"""`medpnet serve`: serve the deployments (nightly, backfill, retrain-fusion, retrain-coarse) on the Prefect API."""

from __future__ import annotations

import os
from pathlib import Path

import typer


def serve(
    workdir: Path = typer.Option(None, "--workdir", help="Data folder the served runs use (default: the settings')."),
    config: Path = typer.Option(None, "--config", "-c", help="YAML settings file (also read by the served runs)."),
    ray_address: str = typer.Option(
        None, "--ray-address", help="Ray cluster for the flows' tasks (default: RAY_ADDRESS, else a local Ray per run)."
    ),
    api_url: str = typer.Option(None, "--api-url", help="Prefect API (default: PREFECT_API_URL or the settings')."),
    limit: int = typer.Option(None, "--limit", help="At most this many flow runs at once."),
):
    """Serve the deployments until Ctrl-C; a restart does not pause their schedules."""
    from flows.deployments import serve_deployments
    from flows.runtime import configured_api_url
    from medpnet.settings import load_settings

    if config is not None:
        os.environ["MEDPNET_CONFIG"] = str(config.resolve())  # the served runs load the same file
    settings = load_settings(config)
    flows_config = settings.flows
    if ray_address:
        os.environ["RAY_ADDRESS"] = ray_address  # read by each run's Ray task runner
    url = api_url or configured_api_url(flows_config)
    if not url:
        raise typer.BadParameter(
            "no Prefect API: set PREFECT_API_URL (e.g. http://127.0.0.1:4200/api after `prefect server start`)"
            " or pass --api-url; serving needs a server that outlives this process",
            param_hint="--api-url",
        )
    os.environ["PREFECT_API_URL"] = url
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    import prefect.settings as ps

    with ps.temporary_settings(updates={ps.PREFECT_API_URL: url}):
        data = (workdir or settings.workdir).resolve()
        typer.echo(f"serving nightly, backfill, retrain-fusion, retrain-coarse against {url} (data: {data})")
        serve_deployments(flows_config, workdir=str(data), limit=limit)


def register(app: typer.Typer) -> None:
    app.command("serve")(serve)
