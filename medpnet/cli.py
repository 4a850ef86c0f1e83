"""The `medpnet` command line. Each command group lives in medpnet/commands/<name>.py and registers itself.

Heavy imports (torch, open3d, prefect, ray) happen inside the commands, so `medpnet --help` is fast.
"""

from __future__ import annotations

import importlib

import typer

from medpnet import __version__

app = typer.Typer(
    name="medpnet",
    help="High-precision registration of die-cast part scans (MEDPNet), nightly on Prefect + Ray.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# One module per command group; each defines `register(app)`.
COMMAND_MODULES = ["config", "demo"]


def _version(value: bool):
    if value:
        typer.echo(f"medpnet {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", callback=_version, is_eager=True, help="Print the version."),
):
    """High-precision registration of die-cast part scans (MEDPNet), nightly on Prefect + Ray."""


for _name in COMMAND_MODULES:
    importlib.import_module(f"medpnet.commands.{_name}").register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
