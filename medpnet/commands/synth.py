"""`medpnet synth`: a synthetic die-cast dataset (parts, scans, pairs, inbox); `medpnet synth contact-sheet`."""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path

import typer

synth_app = typer.Typer(
    help="Generated die-cast parts, scans and pairs (DieCastCloud-like).", invoke_without_command=True
)


@synth_app.callback(invoke_without_command=True)
def synth(
    ctx: typer.Context,
    out: Path = typer.Option(None, "--out", help="Dataset folder (manifest.json, pairs.json, parts/, inbox/)."),
    parts: int = typer.Option(None, "--parts", help="Number of parts (families take turns) [settings: 10]."),
    views: int = typer.Option(None, "--views", help="Scans per part along the robot path [4]."),
    seed: int = typer.Option(None, "--seed", help="Dataset seed [0]."),
    points: int = typer.Option(None, "--points", help="Points per view, 1e4 to 1e7 [30000]."),
    noise: float = typer.Option(None, "--noise", help="Range noise sigma along the beam, mm [0]."),
    outliers: float = typer.Option(None, "--outliers", help="Stray returns per surface point, e.g. 0.01 [0]."),
    clumps: int = typer.Option(None, "--clumps", help="Small clumps (oil, chips) per view [0]."),
    min_overlap: float = typer.Option(None, "--min-overlap", help="Each view overlaps the previous this much [0.85]."),
    families: str = typer.Option(None, "--families", help="Comma-separated families [all five]."),
    inbox: bool = typer.Option(False, "--inbox", help="Also write DIR/inbox/YYYY-MM-DD/<serial>/ for the flows."),
    day: str = typer.Option(None, "--date", help="Scan date of the inbox, YYYY-MM-DD [today, UTC]."),
    workers: int = typer.Option(1, "--workers", help="Threads generating parts in parallel."),
    config: Path = typer.Option(None, "--config", "-c", help="YAML settings file (its synth section)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
):
    """Generate N parts x K views with ground truth: manifest.json, pairs.json, PLY views and meshes."""
    if ctx.invoked_subcommand is not None:
        return
    if out is None:
        typer.echo(ctx.get_help())
        raise typer.Exit(2)
    from datetime import date

    from medpnet.settings import load_settings

    cfg = load_settings(config).synth
    update = {"parts": parts, "views": views, "seed": seed, "min_overlap": min_overlap}
    if families is not None:
        update["families"] = [f.strip() for f in families.split(",") if f.strip()]
    scanner = {"n_points": points, "noise_mm": noise, "outlier_fraction": outliers, "clumps": clumps}
    data = cfg.model_dump()
    data.update({k: v for k, v in update.items() if v is not None})
    data["scanner"].update({k: v for k, v in scanner.items() if v is not None})
    try:
        cfg = type(cfg).model_validate(data)
        scan_day = date.fromisoformat(day) if day else datetime.now(UTC).date()
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    summary = generate(out, cfg, scan_day if inbox else None, workers, quiet)
    typer.echo(json.dumps(summary, indent=2))


def generate(out: Path, cfg, inbox_day, workers: int = 1, quiet: bool = False) -> dict:
    """Generate and write the dataset; returns the summary that the command prints."""
    from concurrent.futures import ThreadPoolExecutor

    import numpy as np

    from medpnet.progress import bar
    from registration.synthetic.dataset import synth_part
    from storage import datasets

    t0 = time.perf_counter()
    base = datasets.stamp_base_ns(inbox_day) if inbox_day else datasets.stamp_base_ns(datetime.now(UTC).date())

    def one(i: int):
        sp = synth_part(cfg, i, base)
        entry, pairs = datasets.write_part(out, sp)
        if inbox_day is not None:
            datasets.write_inbox_part(out / "inbox", inbox_day, sp, cfg.station, views_root=out)
        return entry, pairs

    entries, pairs = [], []
    with bar("synth", cfg.parts, quiet) as advance, ThreadPoolExecutor(max(1, workers)) as pool:
        for entry, prs in pool.map(one, range(cfg.parts)):
            entries.append(entry)
            pairs.extend(prs)
            advance(1)
    datasets.write_index(out, cfg.model_dump(mode="json"), entries, pairs)
    overlaps = np.array([p["overlap"] for p in pairs]) if pairs else np.zeros(0)
    n_points = [v["n_points"] for e in entries for v in e["views"]]
    return {
        "out": str(out),
        "parts": len(entries),
        "clouds": len(n_points),
        "pairs": len(pairs),
        "train_parts": sum(e["split"] == "train" for e in entries),
        "test_parts": sum(e["split"] == "test" for e in entries),
        "points_per_view_mean": float(np.mean(n_points)) if n_points else 0.0,
        "overlap_mean": float(overlaps.mean()) if len(overlaps) else None,
        "overlap_min": float(overlaps.min()) if len(overlaps) else None,
        "pairs_below_min_overlap": int(np.sum(overlaps < cfg.min_overlap)),
        "inbox": str(out / "inbox" / inbox_day.isoformat()) if inbox_day else None,
        "seconds": round(time.perf_counter() - t0, 2),
    }


@synth_app.command("contact-sheet")
def contact_sheet(
    out: Path = typer.Option(Path("docs/families.png"), "--out", help="PNG to write."),
    seeds: int = typer.Option(2, "--seeds", help="Mesh rows (parts per family)."),
    seed: int = typer.Option(0, "--seed", help="First part seed."),
    renderer: str = typer.Option("raycast", "--renderer", help="raycast (fast) or filament (OffscreenRenderer)."),
):
    """Render every family (meshes and one simulated scan each) offscreen into one PNG."""
    from storage.datasets import render_contact_sheet

    if renderer not in ("raycast", "filament"):
        typer.echo(f"error: --renderer must be raycast or filament, got {renderer!r}", err=True)
        raise typer.Exit(2)
    path = render_contact_sheet(out, seeds=seeds, first_seed=seed, renderer=renderer)
    typer.echo(f"wrote {path}")


def register(app: typer.Typer) -> None:
    app.add_typer(synth_app, name="synth")
