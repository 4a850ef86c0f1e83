"""Shared preprocessing for the fine channels: input checks, scale estimates, voxel pyramids, Open3D clouds."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from pykdtree.kdtree import KDTree

from registration import se3
from registration.results import StageResult


def as_points(points, name: str, min_points: int = 10) -> np.ndarray:
    """(N, 3) finite float64 array with at least `min_points` rows, or a ValueError that names the input."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: not an array of numbers ({exc})") from None
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of points, got shape {arr.shape}")
    if len(arr) == 0:
        raise ValueError(f"{name}: the cloud is empty")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise ValueError(f"{name}: {int(bad.sum())} of {len(arr)} points have NaN or infinite coordinates")
    if len(arr) < min_points:
        raise ValueError(f"{name}: only {len(arr)} points, at least {min_points} are needed to register")
    return np.ascontiguousarray(arr)


def as_transform(T, name: str) -> np.ndarray:
    """4x4 rigid float64 transform, or a ValueError that names the input."""
    T = np.asarray(T, dtype=np.float64)
    if not se3.is_rigid(T, atol=1e-5):
        raise ValueError(f"{name}: not a 4x4 rigid transform")
    out = T.copy()
    out[:3, :3] = se3.project_to_so3(T[:3, :3])
    return out


def to_cloud(points: np.ndarray) -> o3d.geometry.PointCloud:
    """Legacy Open3D cloud over a float64 copy of the points."""
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))


class KnnIndex:
    """A k-d tree over points (mm), built once for any number of `nearest` queries.

    pykdtree, not Open3D's tensor index: at 200k points it builds in 15 ms instead of 70, queries as fast or faster
    (50k nearest points: 25 against 41 ms), and releases the GIL while it works, where Open3D's call holds it, so the
    ICP and NDT threads overlap (end to end on the bench's 200k pairs: 0.93x, the same transforms)."""

    def __init__(self, points: np.ndarray):
        self.points = np.ascontiguousarray(points, dtype=np.float64)
        if len(self.points) == 0:
            raise ValueError("kNN index: no points to index")
        self._tree = KDTree(self.points)

    def __len__(self) -> int:
        return len(self.points)

    def query(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """See `nearest`."""
        q = np.ascontiguousarray(q, dtype=np.float64)
        # pykdtree answers a NaN query with an index past the end; Open3D raised. Say which, in a channel's terms.
        bad = ~np.isfinite(q).all(axis=1)
        if bad.any():
            raise ValueError(f"kNN query: {int(bad.sum())} of {len(q)} points are not finite")
        k = min(k, len(self.points))
        d2, idx = self._tree.query(q, k, sqr_dists=True)
        if k == 1:
            d2, idx = d2[:, None], idx[:, None]
        return idx.astype(np.int64), d2


def knn_index(points: np.ndarray) -> KnnIndex:
    """The kNN index of points (mm): one build, any number of `nearest` queries."""
    return KnnIndex(points)


def nearest(index: KnnIndex, q: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(indices, squared distances), each (len(q), min(k, indexed points)): the k nearest indexed points of each
    query, nearest first. A non-finite query point is a ValueError (a channel reports it as failed)."""
    return index.query(q, k)


def estimate_normals(points: np.ndarray, radius_mm: float, max_nn: int) -> np.ndarray:
    """(N, 3) normals by Open3D's tensor PCA of up to max_nn neighbours within radius_mm; a point with too few
    neighbours for a plane may get a non-unit or non-finite vector, so callers check what they use."""
    cloud = o3d.t.geometry.PointCloud(o3d.core.Tensor(np.ascontiguousarray(points, dtype=np.float64)))
    cloud.estimate_normals(max_nn=max_nn, radius=radius_mm)
    return cloud.point.normals.numpy().astype(np.float64, copy=False)


def normals_at(index: KnnIndex, points: np.ndarray, idx: np.ndarray, radius_mm: float, max_nn: int) -> np.ndarray:
    """(len(idx), 3) normals of points[idx] from up to max_nn indexed neighbours within radius_mm: the neighbourhood
    `estimate_normals` takes, for only the points asked (a 50k-point sample of a source touches ~20 % of a 200k
    target: 0.08 s instead of 0.3 s for all). Fewer than 3 neighbours: NaN."""
    neighbours, d2 = nearest(index, points[idx], max_nn)
    return pca_planes(points, neighbours, d2 <= radius_mm**2)[1]


def pca_planes(points: np.ndarray, neighbours: np.ndarray, valid: np.ndarray | None = None, variation: bool = False):
    """(centroids, normals), each (m, 3): the least-squares plane of each neighbourhood (m, k indices into points),
    `valid` (m, k) leaving neighbours out; fewer than 3 left: a NaN normal. `variation`: also the surface variation
    (m,), the smallest eigenvalue over the trace of the neighbourhood's covariance (0 on a plane, 1/3 at most)."""
    w = np.ones(neighbours.shape) if valid is None else valid.astype(np.float64)
    count = w.sum(axis=1)
    coords = [points[:, a][neighbours] for a in range(3)]
    centroid = np.stack([(w * x).sum(axis=1) / np.maximum(count, 1.0) for x in coords], axis=1)
    dev = [x - centroid[:, a : a + 1] for a, x in enumerate(coords)]
    wdev = [w * d for d in dev]
    c = [(wdev[a] * dev[b]).sum(axis=1) for a, b in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2))]
    normals = _smallest_eigenvector(*c)
    normals[count < 3] = np.nan
    if not variation:
        return centroid, normals
    n0, n1, n2 = normals[:, 0], normals[:, 1], normals[:, 2]
    smallest = (
        c[0] * n0 * n0 + c[1] * n1 * n1 + c[2] * n2 * n2 + 2.0 * (c[3] * n0 * n1 + c[4] * n0 * n2 + c[5] * n1 * n2)
    )
    with np.errstate(invalid="ignore", divide="ignore"):
        return centroid, normals, smallest / (c[0] + c[1] + c[2])


@np.errstate(invalid="ignore", divide="ignore", over="ignore", under="ignore")
def _smallest_eigenvector(a, b, c, d, e, f) -> np.ndarray:
    """Unit eigenvector of the smallest eigenvalue of each symmetric [[a, d, e], [d, b, f], [e, f, c]], in closed
    form (the trigonometric eigenvalue, then the longest cross product of two rows of C - lambda I): 3x faster than
    numpy's batched eigh on 3 x 3 matrices. Where C - lambda I has rank 1 or 0 (a line of points, one point
    repeated) any normal of the degenerate space will do: numpy's eigh picks one, as it did before."""
    q = (a + b + c) / 3.0
    aa, bb, cc = a - q, b - q, c - q
    p = np.sqrt(np.maximum((aa * aa + bb * bb + cc * cc + 2.0 * (d * d + e * e + f * f)) / 6.0, 1e-300))
    det = aa * (bb * cc - f * f) - d * (d * cc - f * e) + e * (d * f - bb * e)
    phi = np.arccos(np.clip(det / (2.0 * p**3), -1.0, 1.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    rows = (np.stack([a - lam, d, e], 1), np.stack([d, b - lam, f], 1), np.stack([e, f, c - lam], 1))
    cands = np.stack([np.cross(rows[0], rows[1]), np.cross(rows[0], rows[2]), np.cross(rows[1], rows[2])])
    norm2 = np.einsum("cij,cij->ci", cands, cands)
    best = np.argmax(norm2, axis=0)
    pick = np.arange(len(a))
    n = np.sqrt(norm2[best, pick])
    out = cands[best, pick] / np.where(n > 1e-12 * np.maximum(p, 1e-300) ** 2, n, np.nan)[:, None]
    bad = ~np.isfinite(out).all(axis=1)
    if bad.any():
        C = np.stack([np.stack([a, d, e], 1), np.stack([d, b, f], 1), np.stack([e, f, c], 1)], 1)[bad]
        out[bad] = np.linalg.eigh(np.nan_to_num(C))[1][:, :, 0]
    return out


def robust_extent_mm(points: np.ndarray) -> float:
    """Bounding-box diagonal over the 1st-99th percentiles, so a few stray returns do not inflate it."""
    sample = points[:: max(1, len(points) // 20000)]
    lo, hi = np.percentile(sample, [1, 99], axis=0)
    return float(max(np.linalg.norm(hi - lo), 1e-6))


def point_spacing_mm(points: np.ndarray, extent_mm: float | None = None, sample: int = 200_000) -> float:
    """Mean point spacing from the occupied surface area: sqrt(area / N).

    The area comes from the count of occupied voxels of side h = extent/150; a plane crosses about
    1.5 voxels per h^2 of its area on average over orientations, hence the 1.5. No KD-tree is built.
    Large clouds are estimated on a random sample (spacing scales as 1/sqrt(N)).
    """
    extent = extent_mm or robust_extent_mm(points)
    n = len(points)
    if n > sample:
        points = points[:: n // sample]
    h = extent / 150.0
    area = len(np.unique(voxel_keys(points, h))) * h * h / 1.5
    return float(np.sqrt(area / len(points)) * np.sqrt(len(points) / n))


def voxel_keys(points: np.ndarray, voxel: float) -> np.ndarray:
    """One int64 key per point for its voxel (21 bits per axis, offset so negative indices fit)."""
    idx = np.floor(points / voxel).astype(np.int64) + (1 << 20)
    np.clip(idx, 0, (1 << 21) - 1, out=idx)
    return (idx[:, 0] << 42) | (idx[:, 1] << 21) | idx[:, 2]


def pyramid_voxels(extent_mm: float, spacing_mm: float, coarse_fraction: float, fine_spacings: float) -> list[float]:
    """Voxel sizes coarse to fine, halving from extent*coarse_fraction down to about spacing*fine_spacings."""
    coarse = extent_mm * coarse_fraction
    fine = max(spacing_mm * fine_spacings, 1e-6)
    voxels = [coarse]
    while voxels[-1] / 2.0 >= fine * 0.99:
        voxels.append(voxels[-1] / 2.0)
    if voxels[-1] > fine * 1.5:
        voxels.append(fine)
    return voxels


def subset_spacing_mm(spacing_mm: float, n_points: int, n_subset: int) -> float:
    """Point spacing of a random subset of n_subset out of n_points (n_subset <= 0: all)."""
    if n_subset <= 0 or n_subset >= n_points:
        return spacing_mm
    return spacing_mm * float(np.sqrt(n_points / n_subset))


def random_subset(points: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """At most n rows, chosen at random without replacement (deterministic for a seed); n <= 0 keeps all."""
    if n <= 0 or len(points) <= n:
        return points
    rng = np.random.default_rng(seed)
    return points[np.sort(rng.choice(len(points), n, replace=False))]


@dataclass
class Prepared:
    """A checked pair with its scale and a cache of voxel levels: what both channels need, computed once."""

    source: np.ndarray  # stray returns removed
    target: np.ndarray  # stray returns removed
    init_T_target_source: np.ndarray
    extent_mm: float  # target bounding-box diagonal (robust)
    spacing_mm: float  # target mean point spacing
    stray_removed: tuple[int, int] = (0, 0)  # (source, target) points dropped as stray returns
    # The voxel at which init_T_target_source was verified (the coarse stage's), None if unverified: the fine
    # pyramids need not start coarser than that.
    init_voxel_mm: float | None = None
    # The target's points dropped as stray returns: most are real returns where the beams graze a surface (sparse
    # there), which a visibility test needs (registration.visibility).
    target_strays: np.ndarray = field(default_factory=lambda: np.empty((0, 3)), repr=False)
    source_strays: np.ndarray = field(default_factory=lambda: np.empty((0, 3)), repr=False)  # the same, of the source
    _levels: dict = field(default_factory=dict, repr=False)
    # Open3D clouds per level (normals estimated), KD-trees, range images: what `cached_clouds` made.
    _clouds: dict = field(default_factory=dict, repr=False)
    _portable: set = field(default_factory=set, repr=False)  # the keys of `_clouds` that travel with the pair

    def __getstate__(self) -> dict:
        # Open3D clouds and KD-trees do not pickle, so a worker builds them again. Plain arrays made with
        # `portable` (range images, samples) travel, so that the flow's load task builds them once for every task.
        kept = {k: v for k, v in self._clouds.items() if k in self._portable and not isinstance(v, Future)}
        return {**self.__dict__, "_clouds": kept, "_portable": set(kept)}

    def with_init(self, init_T_target_source: np.ndarray, init_voxel_mm: float | None = None) -> Prepared:
        """The same pair seeded with another initial guess, sharing the level caches (no second preparation);
        `init_voxel_mm`: the voxel at which that guess was verified, if it was."""
        init = as_transform(init_T_target_source, "init_T_target_source")
        return dataclasses.replace(self, init_T_target_source=init, init_voxel_mm=init_voxel_mm)

    def with_own_caches(self) -> Prepared:
        """The same pair and guess with empty level caches of its own. A level is summed from the nearest finer level
        already cached, so its points near the voxel walls depend on what was built before it: each fine channel
        builds its levels on its own caches, as the flow's channel tasks do on the load task's copy of the pair, so
        the two channels in threads never see each other's levels. On one shared cache NDT's levels, and its pose,
        varied with the threads' timing (a weakly held demo gearbox housing: the fused pose 0.09 or 0.56 mm GT RMS
        from run to run), and the flow's NDT ended 0.17 mm from `register`'s."""
        return dataclasses.replace(self, _levels={}, _clouds={}, _portable=set())

    def cached_clouds(self, key: tuple, make: Callable, portable: bool = False) -> tuple:
        """make() once per key: level clouds depend on the pair and the level, never on the initial guess. A key
        `prefetch` started is waited for, not made again. `portable`: the value pickles (plain arrays), so it is
        sent along with the pair to another process."""
        if portable:
            self._portable.add(key)
        if key not in self._clouds:
            self._clouds[key] = make()
        value = self._clouds[key]
        if isinstance(value, Future):
            value = self._clouds[key] = value.result()
        return value

    def prefetch(self, key: tuple, make: Callable, executor: Executor, portable: bool = False) -> None:
        """Start make() for key on executor (a thread pool: the cache is this process's), unless it is cached."""
        if portable:
            self._portable.add(key)
        if key not in self._clouds:
            self._clouds[key] = executor.submit(make)

    def source_sample(self, n: int) -> np.ndarray:
        """A fixed random subset of the source (n points), drawn once per pair: every pose scored on it (the coarse
        stage's dense fitness, the visibility test) sees the same points."""
        return self.cached_clouds(("source_sample", n), lambda: random_subset(self.source, n, seed=1), portable=True)

    def target_sample(self, n: int) -> np.ndarray:
        """The same of the target (the visibility test against the source's sensor)."""
        return self.cached_clouds(("target_sample", n), lambda: random_subset(self.target, n, seed=2), portable=True)

    def dense_fitness(self, T_target_source: np.ndarray, gate_mm: float, n_points: int) -> float:
        """Fraction of a raw source sample within gate_mm of a raw target point: at a gate near the point spacing a
        symmetric wrong pose loses the points its mismatched holes, bosses and edges leave unpaired, and a pose slid
        along a face the points past the other view's edge, which voxel centroids at a few spacings blur over."""
        index = self.cached_clouds(("target_knn",), lambda: knn_index(self.target))
        sample = self.source_sample(n_points)  # one draw per pair, not one per pose
        _, d2 = nearest(index, se3.apply(T_target_source, sample))
        return float(np.mean(d2[:, 0] <= gate_mm**2))

    def level(self, which: str, voxel: float) -> tuple[np.ndarray, np.ndarray]:
        """(centroids, counts) of the source or target at this voxel, built from the nearest finer cached level."""
        key = (which, round(voxel, 9))
        if key not in self._levels:
            finer = [v for (w, v) in list(self._levels) if w == which and v <= voxel / 1.9]
            if finer:
                base, weights = self._levels[(which, max(finer))]
            else:
                base, weights = (self.source if which == "source" else self.target), None
            self._levels[key] = voxel_downsample(base, voxel, weights)
        return self._levels[key]

    def build(self, voxels: list[float], which: tuple[str, ...] = ("target", "source")) -> None:
        """Fill the cache fine to coarse so every level but the finest comes from a small cloud."""
        for v in sorted(voxels):
            for w in which:
                self.level(w, v)


def prepare(source, target, init_T_target_source, stray_spacings: float = 4.0, stray_min_points: int = 3) -> Prepared:
    """Check the inputs (clear errors naming them), estimate the scale, drop isolated stray returns.

    A point is a stray return when its voxel of side stray_spacings x spacing holds fewer than
    stray_min_points points: on a scanned surface such a voxel holds about stray_spacings^2 points.
    """
    src = as_points(source, "source")
    tgt = as_points(target, "target")
    init = as_transform(init_T_target_source if init_T_target_source is not None else np.eye(4), "init_T_target_source")
    extent = robust_extent_mm(tgt)
    spacing = point_spacing_mm(tgt, extent)
    removed, strays, source_strays = (0, 0), np.empty((0, 3)), np.empty((0, 3))
    if stray_min_points > 1:
        ms = density_mask(src, stray_spacings * spacing, stray_min_points)
        mt = density_mask(tgt, stray_spacings * spacing, stray_min_points)
        # A sparse cloud could lose most of itself: then it has no strays to speak of, keep it whole.
        if ms.mean() > 0.5 and mt.mean() > 0.5:
            removed = (int((~ms).sum()), int((~mt).sum()))
            src, tgt, strays, source_strays = src[ms], tgt[mt], tgt[~mt], src[~ms]
    return Prepared(src, tgt, init, extent, spacing, removed, target_strays=strays, source_strays=source_strays)


def voxel_downsample(points: np.ndarray, voxel: float, weights: np.ndarray | None = None):
    """(centroids, counts) of the occupied voxels; `weights` are counts already behind each input point."""
    keys = voxel_keys(points, voxel)
    uniq, inverse = np.unique(keys, return_inverse=True)
    w = np.ones(len(points)) if weights is None else weights.astype(np.float64)
    counts = np.bincount(inverse, weights=w, minlength=len(uniq))
    cent = np.stack([np.bincount(inverse, weights=w * points[:, k], minlength=len(uniq)) for k in range(3)], axis=1)
    return cent / counts[:, None], counts


def density_mask(points: np.ndarray, voxel: float, min_points: int) -> np.ndarray:
    """True for points whose voxel holds at least min_points points: isolated stray returns fail it.

    Counts go through a hash table (bincount) rather than a sort: O(N). A stray return that shares a
    slot with a surface voxel survives, which the table's size (8 slots per point, at most 2^24) keeps rare.
    """
    keys = voxel_keys(points, voxel)
    bits = int(min(24, max(10, np.ceil(np.log2(8 * len(points))))))
    # Fibonacci hashing: the top bits of key * 2^64 / phi spread neighbouring voxels over the table.
    slot = ((keys.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(64 - bits)).astype(np.int64)
    counts = np.bincount(slot, minlength=1 << bits)
    return counts[slot] >= min_points


# What a degenerate pair (every cell too sparse, a singular system, no correspondences) raises inside a channel.
CHANNEL_FAILURES = (np.linalg.LinAlgError, FloatingPointError, MemoryError, IndexError, ValueError)


def run_guarded(method: str, label: str, p: Prepared, run: Callable, config) -> StageResult:
    """run(p, config), with a degenerate pair turned into a not-converged result instead of an exception."""
    t0 = time.perf_counter()
    try:
        return run(p, config)
    except CHANNEL_FAILURES as exc:
        return StageResult(method, p.init_T_target_source, seconds=time.perf_counter() - t0,
                           message=f"{label} failed: {type(exc).__name__}: {exc}")  # fmt: skip
