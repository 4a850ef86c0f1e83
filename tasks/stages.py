"""Thin Prefect tasks over registration + storage: one per stage of a pair, plus archive + catalog.

Every task takes the small `RunSpec` (config, model versions, where results go) and the pair's arrays
(a `PairData`, which prefect_ray hands over as a Ray object ref, so it travels through Ray's object store).
The load task also prepares the pair once (`registration.preprocess.prepare`: stray returns dropped, scale,
voxel levels) and builds the target's range image; the coarse, ICP, NDT and fuse tasks reuse that `Prepared` from
the pair instead of each preparing again.
Prefect caching is off (NO_CACHE): a pair is skipped by its catalog key (content hashes + config
fingerprint + model versions), which also holds across nights, unlike Prefect's default run-scoped key.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import time
from pathlib import Path

import numpy as np
from prefect import task
from prefect.cache_policies import NO_CACHE
from pydantic import BaseModel

from registration import metrics, se3
from registration.results import RegistrationResult, StageResult
from storage.clouds import InputError
from tasks.pairs import PairData, PairRef, load_pair


class RunSpec(BaseModel):
    """What every task of one run needs besides the pair: small, so Prefect's pickled context stays small."""

    pipeline_config: dict  # PipelineConfig.model_dump(mode="json")
    config_fingerprint: str
    model_versions: dict[str, str]
    catalog_path: str
    archive_root: str
    lease_s: float = 3600.0
    previews: bool = False  # render a preview PNG per pair (next to the archive and as its attachment)

    def key(self, ref: PairRef):
        """The catalog key of a pair under this run's config and models."""
        from storage.catalog import PairKey

        return PairKey.make(ref.source_hash, ref.target_hash, self.config_fingerprint, self.model_versions)


class BadScan(ValueError):
    """A scan that cannot be used, with the file named. Picklable (one message argument), so it crosses Ray."""


def _not_bad_input(task, task_run, state) -> bool:
    """Retry transient errors only: a corrupt or missing scan fails the same way every time."""
    try:
        state.result()
    except (InputError, BadScan):
        return False
    except Exception:
        return True
    return True


def stage_task(name: str):
    """Prefect task options shared by the stages; retries are set per run from FlowsConfig."""
    return task(
        name=name,
        cache_policy=NO_CACHE,
        persist_result=False,
        retry_condition_fn=_not_bad_input,
        task_run_name=f"{name} {{pair_name}}",
    )


@functools.lru_cache(maxsize=4)
def _config(config_json: str):
    from registration.pipeline import PipelineConfig

    return PipelineConfig.model_validate_json(config_json)


@functools.lru_cache(maxsize=4)
def _models(config_json: str):
    from registration.pipeline import load_models

    return load_models(_config(config_json))


def _key(spec: RunSpec) -> str:
    return json.dumps(spec.pipeline_config, sort_keys=True)


def config_for(spec: RunSpec):
    """The run's PipelineConfig, parsed once per worker process (the tasks that need no model use this)."""
    return _config(_key(spec))


def pipeline_for(spec: RunSpec):
    """(PipelineConfig, Models) of this run, loaded once per worker process."""
    # Ray workers start with OMP_NUM_THREADS=1; give torch/Open3D the CPUs Ray reserved for the task.
    threads = max(1, int(float(os.environ.get("OMP_NUM_THREADS", "1"))))
    try:
        import torch

        torch.set_num_threads(threads)
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    return config_for(spec), _models(_key(spec))


def prepared(pair: PairData):
    """The pair's Prepared: the one the load task made, or (a pair made elsewhere, e.g. generated) made now."""
    if pair.prepared is None:
        from registration.preprocess import prepare

        pair.prepared = prepare(pair.source, pair.target, None)
    return pair.prepared


@stage_task("load-pair")
def load_pair_task(ref: PairRef, spec: RunSpec, pair_name: str = "") -> PairData:
    """Read both scans of the pair (InputError names a bad file), check them as the pipeline does, prepare once."""
    from registration.preprocess import as_points, prepare
    from registration.visibility import build_views

    try:
        pair = load_pair(ref)
    except InputError as e:
        # storage's InputError does not survive pickling (two-argument __init__): send its message instead.
        raise BadScan(str(e)) from None
    min_points = int(config_for(spec).min_points)
    # Bad input fails the same way on every try: a BadScan, which is not retried.
    try:
        for name, points in zip(ref.names(), (pair.source, pair.target), strict=True):
            as_points(points, name, min_points)
    except ValueError as e:  # names the file (and view)
        raise BadScan(str(e)) from None
    try:
        pair.prepared = prepare(pair.source, pair.target, None)
    except ValueError as e:  # names "source" or "target"
        raise BadScan(f"{ref.pair_id}: {e}") from None
    # The target's range image, once: the coarse task tests poses against it and the fuse task the final pose, each
    # on its own copy of the pair, and each built it again (0.14 s a build at 200k points).
    build_views(pair.prepared, config_for(spec).coarse.visibility)
    return pair


@stage_task("coarse")
def coarse_task(pair: PairData, spec: RunSpec, pair_name: str = "") -> StageResult:
    """Efficient DCP, FPFH+RANSAC and the robot-pose prior; keeps the hypothesis that verifies best."""
    from registration.pipeline import coarse_stage

    config, models = pipeline_for(spec)
    return coarse_stage(pair.source, pair.target, config, models, pair.prior_T_target_source, prepared(pair))


@stage_task("icp")
def icp_task(pair: PairData, coarse: StageResult | None, spec: RunSpec, pair_name: str = "") -> StageResult:
    """Multi-scale ICP seeded with the coarse transform (None: the pair's prior, for training triples)."""
    from registration.icp import align_prepared
    from registration.pipeline import fine_start

    config = config_for(spec)
    # On level caches of its own, as `register`'s channels: the same pose whether or not this worker's copy of the
    # pair was shared with the coarse or NDT task (a task runner without Ray).
    own = prepared(pair).with_own_caches()
    if coarse is None:
        return align_prepared(own.with_init(_seed(pair, coarse)), config.icp)
    start, icp = fine_start(own, coarse, config)  # as `register` starts it
    return align_prepared(start, icp)


@stage_task("ndt")
def ndt_task(pair: PairData, coarse: StageResult | None, spec: RunSpec, pair_name: str = "") -> StageResult:
    """Multi-scale NDT seeded with the coarse transform (None: the pair's prior, for training triples)."""
    from registration.ndt import align_prepared

    return align_prepared(prepared(pair).with_own_caches().with_init(_seed(pair, coarse)), config_for(spec).ndt)


def _seed(pair: PairData, coarse: StageResult | None) -> np.ndarray:
    if coarse is not None:
        return coarse.T_target_source
    return pair.prior_T_target_source if pair.prior_T_target_source is not None else np.eye(4)


@stage_task("fuse")
def fuse_task(
    pair: PairData,
    icp: StageResult,
    ndt: StageResult,
    spec: RunSpec,
    pair_name: str = "",
    coarse: StageResult | None = None,
) -> StageResult:
    """Fusion MLP weight, geodesic blend, epsilon filter; then the final pose's visibility test. With the coarse
    result, a channel that turned away from a kept robot-pose prior is left out, as `register` does."""
    from registration.fusion import fuse_transforms
    from registration.pipeline import prior_fusion_args, review_visibility

    config, models = pipeline_for(spec)
    prior = prior_fusion_args(coarse, {"icp": icp, "ndt": ndt}, config) if coarse is not None else {}
    fused = fuse_transforms(pair.source, pair.target, icp, ndt, config.fusion, model=models.fusion, **prior)
    review_visibility(prepared(pair), fused, config.coarse.visibility)  # as `register` does: scans, sensor frames
    return fused


def pair_metrics(pair: PairData, result: RegistrationResult) -> dict:
    """Catalog metrics: fit, residual, time, and the errors against ground truth when it is known."""
    out = {
        "fitness": float(result.fitness),
        "rmse_mm": float(result.rmse_mm) if np.isfinite(result.rmse_mm) else None,
        "seconds": float(result.seconds),
        "stage_seconds": {k: float(s.seconds) for k, s in result.stages.items()},
    }
    coarse = result.stages.get("coarse")
    if coarse is not None and coarse.extra.get("ambiguous"):
        # Registered, but another pose fitted nearly as well (a near-symmetric part without a prior): to review.
        out["coarse_ambiguous"] = coarse.extra["ambiguous"]
    if result.review:  # that, or the target's sensor rules the final pose out
        out["review"] = result.review
    fused = result.stages.get("fused")
    if fused is not None and fused.extra.get("visibility_violation") is not None:
        out["visibility_violation"] = float(fused.extra["visibility_violation"])
    if pair.gt_T_target_source is not None:
        T, gt = result.T_target_source, pair.gt_T_target_source
        out["rotation_error_deg"] = metrics.rotation_error_deg(T, gt)
        out["translation_error_mm"] = metrics.translation_error_mm(T, gt)
        out["gt_point_rmse_mm"] = metrics.gt_point_rmse_mm(pair.source, T, gt)
    return out


def archive_path(spec: RunSpec, ref: PairRef) -> Path:
    """results/YYYY-MM-DD/<serial>/<k>-<k1>-<key>.mcap: the whole key in the name, so a new config or a newly
    promoted model never overwrites an older result."""
    date, serial, views = ref.pair_id.split("/")
    src, tgt, fingerprint, versions = spec.key(ref).as_tuple()
    models = hashlib.sha256(versions.encode()).hexdigest()[:8]
    name = f"{views}-{src[:8]}{tgt[:8]}-{fingerprint[:8]}-{models}.mcap"
    return Path(spec.archive_root) / "results" / date / serial / name


@stage_task("archive")
def archive_task(
    pair: PairData,
    coarse: StageResult,
    icp: StageResult,
    ndt: StageResult,
    fused: StageResult,
    spec: RunSpec,
    overwrite: bool = False,
    pair_name: str = "",
) -> dict:
    """Write the pair's MCAP result archive; returns the catalog metrics (the flow's driver writes the catalog).

    Without `overwrite`, an archive already complete at the pair's path (its run was cut off after the
    write) is kept and its metrics returned: a pair is never written twice.
    """
    from storage.mcap_archive import read_result_archive, write_result_archive

    path = archive_path(spec, pair.ref)
    if path.is_file() and not overwrite:
        try:
            archive = read_result_archive(path)
            stats = {} if archive.damage else dict(archive.message.get("metrics") or {})
        except Exception:  # a damaged file is rewritten below (atomically)
            stats = {}
        if stats:
            return {**stats, "archive_path": str(path), "archive_reused": True}
    stages = {"coarse": coarse, "icp": icp, "ndt": ndt, "fused": fused}
    result = RegistrationResult(
        T_target_source=fused.T_target_source,
        fitness=fused.fitness,
        rmse_mm=fused.rmse_mm,
        seconds=sum(s.seconds for s in stages.values()),
        stages=stages,
        fusion_weights=dict(fused.extra.get("weights", {})),
        model_versions=dict(spec.model_versions),
        config_fingerprint=spec.config_fingerprint,
    )
    from registration.pipeline import fused_failure

    failure = fused_failure(fused, config_for(spec))
    if failure:
        # As registration.pipeline.register decides: archived for inspection, but the pair failed.
        result.error = f"no trustworthy alignment: {failure}; {fused.message}"
    stats = pair_metrics(pair, result)
    stats["T_target_source"] = se3.as_list(result.T_target_source)
    if result.error:
        stats["error"] = result.error
    t0 = time.perf_counter()
    attachments = {}
    if spec.previews:
        from storage.previews import preview_path, render_preview

        try:
            png = render_preview(pair.source, pair.target, result.T_target_source, out_png=preview_path(path))
            attachments["preview.png"] = png
            stats["preview_path"] = str(preview_path(path))
        except Exception as exc:  # a picture is never worth failing a registered pair for
            stats["preview_error"] = f"{type(exc).__name__}: {exc}"
    write_result_archive(
        path,
        result,
        pair.source,
        pair.target,
        config_json=spec.pipeline_config,
        attachments=attachments,
        metrics=stats,
        pair={
            "pair_id": pair.ref.pair_id,
            "part_serial": pair.ref.part_serial,
            "family": pair.ref.family,
            "source_hash": pair.ref.source_hash,
            "target_hash": pair.ref.target_hash,
        },
    )
    stats["archive_seconds"] = time.perf_counter() - t0
    stats["archive_path"] = str(path)
    return stats
