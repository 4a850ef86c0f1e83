"""The nightly reprocess flow (also the backfill): discover a window of scans, skip done pairs, run the rest on Ray.

Scans come from the inbox and from the sensor logs (`medpnet ingest`'s ARCHIVE/sensor/YYYY-MM-DD/<serial>.mcap);
`flows.sources` picks them.

Per pair: load -> coarse -> (ICP || NDT, two Ray tasks at once) -> fuse -> archive + catalog. A pair that
fails is recorded in the catalog and the run's artifact; the batch goes on. A pair whose Ray worker or
node died (a crash, which Prefect's task retries do not see) is resubmitted, up to `lost_pair_resubmits`.
"""

from __future__ import annotations

import os
import socket
import statistics
import time
from datetime import date, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from prefect.context import get_run_context
from pydantic import BaseModel, Field

from flows.config import FlowsConfig
from flows.runtime import settings_task_runner
from tasks.pairs import PairRef, discover_all
from tasks.stages import RunSpec, archive_task, coarse_task, fuse_task, icp_task, load_pair_task, ndt_task

ARTIFACT_KEY = "reprocess-summary"
# Callables (ref, status, value) run in the driver as each pair finishes: the CLI's progress bar.
PAIR_DONE_HOOKS: list = []


class ReprocessWindow(BaseModel):
    """Which scans to (re)process: the custom-run form of the `backfill` deployment in the Prefect UI."""

    date_from: date | None = Field(
        None, title="From date", description="first scan date (YYYY-MM-DD) to process; empty = yesterday"
    )
    date_to: date | None = Field(
        None, title="To date", description="last scan date (YYYY-MM-DD) to process, inclusive; empty = the From date"
    )
    part_serials: list[str] = Field(
        default_factory=list, title="Part serials", description="only these part serials; empty = every part"
    )
    families: list[str] = Field(
        default_factory=list, title="Families", description="only these part families; empty = every family"
    )
    force: bool = Field(
        False, title="Force", description="redo pairs the catalog already has as done (same inputs, config, models)"
    )

    def resolve(self, today: date) -> tuple[date, date]:
        """The inclusive (first, last) dates; an empty window is yesterday, the nightly run's day."""
        first = self.date_from or (today - timedelta(days=1))
        last = self.date_to or first
        if last < first:
            raise ValueError(f"window: date_to {last} is before date_from {first}")
        return first, last


def _settings(workdir: str | None):
    from medpnet.settings import load_settings

    settings = load_settings(os.environ.get("MEDPNET_CONFIG") or None)
    if workdir:
        settings = settings.model_copy(update={"workdir": Path(workdir)})
    return settings


def _section(settings, name: str, default_factory):
    return getattr(settings, name, None) or default_factory()


def discover(settings, first: date, last: date, part_serials=None, families=None) -> list[PairRef]:
    """The window's pairs from the configured sources: the inbox, then sensor logs of parts not in the inbox."""
    from storage.clouds import InputError
    from storage.config import StorageConfig

    config: FlowsConfig = _section(settings, "flows", FlowsConfig)
    inbox = config.inbox if config.inbox.is_absolute() else Path(settings.workdir) / config.inbox
    archive_root = _section(settings, "storage", StorageConfig).resolved(settings.workdir).archive_root
    inbox = inbox if "inbox" in config.sources else None
    archive_root = archive_root if "sensor_logs" in config.sources else None
    if not (inbox and inbox.is_dir()) and not (archive_root and (archive_root / "sensor").is_dir()):
        where = " or ".join(str(p) for p in (inbox, archive_root and archive_root / "sensor") if p)
        raise InputError(where, "no such inbox or sensor-log folder")
    return discover_all(inbox, archive_root, first, last, part_serials, families)


def run_spec(settings) -> RunSpec:
    """The run's config, model versions and result locations, from the settings."""
    from registration.pipeline import PipelineConfig, load_models
    from storage.config import StorageConfig
    from storage.models import ModelRegistry

    pipeline = _section(settings, "pipeline", PipelineConfig)
    storage = _section(settings, "storage", StorageConfig).resolved(settings.workdir)
    # The registry's champions (the shipped weights until a retraining promotes one), unless the config names files.
    registry = ModelRegistry(storage.models_root)
    run_config = pipeline.model_copy(deep=True)
    from storage.models import RegistryError

    for name, section in (("coarse", run_config.coarse), ("fusion", run_config.fusion)):
        if hasattr(section, "model_path") and section.model_path is None:
            try:
                section.model_path = str(registry.champion(name)[1])
            except RegistryError:
                pass  # no champion and nothing shipped: load_models names the missing file
    models = load_models(run_config)
    return RunSpec(
        pipeline_config=run_config.model_dump(mode="json"),
        # The user's config, not the champion's path: the models enter the key through their versions.
        config_fingerprint=pipeline.fingerprint(),
        model_versions=dict(models.versions),
        catalog_path=str(storage.catalog_path),
        archive_root=str(storage.archive_root),
        lease_s=storage.lease_s,
        previews=_section(settings, "flows", FlowsConfig).previews,
    )


def _owner() -> str:
    """Who claims pairs in the catalog: this flow run, with host and pid so a rerun can tell it is dead."""
    ctx = get_run_context()
    return f"flow-run:{ctx.flow_run.id}@{socket.gethostname()}:{os.getpid()}"


def _owner_dead(worker: str | None) -> bool:
    """True when a 'running' row belongs to a flow run whose process is gone (same host) or that has ended."""
    if not worker or not worker.startswith("flow-run:"):
        return False
    run_id, _, where = worker.removeprefix("flow-run:").partition("@")
    host, _, pid = where.partition(":")
    if host == socket.gethostname() and pid.isdigit():
        try:
            os.kill(int(pid), 0)
        except ProcessLookupError:
            return True
        except PermissionError:
            pass
    from prefect import get_client

    try:
        with get_client(sync_client=True) as client:
            state = client.read_flow_run(run_id).state
        return state is not None and state.is_final()
    except Exception:  # an unknown run id (another server, or deleted): the catalog's lease decides
        return False


def claim_pairs(catalog, spec: RunSpec, refs: list[PairRef], force: bool, owner: str):
    """Split into (ours to run, skipped with reason): done and live-running pairs are skipped unless force."""
    todo, skipped = [], []
    for ref in refs:
        key = spec.key(ref)
        args = dict(pair_id=ref.pair_id, part=ref.part_serial, date=ref.date, family=ref.family, worker=owner)
        if catalog.claim(key, force=force, **args):
            todo.append(ref)
            continue
        row = catalog.get(key)
        if row is not None and row.status == "running" and _owner_dead(row.worker):
            catalog.claim(key, force=True, **args)
            todo.append(ref)
        else:
            skipped.append((ref, "done" if row is not None and row.status == "done" else "running elsewhere"))
    return todo, skipped


def _submit_pair(ref: PairRef, spec: RunSpec, config: FlowsConfig, overwrite: bool) -> list:
    """Submit one pair's chain of Ray tasks; returns [(stage, future)] in order."""
    from prefect_ray.context import remote_options

    name = ref.pair_id

    def opts(t, res):
        return t.with_options(retries=config.task_retries, retry_delay_seconds=config.retry_delay_seconds), res

    chain = []
    task, res = opts(load_pair_task, config.load)
    with remote_options(**res.remote_options()):
        pair = task.submit(ref, spec, pair_name=name)
    chain.append(("load", pair))
    task, res = opts(coarse_task, config.coarse)
    with remote_options(**res.remote_options()):
        coarse = task.submit(pair, spec, pair_name=name)
    chain.append(("coarse", coarse))
    # Both channels are submitted before either is waited on: Ray runs them at once on the coarse result.
    task, res = opts(icp_task, config.icp)
    with remote_options(**res.remote_options()):
        icp = task.submit(pair, coarse, spec, pair_name=name)
    task, res = opts(ndt_task, config.ndt)
    with remote_options(**res.remote_options()):
        ndt = task.submit(pair, coarse, spec, pair_name=name)
    chain += [("icp", icp), ("ndt", ndt)]
    task, res = opts(fuse_task, config.fuse)
    with remote_options(**res.remote_options()):
        fused = task.submit(pair, icp, ndt, spec, pair_name=name, coarse=coarse)
    chain.append(("fuse", fused))
    task, res = opts(archive_task, config.archive)
    with remote_options(**res.remote_options()):
        done = task.submit(pair, coarse, icp, ndt, fused, spec, overwrite=overwrite, pair_name=name)
    chain.append(("archive", done))
    return chain


def _outcome(chain: list) -> tuple[str, object]:
    """('done', metrics) | ('failed', 'stage: error') | ('lost', 'stage: error') for a finished chain.

    The archive task takes every stage's output, so when it completed they all did: the driver then fetches its
    small metrics only, never the upstream results (the scans, the Prepared) out of Ray's object store.
    """
    final = chain[-1][1]
    final.wait()
    if final.state.is_completed():
        return _done(final.result())
    for stage, fut in chain:
        fut.wait()
        state = fut.state
        if state.is_completed():
            continue
        if state.is_crashed():
            return "lost", f"{stage}: {state.message}"
        err = fut.result(raise_on_failure=False)
        text = f"{type(err).__name__}: {err}" if isinstance(err, BaseException) else (state.message or state.name)
        return "failed", f"{stage}: {text}"
    return _done(final.result())


def _done(stats: dict) -> tuple[str, object]:
    if stats.get("error"):
        return "failed", f"fuse: {stats['error']}"
    return "done", stats


def run_pairs(
    refs: list[PairRef], spec: RunSpec, config: FlowsConfig, on_done=None, force: bool = False
) -> tuple[dict, int]:
    """Run the pairs with at most `max_pairs_in_flight` chains on Ray.

    Returns ({pair_id: (status, metrics or error)}, number of resubmissions of lost pairs).
    """
    import ray

    queue = list(refs)
    attempts = {ref.pair_id: 0 for ref in refs}
    running: dict = {}  # archive object ref -> (ref, chain)
    outcomes: dict[str, tuple[str, object]] = {}
    resubmitted = 0
    while queue or running:
        while queue and len(running) < config.max_pairs_in_flight:
            ref = queue.pop(0)
            attempts[ref.pair_id] += 1
            # Only a forced first attempt replaces an existing archive; a resubmission keeps what landed.
            chain = _submit_pair(ref, spec, config, overwrite=force and attempts[ref.pair_id] == 1)
            running[chain[-1][1].wrapped_future] = (ref, chain)
        ready, _ = ray.wait(list(running), num_returns=1)
        ref, chain = running.pop(ready[0])
        status, value = _outcome(chain)
        if status == "lost" and attempts[ref.pair_id] <= config.lost_pair_resubmits:
            get_run_logger().warning(f"{ref.pair_id}: {value}; resubmitting (attempt {attempts[ref.pair_id] + 1})")
            queue.append(ref)
            resubmitted += 1
            continue
        outcomes[ref.pair_id] = ("failed", value) if status == "lost" else (status, value)
        if on_done is not None:
            on_done(ref, *outcomes[ref.pair_id])
    return outcomes, resubmitted


def _fmt(values: list[float], digits: int = 3) -> str:
    if not values:
        return "-"
    return f"{statistics.median(values):.{digits}f} / {max(values):.{digits}f}"


def summarise(window: tuple[date, date], refs, skipped, outcomes, wall_s: float) -> dict:
    """The run's figures: counts, failures with reasons, accuracy and time (median / max)."""
    done = {k: v for k, (s, v) in outcomes.items() if s == "done"}
    failed = {k: v for k, (s, v) in outcomes.items() if s == "failed"}
    col = lambda name: [m[name] for m in done.values() if m.get(name) is not None]  # noqa: E731
    return {
        "window": [window[0].isoformat(), window[1].isoformat()],
        "pairs": len(refs),
        "done": len(done),
        "skipped": len(skipped),
        "failed": len(failed),
        "failures": failed,
        "skipped_reasons": {ref.pair_id: why for ref, why in skipped},
        "rotation_error_deg": col("rotation_error_deg"),
        "translation_error_mm": col("translation_error_mm"),
        "gt_point_rmse_mm": col("gt_point_rmse_mm"),
        "rmse_mm": col("rmse_mm"),
        "pair_seconds": col("seconds"),
        "wall_seconds": wall_s,
        "previews": {k: m["preview_path"] for k, m in done.items() if m.get("preview_path")},
        # Archives written before the visibility review carry only the coarse flag.
        "needs_review": {
            k: m.get("review") or f"coarse pose ambiguous: {m['coarse_ambiguous']}"
            for k, m in done.items()
            if m.get("review") or m.get("coarse_ambiguous")
        },
    }


def summary_markdown(s: dict) -> str:
    """The run's Prefect artifact."""
    lines = [
        f"# Reprocess {s['window'][0]} .. {s['window'][1]}",
        "",
        "| pairs | done | skipped | failed | wall (s) |",
        "| ---: | ---: | ---: | ---: | ---: |",
        f"| {s['pairs']} | {s['done']} | {s['skipped']} | {s['failed']} | {s['wall_seconds']:.1f} |",
        "",
        f"Pairs resubmitted after a lost Ray worker or node: {s.get('resubmitted', 0)}.",
        "",
        "| figure (done pairs) | median / max |",
        "| --- | ---: |",
        f"| rotation error vs ground truth (deg) | {_fmt(s['rotation_error_deg'], 4)} |",
        f"| translation error vs ground truth (mm) | {_fmt(s['translation_error_mm'], 4)} |",
        f"| ground-truth point RMSE (mm) | {_fmt(s['gt_point_rmse_mm'], 4)} |",
        f"| residual RMSE (mm) | {_fmt(s['rmse_mm'], 4)} |",
        f"| seconds per pair (stages) | {_fmt(s['pair_seconds'], 2)} |",
    ]
    if s.get("previews"):
        # file:// links: the artifact is read on the machine (or share) that holds the archive.
        lines += ["", "## Previews", ""]
        lines += [f"- [{k}](file://{v})" for k, v in sorted(s["previews"].items())]
    if s.get("needs_review"):
        # Done, but the coarse pose was not unique or the target's sensor rules the final pose out: a wrong
        # symmetric or slid pose is a plausible answer there.
        lines += ["", "## Registered, to review", "", "| pair | why |", "| --- | --- |"]
        lines += [f"| {k} | {str(v).replace('|', '/')[:300]} |" for k, v in sorted(s["needs_review"].items())]
    if s["failures"]:
        lines += ["", "## Failed pairs", "", "| pair | error |", "| --- | --- |"]
        lines += [f"| {k} | {str(v).replace('|', '/')[:300]} |" for k, v in sorted(s["failures"].items())]
    return "\n".join(lines) + "\n"


@flow(
    name="reprocess",
    task_runner=settings_task_runner(),
    description="Register every scan pair of a date window; skip pairs the catalog has done.",
)
def reprocess(window: ReprocessWindow = ReprocessWindow(), workdir: str | None = None) -> dict:
    """Nightly reprocessing and backfills: discover, skip done, run the rest on Ray, summarise."""
    from storage.catalog import Catalog

    t0 = time.perf_counter()
    logger = get_run_logger()
    settings = _settings(workdir)
    config: FlowsConfig = _section(settings, "flows", FlowsConfig)
    today = datetime.now(ZoneInfo(config.timezone)).date()
    first, last = window.resolve(today)
    refs = discover(settings, first, last, window.part_serials or None, window.families or None)
    spec = run_spec(settings)
    catalog = Catalog(spec.catalog_path, lease_s=spec.lease_s)
    todo, skipped = claim_pairs(catalog, spec, refs, window.force, _owner())
    logger.info(f"{first}..{last}: {len(refs)} pairs, {len(todo)} to run, {len(skipped)} skipped")

    def record(ref, status, value):
        # Only the driver writes the catalog (Ray workers may sit on other nodes without the SQLite file);
        # a pair lost with its worker still gets its error recorded.
        if status == "done":
            catalog.mark_done(spec.key(ref), value, value.get("archive_path"))
        elif status == "failed":
            catalog.mark_failed(spec.key(ref), str(value))
            logger.error(f"{ref.pair_id} failed: {value}")
        for hook in PAIR_DONE_HOOKS:
            hook(ref, status, value)

    outcomes, resubmitted = run_pairs(todo, spec, config, on_done=record, force=window.force)
    summary = summarise((first, last), refs, skipped, outcomes, time.perf_counter() - t0)
    summary["resubmitted"] = resubmitted
    create_markdown_artifact(summary_markdown(summary), key=ARTIFACT_KEY, description="pairs done, skipped, failed")
    return summary
