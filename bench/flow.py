"""`medpnet bench flow`: the nightly flow (Prefect + Ray) vs the same pairs in a plain loop, 1 vs 2 Ray workers.

Both sides do the same work per pair: read both scans, coarse -> ICP || NDT -> fuse, write the MCAP result
archive. The plain loop is one process with the models loaded once and the channels in two threads
(registration.pipeline.register). The flow runs after a warm-up run in the same Ray job, so the timed run
measures orchestration (task submission, Prefect state tracking, object store transfers), not Ray's
worker start-up; start-up is reported separately. Overhead = flow wall / plain wall - 1.
"""

from __future__ import annotations

import os
import platform
import shutil
import tempfile
import time
from datetime import date
from pathlib import Path

from bench.common import write_results

DAY = date(2026, 11, 30)


def _plain_loop(inbox: Path, workdir: Path) -> dict:
    from registration.pipeline import PipelineConfig, load_models, register
    from storage.mcap_archive import write_result_archive
    from tasks.pairs import discover_pairs, load_pair

    config = PipelineConfig()
    t0 = time.perf_counter()
    models = load_models(config)
    load_s = time.perf_counter() - t0
    refs = discover_pairs(inbox, DAY, DAY)
    per_pair = []
    t0 = time.perf_counter()
    for ref in refs:
        t1 = time.perf_counter()
        pair = load_pair(ref)
        result = register(pair.source, pair.target, config, models, prior_T_target_source=pair.prior_T_target_source)
        out = workdir / "plain" / f"{ref.pair_id.replace('/', '_')}.mcap"
        write_result_archive(out, result, pair.source, pair.target, config_json=config.model_dump(mode="json"))
        per_pair.append(time.perf_counter() - t1)
    return {"wall_s": time.perf_counter() - t0, "model_load_s": load_s, "pairs": len(refs), "per_pair_s": per_pair}


def _flow(workdir: Path, cpus: int) -> dict:
    import ray

    from flows.reprocess import ReprocessWindow, reprocess
    from flows.runtime import ray_task_runner

    runner = ray_task_runner(num_cpus=cpus)
    init = dict(runner.init_kwargs, num_cpus=cpus, log_to_driver=False)
    t0 = time.perf_counter()
    ray.init(**init)  # owned here, so the flow runs reuse this Ray job's warm workers
    start_s = time.perf_counter() - t0
    try:
        flow = reprocess.with_options(task_runner=runner)
        t0 = time.perf_counter()
        warm = flow(window=ReprocessWindow(date_from=DAY, force=True, part_serials=[_first_serial(workdir)]),
                    workdir=str(workdir))  # fmt: skip
        warm_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        summary = flow(window=ReprocessWindow(date_from=DAY, force=True), workdir=str(workdir))
        wall = time.perf_counter() - t0
    finally:
        ray.shutdown()
    return {
        "wall_s": wall,
        "ray_start_s": start_s,
        "warmup_run_s": warm_s,
        "warmup_pairs": warm["done"],
        "pairs": summary["done"],
        "failed": summary["failed"],
        "stage_seconds_per_pair": summary["pair_seconds"],
    }


def _first_serial(workdir: Path) -> str:
    return sorted(p.name for p in (workdir / "inbox" / DAY.isoformat()).iterdir())[0]


def run(quick: bool, out: Path, n_pairs: int | None = None, points: int | None = None) -> dict:
    """Time N pairs through the flow (1 and 2 Ray CPUs) and through a plain loop; write the JSON to `out`."""
    from flows.runtime import prefect_api
    from storage.datasets import write_inbox_day

    n_pairs = n_pairs or (4 if quick else 10)
    points = points or (30000 if quick else 60000)
    workdir = Path(tempfile.mkdtemp(prefix="medpnet-bench-flow-"))
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    try:
        inbox = workdir / "inbox"
        write_inbox_day(inbox, DAY, n_pairs, 2, 7, points)
        load0 = os.getloadavg()
        plain = _plain_loop(inbox, workdir)
        t0 = time.perf_counter()
        with prefect_api(database=workdir / "prefect.db"):
            server_s = time.perf_counter() - t0
            flows = {str(c): _flow(workdir, c) for c in (2, 1)}
        load1 = os.getloadavg()
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
    per_pair = sorted(plain["per_pair_s"])[len(plain["per_pair_s"]) // 2]
    result = {
        "benchmark": "flow",
        "quick": quick,
        "pairs": n_pairs,
        "points_per_view": points,
        "plain_loop": plain,
        "flow": flows,
        "prefect_server_start_s": server_s,
        "ratios": {
            "overhead_2_workers": flows["2"]["wall_s"] / plain["wall_s"] - 1.0,
            "speedup_2_vs_1_workers": flows["1"]["wall_s"] / flows["2"]["wall_s"],
            "median_plain_pair_s": per_pair,
        },
        "targets": {"overhead_max": 0.10, "for_pairs_of_at_least_s": 1.0},
        "machine": {
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "load_average_before": load0,
            "load_average_after": load1,
            "note": "2 cores shared with other engineers' jobs: timings are noisy",
        },
    }
    return write_results(out, result)
