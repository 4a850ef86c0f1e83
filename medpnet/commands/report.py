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


def _load_result(path: Path, n_source: int):
    """(T_target_source, residuals or None) from a result JSON or a result MCAP archive."""
    from registration import se3
    from storage.clouds import InputError

    if not path.is_file():
        raise InputError(path, "no such file")
    if path.suffix.lower() == ".mcap":
        from storage import mcap_archive  # written by the storage issue; reads our result archives

        result, _aligned, residuals, *_ = mcap_archive.read_result_archive(path)
        residuals = None if residuals is None or len(residuals) != n_source else residuals
        return result.T_target_source, residuals
    try:
        data = json.loads(path.read_text())
        # `medpnet register` writes RegistrationResult.to_json(); the demo and others write at least this key.
        T = se3.from_list(data["T_target_source"])
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise InputError(path, f"not a JSON result ({e})") from None
    except (KeyError, TypeError, ValueError) as e:
        raise InputError(path, f"no 4x4 T_target_source in the result ({e})") from None
    return T, None


def preview(
    source: Path = typer.Argument(..., help="Source scan (PLY, PCD, XYZ, NPY, ...), in its own frame."),
    target: Path = typer.Argument(..., help="Target scan."),
    result: Path = typer.Argument(..., help="Result JSON with T_target_source (from `medpnet register`), or .mcap."),
    out: Path = typer.Option(Path("preview.png"), "--out", help="Where to write the PNG."),
    width: int = typer.Option(480, help="Width of each of the three panels (px)."),
    height: int = typer.Option(360, help="Height of each panel (px)."),
    residual_max_mm: float = typer.Option(None, help="Top of the residual colour scale (mm); default: automatic."),
):
    """Render a registered pair: before, after, and the aligned source coloured by residual (mm)."""
    from storage import clouds, previews

    try:
        src = clouds.read_points(source)
        tgt = clouds.read_points(target)
        T, residuals = _load_result(result, len(src))
    except clouds.InputError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    config = previews.PreviewConfig(width_px=width, height_px=height, residual_max_mm=residual_max_mm)
    previews.render_preview(src, tgt, T, residuals=residuals, out_png=out, config=config)
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.command("report")(report)
    app.command("preview")(preview)
