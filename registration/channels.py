"""The MDR stage's two fine channels, multi-scale ICP and multi-scale NDT, run side by side for one pair.

Both channels share one `Prepared` pair (input checks, scale estimate, stray-return filter and the
voxel pyramid cache), so that work is done once. Threads are the default: Open3D's C++ loops and
numpy's array kernels release the GIL, the arrays are shared without copies, and nothing is pickled
(legacy Open3D clouds cannot be). bench/fine.py measures threads against processes and against
running the two one after the other; the figures are in bench/results/fine.json ("parallel_modes").
"""

from __future__ import annotations

import time
from concurrent.futures import Future, ProcessPoolExecutor, ThreadPoolExecutor
from typing import Literal

import numpy as np

from registration import icp as icp_mod
from registration import ndt as ndt_mod
from registration.icp import ICPConfig
from registration.ndt import NDTConfig
from registration.preprocess import Prepared, prepare
from registration.results import StageResult

_threads: ThreadPoolExecutor | None = None
_processes: ProcessPoolExecutor | None = None


def channel_pool() -> ThreadPoolExecutor:
    """The process's two channel threads (created on first use)."""
    global _threads
    if _threads is None:
        _threads = ThreadPoolExecutor(max_workers=2, thread_name_prefix="mdr-channel")
    return _threads


def _process_pool() -> ProcessPoolExecutor:
    global _processes
    if _processes is None:
        import multiprocessing as mp

        # forkserver: forking a process that already runs Open3D's thread pool can deadlock.
        _processes = ProcessPoolExecutor(max_workers=2, mp_context=mp.get_context("forkserver"))
    return _processes


def _failed(method: str, init: np.ndarray, exc: BaseException, seconds: float) -> StageResult:
    return StageResult(method, init, seconds=seconds, message=f"{method} raised {type(exc).__name__}: {exc}")


def _icp_in_child(source, target, init, config_json: str) -> StageResult:
    return icp_mod.multiscale_icp(source, target, init, ICPConfig.model_validate_json(config_json))


def _ndt_in_child(source, target, init, config_json: str) -> StageResult:
    return ndt_mod.multiscale_ndt(source, target, init, NDTConfig.model_validate_json(config_json))


def submit_channels(
    source,
    target,
    init_T_target_source,
    icp_config: ICPConfig | None = None,
    ndt_config: NDTConfig | None = None,
    prepared: Prepared | None = None,
) -> tuple[Future, Future]:
    """Start both channels on the shared two-thread pool; `collect_channels` waits for them.

    Work submitted to `channel_pool()` after this queues behind the channels and starts on the first free
    thread (NDT usually ends well before ICP): the pipeline builds the fusion's residual surface there.
    """
    p = _prepared(source, target, init_T_target_source, prepared)
    pool = channel_pool()
    # Each channel on level caches of its own (`Prepared.with_own_caches`): the same levels whichever runs first.
    return pool.submit(icp_mod.align_prepared, p.with_own_caches(), icp_config or ICPConfig()), pool.submit(
        ndt_mod.align_prepared, p.with_own_caches(), ndt_config or NDTConfig()
    )


def collect_channels(futures: tuple[Future, Future], init_T_target_source) -> tuple[StageResult, StageResult]:
    """(icp, ndt) from `submit_channels`; a channel that raised becomes a not-converged result, never an exception."""
    t0 = time.perf_counter()
    init = np.asarray(init_T_target_source, dtype=np.float64)
    out = []
    for method, fut in zip(("multiscale_icp", "multiscale_ndt"), futures, strict=True):
        try:
            out.append(fut.result())
        except Exception as exc:
            out.append(_failed(method, init, exc, time.perf_counter() - t0))
    return out[0], out[1]


def _prepared(source, target, init_T_target_source, prepared: Prepared | None) -> Prepared:
    if prepared is not None:
        # A verification voxel belongs to the guess it verified: another guess starts unverified.
        init = np.asarray(init_T_target_source, dtype=np.float64)
        same = init.shape == (4, 4) and np.allclose(init, prepared.init_T_target_source, rtol=0.0, atol=1e-9)
        return prepared.with_init(init_T_target_source, prepared.init_voxel_mm if same else None)
    return prepare(source, target, init_T_target_source)


def run_channels(
    source,
    target,
    init_T_target_source,
    icp_config: ICPConfig | None = None,
    ndt_config: NDTConfig | None = None,
    parallel: bool = True,
    mode: Literal["threads", "processes"] = "threads",
    prepared: Prepared | None = None,
) -> tuple[StageResult, StageResult]:
    """(icp, ndt) results for one pair, both seeded with init_T_target_source; a failing channel never raises.

    Bad input (wrong shape, NaN, a non-rigid init) raises ValueError naming it, before either channel runs.
    `prepared` (the same pair, already prepared, e.g. by the coarse stage) is reused instead of preparing again.
    """
    icp_config = icp_config or ICPConfig()
    ndt_config = ndt_config or NDTConfig()
    p = _prepared(source, target, init_T_target_source, prepared)
    init = p.init_T_target_source
    t0 = time.perf_counter()
    if not parallel:
        results = []
        for method, fn, cfg in (
            ("multiscale_icp", icp_mod.align_prepared, icp_config),
            ("multiscale_ndt", ndt_mod.align_prepared, ndt_config),
        ):
            try:
                results.append(fn(p.with_own_caches(), cfg))  # as in parallel: neither sees the other's levels
            except Exception as exc:  # a channel's bug must not lose the other channel's answer
                results.append(_failed(method, init, exc, time.perf_counter() - t0))
        return results[0], results[1]
    if mode == "processes":
        pool = _process_pool()
        futures = (
            pool.submit(_icp_in_child, source, target, init, icp_config.model_dump_json()),
            pool.submit(_ndt_in_child, source, target, init, ndt_config.model_dump_json()),
        )
        return collect_channels(futures, init)
    return collect_channels(submit_channels(source, target, init, icp_config, ndt_config, p), init)
