"""`medpnet config dump|fingerprint`."""

from __future__ import annotations

from pathlib import Path

import typer

config_app = typer.Typer(help="Show the configuration.", no_args_is_help=True)


@config_app.command("dump")
def dump(
    config: Path = typer.Option(None, "--config", "-c", help="YAML file to merge over the defaults."),
):
    """Print the effective config as YAML (defaults, then --config, then MEDPNET_* env)."""
    from medpnet.settings import dump_yaml, load_settings

    typer.echo(dump_yaml(load_settings(config)), nl=False)


def register(app: typer.Typer) -> None:
    app.add_typer(config_app, name="config")
