"""Laser-scanner simulator: ray casting (Open3D RaycastingScene) from sensor poses a robot arm would reach.

Sensor frame: z along the optical axis (towards the part), x right, y down, origin at the sensor; points come
back in that frame, in mm. Effects, each off or mild by default and configurable: range noise along the beam,
drop-outs at grazing incidence and on shiny patches, stray returns at wrong ranges, small clumps (oil, chips)
and random erasure (fixtures, occlusion).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from registration import se3
from registration.synthetic.config import ScannerConfig
from registration.synthetic.overlap import overlap_fraction
from registration.synthetic.parts import PartMesh

# Rays are cast in chunks so a 1e7-point view does not hold every ray and hit record in memory at once.
_CHUNK_RAYS = 2_000_000


@dataclass
class View:
    """One scan: points (N, 3) in the SENSOR frame (mm) and the true sensor pose T_world_sensor."""

    points: np.ndarray
    T_world_sensor: np.ndarray
    clean_points: np.ndarray  # the same rows before range noise (stray returns and clumps are their own truth)
    outlier: np.ndarray  # (N,) bool: stray returns and clumps, not on the part's surface
    normals: np.ndarray | None = None  # (N, 3) true surface normals facing the sensor (zero for outliers)


def transform(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """se3.apply without BLAS: an (N,3)x(3,3) matmul through a threaded BLAS is several times slower here."""
    return np.einsum("ij,nj->ni", T[:3, :3], points) + T[:3, 3]


def rotate_rows(points: np.ndarray, R: np.ndarray) -> np.ndarray:
    """points @ R without BLAS."""
    return np.einsum("nj,ji->ni", points, R)


def look_at(position: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> np.ndarray:
    """T_world_sensor for a sensor at `position` whose optical axis (z) points at `target`, rolled about z."""
    z = np.asarray(target, dtype=np.float64) - np.asarray(position, dtype=np.float64)
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.95 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z]) @ se3.rot_z(roll_deg)
    return se3.make_T(R, position)


class PartScanner:
    """A part loaded into a ray-casting scene, plus its shiny patches; scans it from any sensor pose."""

    def __init__(self, part: PartMesh, config: ScannerConfig | None = None, rng: np.random.Generator | None = None):
        self.part = part
        self.config = config or ScannerConfig()
        self.radius = part.radius_mm
        mesh = o3d.t.geometry.TriangleMesh()
        mesh.vertex.positions = o3d.core.Tensor(part.vertices.astype(np.float32))
        mesh.triangle.indices = o3d.core.Tensor(part.triangles.astype(np.int32))
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(mesh)
        # Float64 face planes: Embree's float32 hit distance is refined by an exact ray-plane intersection.
        tri = part.vertices[part.triangles]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self._face_normals = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        self._face_offsets = np.sum(self._face_normals * tri[:, 0], axis=1)
        rng = rng if rng is not None else np.random.default_rng(0)
        # Shiny patches belong to the part (machined faces), so every view of it sees the same ones.
        n = self.config.shiny_patches
        idx = rng.integers(0, len(part.vertices), size=n) if n else np.zeros(0, dtype=int)
        self.shiny_centres = part.vertices[idx]

    def random_pose(self, rng: np.random.Generator) -> np.ndarray:
        """A first sensor pose: random azimuth, elevation in range, aimed near the part centre."""
        c = self.config
        az = rng.uniform(0, 2 * math.pi)
        el = math.radians(rng.uniform(*c.elevation_deg))
        direction = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        return self._pose_from_direction(direction, rng.uniform(-180, 180), rng)

    def neighbour_pose(self, T_world_sensor: np.ndarray, angle_deg: float, rng: np.random.Generator) -> np.ndarray:
        """The robot's next pose: the viewing direction turned by angle_deg about a random perpendicular axis."""
        d = T_world_sensor[:3, 3] / np.linalg.norm(T_world_sensor[:3, 3])
        axis = np.cross(d, se3.random_unit_vector(rng))
        d_new = se3.rotation_about_axis(axis, angle_deg) @ d
        return self._pose_from_direction(d_new, rng.uniform(-20, 20), rng, reference=T_world_sensor)

    def next_view(
        self,
        previous: View,
        rng: np.random.Generator,
        angle_range_deg: tuple[float, float],
        min_overlap: float = 0.0,
        max_tries: int = 40,
    ) -> tuple[View, float, float, int]:
        """The robot's next scan, resampled until it overlaps `previous` by min_overlap: (view, overlap, angle, tries).

        Candidate poses are screened by a visibility test on a sparse probe scan; only candidates that pass are
        scanned at full density, and the overlap that decides (and is returned) is measured on the final clouds.
        If no pose reaches min_overlap, the best one seen is returned.
        """
        T_prev = previous.T_world_sensor
        prev_surface = previous.clean_points[~previous.outlier]
        probe_n = min(self.config.n_points, 2000)
        best = None  # (overlap, view, angle)
        lo, hi = angle_range_deg
        tries = 0
        for attempt in range(max_tries):
            tries = attempt + 1
            # After half the tries, move closer: some views of some parts never reach the overlap further apart.
            angle = float(rng.uniform(lo, hi)) * (1.0 if attempt < max_tries // 2 else 0.5)
            T = self.neighbour_pose(T_prev, angle, rng)
            probe = self.scan(T, rng, n_points=probe_n)
            estimate = self.visible_fraction(T_prev, transform(T, probe.clean_points[~probe.outlier]))
            if best is not None and estimate < max(min_overlap, best[0]):
                continue
            view = self.scan(T, rng)
            T_prev_new = se3.invert(T_prev) @ T
            ov = overlap_fraction(transform(T_prev_new, view.clean_points[~view.outlier]), prev_surface)
            if best is None or ov > best[0]:
                best = (ov, view, angle)
            if ov >= min_overlap:
                break
        return best[1], best[0], best[2], tries

    def _pose_from_direction(self, direction, roll_deg, rng, reference=None) -> np.ndarray:
        c = self.config
        aim = se3.random_unit_vector(rng) * rng.uniform(0, c.look_jitter) * self.radius
        T = look_at(direction * c.standoff_factor * self.radius, aim, roll_deg)
        if reference is not None:
            # Keep the robot's wrist roughly as it was: match the x axis to the previous pose's, then roll.
            R = T[:3, :3]
            x_ref = reference[:3, 0] - np.dot(reference[:3, 0], R[:, 2]) * R[:, 2]
            if np.linalg.norm(x_ref) > 1e-6:
                x_ref /= np.linalg.norm(x_ref)
                R = np.column_stack([x_ref, np.cross(R[:, 2], x_ref), R[:, 2]]) @ se3.rot_z(roll_deg)
                T = se3.make_T(R, T[:3, 3])
        return T

    def _window(self, T_world_sensor: np.ndarray) -> tuple[float, float, float, float]:
        """(u0, u1, v0, v1): the part's extent in tan-angle image coordinates, so no ray is wasted on the void."""
        p = transform(se3.invert(T_world_sensor), self.part.vertices)
        z = np.maximum(p[:, 2], 1e-6 * self.radius)
        u, v = p[:, 0] / z, p[:, 1] / z
        pad_u, pad_v = 0.01 * (u.max() - u.min()), 0.01 * (v.max() - v.min())
        return u.min() - pad_u, u.max() + pad_u, v.min() - pad_v, v.max() + pad_v

    def _grid(self, window: tuple[float, float, float, float], n_rays: int) -> np.ndarray:
        """About n_rays unit ray directions (sensor frame) on a square-pitch grid over the window."""
        u0, u1, v0, v1 = window
        pitch = math.sqrt((u1 - u0) * (v1 - v0) / max(n_rays, 1))
        nu, nv = max(int(round((u1 - u0) / pitch)), 2), max(int(round((v1 - v0) / pitch)), 2)
        uu, vv = np.meshgrid(np.linspace(u0, u1, nu), np.linspace(v0, v1, nv))
        d = np.stack([uu.ravel(), vv.ravel(), np.ones(nu * nv)], axis=1)
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def visible_fraction(self, T_world_sensor: np.ndarray, world_points: np.ndarray) -> float:
        """Expected fraction of surface points this sensor would also return: unoccluded, in range, not grazing.

        Density-free (one ray per point), so a cheap low-density probe predicts a full-density pair's overlap.
        """
        if len(world_points) == 0:
            return 0.0
        rel = world_points - T_world_sensor[:3, 3]
        rng_mm = np.linalg.norm(rel, axis=1)
        dirs_s = rotate_rows(rel / rng_mm[:, None], T_world_sensor[:3, :3])  # into the sensor frame
        t, normals = self._cast(T_world_sensor, dirs_s)
        tol = 1e-3 * self.radius + 1e-4 * rng_mm
        seen = np.isfinite(t) & (np.abs(t - rng_mm) < tol) & (dirs_s[:, 2] > 0)
        keep = self._keep_probability(np.abs(np.sum(normals * dirs_s, axis=1)))
        return float(np.mean(seen * keep))

    def _cast(self, T_world_sensor: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Range t (inf where missed) and sensor-frame surface normals for each ray."""
        R, o = T_world_sensor[:3, :3], T_world_sensor[:3, 3]
        t_all = np.empty(len(dirs), dtype=np.float64)
        n_all = np.empty((len(dirs), 3), dtype=np.float64)
        for s in range(0, len(dirs), _CHUNK_RAYS):
            d = dirs[s : s + _CHUNK_RAYS]
            d_w = rotate_rows(d, R.T)
            rays = np.concatenate([np.broadcast_to(o, d.shape), d_w], axis=1).astype(np.float32)
            hit = self.scene.cast_rays(o3d.core.Tensor(rays))
            t = hit["t_hit"].numpy().astype(np.float64)
            ok = np.isfinite(t)
            face = hit["primitive_ids"].numpy()[ok].astype(np.int64)
            n_w = self._face_normals[face]
            d_w = d_w[ok]
            t[ok] = (self._face_offsets[face] - np.einsum("ij,j->i", n_w, o)) / np.einsum("ij,ij->i", n_w, d_w)
            n = np.zeros((len(d), 3))
            n[ok] = rotate_rows(n_w, R)  # world -> sensor: R^T n
            t_all[s : s + len(d)] = t
            n_all[s : s + len(d)] = n
        return t_all, n_all

    def _keep_probability(self, cos_inc: np.ndarray) -> np.ndarray:
        c = self.config
        inc = np.degrees(np.arccos(np.clip(cos_inc, 0.0, 1.0)))
        span = max(c.grazing_end_deg - c.grazing_start_deg, 1e-6)
        return 1.0 - np.clip((inc - c.grazing_start_deg) / span, 0.0, 1.0)

    def scan(self, T_world_sensor: np.ndarray, rng: np.random.Generator, n_points: int | None = None) -> View:
        """One view from T_world_sensor with every configured effect; about n_points points (never more)."""
        c = self.config
        n_target = int(n_points or c.n_points)
        window = self._window(T_world_sensor)
        # Probe with a coarse grid to size the real one: hits x survival decide how many rays we need.
        probe_dirs = self._grid(window, 2500)
        t_p, n_p = self._cast(T_world_sensor, probe_dirs)
        ok = np.isfinite(t_p)
        survive = float(np.sum(self._keep_probability(np.abs(np.sum(n_p[ok] * probe_dirs[ok], axis=1)))))
        frac = max(survive / len(probe_dirs), 1e-3)
        dirs = self._grid(window, int(math.ceil(1.1 * n_target / frac)))
        t, normals = self._cast(T_world_sensor, dirs)
        hit = np.isfinite(t)
        dirs, t, normals = dirs[hit], t[hit], normals[hit]
        cos_inc = np.abs(np.sum(normals * dirs, axis=1))
        keep = rng.random(len(t)) < self._keep_probability(cos_inc)
        clean = dirs * t[:, None]
        if len(self.shiny_centres):
            world = transform(T_world_sensor, clean)
            r2 = (c.shiny_radius * self.radius) ** 2
            on_shiny = np.zeros(len(t), dtype=bool)
            for centre in self.shiny_centres:
                on_shiny |= np.sum((world - centre) ** 2, axis=1) < r2
            keep &= ~(on_shiny & (rng.random(len(t)) < c.shiny_dropout))
        if c.erasure_regions and keep.any():
            r2 = (c.erasure_radius * self.radius) ** 2
            for centre in clean[rng.choice(np.flatnonzero(keep), size=c.erasure_regions)]:
                keep &= np.sum((clean - centre) ** 2, axis=1) >= r2
        idx = np.flatnonzero(keep)
        if len(idx) > n_target:
            idx = np.sort(rng.choice(idx, size=n_target, replace=False))
        dirs, t, normals, clean = dirs[idx], t[idx], normals[idx], clean[idx]
        noisy = dirs * (t + rng.normal(0.0, c.noise_mm, len(t)))[:, None] if c.noise_mm > 0 else clean.copy()
        extra = []
        if c.clumps and len(t):
            for i in rng.integers(0, len(t), size=c.clumps):
                towards = -np.sign(np.dot(normals[i], dirs[i])) * normals[i]  # the side the sensor sees
                centre = clean[i] + towards * rng.uniform(1.0, 3.0) * c.clump_size_mm
                extra.append(centre + rng.normal(0.0, c.clump_size_mm, (c.clump_points, 3)))
        n_stray = int(round(c.outlier_fraction * len(t)))
        if n_stray and len(t):
            # Multipath and spray: real beams, wrong ranges, anywhere from well before the part to behind it.
            beams = dirs[rng.integers(0, len(dirs), size=n_stray)]
            ranges = rng.uniform(0.6, 1.3, n_stray) * float(np.median(t))
            extra.append(beams * ranges[:, None])
        stray = np.concatenate(extra) if extra else np.zeros((0, 3))
        points = np.concatenate([noisy, stray])
        clean_points = np.concatenate([clean, stray])
        outlier = np.concatenate([np.zeros(len(noisy), dtype=bool), np.ones(len(stray), dtype=bool)])
        facing = normals * -np.sign(np.sum(normals * dirs, axis=1))[:, None]
        normals_out = np.concatenate([facing, np.zeros_like(stray)])
        return View(points, T_world_sensor, clean_points, outlier, normals_out)


def scan_views(
    part: PartMesh,
    n_views: int,
    scanner: ScannerConfig | None = None,
    rng: np.random.Generator | None = None,
    min_overlap: float = 0.0,
    max_tries: int = 40,
) -> list[View]:
    """n_views scans along a robot path around the part, each view_step_deg from the one before.

    With min_overlap > 0 each next pose is resampled until it overlaps the previous view that much.
    """
    if n_views < 1:
        raise ValueError(f"n_views must be at least 1, got {n_views}")
    rng = rng if rng is not None else np.random.default_rng(0)
    ps = PartScanner(part, scanner, rng)
    views = [ps.scan(ps.random_pose(rng), rng)]
    for _ in range(n_views - 1):
        views.append(ps.next_view(views[-1], rng, ps.config.view_step_deg, min_overlap, max_tries)[0])
    return views
