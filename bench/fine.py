"""`medpnet bench fine`: tables 2 and 3 of the paper and the scale curve, ours against the peers.

Every method starts from the same centroid alignment (translation between the two clouds' centroids)
of the same generated pair; rmse_mm is the ground-truth point RMSE on the clean source
(registration.metrics.gt_point_rmse_mm). seconds: wall time of the call (inputs as numpy arrays;
everything the method needs - normals, downsampling, trees - is inside). peak_mb: peak RSS above the
RSS before the call, sampled every 5 ms by a thread with psutil (for PCL, the child process's RSS).
Each row is one (method, condition): errors are the mean over the condition's pairs, seconds the median.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import psutil

from bench import peers
from bench.common import machine, now_utc, write_results
from registration import metrics, se3
from registration.channels import run_channels
from registration.icp import multiscale_icp
from registration.ndt import multiscale_ndt
from registration.synthetic import FAMILIES, make_pair

OURS = ("multiscale_icp", "multiscale_ndt", "channels_parallel")
PEER_NAMES = ("open3d_icp", "open3d_gicp", "open3d_ndt", "small_gicp", "small_vgicp", "pcl_ndt", "pcl_icp")

# (condition, make_pair overrides); every condition name says clean or noisy.
TABLE2 = [
    ("table2_clean", {}),
    ("table2_noisy_0.1mm", {"noise_mm": 0.1}),
    ("table2_noisy_0.5mm_outliers", {"noise_mm": 0.5, "outlier_fraction": 0.01}),
]
TABLE3 = [(f"table3_rot{d}_clean", {"rotation_deg": float(d), "translation_mm": 100.0}) for d in (10, 20, 30)] + [
    (f"table3_trans{t}_clean", {"rotation_deg": 10.0, "translation_mm": float(t)}) for t in (100, 500, 1000)
]


class PeakRSS:
    """Peak resident memory above the starting level while the block runs (MiB), sampled every 5 ms."""

    def __enter__(self):
        self._proc = psutil.Process()
        self._base = self._proc.memory_info().rss
        self._peak = self._base
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._stop.is_set():
            self._peak = max(self._peak, self._proc.memory_info().rss)
            self._stop.wait(0.005)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        self._peak = max(self._peak, self._proc.memory_info().rss)
        self.mb = (self._peak - self._base) / 2**20
        return False


def _ours(name: str) -> Callable:
    if name == "multiscale_icp":
        return lambda s, t, init, scale: multiscale_icp(s, t, init).T_target_source
    if name == "multiscale_ndt":
        return lambda s, t, init, scale: multiscale_ndt(s, t, init).T_target_source
    return None


def _call(method: str, pair, init: np.ndarray, scale: peers.Scale, pcl_timeout_s: float) -> dict:
    """One method on one pair: errors against ground truth, seconds, peak MiB (or an error note)."""
    gt = pair.T_target_source
    clean = pair.clean_source if pair.clean_source is not None else pair.source
    cpu = None  # process CPU seconds, all threads: less sensitive than wall time to a shared machine's load
    try:
        if method.startswith("pcl_"):
            T, seconds, peak = peers.run_pcl(method, pair.source, pair.target, init, scale, pcl_timeout_s)
        elif method == "channels_parallel":
            with PeakRSS() as mem:
                t0, c0 = time.perf_counter(), time.process_time()
                icp, ndt = run_channels(pair.source, pair.target, init)
                seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            peak = mem.mb
            # Both channels feed the fusion stage: report the worse one, not a ground-truth pick.
            errs = [metrics.gt_point_rmse_mm(clean, r.T_target_source, gt) for r in (icp, ndt)]
            T = (icp, ndt)[int(np.argmax(errs))].T_target_source
        else:
            fn = _ours(method) or peers.PEERS[method]
            with PeakRSS() as mem:
                t0, c0 = time.perf_counter(), time.process_time()
                T = fn(pair.source, pair.target, init, scale)
                seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
            peak = mem.mb
    except (TimeoutError, RuntimeError, FileNotFoundError) as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}
    if not np.all(np.isfinite(T)):
        return {"error": "non-finite transform", "seconds": seconds}
    return {
        "rmse_mm": metrics.gt_point_rmse_mm(clean, T, gt),
        "rot_err_deg": metrics.rotation_error_deg(T, gt),
        "trans_err_mm": metrics.translation_error_mm(T, gt),
        "seconds": seconds,
        "peak_mb": peak,
        "cpu_seconds": cpu,
    }


def _row(method: str, condition: str, n_points: int, calls: list[dict]) -> dict:
    ok = [c for c in calls if "error" not in c]
    if not ok:
        return {
            "method": method, "condition": condition, "n_points": n_points, "rmse_mm": None,
            "rot_err_deg": None, "trans_err_mm": None, "seconds": None, "peak_mb": None,
        }  # fmt: skip
    # A failed call counts as failed in the accuracy: rmse is over the calls that returned.
    return {
        "method": method,
        "condition": condition,
        "n_points": n_points,
        "rmse_mm": float(np.mean([c["rmse_mm"] for c in ok])),
        "rot_err_deg": float(np.mean([c["rot_err_deg"] for c in ok])),
        "trans_err_mm": float(np.mean([c["trans_err_mm"] for c in ok])),
        "seconds": float(np.median([c["seconds"] for c in ok])),
        "peak_mb": float(max(c["peak_mb"] for c in ok)),
    }


def _centroid_init(pair) -> np.ndarray:
    return se3.make_T(None, pair.target.mean(axis=0) - pair.source.mean(axis=0))


def _pairs(condition_overrides: dict, n_points: int, seeds: list[int]):
    for seed in seeds:
        kw = {"rotation": "fixed", "rotation_deg": 10.0, "translation": "fixed", "translation_mm": 100.0}
        kw.update(condition_overrides)
        yield make_pair(seed, family=FAMILIES[seed % len(FAMILIES)], n_points=n_points, **kw)


def _ratio(rows: list[dict], num: str, den: str, key: str, prefix: str = "table") -> float | None:
    """Median over the shared table conditions of num/den for one key."""
    by = {(r["method"], r["condition"]): r for r in rows if r["condition"].startswith(prefix)}
    vals = []
    for (m, cond), r in by.items():
        other = by.get((den, cond))
        if m == num and other and r[key] is not None and other[key] not in (None, 0):
            vals.append(r[key] / other[key])
    return float(np.median(vals)) if vals else None


def _slope(rows: list[dict], method: str) -> float | None:
    """Exponent b of seconds ~ n^b from a log-log fit over the scale rows (n log n reads as about 1.05-1.1)."""
    pts = [(r["n_points"], r["seconds"]) for r in rows if r["method"] == method and r["condition"].startswith("scale")]
    pts = [(n, s) for n, s in pts if s]
    if len(pts) < 3:
        return None
    n, s = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(n, s, 1)[0])


def _parallel_modes(pair, repeats: int) -> dict:
    """Median seconds of run_channels as threads, as processes, and one after the other, on one pair."""
    init = _centroid_init(pair)
    out = {}
    for label, kw in (("threads", {}), ("processes", {"mode": "processes"}), ("sequential", {"parallel": False})):
        times = []
        for _ in range(repeats + (1 if label == "processes" else 0)):  # the first process call starts the pool
            t0 = time.perf_counter()
            run_channels(pair.source, pair.target, init, **kw)
            times.append(time.perf_counter() - t0)
        if label == "processes":
            times = times[1:]
        out[label] = float(np.median(times))
    out["n_points"] = len(pair.source)
    return out


def run(
    quick: bool,
    out: Path,
    progress: Callable[[int], None] | None = None,
    sections: tuple[str, ...] = ("tables", "scale"),
    scale_ns: list[int] | None = None,
    scale_methods: tuple[str, ...] | None = None,
    **_,
) -> dict:
    """Run the benchmark (tables 2-3, then the scale curve), write the JSON to `out`, return it."""
    started = now_utc()
    load_at_start = list(os.getloadavg())
    advance = progress or (lambda n=1: None)
    pcl = peers.pcl_available()
    table_n = 20_000 if quick else 200_000
    seeds = [0] if quick else [0, 1]
    conditions = TABLE2 + (TABLE3 if not quick else [TABLE3[2], TABLE3[5]])
    default_ns = [10_000, 30_000, 100_000, 200_000] if quick else [10_000, 100_000, 200_000, 1_000_000, 5_000_000]
    scale_ns = scale_ns or default_ns
    scale_methods = scale_methods or (*OURS, "open3d_icp", "small_gicp")
    notes = []
    methods = list(OURS) + [m for m in PEER_NAMES if not m.startswith("pcl_") or pcl[m]]
    for m in PEER_NAMES:
        if m.startswith("pcl_") and not pcl[m]:
            notes.append(f"{m} skipped: {peers.PCL_BINARIES[m]} not installed (make bench-deps installs pcl-tools)")
    pcl_timeout = 10.0 if quick else 60.0
    rows: list[dict] = []
    errors: list[str] = []
    cpu_seconds: dict[str, float] = {}
    t_start = time.perf_counter()
    budget_s = 110.0 if quick else 40 * 60.0  # past it, the remaining scale sizes are skipped (noted)

    def measure(cond: str, pairs: list, names, n: int):
        for method in names:
            calls = []
            for pair in pairs:
                c = _call(method, pair, _centroid_init(pair), peers.Scale.of(pair.target), pcl_timeout)
                if "error" in c:
                    errors.append(f"{method} / {cond} / seed {pair.seed}: {c['error']}")
                calls.append(c)
            rows.append(_row(method, cond, n, calls))
            cpus = [c["cpu_seconds"] for c in calls if c.get("cpu_seconds") is not None]
            if cpus:
                cpu_seconds[f"{method}/{cond}"] = float(np.median(cpus))
            advance(1)

    for cond, kw in conditions if "tables" in sections else []:
        pairs = list(_pairs(kw, table_n, seeds))
        # PCL's ICP is slow at full size: one pair per condition keeps the run bounded.
        names = [m for m in methods if m != "pcl_icp"]
        if cond.startswith("table3") and not quick:
            # Table 3 compares ICP, NDT and MDR: the single-scale Open3D/small_gicp/PCL peers, not every variant.
            names = [m for m in names if m not in ("open3d_gicp", "small_vgicp")]
        measure(cond, pairs, names, table_n)
        if "pcl_icp" in methods and (cond.startswith("table2") if not quick else cond == "table2_clean"):
            measure(cond, pairs[:1], ["pcl_icp"], table_n)
    modes = _parallel_modes(next(_pairs({}, table_n, [0])), repeats=1 if quick else 3) if "tables" in sections else {}
    for n in scale_ns if "scale" in sections else []:
        if time.perf_counter() - t_start > budget_s:
            notes.append(f"scale sizes from {n} up skipped: the run passed its {budget_s:.0f} s budget")
            break
        pair = next(_pairs({}, n, [0]))
        # Quick: only ours and the fastest peers on the curve; full: every peer up to 2e5, then the fastest.
        names = scale_methods if (quick or n > 200_000) else [m for m in methods if m != "pcl_icp"]
        measure(f"scale_{n:.0e}_clean".replace("+0", ""), [pair], names, n)
        del pair

    ratios = {
        "icp_time_vs_open3d_icp": _ratio(rows, "multiscale_icp", "open3d_icp", "seconds"),
        "icp_rmse_vs_open3d_icp": _ratio(rows, "multiscale_icp", "open3d_icp", "rmse_mm"),
        "icp_time_vs_small_gicp": _ratio(rows, "multiscale_icp", "small_gicp", "seconds"),
        "icp_rmse_vs_small_gicp": _ratio(rows, "multiscale_icp", "small_gicp", "rmse_mm"),
        "ndt_time_vs_open3d_ndt": _ratio(rows, "multiscale_ndt", "open3d_ndt", "seconds"),
        "ndt_rmse_vs_open3d_ndt": _ratio(rows, "multiscale_ndt", "open3d_ndt", "rmse_mm"),
        "ndt_time_vs_pcl_ndt": _ratio(rows, "multiscale_ndt", "pcl_ndt", "seconds"),
        "ndt_rmse_vs_pcl_ndt": _ratio(rows, "multiscale_ndt", "pcl_ndt", "rmse_mm"),
        "channels_time_vs_small_gicp": _ratio(rows, "channels_parallel", "small_gicp", "seconds"),
        "channels_rmse_vs_small_gicp": _ratio(rows, "channels_parallel", "small_gicp", "rmse_mm"),
        "parallel_threads_vs_sequential": modes["threads"] / modes["sequential"] if modes else None,
        "parallel_processes_vs_threads": modes["processes"] / modes["threads"] if modes else None,
        "scale_exponent_channels_parallel": _slope(rows, "channels_parallel"),
        "scale_exponent_multiscale_icp": _slope(rows, "multiscale_icp"),
        "scale_exponent_multiscale_ndt": _slope(rows, "multiscale_ndt"),
        "scale_exponent_small_gicp": _slope(rows, "small_gicp"),
    }
    result = {
        "rows": rows,
        "ratios": ratios,
        "machine": machine(
            load_average_at_start=load_at_start,
            quick=quick,
            pairs_per_condition=len(seeds),
            init="centroid alignment of the two clouds (same for every method)",
            parallel_modes_seconds=modes,
            pcl_binaries=pcl,
            pcl_seconds_include="process start, PCD read and write (PCL has no in-process Python API here)",
            peak_mb_method="peak RSS above the pre-call RSS, psutil sampled every 5 ms (child RSS for PCL); memory "
            "the allocator already holds from earlier calls is not counted again, so repeated calls read low",
            cpu_seconds=cpu_seconds,
            wall_seconds_total=time.perf_counter() - t_start,
            notes=notes,
            errors=errors,
        ),
        "started": started,
    }
    return write_results(out, result)
