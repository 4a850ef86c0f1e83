"""`medpnet models list|show|promote|register`: the model registry (champion / challenger)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

models_app = typer.Typer(help="The model registry: versions, metadata, the champion.", no_args_is_help=True)

ROOT = typer.Option(None, "--root", help="Registry root [storage.models_root under the workdir].")
CONFIG = typer.Option(None, "--config", "-c", help="YAML settings file.")


def _registry(root: Path | None, config: Path | None):
    from medpnet.settings import load_settings
    from storage.models import ModelRegistry

    if root is None:
        settings = load_settings(config)
        root = settings.storage.resolved(settings.workdir).models_root
    return ModelRegistry(root)


def _fail(e: Exception) -> None:
    typer.echo(f"error: {e}", err=True)
    raise typer.Exit(2)


@models_app.command("list")
def list_models(root: Path = ROOT, config: Path = CONFIG, as_json: bool = typer.Option(False, "--json")):
    """Every model with its versions, the champion marked with *."""
    from storage.models import SHIPPED_WEIGHTS, RegistryError

    reg = _registry(root, config)
    rows = []
    for name in sorted(set(reg.names()) | set(SHIPPED_WEIGHTS)):
        try:
            champ, path = reg.champion(name)
        except RegistryError:
            champ, path = None, None
        for v in reg.versions(name):
            mv = reg.get(name, v)
            rows.append(
                {
                    "name": name,
                    "version": v,
                    "champion": v == champ,
                    "created": mv.metadata.get("created"),
                    "metrics": mv.metadata.get("metrics", {}),
                    "weights": str(mv.weights),
                }
            )
        if champ == "shipped":
            rows.append(
                {
                    "name": name,
                    "version": "shipped",
                    "champion": True,
                    "created": None,
                    "metrics": {},
                    "weights": str(path),
                }
            )
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    if not rows:
        typer.echo(f"no models in {reg.root} and no shipped weights")
    for r in rows:
        metrics = ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in r["metrics"].items())
        typer.echo(
            f"{'*' if r['champion'] else ' '} {r['name']:<10} {r['version']:<8} {r['created'] or '':<21} {metrics}"
        )


@models_app.command("show")
def show(
    name: str = typer.Argument(..., help="Model name, e.g. coarse or fusion."),
    version: str = typer.Argument(None, help="Version (default: the champion)."),
    root: Path = ROOT,
    config: Path = CONFIG,
):
    """One version's metadata as JSON (metrics, training data, created, parent, weights)."""
    from storage.models import SHIPPED_VERSION, RegistryError

    reg = _registry(root, config)
    try:
        if version is None:
            version, path = reg.champion(name)
            if version == SHIPPED_VERSION:
                typer.echo(
                    json.dumps({"name": name, "version": version, "champion": True, "weights": str(path)}, indent=2)
                )
                return
        mv = reg.get(name, version)
    except (RegistryError, ValueError) as e:
        _fail(e)
    typer.echo(json.dumps({**mv.metadata, "champion": mv.champion, "weights": str(mv.weights)}, indent=2))


@models_app.command("promote")
def promote(
    name: str = typer.Argument(..., help="Model name."),
    version: str = typer.Argument(..., help="Version to make the champion, e.g. v3."),
    reason: str = typer.Option("", "--reason", help="Why (kept in history.jsonl)."),
    root: Path = ROOT,
    config: Path = CONFIG,
):
    """Make a version the champion (an atomic swap of champion.json)."""
    from storage.models import RegistryError

    reg = _registry(root, config)
    try:
        previous = reg.champion(name)[0]
    except RegistryError:
        previous = None
    try:
        reg.promote(name, version, reason=reason)
    except (RegistryError, ValueError) as e:
        _fail(e)
    typer.echo(f"{name}: champion {previous} -> {version}")


@models_app.command("register")
def register_version(
    name: str = typer.Argument(..., help="Model name."),
    weights: Path = typer.Argument(..., help="Weights file to copy in."),
    metadata: str = typer.Option("{}", "--metadata", help="JSON object: metrics, training_data, notes."),
    promote_it: bool = typer.Option(False, "--promote", help="Also make it the champion."),
    root: Path = ROOT,
    config: Path = CONFIG,
):
    """Add a weights file as the next version (a challenger until promoted)."""
    reg = _registry(root, config)
    try:
        meta = json.loads(metadata)
        version = reg.register(name, weights, meta)
    except (ValueError, FileNotFoundError) as e:
        _fail(e)
    if promote_it:
        reg.promote(name, version, reason="registered with --promote")
    typer.echo(f"{name}: registered {version}{' (champion)' if promote_it else ''}")


def register(app: typer.Typer) -> None:
    app.add_typer(models_app, name="models")
