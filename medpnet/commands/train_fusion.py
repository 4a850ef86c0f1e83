"""`medpnet train fusion --out registration/weights`: generate (ICP, NDT, GT) triples, train the fusion MLP, ship it."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def train_fusion_command(
    out: Path = typer.Option(Path("registration/weights"), "--out", help="Folder for fusion-mlp.pt and its .json."),
    n_triples: int = typer.Option(300, "--n-triples", help="Training triples (the paper's 300)."),
    n_held_out: int = typer.Option(60, "--n-held-out", help="Held-out triples for the metrics."),
    seed: int = typer.Option(0, "--seed", help="Data seed: pair i uses seed + i."),
    n_points: list[int] = typer.Option(
        [20_000, 60_000, 200_000],
        "--n-points",
        help="Points per generated view; repeat for a mix (each noise level meets each density).",
    ),
    init_max_deg: float = typer.Option(3.0, "--init-max-deg", help="Coarse-sized initial rotation error (deg)."),
    init_max_mm: float = typer.Option(3.0, "--init-max-mm", help="Coarse-sized initial shift per axis (mm)."),
    config: Path | None = typer.Option(None, "--config", "-c", help="YAML from `medpnet config dump`."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
):
    """Train the fusion MLP on generated pairs run through the real ICP and NDT channels (a few minutes)."""
    from medpnet.progress import bar
    from medpnet.settings import load_settings
    from registration.fusion import TRIPLE_NOISE_LEVELS_MM, generate_triples, train_fusion

    pipeline = load_settings(config).pipeline
    fusion_cfg = pipeline.fusion.model_copy(update={"n_triples": n_triples})
    kwargs = dict(
        points_levels=tuple(n_points),
        init_max_deg=init_max_deg,
        init_max_mm=init_max_mm,
        icp_config=pipeline.icp,
        ndt_config=pipeline.ndt,
        config=fusion_cfg,
    )
    held_seed = seed + 1_000_000  # disjoint from the training seeds
    with bar("triples", n_triples + n_held_out, quiet) as advance:
        train = generate_triples(n_triples, seed, progress=advance, **kwargs)
        held = generate_triples(n_held_out, held_seed, progress=advance, **kwargs)
    data_info = {
        "generator": "registration.synthetic.make_pair + registration.channels.run_channels",
        "seed": seed,
        "held_out_seed": held_seed,
        "n_points": list(n_points),
        "noise_levels_mm": list(TRIPLE_NOISE_LEVELS_MM),
        "init_max_deg": init_max_deg,
        "init_max_mm": init_max_mm,
        "icp_config": pipeline.icp.fingerprint(),
        "ndt_config": pipeline.ndt.fingerprint(),
    }
    model = train_fusion(train, fusion_cfg, held_out=held, data_info=data_info)
    path = model.save(Path(out) / "fusion-mlp.pt")
    typer.echo(json.dumps(model.metadata["metrics"], indent=2))
    typer.echo(f"wrote {path} ({model.version})")


def register(train_app: typer.Typer) -> None:
    train_app.command("fusion")(train_fusion_command)
