"""Visibility consistency of a pose against the target scan as its sensor saw it (Huber & Hebert's free-space test).

A raw scan comes off the scanner in its sensor frame, the sensor at the origin. Under the right pose every source
point the target's sensor faces is either on the target's surface or behind it (occluded); it is never in front of
it (the beam went through there: free space) and never where the beam hit nothing at all (background, around the
part's silhouette). A near-symmetric wrong pose that overlaps as well as the truth, or better, by point distances
(a pump body a quarter turn about its bore, a manifold flipped end for end) usually puts a few percent of the
source in such places; the truth puts next to none there (at most 0.05 % on 128 table 4 pairs).

Surfaces the target's sensor would see at grazing incidence take no part: a scanner loses those returns (a thin wall
seen edge-on), so its free space behind them is not evidence. Holes inside the part's outline are no evidence either
(a fixture cropped out, a shiny patch): only free space and what lies beyond the silhouette rule a pose out, and
free space only where the pixel has a return of its own (a hole's rim may border a farther surface).

Where the source is a raw scan too (`VisibilityConfig.source_is_scan`), the target is tested the same way against
the source's range image, and the larger of the two fractions rules.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from registration import se3
from registration.config import Config
from registration.preprocess import (
    Prepared,
    estimate_normals,
    knn_index,
    nearest,
    pca_planes,
    point_spacing_mm,
    subset_spacing_mm,
)

# Beyond this angle from the mean ray the gnomonic projection stretches without bound; a raw scan's field of view is
# far narrower, so a cloud reaching it is not in a sensor frame (a CAD model sampled, a merged or world-frame cloud).
_MAX_RAY_ANGLE_DEG = 70.0


class VisibilityConfig(Config):
    """The visibility test of a pose against the target's range image."""

    # On 128 table 4 pairs the truth put at most 0.05 % of the source where the target's sensor rules it out
    # (surfaces faced within 60 deg); the near-symmetric wrong poses that out-scored it by dense fitness 0.5-3.4 %.
    # Free space on own-return pixels only: the truth at most 0.16 % on 60 pairs with 3 regions a view cropped out
    # (fixtures), 0.01 % on 120 bench so3 pairs; every finalist over 10 deg off that 0.3 % ruled out before, 0.2 % does.
    enabled: bool = Field(
        True, description="the target is a raw scan in its sensor frame (scanner at the origin, as scans come off it)"
    )
    max_violation: float = Field(0.002, ge=0, le=1, description="a pose putting more of the source there is ruled out")
    incidence_deg: float = Field(60.0, gt=0, le=90, description="only surfaces faced within this angle are tested")
    depth_spacings: float = Field(3.0, gt=0, description="free space starts this far in front of the target (spacings)")
    pixel_spacings: float = Field(1.5, gt=0, description="range-image pixel (target point spacings at the part)")
    sample_points: int = Field(20_000, ge=100, description="source points tested")
    # Off by default: a source moved off its sensor frame (bench coarse's and table 4's protocols turn it about its
    # centroid) has no free space to test. On 160 uniform-SO(3) pairs at 6k points whose source stayed a raw scan
    # (turned about its own sensor), the coarse stage landed 156 within 10 deg with both tests, 154 with the target's
    # alone (two pump bodies: their picks put 2.4 and 3.1 % of the target in the source's free space); the truth put
    # at most 0.12 % anywhere.
    source_is_scan: bool = Field(
        False,
        description="the source is a raw scan in its sensor frame too: the target is also tested against the "
        "source's range image",
    )
    # In that test, target points whose neighbourhood is not a plane take no part. In a prototype that also tested
    # the target's stray returns, normals from a 6k-point sample over 3 of its spacings (16 mm on a 728 mm cover)
    # spanned both faces of its thin walls and came out 23 deg from the source's ray where the true one is 87.5: the
    # walls the source's sensor saw edge-on (their returns lost) counted, and the truth put 3.1 % of the target in
    # the source's free space (0 with the gate, 76-83 % of the sample kept). Here the sample leaves the strays out
    # and those 160 pairs come out the same with and without the gate: it guards what the stray filter leaves.
    max_surface_variation: float = Field(
        0.05, gt=0, le=1 / 3, description="tested target points above this surface variation take no part"
    )


@dataclass(frozen=True)
class Violations:
    """Fractions of the source points tested: in the target's free space, on its background (inside the part's
    outline in the range image but where no return came back), and beyond the range image (outside the silhouette's
    bounding box, where only background is possible when the part is whole in view, as the scan cell frames it)."""

    free_space: float
    background: float
    outside: float

    @property
    def total(self) -> float:
        """What rules a pose out: free space and beyond the silhouette. Not the background inside the outline: a
        hole there may be an occlusion without a return, a fixture cropped out or a shiny patch, and with 3 such
        holes (the generator's erasure regions) the truth put 3-8 % of the source in them, where no pose that
        mattered on 128 table 4 pairs put more than 0.05 %."""
        return self.free_space + self.outside


class RangeImage:
    """The target cloud as its sensor saw it: a gnomonic image about the mean ray with the nearest range per pixel."""

    def __init__(self, target: np.ndarray, spacing_mm: float, pixel_spacings: float = 1.5):
        ranges = np.linalg.norm(target, axis=1)
        rays = target / ranges[:, None]
        z = rays.mean(axis=0)
        z /= np.linalg.norm(z)
        a = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        x = np.cross(a, z)
        x /= np.linalg.norm(x)
        self.R_image_sensor = np.stack([x, np.cross(z, x), z])
        self.pixel = pixel_spacings * spacing_mm / float(np.median(ranges))
        uv, _ = self._project(target)
        self.lo = uv.min(axis=0) - 2.0 * self.pixel
        ij = self._pixels(uv)
        self.shape = (int(ij[:, 0].max()) + 3, int(ij[:, 1].max()) + 3)
        img = np.full(self.shape, np.inf)
        np.minimum.at(img, (ij[:, 0], ij[:, 1]), ranges)
        self.has_return = np.isfinite(img)
        # The nearest range of each 3x3 neighbourhood: closes the gaps between beams, and a point just off a pixel
        # that a surface covers compares against that surface.
        pad = np.pad(img, 1, constant_values=np.inf)
        h, w = self.shape
        shifts = [pad[1 + i : 1 + i + h, 1 + j : 1 + j + w] for i in (-1, 0, 1) for j in (-1, 0, 1)]
        self.range_mm = np.minimum.reduce(shifts)
        occupied = np.isfinite(self.range_mm)
        rows, cols = occupied.any(axis=1), occupied.any(axis=0)
        # The outline: per row and per column, the first and last pixel with a return.
        self.row_lo = np.where(rows, occupied.argmax(axis=1), w)
        self.row_hi = np.where(rows, w - 1 - occupied[:, ::-1].argmax(axis=1), -1)
        self.col_lo = np.where(cols, occupied.argmax(axis=0), h)
        self.col_hi = np.where(cols, h - 1 - occupied[::-1, :].argmax(axis=0), -1)

    @staticmethod
    def for_scan(target: np.ndarray, spacing_mm: float, pixel_spacings: float = 1.5) -> RangeImage | None:
        """The range image of a raw scan, or None when the cloud cannot be one (a point at or behind the sensor
        plane, or rays spread wider than a scanner's field of view)."""
        ranges = np.linalg.norm(target, axis=1)
        if len(target) < 10 or not np.all(ranges > 0):
            return None
        rays = target / ranges[:, None]
        mean = rays.mean(axis=0)
        if np.linalg.norm(mean) < 1e-6:
            return None
        cos = rays @ (mean / np.linalg.norm(mean))
        if cos.min() <= np.cos(np.deg2rad(_MAX_RAY_ANGLE_DEG)):
            return None
        return RangeImage(target, spacing_mm, pixel_spacings)

    def _project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c = points @ self.R_image_sensor.T
        depth = c[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            return c[:, :2] / depth[:, None], depth

    def _pixels(self, uv: np.ndarray) -> np.ndarray:
        return np.floor((uv - self.lo) / self.pixel).astype(np.int64)

    def seen(self, points: np.ndarray, depth_tol_mm: float) -> np.ndarray:
        """Which points the sensor could have returned: on a pixel with a return and not behind the nearest return
        of its 3x3 neighbourhood by more than `depth_tol_mm` (what is occluded there, or off the scan, has no
        partner in the target). Strict on sloped faces, where that return is nearer than the surface on the ray."""
        _, _, _, _, r_target = self._lookup(points)
        return np.isfinite(r_target) & (np.linalg.norm(points, axis=1) <= r_target + depth_tol_mm)

    def hidden(self, points: np.ndarray, depth_tol_mm: float) -> np.ndarray:
        """Which points the sensor could not have seen: off its image, or behind the nearest return of their pixel's
        neighbourhood by more than `depth_tol_mm`. A pixel without a return is not hiding anything (the beams went
        through, or grazed a surface)."""
        _, in_image, _, _, r_target = self._lookup(points)
        return ~in_image | (np.isfinite(r_target) & (np.linalg.norm(points, axis=1) > r_target + depth_tol_mm))

    def _lookup(self, points: np.ndarray) -> tuple[np.ndarray, ...]:
        """(depth along the image axis, in the image, pixel row, pixel column, the pixel's nearest range or inf) of
        sensor-frame points; row and column are clipped into the image."""
        uv, depth = self._project(points)
        ij = self._pixels(np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0))
        h, w = self.shape
        in_image = (depth > 0) & (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < h) & (ij[:, 1] < w)
        i, j = np.clip(ij[:, 0], 0, h - 1), np.clip(ij[:, 1], 0, w - 1)
        return depth, in_image, i, j, np.where(in_image, self.range_mm[i, j], np.inf)

    def violations(
        self,
        T_target_source: np.ndarray,
        source: np.ndarray,
        source_normals: np.ndarray,
        depth_tol_mm: float,
        max_incidence_deg: float = 60.0,
    ) -> Violations:
        """Where the target's sensor says the posed source points cannot be (see the module docstring)."""
        q = se3.apply(T_target_source, source)
        n = source_normals @ np.asarray(T_target_source)[:3, :3].T
        rq = np.linalg.norm(q, axis=1)
        # Faced by the target's sensor no more grazing than max_incidence (a normal that could not be estimated
        # gives NaN here and takes no part).
        with np.errstate(invalid="ignore"):
            facing = np.abs(np.sum(q * n, axis=1)) >= np.cos(np.deg2rad(max_incidence_deg)) * rq
        depth, in_image, i, j, r_target = self._lookup(q)
        hit = np.isfinite(r_target)
        in_row = (j >= self.row_lo[i]) & (j <= self.row_hi[i])
        inside = in_image & in_row & (i >= self.col_lo[j]) & (i <= self.col_hi[j])
        # Free space only where the pixel has a return of its own: the 3x3 fill also reaches into a hole's rim (a
        # fixture cropped out), where the returns beside it may be of a farther surface the part's own one hid.
        own = self.has_return[i, j]
        count = max(len(q), 1)
        return Violations(
            free_space=float(np.sum(facing & hit & own & (rq < r_target - depth_tol_mm)) / count),
            background=float(np.sum(facing & inside & ~hit) / count),
            outside=float(np.sum(facing & ~in_image & (depth > 0)) / count),
        )


def _scan_view_makers(p: Prepared, config: VisibilityConfig) -> dict[tuple, Callable]:
    """The cache keys of `scan_view` and what makes each."""
    n = config.sample_points
    # Normals from the sample itself, over about 3 of its point spacings (it is sparser than the scan).
    radius = 3.0 * subset_spacing_mm(p.spacing_mm, len(p.source), min(n, len(p.source)))
    return {
        # From the whole scan: the returns the stray filter dropped are mostly grazing surfaces, sparse but real, and
        # without them their pixels read as free space (a right pose put 0.12 % of its points there). A true stray
        # only makes its pixel nearer or occupied, which can hide a violation but never invent one.
        ("range_image", config.pixel_spacings): lambda: RangeImage.for_scan(
            np.vstack([p.target, p.target_strays]), p.spacing_mm, config.pixel_spacings
        ),
        ("source_sample_normals", n): lambda: estimate_normals(p.source_sample(n), radius, 20),
    }


def scan_view(p: Prepared, config: VisibilityConfig) -> tuple[RangeImage, np.ndarray, np.ndarray] | None:
    """(the target's range image, the tested source sample, its normals), cached on the prepared pair; None when the
    target cannot be a raw scan in its sensor frame."""
    (image_key, make_image), (normals_key, make_normals) = _scan_view_makers(p, config).items()
    image = p.cached_clouds(image_key, make_image, portable=True)
    if image is None:
        return None
    sample = p.source_sample(config.sample_points)  # the coarse stage's dense fitness scores the same points
    return image, sample, p.cached_clouds(normals_key, make_normals, portable=True)


def prefetch_scan_view(p: Prepared, config: VisibilityConfig, executor: Executor) -> None:
    """Build what `scan_view` reads on executor's threads, so that the first test waits for it (or finds it done)
    instead of building it on the caller's."""
    if config.enabled:
        for key, make in _scan_view_makers(p, config).items():
            p.prefetch(key, make, executor, portable=True)


def build_views(p: Prepared, config: VisibilityConfig) -> None:
    """Build what the visibility tests read, here and now. The flow's load task does: the views travel with the
    pair (portable cache entries), so the coarse and fuse tasks, each on its own copy, do not build them again."""
    if config.enabled and scan_view(p, config) is not None and config.source_is_scan:
        source_view(p, config)


def source_view(p: Prepared, config: VisibilityConfig) -> tuple[RangeImage, np.ndarray, np.ndarray, float] | None:
    """(the source's range image, the tested target sample, its normals where its neighbourhood is a plane, the
    source's point spacing), cached on the prepared pair; None when the source cannot be a raw scan."""

    def make():
        scan = np.vstack([p.source, p.source_strays])
        spacing = point_spacing_mm(scan)
        image = RangeImage.for_scan(scan, spacing, config.pixel_spacings)
        if image is None:
            return None
        sample = p.target_sample(config.sample_points)
        radius = 3.0 * subset_spacing_mm(p.spacing_mm, len(p.target), len(sample))
        # The same neighbourhoods as the forward test's `estimate_normals`, by pca_planes: the gate needs the spread.
        neighbours, d2 = nearest(knn_index(sample), sample, 20)
        valid = d2 <= radius**2
        _, normals, variation = pca_planes(sample, neighbours, valid, variation=True)
        planar = (variation <= config.max_surface_variation) & (valid.sum(axis=1) >= 6)
        return image, sample, np.where(planar[:, None], normals, np.nan), spacing

    key = ("source_view", config.pixel_spacings, config.sample_points, config.max_surface_variation)
    return p.cached_clouds(key, make, portable=True)


def pose_violations(
    p: Prepared, T_target_source: np.ndarray, config: VisibilityConfig
) -> tuple[float | None, float | None]:
    """(fraction of the source sample the target's sensor says cannot be where this pose puts it, the same of the
    target sample and the source's sensor); None where a test does not apply (disabled, not a raw scan in its
    sensor frame, or `source_is_scan` off)."""
    view = scan_view(p, config) if config.enabled else None
    if view is None:
        return None, None
    image, sample, normals = view
    forward = image.violations(T_target_source, sample, normals, config.depth_spacings * p.spacing_mm,
                               config.incidence_deg).total  # fmt: skip
    back = source_view(p, config) if config.source_is_scan else None
    if back is None:
        return forward, None
    image, sample, normals, spacing = back
    reverse = image.violations(se3.invert(T_target_source), sample, normals, config.depth_spacings * spacing,
                               config.incidence_deg).total  # fmt: skip
    return forward, reverse


def pose_violation(p: Prepared, T_target_source: np.ndarray, config: VisibilityConfig) -> float | None:
    """The larger of `pose_violations`: what rules a pose out; None when no test applies."""
    forward, reverse = pose_violations(p, T_target_source, config)
    return forward if reverse is None else max(forward, reverse)
