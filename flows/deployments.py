"""The deployments and their schedules (kept apart from the flows): nightly, backfill, retrain-fusion, retrain-coarse.

`medpnet serve` serves them against the configured Prefect API. A backfill is the `backfill` deployment's
custom run in the UI: Prefect renders the flow's `ReprocessWindow` parameter as a form.
"""

from __future__ import annotations

from flows.config import FlowsConfig

NIGHTLY = "nightly"
BACKFILL = "backfill"
RETRAIN_FUSION = "retrain-fusion"
RETRAIN_COARSE = "retrain-coarse"
NAMES = (NIGHTLY, BACKFILL, RETRAIN_FUSION, RETRAIN_COARSE)


def build_deployments(config: FlowsConfig | None = None, workdir: str | None = None, names=NAMES) -> list:
    """RunnerDeployments for `prefect.serve`; `workdir` is bound as a parameter so served runs find the data."""
    from prefect.deployments.runner import EntrypointType
    from prefect.schedules import Cron

    from flows.reprocess import reprocess
    from flows.train_coarse import train_coarse
    from flows.train_fusion import train_fusion

    config = config or FlowsConfig()
    tz = config.timezone
    base = {} if workdir is None else {"workdir": str(workdir)}
    specs = {
        # Default window = yesterday in the schedule's time zone.
        NIGHTLY: (reprocess, [Cron(config.nightly_cron, timezone=tz)], "reprocess yesterday's scans"),
        BACKFILL: (reprocess, [], "reprocess any date window: start it from the UI's custom run"),
        RETRAIN_FUSION: (train_fusion, [Cron(config.retrain_fusion_cron, timezone=tz)], "retrain the fusion MLP"),
        RETRAIN_COARSE: (train_coarse, [Cron(config.retrain_coarse_cron, timezone=tz)], "retrain Efficient DCP"),
    }
    out = []
    for name in names:
        flow, schedules, description = specs[name]
        out.append(
            flow.to_deployment(
                name=name,
                schedules=schedules,
                parameters=dict(base),
                description=description,
                tags=["medpnet"],
                # Import by module path: the package is installed, so any working directory (or image) finds it.
                entrypoint_type=EntrypointType.MODULE_PATH,
                # One nightly run at a time: a slow night must not overlap the next.
                concurrency_limit=1 if name in (NIGHTLY, RETRAIN_FUSION, RETRAIN_COARSE) else None,
            )
        )
    return out


def serve_deployments(config: FlowsConfig | None = None, workdir: str | None = None, limit: int | None = None) -> None:
    """Serve every deployment until interrupted; a restart does not pause them (pause_on_shutdown=False)."""
    from prefect import serve

    serve(*build_deployments(config, workdir), pause_on_shutdown=False, limit=limit)
