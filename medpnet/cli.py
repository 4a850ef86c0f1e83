"""The `medpnet` command line. Each command group lives in medpnet/commands/<name>.py and registers itself.

Heavy imports (torch, open3d, prefect, ray) happen inside the commands, so `medpnet --help` is fast.
"""

from __future__ import annotations

import importlib
import importlib.util

import typer

from medpnet import __version__

app = typer.Typer(
    name="medpnet",
    help="High-precision registration of die-cast part scans (MEDPNet), nightly on Prefect + Ray.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)

# One module per command group; each defines `register(app)`. Listed in the order --help shows them.
COMMAND_MODULES = [
    "demo",  # the README's main job
    "register",  # one pair or a pairs file through the whole pipeline
    "synth",  # generated die-cast parts, scans and pairs
    "ingest",  # inbox -> MCAP sensor logs
    "train",  # Efficient DCP and the fusion MLP
    "models",  # the model registry
    "bench",  # benchmarks against the peers, JSON out
    "report",  # benchmark tables and plots
    "serve",  # Prefect deployments
    "config",  # the settings
]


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
    # A group whose module is not written yet is left out; an error inside an existing module still raises.
    if importlib.util.find_spec(f"medpnet.commands.{_name}") is not None:
        importlib.import_module(f"medpnet.commands.{_name}").register(app)


def main() -> None:
    app()


if __name__ == "__main__":
    main()
