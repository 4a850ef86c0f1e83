"""`medpnet train coarse|fusion`: each model's training command lives in its own module."""

from __future__ import annotations

import importlib
import importlib.util

import typer

train_app = typer.Typer(help="Train the models (Efficient DCP, the fusion MLP).", no_args_is_help=True)

# medpnet/commands/train_coarse.py and train_fusion.py each define register(train_app).
for _name in ("train_coarse", "train_fusion"):
    if importlib.util.find_spec(f"medpnet.commands.{_name}") is not None:
        importlib.import_module(f"medpnet.commands.{_name}").register(train_app)


def register(app: typer.Typer) -> None:
    app.add_typer(train_app, name="train")
