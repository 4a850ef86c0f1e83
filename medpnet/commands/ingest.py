"""`medpnet ingest INBOX --out ARCHIVE`: the scanner inbox (and cell recordings) -> MCAP sensor logs."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def ingest(
    inbox: Path = typer.Argument(
        ..., help="Inbox folder (YYYY-MM-DD/<serial>/view-k.ply + pose files, *.mcap) or one recording."
    ),
    out: Path = typer.Option(
        None, "--out", help="Archive root; logs go to OUT/sensor/YYYY-MM-DD/<serial>.mcap [storage.archive_root]."
    ),
    config: Path = typer.Option(None, "--config", "-c", help="YAML settings file."),
    force: bool = typer.Option(False, "--force", help="Rewrite logs that already exist."),
    units: str = typer.Option("auto", "--units", help="Units of MCAP recordings: m, mm, or auto (metadata, else m)."),
    station: str = typer.Option(None, "--station", help="Station name for recordings that do not carry one."),
    tcp_frame: str = typer.Option(None, "--tcp-frame", help="TCP frame in recordings [the sensor frame's parent]."),
    world_frame: str = typer.Option(None, "--world-frame", help="World frame in recordings [the root of the tree]."),
    recover: bool = typer.Option(False, "--recover", help="Keep the views of a damaged recording that still read."),
    as_json: bool = typer.Option(False, "--json", help="Print the report as JSON."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
):
    """Write one MCAP sensor log per scanned part; parts already in the archive are skipped, bad ones reported."""
    from medpnet.progress import bar
    from medpnet.settings import load_settings
    from storage.mcap_ingest import find_inputs
    from storage.mcap_ingest import ingest as run_ingest

    settings = load_settings(config)
    storage = settings.storage.resolved(settings.workdir)
    out = out or storage.archive_root
    try:
        total = len(find_inputs(inbox))
    except ValueError as e:  # InputError: no such inbox
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    with bar("ingest", total, quiet) as advance:
        report = run_ingest(
            inbox,
            out,
            force=force,
            units=units,
            station=station,
            compression=storage.compression,
            progress=advance,
            world_frame=world_frame,
            tcp_frame=tcp_frame,
            recover=recover,
        )
    if as_json:
        doc = {
            "written": [str(p) for p in report.written],
            "skipped": [str(p) for p in report.skipped],
            "failed": [{"input": str(p), "error": e} for p, e in report.failed],
            "recovered": [{"input": str(p), "damage": e} for p, e in report.recovered],
            "views": report.views,
            "points": report.points,
        }
        typer.echo(json.dumps(doc, indent=2))
    else:
        typer.echo(
            f"ingested {len(report.written)} parts ({report.views} views, {report.points} points) into {out}; "
            f"skipped {len(report.skipped)} already there; {len(report.failed)} failed"
        )
        for _, e in report.failed:
            typer.echo(f"  failed: {e}", err=True)
        for p, e in report.recovered:
            typer.echo(f"  recovered part of {p}: {e}", err=True)
    if report.failed:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("ingest")(ingest)
