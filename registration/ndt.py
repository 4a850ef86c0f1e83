"""Multi-scale NDT (paper section 3.4, the NDT channel of MDR): Magnusson's point-to-distribution NDT.

The target becomes one Gaussian per occupied cell at each resolution; the source pose maximises
sum_i exp(-d2/2 q_i^T Sigma_i^-1 q_i), q_i = T x_i - mu_i (Magnusson 2009, eq. 6.9-6.10 with a
unit-free d2). Each resolution's pose seeds the next, coarse to fine. Steps are Gauss-Newton on SE(3)
(the positive part of the Newton Hessian, so every step descends) with Levenberg damping and a
backtracking line search. The cell statistics (count, sum x, sum x x^T) are built once at the finest
resolution and summed upwards, so every coarser level is exact and cheap. Coarse levels score each
point against its cell and the 6 face neighbours (a wider basin); fine levels use the one cell.

Open3D 0.20's `registration_ndt` measured fragile here (it does not converge from a few degrees off
even at coarse resolutions) and slower; bench/fine.py keeps it as the `open3d_ndt` peer.
"""

from __future__ import annotations

import time

import numpy as np
from pydantic import Field

from registration import se3
from registration.config import Config
from registration.preprocess import Prepared, prepare, random_subset, run_guarded, subset_spacing_mm, voxel_keys
from registration.results import StageResult

_NEIGHBOURS7 = np.array([[0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]])


class NDTConfig(Config):
    """Multi-scale NDT; the defaults register 200k-point scans of 100-500 mm parts to about 0.01 mm."""

    resolutions_mm: list[float] | None = Field(None, description="explicit cell sizes, coarse to fine; None = auto")
    coarse_fraction: float = Field(0.25, gt=0, description="coarsest cell / target bounding-box diagonal")
    fine_spacings: float = Field(4.0, gt=0, description="finest cell in units of the target point spacing")
    source_voxel_ratio: float = Field(0.5, gt=0, description="source voxel / cell size on all but the final level")
    final_source_points: int = Field(20_000, ge=0, description="raw source points at the finest level (0 = all)")
    neighbour_levels: int = Field(2, ge=0, description="the coarsest levels that also score the 6 face neighbours")
    min_points_per_cell: int = Field(6, ge=4)
    eigen_ratio: float = Field(0.01, gt=0, le=1, description="finest level: smallest covariance eigenvalue / largest")
    coarse_eigen_ratio: float = Field(0.3, gt=0, le=1, description="the same at the coarsest level (wide basin)")
    in_plane_inflation: float = Field(10.0, ge=1, description="finest level: in-plane variances x this (1 = classic)")
    d2: float = Field(0.5, gt=0, description="width of the score Gaussian (Magnusson's d2, unit-free here)")
    max_iterations: int = Field(40, ge=1, description="per level")
    tolerance: float = Field(0.01, gt=0, description="a level has converged when a step moves points < this x cell")
    final_tolerance: float = Field(2e-4, gt=0, description="the same at the finest level")
    inlier_mahalanobis: float = Field(3.0, gt=0, description="fitness counts points within this many sigmas")
    min_fitness: float = Field(0.5, ge=0, le=1, description="below this inlier fraction the result is not trusted")
    seed: int = 0


def resolutions(extent_mm: float, spacing_mm: float, config: NDTConfig, subset_spacing: float = 0.0) -> list[float]:
    """Cell sizes coarse to fine: halving from extent x coarse_fraction to fine_spacings x spacing.

    Cells never go finer than the final source subset's spacing: past that a cell sees fewer source
    points than it has target points, and on dense clouds the extra levels only cost time.
    """
    if config.resolutions_mm:
        return list(config.resolutions_mm)
    out = [extent_mm * config.coarse_fraction]
    fine = max(spacing_mm * config.fine_spacings, subset_spacing)
    while out[-1] / 2.0 >= fine * 0.99:
        out.append(out[-1] / 2.0)
    return out


class CellGrid:
    """Gaussians of one resolution: sorted cell keys, means, inverse covariances, smallest-eigenvector normals."""

    def __init__(self, resolution, keys, count, s1, s2, min_points: int, eigen_ratio: float, inflation: float = 1.0):
        self.resolution = resolution
        ok = count >= min_points
        keys, count, s1, s2 = keys[ok], count[ok], s1[ok], s2[ok]
        mean = s1 / count[:, None]
        cov = s2 / count[:, None, None] - mean[:, :, None] * mean[:, None, :]
        cov *= (count / np.maximum(count - 1, 1))[:, None, None]
        w, v = np.linalg.eigh(cov)
        # Clamp flat directions (Magnusson): a planar cell keeps a finite thickness.
        w = np.maximum(w, np.maximum(w[:, 2:3] * eigen_ratio, 1e-12))
        # In-plane pull depends on how each view happened to sample the cell, not on the pose: damp it.
        w[:, 1:] *= inflation
        self.keys = keys
        self.mean = mean
        self.inv_cov = np.einsum("nij,nj,nkj->nik", v, 1.0 / w, v)
        self.normal = v[:, :, 0]

    def __len__(self) -> int:
        return len(self.keys)

    def lookup(self, points: np.ndarray, neighbours: bool) -> tuple[np.ndarray, np.ndarray]:
        """(point index, cell index) pairs for the cell containing each point (and its 6 neighbours)."""
        if len(self.keys) == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        base = np.floor(points / self.resolution).astype(np.int64)
        offsets = _NEIGHBOURS7 if neighbours else _NEIGHBOURS7[:1]
        pi, ci = [], []
        for off in offsets:
            k = _pack(base + off)
            j = np.searchsorted(self.keys, k)
            j = np.minimum(j, len(self.keys) - 1)
            hit = self.keys[j] == k
            pi.append(np.nonzero(hit)[0])
            ci.append(j[hit])
        return np.concatenate(pi), np.concatenate(ci)


def _pack(idx: np.ndarray) -> np.ndarray:
    idx = idx + (1 << 20)
    np.clip(idx, 0, (1 << 21) - 1, out=idx)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def _unpack(keys: np.ndarray) -> np.ndarray:
    mask = (1 << 21) - 1
    return np.stack([(keys >> 42) & mask, (keys >> 21) & mask, keys & mask], axis=1) - (1 << 20)


def build_grids(target: np.ndarray, res: list[float], config: NDTConfig) -> list[CellGrid]:
    """One CellGrid per resolution; statistics accumulate at the finest and are summed into the coarser.

    Cells nest only for sizes that are powers of two of the finest; other sizes are built from the points.
    """
    finest = min(res)
    keys = voxel_keys(target, finest)
    uniq, inv = np.unique(keys, return_inverse=True)
    n = len(uniq)
    count = np.bincount(inv, minlength=n).astype(np.float64)
    s1 = np.stack([np.bincount(inv, weights=target[:, a], minlength=n) for a in range(3)], axis=1)
    s2 = np.empty((n, 3, 3))
    for a in range(3):
        for b in range(a, 3):
            s2[:, a, b] = s2[:, b, a] = np.bincount(inv, weights=target[:, a] * target[:, b], minlength=n)
    base_idx = _unpack(uniq)
    grids = []
    for level, r in enumerate(res):
        ratio = _eigen_ratio(level, len(res), config)
        inflation = config.in_plane_inflation if level == len(res) - 1 else 1.0
        shift = np.log2(r / finest)
        if abs(shift - round(shift)) < 1e-6:
            idx = base_idx >> int(round(shift))  # floor division by 2^k, exact for the offset-free indices
            k = _pack(idx)
            u, j = np.unique(k, return_inverse=True)
            m = len(u)
            c = np.bincount(j, weights=count, minlength=m)
            t1 = np.stack([np.bincount(j, weights=s1[:, a], minlength=m) for a in range(3)], axis=1)
            t2 = np.stack([np.bincount(j, weights=s2[:, a, b], minlength=m) for a in range(3) for b in range(3)], 1)
            grids.append(CellGrid(r, u, c, t1, t2.reshape(m, 3, 3), config.min_points_per_cell, ratio, inflation))
        else:
            cfg = config.model_copy(
                update={"eigen_ratio": ratio, "coarse_eigen_ratio": ratio, "in_plane_inflation": inflation}
            )
            grids.extend(build_grids(target, [r], cfg))
    return grids


def _eigen_ratio(level: int, n_levels: int, config: NDTConfig) -> float:
    """Geometric schedule from coarse_eigen_ratio to eigen_ratio: round cells while far, flat cells when close."""
    if n_levels <= 1:
        return config.eigen_ratio
    a = level / (n_levels - 1)
    return float(config.coarse_eigen_ratio ** (1 - a) * config.eigen_ratio**a)


def _score(grid: CellGrid, x: np.ndarray, neighbours: bool, d2: float, with_derivatives: bool):
    """Score -sum exp(-d2/2 m) (lower is better) and, optionally, its gradient and Gauss-Newton Hessian.

    Derivatives are for a left perturbation about the points' centroid c: x' = exp(xi) (x - c) + c.
    """
    pi, ci = grid.lookup(x, neighbours)
    if len(pi) == 0:
        return 0.0, None, None, pi, ci
    q = x[pi] - grid.mean[ci]
    A = grid.inv_cov[ci]
    Aq = np.matmul(A, q[:, :, None])[:, :, 0]
    m = np.einsum("ni,ni->n", q, Aq)
    e = np.exp(-0.5 * d2 * m)
    f = -float(e.sum())
    if not with_derivatives:
        return f, e, None, pi, ci
    c = x.mean(axis=0)
    p = x[pi] - c
    # d x' / d xi = [-hat(p) | I]; gradient of -e is d2 e (A q)^T J.
    n = len(pi)
    J = np.zeros((n, 3, 6))
    J[:, 0, 1], J[:, 0, 2] = p[:, 2], -p[:, 1]
    J[:, 1, 0], J[:, 1, 2] = -p[:, 2], p[:, 0]
    J[:, 2, 0], J[:, 2, 1] = p[:, 1], -p[:, 0]
    J[:, 0, 3] = J[:, 1, 4] = J[:, 2, 5] = 1.0
    w = d2 * e
    Jf = J.reshape(3 * n, 6)
    g = Jf.T @ (w[:, None] * Aq).reshape(3 * n)
    AJ = np.matmul(A, J) * w[:, None, None]
    H = Jf.T @ AJ.reshape(3 * n, 6)
    return f, g, H, pi, ci


def _about(xi: np.ndarray, c: np.ndarray) -> np.ndarray:
    """exp(xi) applied about the point c: T_c exp(xi) T_c^-1."""
    Tc = se3.make_T(None, c)
    return Tc @ se3.exp_se3(xi) @ se3.invert(Tc)


def _optimise_level(grid: CellGrid, src: np.ndarray, T: np.ndarray, neighbours: bool, config: NDTConfig, tol: float):
    """Damped Gauss-Newton with backtracking on one resolution; returns (T, iterations, converged)."""
    lam = 1e-3
    extent = float(np.linalg.norm(src.max(0) - src.min(0)))
    x = se3.apply(T, src)
    f, g, H, _, _ = _score(grid, x, neighbours, config.d2, True)
    for it in range(1, config.max_iterations + 1):
        if g is None or f > -1e-9 * len(src):
            return T, it, False  # nothing within reach of any cell: no information to move on
        c = x.mean(axis=0)
        accepted = False
        for _ in range(8):
            Hd = H + lam * np.diag(np.maximum(np.diag(H), 1e-9))
            try:
                xi = -np.linalg.solve(Hd, g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            for alpha in (1.0, 0.5, 0.25):
                T_try = _about(alpha * xi, c) @ T
                x_try = se3.apply(T_try, src)
                f_try = _score(grid, x_try, neighbours, config.d2, False)[0]
                if f_try < f:
                    accepted = True
                    break
            if accepted:
                break
            lam *= 10.0
        if not accepted:
            return T, it, True  # no descent direction left: at the minimum to numerical precision
        moved = float(np.linalg.norm(alpha * xi[3:]) + np.linalg.norm(alpha * xi[:3]) * extent / 2.0)
        T, x = T_try, x_try
        lam = max(lam / 10.0, 1e-7)
        if moved < tol:
            return T, it, True
        f, g, H, _, _ = _score(grid, x, neighbours, config.d2, True)
    return T, config.max_iterations, False


def multiscale_ndt(source, target, init_T_target_source=None, config: NDTConfig | None = None) -> StageResult:
    """Coarse-to-fine NDT of source onto target, seeded with init_T_target_source; never raises for a bad pair."""
    config = config or NDTConfig()
    return align_prepared(prepare(source, target, init_T_target_source), config)


def align_prepared(p: Prepared, config: NDTConfig) -> StageResult:
    """The channel on an already prepared pair (run_channels prepares once for both); never raises for a bad pair."""
    return run_guarded("multiscale_ndt", "NDT", p, _run, config)


def _run(p: Prepared, config: NDTConfig) -> StageResult:
    t0 = time.perf_counter()
    sub = subset_spacing_mm(p.spacing_mm, len(p.source), config.final_source_points)
    res = resolutions(p.extent_mm, p.spacing_mm, config, sub)
    grids = build_grids(p.target, res, config)
    p.build([r * config.source_voxel_ratio for r in res[:-1]], which=("source",))
    T = p.init_T_target_source.copy()
    iterations: list[int] = []
    levels: list[dict] = []
    converged = False
    src = p.source
    for level, grid in enumerate(grids):
        t_level = time.perf_counter()
        final = level == len(grids) - 1
        if len(grid) == 0:
            levels.append({"resolution_mm": grid.resolution, "cells": 0, "converged": False})
            iterations.append(0)
            continue
        if final:
            src = random_subset(p.source, config.final_source_points, config.seed + 1)
        else:
            src = p.level("source", grid.resolution * config.source_voxel_ratio)[0]
        tol = (config.final_tolerance if final else config.tolerance) * grid.resolution
        T, n_iter, converged = _optimise_level(grid, src, T, level < config.neighbour_levels, config, tol)
        iterations.append(n_iter)
        levels.append(
            {
                "resolution_mm": grid.resolution,
                "cells": len(grid),
                "source_points": len(src),
                "converged": converged,
                "seconds": time.perf_counter() - t_level,
            }
        )
    fitness, rmse = _fit(grids[-1], se3.apply(T, src), config) if grids else (0.0, float("inf"))
    problems = []
    if fitness < config.min_fitness:
        problems.append(f"fitness {fitness:.3f} < {config.min_fitness}")
    if not converged:
        problems.append(f"finest level did not settle within {config.max_iterations} iterations")
    ok = fitness >= config.min_fitness
    return StageResult(
        method="multiscale_ndt",
        T_target_source=T,
        fitness=fitness,
        rmse_mm=rmse,
        converged=ok,
        seconds=time.perf_counter() - t0,
        iterations=iterations,
        message="; ".join(problems) if problems else "converged",
        extra={
            "levels": levels,
            "resolutions_mm": res,
            "spacing_mm": p.spacing_mm,
            "stray_removed": list(p.stray_removed),
        },
    )


def _fit(grid: CellGrid, x: np.ndarray, config: NDTConfig) -> tuple[float, float]:
    """(inlier fraction, RMS distance along the cell normals of the inliers): the NDT analogue of ICP's fit."""
    pi, ci = grid.lookup(x, False)
    if len(pi) == 0:
        return 0.0, float("inf")
    q = x[pi] - grid.mean[ci]
    m = np.einsum("ni,nij,nj->n", q, grid.inv_cov[ci], q)
    inl = m <= config.inlier_mahalanobis**2
    if not inl.any():
        return 0.0, float("inf")
    dn = np.einsum("ni,ni->n", q[inl], grid.normal[ci[inl]])
    return float(inl.sum() / len(x)), float(np.sqrt(np.mean(dn**2)))
