"""`medpnet demo`: the README's main job on embedded defaults: a production day through the nightly flow."""

from __future__ import annotations

import os
from datetime import UTC, date, datetime, timedelta
from pathlib import Path

import typer


def _day_to_process(inbox: Path) -> tuple[date, bool]:
    """(the day to run, whether it must be generated): the inbox's latest day, else yesterday (the nightly's)."""
    days = []
    if inbox.is_dir():
        for p in inbox.iterdir():
            try:
                days.append(date.fromisoformat(p.name))
            except ValueError:
                continue
    if days:
        return max(days), False
    return datetime.now(UTC).date() - timedelta(days=1), True


def demo(
    workdir: Path = typer.Option(Path("medpnet-demo"), "--workdir", help="Folder for the demo's data and results."),
    parts: int = typer.Option(3, help="Parts scanned on the generated production day."),
    views: int = typer.Option(3, help="Views per part (consecutive views make the pairs)."),
    points: int = typer.Option(20000, help="Points per view."),
    seed: int = typer.Option(0, help="Seed for the generated parts and scans."),
    ray_address: str = typer.Option(None, "--ray-address", help="Ray cluster (default: RAY_ADDRESS, else local)."),
    verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's and Ray's logs."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bar."),
):
    """Generate a small production day, run the nightly flow on it (embedded Prefect, local Ray), print the summary.

    A second run finds every pair in the catalog and skips it.
    """
    if not verbose:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
        os.environ.setdefault("RAY_DEDUP_LOGS", "1")
    from rich.console import Console
    from rich.table import Table

    from flows import reprocess as rp
    from flows.runtime import prefect_api, ray_task_runner
    from medpnet.progress import bar
    from medpnet.settings import load_settings
    from storage.catalog import Catalog
    from storage.datasets import write_inbox_day

    console = Console()
    workdir = workdir.resolve()
    settings = load_settings(os.environ.get("MEDPNET_CONFIG") or None).model_copy(update={"workdir": workdir})
    inbox = settings.flows.inbox if settings.flows.inbox.is_absolute() else workdir / settings.flows.inbox
    day, generate = _day_to_process(inbox)
    if generate:
        console.print(f"generating {parts} parts x {views} views for {day} into {inbox}")
        write_inbox_day(inbox, day, parts, views, seed, points)
    n_pairs = len(rp.discover(settings, day, day))
    console.print(f"nightly flow on {day}: {n_pairs} pairs (embedded Prefect API, Ray)")

    runner = ray_task_runner(settings.flows, address=ray_address)
    runner.init_kwargs["log_to_driver"] = verbose
    with prefect_api(settings.flows, database=workdir / ".prefect" / "prefect.db"), bar("pairs", n_pairs, quiet) as adv:
        rp.PAIR_DONE_HOOKS.append(lambda *_: adv(1))
        try:
            flow = rp.reprocess.with_options(task_runner=runner)
            summary = flow(window=rp.ReprocessWindow(date_from=day), workdir=str(workdir))
        finally:
            rp.PAIR_DONE_HOOKS.clear()

    storage = settings.storage.resolved(workdir)
    rows = Catalog(storage.catalog_path).query(date_from=day, date_to=day)
    table = Table(title=f"medpnet nightly {day}: {summary['done']} done, {summary['skipped']} skipped, "
                  f"{summary['failed']} failed, {summary['wall_seconds']:.1f} s")  # fmt: skip
    for col in ("pair", "status", "rot err (deg)", "trans err (mm)", "GT RMSE (mm)", "residual (mm)", "s"):
        table.add_column(col, justify="left" if col in ("pair", "status") else "right", no_wrap=col == "pair")
    for r in rows:
        m = r.metrics or {}
        fmt = lambda k, d=4, m=m: "-" if m.get(k) is None else f"{m[k]:.{d}f}"  # noqa: E731
        status = "skipped" if r.pair_id in summary["skipped_reasons"] else r.status
        table.add_row(
            r.pair_id.split("/", 1)[-1], status, fmt("rotation_error_deg"), fmt("translation_error_mm"),
            fmt("gt_point_rmse_mm"), fmt("rmse_mm"), fmt("seconds", 2),
        )  # fmt: skip
    console.print(table)
    for pair_id, error in summary["failures"].items():
        console.print(f"[red]failed[/red] {pair_id}: {error}")
    for pair_id, why in summary.get("needs_review", {}).items():
        console.print(f"[yellow]review[/yellow] {pair_id}: {why}")
    console.print(f"catalog: {storage.catalog_path}\narchives: {storage.archive_root / 'results' / day.isoformat()}")
    if summary["failed"]:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)
