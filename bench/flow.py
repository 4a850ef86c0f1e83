"""`medpnet bench flow`: the nightly flow (Prefect + Ray) vs the same pairs in a plain loop, 1 vs 2 Ray workers.

Both sides do the same work per pair: read both scans, coarse -> ICP || NDT -> fuse, write the MCAP result
archive (no preview PNG on either side: a picture is work, not orchestration). The plain loop is one process
with the models loaded once and the channels in two threads (registration.pipeline.register). The flow runs
after a warm-up run in the same Ray job (one pair per Ray CPU, so every worker has imported its libraries and
loaded the models), so the timed run measures orchestration (task submission, Prefect state tracking, object
store transfers), not Ray's worker start-up; start-up is reported separately. Overhead = flow wall / plain
wall - 1; the per-pair cost outside the stages comes from the 1-CPU run, where the tasks run one at a time.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from datetime import date
from pathlib import Path

from prefect import flow, task
from prefect.cache_policies import NO_CACHE

from bench.common import machine, now_utc, write_results

DAY = date(2026, 11, 30)


@task(cache_policy=NO_CACHE, persist_result=False)
def _bare(previous: int | None = None, hold_s: float = 0.0) -> int:
    """Only the task machinery (Ray dispatch, Prefect's task engine and state events); returns the worker's pid.

    It imports what the stage tasks import, so a task that lands on a fresh worker pays the same start-up.
    """
    import tasks.stages  # noqa: F401  (torch, Open3D, registration)

    time.sleep(hold_s)
    return os.getpid()


@flow(name="bench-task-overhead")
def _bare_flow(n: int, num_cpus: float, hold_s: float) -> dict:
    """A chain of n bare tasks (latency per task), then n bare tasks at once holding hold_s each (worker count)."""
    from prefect_ray.context import remote_options

    with remote_options(num_cpus=1.0, max_retries=0):
        t0 = time.perf_counter()
        _bare.submit().result()  # starts a worker (imports included)
        first_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        fut = None
        for _ in range(n):
            fut = _bare.submit(fut)  # each waits for the previous one: nothing overlaps
        fut.result()
        chain_s = (time.perf_counter() - t0) / n
    with remote_options(num_cpus=num_cpus, max_retries=0):
        t0 = time.perf_counter()
        pids = {f.result() for f in [_bare.submit(None, hold_s) for _ in range(n)]}
        parallel_s = time.perf_counter() - t0
    return {"first_task_s": first_s, "chain_s_per_task": chain_s, "parallel_wall_s": parallel_s, "workers": len(pids)}


def _task_overhead(cpus: int, n: int = 16, hold_s: float = 0.5) -> dict:
    """Per-task cost of Prefect + Ray on bare tasks, and how many Ray workers whole vs half-CPU tasks start."""
    import ray

    from flows.runtime import ray_task_runner

    runner = ray_task_runner(num_cpus=cpus)
    out = {"tasks": n, "hold_s": hold_s}
    for num_cpus in (1.0, 0.5):
        ray.init(**dict(runner.init_kwargs, num_cpus=cpus, log_to_driver=False))  # fresh workers for each
        try:
            got = _bare_flow.with_options(task_runner=runner)(n, num_cpus, hold_s)
        finally:
            ray.shutdown()
        ideal = n * hold_s / min(n, int(cpus / num_cpus))
        out[f"num_cpus_{num_cpus}"] = {**got, "parallel_ideal_s": ideal}
    return out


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
        warm = flow(window=ReprocessWindow(date_from=DAY, force=True, part_serials=_serials(workdir)[:cpus]),
                    workdir=str(workdir))  # fmt: skip
        warm_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        summary = flow(window=ReprocessWindow(date_from=DAY, force=True), workdir=str(workdir))
        wall = time.perf_counter() - t0
    finally:
        ray.shutdown()
    stages = summary["pair_seconds"]
    return {
        "wall_s": wall,
        "ray_start_s": start_s,
        "warmup_run_s": warm_s,
        "warmup_pairs": warm["done"],
        "pairs": summary["done"],
        "failed": summary["failed"],
        "stage_seconds_per_pair": stages,
        # CPU-seconds of work outside the registration stages per pair (load + prepare, archive, orchestration)
        "outside_stages_s_per_pair": (wall * cpus - sum(stages)) / max(1, len(stages)),
    }


def _serials(workdir: Path) -> list[str]:
    return sorted(p.name for p in (workdir / "inbox" / DAY.isoformat()).iterdir())


def run(quick: bool, out: Path, n_pairs: int | None = None, points: int | None = None) -> dict:
    """Time N pairs through the flow (1 and 2 Ray CPUs) and through a plain loop; write the JSON to `out`."""
    from flows.runtime import prefect_api
    from storage.datasets import write_inbox_day

    n_pairs = n_pairs or (4 if quick else 10)
    points = points or (30000 if quick else 60000)
    workdir = Path(tempfile.mkdtemp(prefix="medpnet-bench-flow-"))
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")
    previews = os.environ.get("MEDPNET_FLOWS__PREVIEWS")
    os.environ["MEDPNET_FLOWS__PREVIEWS"] = "false"  # the plain loop renders none either
    try:
        inbox = workdir / "inbox"
        write_inbox_day(inbox, DAY, n_pairs, 2, 7, points)
        started = now_utc()
        load0 = os.getloadavg()
        plain = _plain_loop(inbox, workdir)
        t0 = time.perf_counter()
        with prefect_api(database=workdir / "prefect.db"):
            server_s = time.perf_counter() - t0
            bare = _task_overhead(2)
            flows = {str(c): _flow(workdir, c) for c in (2, 1)}
        load1 = os.getloadavg()
    finally:
        shutil.rmtree(workdir, ignore_errors=True)
        if previews is None:
            os.environ.pop("MEDPNET_FLOWS__PREVIEWS", None)
        else:
            os.environ["MEDPNET_FLOWS__PREVIEWS"] = previews
    per_pair = sorted(plain["per_pair_s"])[len(plain["per_pair_s"]) // 2]
    result = {
        "benchmark": "flow",
        "quick": quick,
        "pairs": n_pairs,
        "points_per_view": points,
        "plain_loop": plain,
        "flow": flows,
        "bare_tasks": bare,
        "prefect_server_start_s": server_s,
        "ratios": {
            "overhead_2_workers": flows["2"]["wall_s"] / plain["wall_s"] - 1.0,
            "overhead_1_worker": flows["1"]["wall_s"] / plain["wall_s"] - 1.0,
            "speedup_2_vs_1_workers": flows["1"]["wall_s"] / flows["2"]["wall_s"],
            "plain_s_per_pair": plain["wall_s"] / max(1, plain["pairs"]),
            "flow_2_workers_s_per_pair": flows["2"]["wall_s"] / max(1, flows["2"]["pairs"]),
            "flow_1_worker_s_per_pair": flows["1"]["wall_s"] / max(1, flows["1"]["pairs"]),
            "median_plain_pair_s": per_pair,
        },
        "targets": {"overhead_max": 0.10, "for_pairs_of_at_least_s": 1.0},
        "machine": machine(
            load_average_before=load0,
            load_average_after=load1,
            note="2 cores shared with other engineers' jobs: timings are noisy",
        ),
        "started": started,
    }
    return write_results(out, result)
