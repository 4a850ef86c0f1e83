"""The `flows` settings section: where the flows find Prefect and Ray, schedules, retries and Ray resources.

Pure pydantic (no prefect import), so `medpnet config dump` stays fast.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from registration.config import Config


class RayResources(Config):
    """Ray resources for one task kind (passed through prefect_ray's `remote_options`)."""

    num_cpus: float = Field(1.0, gt=0, description="CPUs Ray reserves for one task of this kind")
    memory_mb: int | None = Field(None, gt=0, description="memory Ray reserves for one task (None = no reservation)")

    def remote_options(self) -> dict:
        """The keyword arguments for `ray.remote` / prefect_ray's `remote_options`."""
        # max_retries=0: Prefect's task retries are the one retry layer; a Ray retry would rerun a
        # task run Prefect already marked as running under the same id.
        options = {"num_cpus": self.num_cpus, "max_retries": 0}
        if self.memory_mb is not None:
            options["memory"] = self.memory_mb * 1024 * 1024
        return options


class FlowsConfig(Config):
    """Prefect + Ray settings for the nightly, backfill and retraining flows."""

    inbox: Path = Field(
        Path("inbox"), description="the scanner cells' inbox (YYYY-MM-DD/<serial>/view-k.ply); relative = under workdir"
    )
    sources: list[Literal["inbox", "sensor_logs"]] = Field(
        default_factory=lambda: ["inbox", "sensor_logs"],
        min_length=1,
        description="where the reprocess flow finds scans: the inbox and/or the sensor logs "
        "(ARCHIVE/sensor/YYYY-MM-DD/<serial>.mcap); a part in both is read from the inbox",
    )
    prefect_api_url: str | None = Field(
        None, description="Prefect API to report to; None = PREFECT_API_URL, else a local server started for the run"
    )
    ray_address: str | None = Field(
        None, description="Ray cluster to run on (e.g. 'auto' or 'ray://head:10001'); None = RAY_ADDRESS, else local"
    )
    ray_num_cpus: int | None = Field(
        None, ge=1, description="CPUs of the local Ray instance when one is started (None = all of the machine's)"
    )
    timezone: str = Field("UTC", description="time zone of the schedules and of 'yesterday' for the nightly run")
    nightly_cron: str = Field("0 2 * * *", description="when `nightly` reprocesses yesterday's scans")
    retrain_fusion_cron: str = Field("0 3 * * 0", description="when `retrain-fusion` runs (weekly, Sunday 03:00)")
    retrain_coarse_cron: str = Field("0 4 1 * *", description="when `retrain-coarse` runs (monthly, the 1st, 04:00)")
    previews: bool = Field(
        True, description="render a before/after/residual PNG per pair, next to its archive and attached to it"
    )
    task_retries: int = Field(1, ge=0, description="Prefect retries of a failed task (the only retry layer)")
    retry_delay_seconds: float = Field(2.0, ge=0, description="wait before a Prefect task retry")
    lost_pair_resubmits: int = Field(
        2, ge=0, description="times a pair whose Ray worker or node died is resubmitted (a crash is not a task error)"
    )
    max_pairs_in_flight: int = Field(
        8, ge=1, description="pairs submitted to Ray at once (bounds the scans held in Ray's object store)"
    )
    # One CPU per task kind: every stage is CPU-bound (the load task prepares the pair, the archive task
    # compresses), and a fractional CPU lets Ray run more tasks than cores, so it starts extra workers (each
    # importing torch, Open3D and Prefect) and kills them again when they idle.
    load: RayResources = Field(default_factory=RayResources)
    coarse: RayResources = Field(default_factory=RayResources)
    icp: RayResources = Field(default_factory=RayResources)
    ndt: RayResources = Field(default_factory=RayResources)
    fuse: RayResources = Field(default_factory=RayResources)
    archive: RayResources = Field(default_factory=RayResources)
