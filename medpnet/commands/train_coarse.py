"""`medpnet train coarse`: train Efficient DCP (or DCP-v2 with --attention dot) and write the weights."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import typer


def train_coarse(
    out: Path = typer.Option(Path("registration/weights"), "--out", help="Folder for <name>.pt and <name>.json."),
    minutes: float = typer.Option(60.0, help="Wall-clock budget; the lr schedule ends with it."),
    steps: int = typer.Option(6000, help="Optimiser steps at most."),
    attention: str = typer.Option("efficient", help="efficient (Efficient DCP) or dot (DCP-v2)."),
    name: str = typer.Option(None, help="Weights file stem (default edcp-v2, or dcpv2-v2 for dot)."),
    n_points: int = typer.Option(384, help="Points per cloud in training."),
    sampling: str = typer.Option("random", help="random or fps: how the points are drawn; inference follows it."),
    batch_size: int = typer.Option(4, help="Pairs per step."),
    train_pairs: int = typer.Option(1000, min=1, help="Generated base pairs (train split), re-posed every step."),
    val_pairs: int = typer.Option(40, min=1, help="Generated pairs (val split) the best checkpoint is chosen on."),
    seed: int = typer.Option(0, help="Seed for data, init and sampling."),
    init: Path = typer.Option(None, "--init", help="Fine-tune: start from these weights (its network config)."),
    lr: float = typer.Option(1e-3, help="Peak learning rate (cosine to lr-min over the budget)."),
    lr_min: float = typer.Option(2e-5, help="Final learning rate."),
    train_head: str = typer.Option(
        "dcp", "--train-head", help="Head the loss goes through: dcp (DCP's) or robust (the inference head)."
    ),
    family_weight: list[str] = typer.Option(
        None, "--family-weight", help="FAMILY=W: that part family's relative weight in the train pool (others 1)."
    ),
    hard_fraction: float = typer.Option(
        0.0,
        "--hard-fraction",
        min=0.0,
        max=1.0,
        help="Share of each batch drawn by each pool pair's last rotation error (hard-example mining); 0 = uniform.",
    ),
    shape_radii: str = typer.Option(
        None,
        "--shape-radii",
        help="R1,R2,...: also feed each point's local shape in the dense scan at these radii (fractions of the "
        "part's extent) to the network; a fine-tune from an xyz network starts as it (new inputs at zero).",
    ),
    threads: int = typer.Option(0, help="torch threads (0 = torch's default)."),
    work_dir: Path = typer.Option(Path("out/train-coarse"), help="Checkpoints and the cached pools (resumable)."),
    log_file: Path = typer.Option(None, help="Also append JSON lines of progress here."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Train the coarse network on generated die-cast pairs (table 1 protocol); resumes from its checkpoint."""
    from medpnet.progress import bar
    from registration.coarse.model import HeadConfig
    from registration.coarse.train import DataConfig, TrainConfig, train

    if attention not in ("efficient", "dot"):
        raise typer.BadParameter(f"--attention must be efficient or dot, got {attention!r}")
    if sampling not in ("random", "fps"):
        raise typer.BadParameter(f"--sampling must be random or fps, got {sampling!r}")
    if train_head not in ("dcp", "robust"):
        raise typer.BadParameter(f"--train-head must be dcp or robust, got {train_head!r}")
    try:
        radii = tuple(float(r) for r in shape_radii.split(",")) if shape_radii else ()
    except ValueError:
        raise typer.BadParameter(f"--shape-radii takes R1,R2,... (numbers), got {shape_radii!r}") from None
    if any(not 0 < r <= 1 for r in radii):
        raise typer.BadParameter(f"--shape-radii: each is a fraction of the part's extent in (0, 1], got {radii}")
    weights = {}
    for item in family_weight or []:
        fam, _, w = item.partition("=")
        try:
            weights[fam] = float(w)
        except ValueError:
            raise typer.BadParameter(f"--family-weight takes FAMILY=W, got {item!r}") from None
    try:
        data = DataConfig(family_weights=weights or None)
    except ValueError as e:  # pydantic's ValidationError: say it as the option's error, not a traceback
        raise typer.BadParameter(str(e.errors()[0]["msg"]), param_hint="--family-weight") from None
    cfg = TrainConfig(
        data=data,
        net=TrainConfig().net.model_copy(update={"attention": attention, "shape_radii": radii}),
        name=name or ("edcp-v2" if attention == "efficient" else "dcpv2-v2"),
        minutes=minutes,
        steps=steps,
        n_points=n_points,
        sampling=sampling,
        batch_size=batch_size,
        train_pairs=train_pairs,
        val_pairs=val_pairs,
        seed=seed,
        threads=threads,
        init_weights=str(init) if init else None,
        lr=lr,
        lr_min=lr_min,
        train_head=HeadConfig() if train_head == "robust" else None,
        hard_fraction=hard_fraction,
    )

    def log(rec: dict) -> None:
        line = json.dumps(rec)
        if log_file is not None:
            with open(log_file, "a") as f:
                f.write(line + "\n")
        if "rmse_r" in rec or not sys.stderr.isatty():
            typer.echo(line, err=True)

    with bar(f"train {cfg.name}", cfg.steps, quiet) as advance:
        meta = train(cfg, out, work_dir, log=log, progress=advance)
    best = meta["val_best"] or {}
    typer.echo(
        json.dumps(
            {
                "weights": str(out / f"{cfg.name}.pt"),
                "version": meta["version"],
                "steps": meta["steps"],
                "train_seconds": meta["train_seconds"],
                "val_rmse_r": best.get("rmse_r"),
                "val_mae_r": best.get("mae_r"),
            },
            indent=2,
        )
    )


def register(train_app: typer.Typer) -> None:
    train_app.command("coarse")(train_coarse)
