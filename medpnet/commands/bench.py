"""`medpnet bench fine|coarse|table1|so3|medpnet|flow|days`: each writes one JSON file; see bench/<name>.py."""

from __future__ import annotations

import importlib
import inspect
import json
from pathlib import Path

import typer

bench_app = typer.Typer(help="Benchmarks against the peers (JSON out).", no_args_is_help=True)

QUICK = typer.Option(False, "--quick", help="A small run that finishes in about two minutes.")
OUT = typer.Option(..., "--out", help="Where to write the JSON results.")


def _run(name: str, quick: bool, out: Path, **kwargs) -> None:
    # Each bench module exposes run(quick: bool, out: Path, **kwargs) -> dict and writes `out` itself;
    # those whose run() takes `progress` advance the bar per measurement, the others show elapsed time.
    from medpnet.progress import bar

    module = importlib.import_module(f"bench.{name}")
    with bar(f"bench {name}", None) as advance:
        if "progress" in inspect.signature(module.run).parameters:
            kwargs["progress"] = advance
        result = module.run(quick=quick, out=out, **kwargs)
    typer.echo(json.dumps(result.get("ratios", {}), indent=2))
    typer.echo(f"wrote {out}")


@bench_app.command("fine")
def fine(quick: bool = QUICK, out: Path = OUT):
    """Tables 2 and 3 and the scale curve: multi-scale ICP and NDT vs Open3D, small_gicp and PCL."""
    _run("fine", quick, out)


@bench_app.command("coarse")
def coarse(
    quick: bool = QUICK,
    out: Path = OUT,
    so3_pairs: int = typer.Option(
        None, "--so3-pairs", help="Uniform-SO(3) pairs at each density (default 160; with --quick 5 and 2)."
    ),
):
    """Table 1 and the attention cost: Efficient DCP vs DCP-v2, FPFH+RANSAC and FGR."""
    _run("coarse", quick, out, so3_pairs=so3_pairs)


@bench_app.command("table1")
def table1(
    quick: bool = QUICK,
    out: Path = OUT,
    pairs: int = typer.Option(None, "--pairs", help="Table 1 test pairs (default 400; 6 with --quick)."),
):
    """Efficient DCP vs DCP-v2 on enough table 1 pairs to read the targets: rows and paired bootstrap intervals."""
    _run("table1", quick, out, pairs=pairs)


@bench_app.command("so3")
def so3(
    quick: bool = QUICK,
    out: Path = OUT,
    pairs: int = typer.Option(None, "--pairs", help="Uniform-SO(3) pairs (default 640; 4 with --quick)."),
    first: int = typer.Option(0, "--first", help="First pair of the sequence (bench coarse's 160 are 0-159)."),
    points: int = typer.Option(None, "--points", help="Points per view (default 200000; 20000 with --quick)."),
):
    """The coarse stage without a prior on many uniform-SO(3) pairs: the within-10-deg rate and its 95 % interval."""
    _run("so3", quick, out, pairs=pairs, first=first, points=points)


@bench_app.command("medpnet")
def medpnet(
    quick: bool = QUICK,
    out: Path = OUT,
    pairs: int = typer.Option(None, "--pairs", help="Pairs per condition (default 32; 3 with --quick)."),
    points: int = typer.Option(None, "--points", help="Points per view (default 200000; 8000 with --quick)."),
):
    """Table 4 and the fusion ablation: every stage and the whole pipeline vs Open3D's global pipeline."""
    _run("medpnet", quick, out, n_pairs=pairs, n_points=points)


@bench_app.command("flow")
def flow(quick: bool = QUICK, out: Path = OUT):
    """Orchestration overhead of the Prefect + Ray flow vs a plain loop, 1 vs 2 Ray workers."""
    _run("flow", quick, out)


@bench_app.command("days")
def days(
    quick: bool = QUICK,
    out: Path = OUT,
    n_days: int = typer.Option(None, "--days", help="Generated production days (default 30; 1 with --quick)."),
    points: int = typer.Option(
        None, "--points", help="Points per view (default 20000, as the demo; 8000 with --quick)."
    ),
    seed: int = typer.Option(1, "--seed", help="Seed of the generated parts (the demo's is 0)."),
    accuracy: bool = typer.Option(
        False, "--accuracy", help="medpnet with the fusion's accuracy setting, as `medpnet register --accuracy`."
    ),
):
    """Production days as the nightly flow registers them: pairs within 0.1 mm, and every one beyond it flagged?"""
    _run("days", quick, out, days=n_days, points=points, seed=seed, accuracy=accuracy)


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
