"""Multi-scale ICP (paper section 3.4, the ICP channel of MDR): coarse-to-fine over a voxel pyramid.

Each level voxel-downsamples both clouds, estimates target normals once, and runs Open3D's legacy
point-to-plane (or generalized) ICP seeded with the previous level's transform. The correspondence
distance and the robust kernel shrink with the level; the finest level uses a random subset of the
raw source (no voxel averaging, so no sampling bias) against a target voxelized at about the point
spacing. Open3D's result carries no iteration count, so each level runs in short chunks and stops when
one chunk moves the transform less than the level's tolerance: that is the per-level convergence test.
"""

from __future__ import annotations

import time
from typing import Literal, NamedTuple

import numpy as np
import open3d as o3d
from pydantic import Field

from registration import se3
from registration.config import Config
from registration.preprocess import (
    KnnIndex,
    Prepared,
    estimate_normals,
    knn_index,
    nearest,
    normals_at,
    prepare,
    pyramid_voxels,
    random_subset,
    run_guarded,
    subset_spacing_mm,
    to_cloud,
)
from registration.results import StageResult

reg = o3d.pipelines.registration
_GICP_EPS = 1e-3  # Open3D's default plane thickness for GICP covariances


class ICPConfig(Config):
    """Multi-scale ICP; the defaults register 200k-point scans of 100-500 mm parts to about 0.005 mm."""

    method: Literal["point_to_plane", "gicp"] = "point_to_plane"
    final_method: Literal["same", "gicp"] = Field(
        "gicp", description="the final level's estimator: GICP measured 10-100x more accurate on scanner-sampled parts"
    )
    coarse_point_to_point: int = Field(1, ge=0, description="the coarsest levels run point-to-point (wider basin)")
    voxels_mm: list[float] | None = Field(None, description="explicit pyramid, coarse to fine; None = automatic")
    coarse_fraction: float = Field(0.04, gt=0, description="coarsest voxel / target bounding-box diagonal")
    # From a start the coarse stage verified at voxel v, a first level at 0.04 of the diagonal (1.5-4 v, gate 6 voxels,
    # point-to-point) walked a manifold from 0.5 mm to a quarter turn 75 mm off and a bracket from 0.09 to 7 mm. Off
    # until the twentieth session, because at 200k points NDT and the fusion rescued those pairs (starting at v / 2 the
    # channel alone landed within 0.05 mm on 83 of 96 table 4 pairs against 82, within 1 mm on 88 against 85, in 0.69
    # s against 0.84). At `make demo`'s 20k points (sigma 0.05 mm) they do not: over 144 demo pairs (24 days) the wide
    # level took a bracket verified at 0.065 mm to 4.8 mm and NDT ended 0.8 mm off, fused 0.31 mm, unflagged; ICP past
    # 0.1 mm GT RMS 19 -> 11 of 144 at v / 2 with final_max_iterations 60 (at v: 14). The wide pyramid stays for a
    # start the coarse stage did not verify, and NDT keeps its own from every start.
    verified_start_voxels: float = Field(
        0.5, ge=0, description="with a verified start (Prepared.init_voxel_mm), the first voxel / that voxel; 0 = off"
    )
    fine_spacings: float = Field(5.0, gt=0, description="finest pyramid voxel in units of the target point spacing")
    final_level: bool = Field(True, description="finish on random subsets of the raw clouds (no voxel bias)")
    final_source_points: int = Field(20_000, ge=0, description="raw source points at the final level (0 = all)")
    final_target_points: int = Field(40_000, ge=0, description="raw target points at the final level (0 = all)")
    correspondence_factor: float = Field(3.0, gt=0, description="max correspondence distance / voxel")
    coarse_correspondence_factor: float = Field(6.0, gt=0, description="the same at the coarsest level")
    # A tighter final gate: with 3 subset spacings, source points past the other view's edge pair with boundary
    # points whose tilted normals pull the part in-plane. 1 spacing, floored at 3 x the previous level's residual
    # RMSE, cut the noisy-pair GT error 5-20 % and the final level's time on 12 pairs at 200k points.
    final_correspondence_factor: float | None = Field(
        1.0, gt=0, description="the same at the raw final level (None = correspondence_factor)"
    )
    final_noise_sigmas: float = Field(
        3.0, ge=0, description="the final level's max distance is at least this x the previous level's residual RMSE"
    )
    # numpy: the same iterations as Open3D's on plane covariances, with a closed-form whitening (see _PlaneGICP).
    final_gicp_backend: Literal["numpy", "open3d"] = Field(
        "numpy", description="the final level's GICP: numpy (closed-form plane whitening) or Open3D's"
    )
    kernel: Literal["tukey", "huber", "none"] = "tukey"
    # An overlap that is mostly one face holds only some of the six degrees of freedom: there the point-to-plane
    # normal equations are near singular, and an undamped step moves along the free directions by whatever the wrong
    # pairings of a coarse gate push (a gearbox housing's view pair, started at the exact truth: 7-14 deg in one
    # Open3D step, 130-160 deg in 30; smallest relative eigenvalues 2e-6 to 1e-4, against >= 4e-3 at the truth of
    # every one of 40 table 4 pairs and >= 6e-4 for a pump body's bore, whose weak turn the plain step gets right).
    # Below the ratio the level adds a point-to-point term of weight `degenerate_point_weight`, which holds the free
    # directions by the points' own positions (GICP's plane covariances do the same with 1e-3). On that pair, over
    # four voxel grids 3-6 % apart, it ended 0.03-0.12 deg from the truth; freezing those directions instead (Zhang,
    # Kaess and Singh 2016) ended up to 2.2 deg off at this ratio and held a pump body's p2p error at 1e-3.
    degenerate_eigen_ratio: float = Field(
        1e-4, ge=0, lt=1, description="point-to-plane levels: below this smallest / largest eigenvalue, regularise"
    )
    degenerate_point_weight: float = Field(
        0.1, gt=0, description="the point-to-point term's weight there, against 1 for the point-to-plane term"
    )
    # Above `degenerate_eigen_ratio` a level runs unregularised, yet a one-sided overlap may still leave its final
    # position along a face to few points. On 144 `make demo` pairs (24 days to 2026-12-18) the smallest tested ratio
    # of every pair that ended past 0.1 mm GT RMS and unflagged was 4.4e-4 or less on 7 of 11, and no pair that ended
    # within 0.1 mm tested below 1.7e-3: between the two, such a pair is marked for review, not changed.
    review_eigen_ratio: float = Field(
        1e-3, ge=0, lt=1, description="point-to-plane levels: below this smallest / largest eigenvalue, mark for review"
    )
    kernel_sigmas: float = Field(4.0, gt=0, description="kernel scale / previous level's residual RMSE")
    normals_max_nn: int = Field(12, ge=5)
    max_iterations: int = Field(30, ge=1, description="per level")
    # A slide along what a one-sided overlap leaves weakly held shrinks by a fraction per iteration: on 144 demo pairs
    # (20k points, sigma 0.05 mm) from a verified start, 30 iterations left the ICP channel past 0.1 mm GT RMS on 13
    # and 60 on 11 (a bracket 0.121 -> 0.032 mm); on 8 noisy 200k table 4 pairs most finest levels settle under 30.
    final_max_iterations: int | None = Field(60, ge=1, description="the finest level's (None = max_iterations)")
    chunk: int = Field(3, ge=1, description="iterations between convergence tests")
    tolerance: float = Field(0.01, gt=0, description="a level has converged when a chunk moves points < this x voxel")
    final_tolerance: float = Field(1e-3, gt=0, description="the same at the finest level")
    min_fitness: float = Field(0.5, ge=0, le=1, description="below this inlier fraction the result is not trusted")
    max_rmse_ratio: float = Field(0.4, gt=0, description="residual RMSE / correspondence distance above which not")
    seed: int = 0


def _kernel(name: str, scale: float):
    if name == "tukey":
        return reg.TukeyLoss(k=scale)
    if name == "huber":
        return reg.HuberLoss(k=scale)
    return reg.L2Loss()


def _level_clouds(p: Prepared, voxel: float, final: bool, config: ICPConfig, noise_mm: float | None, gicp: bool):
    """(source, target, voxel) Open3D clouds for one level; the target has normals. Cached on `p`.

    The finest level uses random subsets of the raw clouds: a voxel centroid on a curved surface sits
    off the surface by about voxel^2 / 8R, a random raw point does not, so that level carries no
    sampling bias. Its "voxel" is the subset's own point spacing.
    """
    if final:
        n_final = len(p.target) if config.final_target_points <= 0 else min(len(p.target), config.final_target_points)
        voxel = p.spacing_mm * np.sqrt(len(p.target) / n_final)
        radius = max(2.5 * voxel, 4.0 * (noise_mm or 0.0))
    else:
        radius = 2.5 * voxel
    key = ("icp", final, round(voxel, 9), round(radius, 9), gicp, config.normals_max_nn, config.final_gicp_backend,
           config.final_target_points, config.final_source_points, config.seed)  # fmt: skip
    source, target = p.cached_clouds(key, lambda: _make_level_clouds(p, voxel, final, config, radius, gicp))
    return source, target, voxel


def _make_level_clouds(p: Prepared, voxel: float, final: bool, config: ICPConfig, radius: float, gicp: bool):
    if final:
        tgt = random_subset(p.target, config.final_target_points, config.seed)
        src = random_subset(p.source, config.final_source_points, config.seed + 1)
    else:
        tgt = p.level("target", voxel)[0]
        src = p.level("source", voxel)[0]
    source, target = to_cloud(src), to_cloud(tgt)
    search = o3d.geometry.KDTreeSearchParamHybrid(radius=radius, max_nn=config.normals_max_nn)
    target.estimate_normals(search)
    if gicp:
        source.estimate_normals(search)
    if gicp and not (final and config.final_gicp_backend == "numpy"):
        # GICP's plane covariances, I - (1 - eps) n n^T, set once per level: Open3D would otherwise
        # re-estimate them (20-neighbour normals for the source) on every chunk.
        for cloud in (source, target):
            n = np.asarray(cloud.normals)
            cov = np.eye(3)[None] - (1.0 - _GICP_EPS) * n[:, :, None] * n[:, None, :]
            cloud.covariances = o3d.utility.Matrix3dVector(cov)
    return source, target


class _Result(NamedTuple):
    """What the loop reads from an Open3D RegistrationResult."""

    transformation: np.ndarray
    fitness: float
    inlier_rmse: float


class _PlaneGICP:
    """Open3D's generalized ICP on plane covariances (I - (1 - eps) n n^T), in numpy with a closed-form whitening.

    The same iteration as `registration_generalized_icp`: nearest target point within the gate, residual whitened by
    W = (C_target + R C_source R^T)^(-1/2), robust weights per whitened component, one Gauss-Newton step, the
    result evaluated at the new pose. Open3D takes W by a 3 x 3 matrix square root per point (33 ms an iteration
    at 20k points); with two plane covariances M = 2 I - (1 - eps)(u u^T + v v^T) has the eigenvectors
    (u +- v) / |u +- v| (eigenvalues 2 - (1 - eps)(1 +- u.v)) and u x v (2), so W is closed-form (~6 ms; 27 ms
    the whole iteration).
    """

    def __init__(
        self, source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud, max_dist: float,
        index: KnnIndex | None = None,
    ):  # fmt: skip
        self.p = np.asarray(source.points, dtype=np.float64)
        self.n_s = np.asarray(source.normals, dtype=np.float64)  # empty for point-to-plane: unused there
        self.y = np.asarray(target.points, dtype=np.float64)
        self.n_t = np.asarray(target.normals, dtype=np.float64)
        self.max_dist = max_dist
        self.index = index if index is not None else knn_index(self.y)
        self._last: tuple[np.ndarray, tuple] | None = None

    def _match(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        # The evaluation that ends one run is the association that starts the next: kept, not searched twice.
        if self._last is not None and np.array_equal(self._last[0], T):
            return self._last[1]
        # kNN then the gate: Open3D's tensor hybrid search gathers the whole radius first (46 ms at 20k points).
        q = se3.apply(T, self.p)
        idx, d2 = nearest(self.index, q)
        match = (q, d2[:, 0] <= self.max_dist**2, idx[:, 0])
        self._last = (T.copy(), match)
        return match

    def _evaluate(self, T: np.ndarray) -> _Result:
        q, ok, idx = self._match(T)
        if not ok.any():
            return _Result(T, 0.0, 0.0)
        d = q[ok] - self.y[idx[ok]]
        return _Result(T, float(ok.mean()), float(np.sqrt(np.mean(np.einsum("ij,ij->i", d, d)))))

    def _whitening(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        a = 1.0 - _GICP_EPS
        c = np.einsum("ij,ij->i", u, v)
        W = np.broadcast_to(np.eye(3) / np.sqrt(2.0), (len(u), 3, 3)).copy()
        for sign in (1.0, -1.0):
            e = u + sign * v
            norm2 = np.einsum("ij,ij->i", e, e)
            lam = 2.0 - a * (1.0 + sign * c)
            # A vanishing u +- v has eigenvalue 2 (the same as the isotropic part): it adds nothing.
            coef = np.where(norm2 > 1e-12, (1.0 / np.sqrt(lam) - 1.0 / np.sqrt(2.0)) / np.maximum(norm2, 1e-12), 0.0)
            W += coef[:, None, None] * e[:, :, None] * e[:, None, :]
        return W

    def run(self, T: np.ndarray, iterations: int, kernel_k: float) -> _Result:
        """`iterations` GICP iterations from T, with Tukey weights of scale kernel_k (Open3D's TukeyLoss)."""
        T = np.asarray(T, dtype=np.float64).copy()
        for _ in range(iterations):
            q, ok, idx = self._match(T)
            if ok.sum() < 6:
                return self._evaluate(T)
            q, y = q[ok], self.y[idx[ok]]
            W = self._whitening(self.n_t[idx[ok]], self.n_s[ok] @ T[:3, :3].T)
            r = np.matmul(W, (q - y)[:, :, None])[:, :, 0]  # (m, 3) whitened residuals
            J = np.empty((len(q), 3, 6))
            J[:, :, :3] = -np.matmul(W, se3.hat(q))
            J[:, :, 3:] = W
            w = _robust_weights("tukey", r, kernel_k)
            Jf, wf, rf = J.reshape(-1, 6), w.reshape(-1), r.reshape(-1)
            JTJ = Jf.T @ (Jf * wf[:, None])
            JTr = Jf.T @ (wf * rf)
            x = np.linalg.solve(JTJ + 1e-12 * np.eye(6), -JTr)
            T = _vector6_to_T(x) @ T
        return self._evaluate(T)


def _robust_sigma(r: np.ndarray) -> float:
    """The residuals' robust sigma: 1.4826 x median |r| (the standard deviation for Gaussian residuals)."""
    return 1.4826 * float(np.median(np.abs(r)))


def _robust_weights(name: str, r: np.ndarray, k: float) -> np.ndarray:
    """Open3D's kernels' IRLS weights: TukeyLoss, HuberLoss, L2Loss."""
    e = np.abs(r) / k
    if name == "tukey":
        return np.where(e <= 1.0, (1.0 - e**2) ** 2, 0.0)
    if name == "huber":
        return np.where(e <= 1.0, 1.0, 1.0 / np.maximum(e, 1e-30))
    return np.ones_like(r)


class _DegenerateAwarePlaneICP(_PlaneGICP):
    """Point-to-plane ICP for an overlap that leaves directions free: `degenerate(T)` tests the normal equations, `run`
    adds a point-to-point term of weight `point_weight` that holds what the planes do not.

    Linearised about the correspondences' centroid with rotation in mm at the half extent (columns comparable, so one
    eigenvalue ratio means the same on any part). Open3D's estimation solves the plain 6 x 6 system; the loop switches
    a level to this one only when `degenerate` finds it rank deficient, so a well-held pair runs Open3D's iterations.
    """

    def __init__(self, source, target, max_dist: float, kernel: str, half_extent_mm: float, ratio: float,
                 point_weight: float, index: KnnIndex | None = None):  # fmt: skip
        super().__init__(source, target, max_dist, index)
        self.kernel, self.L, self.ratio, self.point_weight = kernel, half_extent_mm, ratio, point_weight
        self.last_ratio: float | None = None  # smallest / largest eigenvalue at the last test

    def _system(self, T: np.ndarray, kernel_k: float, point_weight: float, sample: int = 0):
        if sample and len(self.p) > sample:
            # The test needs the geometry's spectrum, not every point: a spread subset, its own query (~4x cheaper).
            q = se3.apply(T, self.p[:: -(-len(self.p) // sample)])  # at most `sample` points
            idx, d2 = nearest(self.index, q)
            ok, idx = d2[:, 0] <= self.max_dist**2, idx[:, 0]
        else:
            q, ok, idx = self._match(T)
        if ok.sum() < 6:
            return None
        q, y, n = q[ok], self.y[idx[ok]], self.n_t[idx[ok]]
        c = y.mean(axis=0)
        r = np.einsum("ij,ij->i", q - y, n)
        J = np.hstack([np.cross(q - c, n) / self.L, n])
        w = _robust_weights(self.kernel, r, kernel_k)
        H, g = J.T @ (J * w[:, None]), J.T @ (w * r)
        if point_weight > 0:
            e = q - y  # d(q)/d(rotation, translation) = [-hat(q - c) / L, I]
            Jp = np.zeros((len(q), 3, 6))
            Jp[:, :, :3] = -se3.hat(q - c) / self.L
            Jp[:, :, 3:] = np.eye(3)
            wp = point_weight * w
            H = H + np.einsum("n,nia,nib->ab", wp, Jp, Jp)
            g = g + np.einsum("n,nia,ni->a", wp, Jp, e)
        return H, g, c

    def degenerate(self, T: np.ndarray, kernel_k: float, sample: int = 1000) -> bool:
        system = self._system(T, kernel_k, 0.0, sample)
        if system is None:
            return False
        ev = np.linalg.eigvalsh(system[0])
        self.last_ratio = float(ev[0] / ev[-1]) if ev[-1] > 0 else 0.0
        return bool(ev[0] < self.ratio * ev[-1])

    def run(self, T: np.ndarray, iterations: int, kernel_k: float) -> _Result:
        T = np.asarray(T, dtype=np.float64).copy()
        for _ in range(iterations):
            system = self._system(T, kernel_k, self.point_weight)
            if system is None:
                break
            H, g, c = system
            x = -np.linalg.solve(H, g)
            xi = np.concatenate([x[:3] / self.L, x[3:]])
            T = se3.compose(se3.make_T(t=c), se3.exp_se3(xi), se3.make_T(t=-c), T)
        return self._evaluate(T)


class _SeenPlaneICP(_DegenerateAwarePlaneICP):
    """Point-to-plane ICP that pairs only the source points `keep(posed points)` allows, tested again every `remask`
    iterations: a source point the target's sensor could not have seen has no partner, and within the gate its
    nearest target point only pulls it (the classic overlap-boundary bias of ICP)."""

    def __init__(self, source, target, max_dist: float, half_extent_mm: float, keep, remask: int,
                 index: KnnIndex | None = None):  # fmt: skip
        super().__init__(source, target, max_dist, "tukey", half_extent_mm, 0.0, 0.0, index)
        self.keep, self.remask = keep, remask
        self.mask = np.ones(len(self.p), dtype=bool)

    def _match(self, T: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        q, ok, idx = super()._match(T)
        return q, ok & self.mask, idx

    def run(self, T: np.ndarray, iterations: int, kernel_k: float, tol_mm: float = 0.0) -> _Result:
        """As the parent's; stops once `remask` iterations move no point more than tol_mm."""
        T = np.asarray(T, dtype=np.float64).copy()
        for start in range(0, iterations, self.remask):
            self.mask = np.asarray(self.keep(se3.apply(T, self.p)), dtype=bool)
            T_new = super().run(T, min(self.remask, iterations - start), kernel_k).transformation
            moved = se3.max_motion_mm(T, T_new, 2.0 * self.L)
            T = T_new
            if moved < tol_mm:
                break
        return self._evaluate(T)


def seen_point_to_plane(
    p: Prepared, T_target_source: np.ndarray, voxels_mm: list[float], keep, gate_voxels: float = 2.0,
    iterations: int = 30, remask: int = 3, tolerance: float = 0.01,
) -> np.ndarray:  # fmt: skip
    """Point-to-plane ICP over voxel levels (coarse to fine) pairing only the source points `keep` allows at their
    current pose (`keep`: (n, 3) posed points -> (n,) bool, e.g. RangeImage.seen); the gate and the Tukey kernel
    are `gate_voxels` level voxels, and a level ends when `remask` iterations move no point `tolerance` voxels. The
    refined pose; the start where a level's system is singular."""
    T = np.asarray(T_target_source, dtype=np.float64).copy()
    config = ICPConfig()
    for voxel in voxels_mm:
        src, tgt, _ = _level_clouds(p, voxel, False, config, None, False)
        index = p.cached_clouds(("knn", id(tgt)), lambda tgt=tgt: knn_index(np.asarray(tgt.points)))
        gate = gate_voxels * voxel
        icp = _SeenPlaneICP(src, tgt, gate, p.extent_mm / 2, keep, remask, index=index)
        try:
            T = icp.run(T, iterations, gate, tolerance * voxel).transformation
        except np.linalg.LinAlgError:  # too few pairs left to hold six directions
            return np.asarray(T_target_source, dtype=np.float64).copy()
    return T


def _vector6_to_T(x: np.ndarray) -> np.ndarray:
    """Open3D's TransformVector6dToMatrix4d: R = Rz(x2) Ry(x1) Rx(x0), then the translation x3..5."""
    deg = np.degrees(x[:3])
    return se3.make_T(se3.rot_z(deg[2]) @ se3.rot_y(deg[1]) @ se3.rot_x(deg[0]), x[3:])


def multiscale_icp(source, target, init_T_target_source=None, config: ICPConfig | None = None) -> StageResult:
    """Coarse-to-fine ICP of source onto target, seeded with init_T_target_source; never raises for a bad pair."""
    config = config or ICPConfig()
    return align_prepared(prepare(source, target, init_T_target_source), config)


def align_prepared(p: Prepared, config: ICPConfig) -> StageResult:
    """The channel on an already prepared pair (run_channels prepares once for both); never raises for a bad pair."""
    return run_guarded("multiscale_icp", "ICP", p, _run, config)


def _run(p: Prepared, config: ICPConfig) -> StageResult:
    t0 = time.perf_counter()
    fine = config.fine_spacings
    if config.final_level:
        # Levels finer than twice the final subset's spacing cost the most and add nothing the final level lacks.
        sub = subset_spacing_mm(p.spacing_mm, len(p.target), config.final_target_points)
        fine = max(fine, 2.0 * sub / p.spacing_mm)
    coarse_fraction = config.coarse_fraction
    verified = config.voxels_mm is None and p.init_voxel_mm is not None and config.verified_start_voxels > 0
    if verified:
        coarse_fraction = min(coarse_fraction, config.verified_start_voxels * p.init_voxel_mm / p.extent_mm)
    voxels = config.voxels_mm or pyramid_voxels(p.extent_mm, p.spacing_mm, coarse_fraction, fine)
    p.build(voxels)
    if config.final_level:
        voxels = [*voxels, 0.0]  # placeholder: the final level's spacing is set by its subset
    T = p.init_T_target_source.copy()
    iterations: list[int] = []
    levels: list[dict] = []
    prev_rmse = None
    result = None
    level_converged = False
    try:
        for level, voxel in enumerate(voxels):
            t_level = time.perf_counter()
            final = level == len(voxels) - 1
            # A verified start is in the basin already: no wide point-to-point level to walk it out.
            point_to_point = level < config.coarse_point_to_point and not final and not verified
            gicp = not point_to_point and (
                config.method == "gicp" or (final and config.final_level and config.final_method == "gicp")
            )
            src, tgt, voxel = _level_clouds(p, voxel, final and config.final_level, config, prev_rmse, gicp)
            tol = (config.final_tolerance if final else config.tolerance) * voxel
            wide = level == 0 and not verified
            factor = config.coarse_correspondence_factor if wide else config.correspondence_factor
            raw_final = final and config.final_level
            if raw_final and config.final_correspondence_factor is not None:
                factor = config.final_correspondence_factor
            max_dist = factor * voxel
            if raw_final and prev_rmse is not None:
                # Never wider than the pyramid's gate: a non-overlapping pair's large residual must not widen it.
                floor = min(config.final_noise_sigmas * prev_rmse, config.correspondence_factor * voxel)
                max_dist = max(max_dist, floor)
            # The kernel follows the residual once it is known: wide while far, tight near the noise floor.
            scale = max_dist if prev_rmse is None else float(np.clip(config.kernel_sigmas * prev_rmse, voxel, max_dist))
            kernel = _kernel(config.kernel, scale)
            if point_to_point:
                # Point-to-plane lets far-off points slide along their planes and can spin a far-off start;
                # point-to-point converges slower but only downhill, which the coarse level needs.
                estimation = reg.TransformationEstimationPointToPoint(False)
                fn = reg.registration_icp
            elif gicp:
                estimation = reg.TransformationEstimationForGeneralizedICP(kernel)
                fn = reg.registration_generalized_icp
            else:
                estimation = reg.TransformationEstimationPointToPlane(kernel)
                fn = reg.registration_icp
            # Relative criteria of zero: every chunk runs its full count, so iterations are exact.
            criteria = reg.ICPConvergenceCriteria(relative_fitness=0.0, relative_rmse=0.0, max_iteration=config.chunk)
            numpy_gicp = gicp and raw_final and config.final_gicp_backend == "numpy" and config.kernel == "tukey"
            plane_gicp = _PlaneGICP(src, tgt, max_dist) if numpy_gicp else None
            # Not at GICP levels: their plane covariances carry a point-to-point part of their own.
            watch = None
            if not point_to_point and not gicp and config.degenerate_eigen_ratio > 0:
                ratio, weight = config.degenerate_eigen_ratio, config.degenerate_point_weight
                # The level's target index once per pair (the coarse stage verifies 10-30 hypotheses on one level).
                index = p.cached_clouds(("knn", id(tgt)), lambda tgt=tgt: knn_index(np.asarray(tgt.points)))
                watch = _DegenerateAwarePlaneICP(
                    src, tgt, max_dist, config.kernel, p.extent_mm / 2, ratio, weight, index=index
                )
            n_iter, level_converged, degenerate = 0, False, False
            max_iter = config.final_max_iterations if final and config.final_max_iterations else config.max_iterations
            while n_iter < max_iter:
                # Tested at the level's start only: the chunks of a level start near where it ends (the coarse
                # stage's hypotheses and the channels' levels alike), and a test per chunk cost 0.1 s a pair there.
                if watch is not None and n_iter == 0 and watch.degenerate(T, scale):
                    degenerate = True
                if degenerate:
                    result = watch.run(T, config.chunk, scale)
                elif plane_gicp is not None:
                    result = plane_gicp.run(T, config.chunk, scale)
                else:
                    result = fn(src, tgt, max_dist, T, estimation, criteria)
                n_iter += config.chunk
                if not np.all(np.isfinite(result.transformation)):
                    raise FloatingPointError(f"non-finite transform at level {level}")
                moved = se3.max_motion_mm(T, result.transformation, p.extent_mm)
                T = np.asarray(result.transformation).copy()
                if result.fitness == 0.0:
                    break
                if moved < tol:
                    level_converged = True
                    break
            iterations.append(n_iter)
            prev_rmse = result.inlier_rmse if result.fitness > 0 else None
            ratio_now = watch.last_ratio if watch is not None else None
            levels.append(
                {
                    "voxel_mm": voxel,
                    "source_points": len(src.points),
                    "target_points": len(tgt.points),
                    "max_correspondence_mm": max_dist,
                    "kernel_scale_mm": scale,
                    "fitness": float(result.fitness),
                    "rmse_mm": float(result.inlier_rmse),
                    "converged": level_converged,
                    "degenerate": degenerate,
                    # Smallest / largest eigenvalue of the level's point-to-plane normal equations (None: not tested).
                    "eigen_ratio": ratio_now,
                    # Below `review_eigen_ratio`: RegistrationResult.review marks the pair (results.weakly_held).
                    "weakly_held": degenerate or (ratio_now is not None and ratio_now < config.review_eigen_ratio),
                    "seconds": time.perf_counter() - t_level,
                }
            )
            if result.fitness == 0.0:
                break
    except RuntimeError as exc:  # Open3D raises on degenerate clouds (e.g. no normals possible)
        return StageResult(
            "multiscale_icp", p.init_T_target_source, seconds=time.perf_counter() - t0, iterations=iterations,
            message=f"ICP failed: {exc}", extra={"levels": levels, "voxels_mm": voxels},
        )  # fmt: skip
    fitness = float(result.fitness) if result is not None else 0.0
    rmse = float(result.inlier_rmse) if result is not None and fitness > 0 else float("inf")
    final_dist = levels[-1]["max_correspondence_mm"] if levels else 0.0
    problems = []
    if fitness < config.min_fitness:
        problems.append(f"fitness {fitness:.3f} < {config.min_fitness}")
    if fitness > 0 and rmse > config.max_rmse_ratio * final_dist:
        problems.append(f"residual {rmse:.3f} mm > {config.max_rmse_ratio} x correspondence distance {final_dist:.3f}")
    unsettled = f"finest level did not settle within {iterations[-1] if iterations else 0} iterations"
    if len(levels) < len(voxels):
        problems.append(f"lost all correspondences at level {len(levels) - 1}")
    elif not level_converged:
        problems.append(unsettled)
    # An unsettled finest level with a good fit is still a usable answer; a poor fit is not.
    converged = not problems or problems == [unsettled]
    return StageResult(
        method="multiscale_icp",
        T_target_source=T,
        fitness=fitness,
        rmse_mm=rmse,
        converged=converged,
        seconds=time.perf_counter() - t0,
        iterations=iterations,
        message="; ".join(problems) if problems else "converged",
        extra={
            "levels": levels,
            "voxels_mm": [lv["voxel_mm"] for lv in levels],
            "spacing_mm": p.spacing_mm,
            "extent_mm": p.extent_mm,  # how far a turn moves the part's points (results.weakly_held compares poses)
            "stray_removed": list(p.stray_removed),
            "method": config.method,
            "verified_start": verified,
        },
    )


# The polish's target normals: up to 20 neighbours within 2.5 target spacings (see polish_point_to_plane).
POLISH_NORMAL_SPACINGS = 2.5
POLISH_NORMALS_MAX_NN = 20


def polish_target_normals(target: np.ndarray, spacing_mm: float) -> np.ndarray:
    """(N, 3) normals of the whole target as `polish_point_to_plane` estimates them by default, for its
    `target_normals` where they are computed ahead (the pipeline does it on a channel thread left free)."""
    return estimate_normals(target, POLISH_NORMAL_SPACINGS * spacing_mm, POLISH_NORMALS_MAX_NN)


def polish_point_to_plane(
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    spacing_mm: float,
    normal_spacings: float = POLISH_NORMAL_SPACINGS,
    normals_max_nn: int = POLISH_NORMALS_MAX_NN,
    gates_spacings: tuple[float, ...] = (1.5, 0.5),
    max_associations: int = 3,
    reassociate_spacings: float = 0.05,
    gauss_newton_steps: int = 2,
    target_index: KnnIndex | None = None,
    target_normals: np.ndarray | None = None,
    normals: Literal["all", "touched"] = "all",
    extrapolate: float = 0.0,
    robust_sigmas: float = 0.0,
    robust_floor_gates: float = 0.0,
    robust_max_noise_spacings: float = float("inf"),
) -> np.ndarray:
    """Full-resolution point-to-plane ICP from an already close pose: every point, 20-neighbour normals, gates of a
    point spacing or so. Where the pyramid's subsets let a flat part creep in-plane (a noisy 550 x 660 mm cover ended
    0.68 mm off), the dense cloud's edges and holes hold it (0.010 mm). The last gate is half a spacing: wider gates
    pair points past the other view's edge with tilted boundary normals, a bias of 5-17 um on clean pairs that 0.5
    spacings removes. Its accuracy is that of all the points (a 100k source subset: noisy median 0.0042 mm instead
    of 0.0025 on the 32 table 4 pairs).

    The cost is the nearest-neighbour queries of 200k points, so the correspondences are fixed once per gate and
    solved by Gauss-Newton to their minimum; a gate associates again only while that moved the points more than
    `reassociate_spacings` (the start is the fused pose, usually within 0.03 mm: one association a gate). Open3D's
    ICP re-associated on each of its 5 + 5 iterations. Normals are the other half of the cost: 20 neighbours within
    2.5 spacings instead of 30 within 3 cost 0.1 s less at 200k points for the same accuracy; 10 neighbours doubled the
    noisy GT error (a point's own noise tilts a small neighbourhood's plane towards it).
    `target_index` is a prebuilt kNN index of `target` (the fusion's residual surface has one); `target_normals`
    replaces the normal estimate; `normals="touched"` estimates them (the same neighbourhoods) only for the target
    points a correspondence uses, as they first are: cheaper when a source sample touches a small part of the target.
    `extrapolate` > 0: where two successive associations step the same way (a slide along a weakly held direction,
    which each association shortens only by a fraction), jump ahead to where that geometric series ends, at most this
    many steps; the next association checks the jump.
    `robust_sigmas` > 0: after the gates, one more pass at the last gate with Tukey weights of scale `robust_sigmas` x
    the residuals' robust sigma (1.4826 x median |r|), at least `robust_floor_gates` x that gate. Pairs across an edge
    or past the other view's boundary take a normal of another face, and their pull moves the minimum along whatever
    the overlap holds weakly: on a noise-free manifold the plain polish, started at the truth, ended 39 um off and
    with the pass 2.7 um (the test). Only after the plain gates: from a start 1-2 mm off the kernel rejects
    the very pairs that would bring it in (a clean cover, 1.7 mm off, stayed 0.6 mm off where the plain gates reach
    0.1). Not where the residuals' robust sigma at the last association is past `robust_max_noise_spacings` target
    spacings: on noisy scans the kernel cost accuracy (sigma 0.2 mm on a box: 0.0040 -> 0.0111 mm at 3 sigmas, 0.0065
    at 6).
    """
    source = np.ascontiguousarray(source, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    if target_index is None:
        target_index = knn_index(target)
    radius = normal_spacings * spacing_mm
    if target_normals is not None:
        normal = np.asarray(target_normals, dtype=np.float64)
    elif normals == "all":
        normal = estimate_normals(target, radius, normals_max_nn)
    else:
        normal = np.full((len(target), 3), np.nan)
    # Lazy: which target points have their normal yet (None: all have).
    known = None if target_normals is not None or normals == "all" else np.zeros(len(target), dtype=bool)
    T = np.asarray(T_target_source, dtype=np.float64).copy()
    c = target.mean(axis=0)
    C, C_inv = se3.make_T(t=c), se3.make_T(t=-c)
    passes = [(g, 0.0) for g in gates_spacings]
    if robust_sigmas > 0:
        passes.append((gates_spacings[-1], robust_sigmas))
    noise_mm = 0.0  # the residuals' robust sigma at the last association
    for gate, robust in passes:
        if robust > 0 and noise_mm > robust_max_noise_spacings * spacing_mm:
            break
        previous = None
        for _ in range(max_associations):
            q = se3.apply(T, source)
            idx, d2 = nearest(target_index, q)
            idx, d2 = idx[:, 0], d2[:, 0]
            near = d2 <= (gate * spacing_mm) ** 2
            if known is not None:
                need = np.unique(idx[near & ~known[idx]])
                if len(need):
                    normal[need] = normals_at(target_index, target, need, radius, normals_max_nn)
                    known[need] = True
            # A point with too few neighbours for a plane has no usable normal: it takes no part.
            n_idx = normal[idx]
            keep = near & np.isfinite(n_idx).all(axis=1) & (np.einsum("ij,ij->i", n_idx, n_idx) > 0.5)
            if keep.sum() < 6:
                return T
            p, y, n = source[keep], target[idx[keep]], n_idx[keep]
            noise_mm = _robust_sigma(np.einsum("ij,ij->i", q[keep] - y, n))
            T_new = _point_to_plane_fixed(
                p, y, n, T, gauss_newton_steps, robust, robust_floor_gates * gate * spacing_mm
            )
            moved = float(np.sqrt(np.mean(np.sum((se3.apply(T_new, p) - q[keep]) ** 2, axis=1))))
            step = se3.log_se3(C_inv @ T_new @ se3.invert(T) @ C)  # the step as a twist about the target's centroid
            T = T_new
            if extrapolate > 0 and previous is not None:
                ratio = float(np.linalg.norm(step) / max(np.linalg.norm(previous), 1e-30))
                cos = float(step @ previous) / max(float(np.linalg.norm(step) * np.linalg.norm(previous)), 1e-30)
                if cos > 0.9 and ratio < 0.95:
                    T = C @ se3.exp_se3(min(ratio / (1.0 - ratio), extrapolate) * step) @ C_inv @ T
                    previous = None
                    continue
            previous = step
            if moved < reassociate_spacings * spacing_mm:
                break
    return T


def symmetric_polish(
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    source_spacing_mm: float,
    target_spacing_mm: float,
    gates_spacings: tuple[float, ...] = (1.5, 0.5),
    max_associations: int = 3,
    target_index: KnnIndex | None = None,
    reassociate_spacings: float = 0.05,
    extrapolate: float = 0.0,
    robust_sigmas: float = 0.0,
    robust_floor_gates: float = 0.0,
    robust_max_noise_spacings: float = float("inf"),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(midpoint, forward, reverse): the full-resolution point-to-plane minimum of the source on the target's planes,
    that of the target on the source's planes (inverted), and their geodesic midpoint.

    One direction's minimum carries the bias of the planes it fits to one cloud (its noise and sampling tilt them,
    its edges pull what lies past them); the other direction's planes come from the other cloud, so much of that
    bias changes sign between them. Measured on 77 table 4 pairs at 200k points whose channels both landed within
    0.05 mm: GT point RMSE median 0.0005 mm clean and 0.0022 noisy for the midpoint, against 0.0013 / 0.0024 forward
    alone and 0.0012 / 0.0042 for the fusion's pick; at least as good as the better channel (within 1 um) on 74 of 77
    (forward alone 67, the pick 69). The cost is both clouds' normals and their nearest-neighbour queries, about 2.5x
    the one-way polish. The two directions run one after the other: in two threads they took as long (3.4-3.9 s
    against 3.7 s on a 200k pair, with OMP_NUM_THREADS=1 too), Open3D's calls overlapping little.
    """
    T = np.asarray(T_target_source, dtype=np.float64)
    steps = {"max_associations": max_associations, "reassociate_spacings": reassociate_spacings,
             "extrapolate": extrapolate, "robust_sigmas": robust_sigmas, "robust_floor_gates": robust_floor_gates,
             "robust_max_noise_spacings": robust_max_noise_spacings}  # fmt: skip
    T_fwd = polish_point_to_plane(
        source, target, T, target_spacing_mm, gates_spacings=gates_spacings, target_index=target_index, **steps
    )
    T_source_target = polish_point_to_plane(
        target, source, se3.invert(T), source_spacing_mm, gates_spacings=gates_spacings, **steps
    )
    T_rev = se3.invert(T_source_target)
    return se3.interpolate(T_fwd, T_rev, 0.5), T_fwd, T_rev


def translate_point_to_plane(
    source: np.ndarray,
    target: np.ndarray,
    T_target_source: np.ndarray,
    spacing_mm: float,
    gates_spacings: tuple[float, ...] = (3.0, 1.5, 1.0),
    max_associations: int = 10,
    target_index: KnnIndex | None = None,
    target_normals: np.ndarray | None = None,
) -> np.ndarray:
    """T_target_source with its rotation held and its translation fitted by point-to-plane over every source point.

    Where the geometry turns a pose it does not hold (a sparse pump body about its bore: the partial views pair more
    turned), a rotation known to a robot's 0.05 deg is kept, and the three translations, which the overlap's other
    faces hold, come from the scan: on two such `bench days` pairs the robot poses' 0.37 and 0.68 mm GT RMS went to
    0.048 and 0.27 mm (the rest is the robot's rotation error at the part's radius). Gates in target point spacings,
    each re-associated until a step moves the part by less than 0.1 um; the last is 1 spacing, not the polish's 0.5:
    on those two pairs a further 0.5-spacing gate gained nothing (0.048 -> 0.048, 0.27 -> 0.28 mm)."""
    source = np.ascontiguousarray(source, dtype=np.float64)
    target = np.ascontiguousarray(target, dtype=np.float64)
    index = target_index if target_index is not None else knn_index(target)
    normal = target_normals if target_normals is not None else polish_target_normals(target, spacing_mm)
    T = np.asarray(T_target_source, dtype=np.float64).copy()
    for gate in gates_spacings:
        for _ in range(max_associations):
            q = se3.apply(T, source)
            idx, d2 = nearest(index, q)
            idx, near = idx[:, 0], d2[:, 0] <= (gate * spacing_mm) ** 2
            n = normal[idx[near]]
            ok = np.isfinite(n).all(axis=1)
            n, r_q, r_y = n[ok], q[near][ok], target[idx[near]][ok]
            if len(n) < 3:
                return T
            r = np.einsum("ij,ij->i", r_q - r_y, n)
            H = n.T @ n
            if np.linalg.eigvalsh(H)[0] <= 1e-9 * max(np.trace(H), 1e-12):
                return T  # a translation the overlap does not hold: leave it where it was
            step = -np.linalg.solve(H, n.T @ r)
            T[:3, 3] += step
            if np.linalg.norm(step) < 1e-4:
                break
    return T


def _point_to_plane_fixed(
    p: np.ndarray,
    y: np.ndarray,
    n: np.ndarray,
    T: np.ndarray,
    steps: int,
    robust_sigmas: float = 0.0,
    robust_floor_mm: float = 0.0,
) -> np.ndarray:
    """Gauss-Newton on fixed correspondences p -> (y, n): min sum (n . (T p - y))^2, linearized about their centroid
    (rotation about the centroid decouples it from translation: a well-conditioned 6x6 system)."""
    c = y.mean(axis=0)
    C, C_inv = se3.make_T(t=c), se3.make_T(t=-c)
    for _ in range(steps):
        q = se3.apply(T, p) - c
        r = np.einsum("ij,ij->i", q - (y - c), n)
        J = np.hstack([np.cross(q, n), n])
        if robust_sigmas > 0:
            k = max(robust_sigmas * _robust_sigma(r), robust_floor_mm, 1e-6)
            w = _robust_weights("tukey", r, k)
            if np.count_nonzero(w) < 6:
                break
        else:
            w = np.ones_like(r)
        xi = -np.linalg.solve(J.T @ (J * w[:, None]) + 1e-12 * np.eye(6), J.T @ (w * r))
        T = se3.compose(C, se3.exp_se3(xi), C_inv, T)
        if np.linalg.norm(xi[:3]) < 1e-9 and np.linalg.norm(xi[3:]) < 1e-7:
            break
    return T
