"""`medpnet report BENCH_DIR --out DIR` (benchmark tables and plots) and `medpnet preview` (one pair as a PNG)."""

from __future__ import annotations

import json
from pathlib import Path

import typer


def report(
    bench_dir: Path = typer.Argument(..., help="Folder with the bench JSON files (fine, coarse, medpnet, flow)."),
    out: Path = typer.Option(Path("report"), "--out", help="Folder for report.md, report.html and figures/."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
):
    """Build the benchmark report: the paper's tables 1-4 next to the measured rows, and plots."""
    from bench import report as bench_report
    from medpnet import progress

    if not bench_dir.is_dir():
        typer.echo(f"error: {bench_dir}: no such benchmark folder", err=True)
        raise typer.Exit(2)
    with progress.bar("report", bench_report.STEPS, quiet=quiet) as advance:
        paths = bench_report.build_report(bench_dir, out, progress=advance)
    for name, path in paths.items():
        typer.echo(f"wrote {path}" if name.startswith("report") else f"  figure {path}")
    typer.echo(f"report.md and report.html in {out}")


def _load_result(path: Path):
    """T_target_source from a result JSON (`medpnet register` writes RegistrationResult.to_json())."""
    from registration import se3
    from storage.clouds import InputError

    if not path.is_file():
        raise InputError(path, "no such file")
    try:
        return se3.from_list(json.loads(path.read_text())["T_target_source"])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not a JSON result ({e})") from None
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"no 4x4 T_target_source in the result ({e})") from None


def preview(
    inputs: list[Path] = typer.Argument(
        ...,
        metavar="RESULT.mcap | SOURCE TARGET RESULT.json",
        help="A result archive (it holds everything), or the two scans and the result JSON.",
        show_default=False,
    ),
    out: Path = typer.Option(None, "--out", help="Where to write the PNG; default: next to the archive or result."),
    width: int = typer.Option(480, help="Width of each of the three panels (px)."),
    height: int = typer.Option(360, help="Height of each panel (px)."),
    residual_max_mm: float = typer.Option(None, help="Top of the residual colour scale (mm); default: automatic."),
):
    """Render a registered pair: before, after, and the aligned source coloured by residual (mm)."""
    from storage import clouds, mcap_archive, previews

    config = previews.PreviewConfig(width_px=width, height_px=height, residual_max_mm=residual_max_mm)
    try:
        if len(inputs) == 1:
            out = out or previews.preview_path(inputs[0])
            previews.render_archive_preview(inputs[0], out_png=out, config=config)
        elif len(inputs) == 3:
            source, target, result = inputs
            out = out or previews.preview_path(result)
            src, tgt, T = clouds.read_points(source), clouds.read_points(target), _load_result(result)
            previews.render_preview(src, tgt, T, out_png=out, config=config)
        else:
            typer.echo("error: give RESULT.mcap, or SOURCE TARGET RESULT.json", err=True)
            raise typer.Exit(2)
    except (clouds.InputError, mcap_archive.ArchiveError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.command("report")(report)
    app.command("preview")(preview)
