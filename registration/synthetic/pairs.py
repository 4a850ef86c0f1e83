"""Pair sampler: two neighbouring scans of one part with ground truth, following the paper's protocols.

The target is view A in its sensor frame. The source is view B expressed in the target frame (`frame="target"`,
the default) or in its own sensor frame (`frame="sensor"`), then moved by the protocol's perturbation
(a rotation about the source centroid and a shift) so that `T_target_source` maps it back onto the target;
`pivot="sensor"` turns view B about its own sensor instead, so the source stays a raw scan in a sensor frame.
With `frame="target"` the ground truth *is* the perturbation: its angle is the protocol's rotation and it moves
the source centroid by the protocol's translation, which is what Tables 1 and 3 mean by an initial offset.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from registration import se3
from registration.config import Config
from registration.synthetic.parts import FAMILIES, make_part, random_size_mm
from registration.synthetic.scanner import PartScanner, ScannerConfig, transform


class PairConfig(Config):
    """How make_pair builds a pair. n_points, noise_mm and outlier_fraction override the scanner section."""

    family: str | None = Field(None, description=f"one of {FAMILIES}; None picks one at random")
    size_mm: float | None = Field(None, description="largest part extent (mm); None: log-uniform 80-800 mm")
    n_points: int = Field(20_000, ge=100, le=20_000_000, description="points per view")
    noise_mm: float = Field(0.0, ge=0, description="range noise sigma along the beam (mm)")
    outlier_fraction: float = Field(0.0, ge=0, le=1, description="stray returns per surface point")
    rotation: Literal["per_axis", "fixed", "uniform", "none"] = Field(
        "per_axis",
        description="per_axis: each Euler angle U[0, max_rotation_deg] (Table 1); fixed: rotation_deg "
        "about a random axis (Table 3); uniform: Haar SO(3); none",
    )
    max_rotation_deg: float = Field(60.0, ge=0, le=180)
    rotation_deg: float = Field(10.0, ge=0, le=180)
    translation: Literal["uniform", "fixed", "none"] = Field(
        "uniform", description="uniform: each axis U[-max, max] (Table 1); fixed: translation_mm in a random direction"
    )
    max_translation_mm: float = Field(150.0, ge=0)
    translation_mm: float = Field(100.0, ge=0)
    scale_range: tuple[float, float] = Field((1.0, 1.0), description="part scale augmentation, e.g. (0.95, 1.05)")
    min_overlap: float = Field(0.85, ge=0, le=1, description="resample view B until this overlap is reached")
    view_angle_deg: tuple[float, float] = Field((15.0, 35.0), description="angle between the two sensor poses")
    max_tries: int = Field(40, ge=1, description="view B resamples before keeping the best seen")
    frame: Literal["target", "sensor"] = Field("target", description="source before the perturbation")
    pivot: Literal["centroid", "sensor"] = Field(
        "centroid",
        description="centroid: the perturbation turns the source about its centroid, then shifts it; sensor: the "
        "source stays a raw scan, view B in its own sensor frame turned about that sensor, no shift (frame ignored)",
    )
    scanner: ScannerConfig = Field(default_factory=ScannerConfig)

    @model_validator(mode="after")
    def _check(self):
        if self.family is not None and self.family not in FAMILIES:
            raise ValueError(f"unknown family {self.family!r}; choose one of {FAMILIES}")
        lo, hi = self.scale_range
        if not 0 < lo <= hi:
            raise ValueError(f"scale_range must be 0 < low <= high, got {self.scale_range}")
        return self


@dataclass
class ScanPair:
    """A source/target pair with ground truth T_target_source (target ~ T_target_source * source)."""

    source: np.ndarray
    target: np.ndarray
    T_target_source: np.ndarray
    overlap: float
    family: str
    part_id: str
    seed: int
    clean_source: np.ndarray | None = None  # source rows before range noise: ground-truth point RMSE
    clean_target: np.ndarray | None = None
    source_outlier: np.ndarray | None = None  # (N,) bool: stray returns and clumps
    target_outlier: np.ndarray | None = None
    target_normals: np.ndarray | None = None  # true surface normals of the target rows (zero for outliers)
    T_world_target_sensor: np.ndarray | None = None
    T_world_source_sensor: np.ndarray | None = None
    T_perturbation: np.ndarray | None = None  # the protocol's part of the ground truth
    view_angle_deg: float = 0.0
    extra: dict = field(default_factory=dict)


def random_perturbation(cfg: PairConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The protocol's rotation R and translation t."""
    if cfg.rotation == "per_axis":
        R = se3.random_rotation_per_axis(rng, cfg.max_rotation_deg)
    elif cfg.rotation == "fixed":
        R = se3.rotation_about_axis(se3.random_unit_vector(rng), cfg.rotation_deg)
    elif cfg.rotation == "uniform":
        R = se3.random_rotation_uniform(rng)
    else:
        R = np.eye(3)
    if cfg.translation == "uniform":
        t = rng.uniform(-cfg.max_translation_mm, cfg.max_translation_mm, 3)
    elif cfg.translation == "fixed":
        t = se3.random_unit_vector(rng) * cfg.translation_mm
    else:
        t = np.zeros(3)
    return R, t


def resolve_config(config: PairConfig | None = None, **overrides) -> PairConfig:
    """config (or the defaults) with keyword overrides applied and validated."""
    base = (config or PairConfig()).model_dump()
    unknown = set(overrides) - set(PairConfig.model_fields)
    if unknown:
        raise ValueError(f"unknown PairConfig field(s) {sorted(unknown)}; known: {sorted(PairConfig.model_fields)}")
    if isinstance(overrides.get("scanner"), ScannerConfig):
        overrides["scanner"] = overrides["scanner"].model_dump()
    return PairConfig.model_validate({**base, **overrides})


def make_pair(seed: int, config: PairConfig | None = None, **overrides) -> ScanPair:
    """Two neighbouring scans of one generated part, with ground truth and measured overlap; deterministic in seed."""
    cfg = resolve_config(config, **overrides)
    rng = np.random.default_rng(int(seed))
    family = cfg.family or FAMILIES[int(rng.integers(len(FAMILIES)))]
    part_seed = int(rng.integers(2**31))
    size = cfg.size_mm if cfg.size_mm is not None else random_size_mm(rng)
    # Scaling applies to the part, so both views see the same scaled part and the pair stays rigid.
    size *= float(rng.uniform(*cfg.scale_range))
    part = make_part(family, part_seed, size)
    scanner_cfg = cfg.scanner.model_copy(
        update={"n_points": cfg.n_points, "noise_mm": cfg.noise_mm, "outlier_fraction": cfg.outlier_fraction}
    )
    ps = PartScanner(part, scanner_cfg, rng)
    T_a = ps.random_pose(rng)
    view_a = ps.scan(T_a, rng)
    view_b, overlap, angle, tries = ps.next_view(view_a, rng, cfg.view_angle_deg, cfg.min_overlap, cfg.max_tries)
    T_b = view_b.T_world_sensor
    T_ab = se3.invert(T_a) @ T_b  # sensor B -> sensor A
    T_base = np.eye(4) if cfg.frame == "target" and cfg.pivot == "centroid" else T_ab
    base_pts = transform(T_ab @ se3.invert(T_base), view_b.points)
    base_clean = transform(T_ab @ se3.invert(T_base), view_b.clean_points)
    surface = ~view_b.outlier
    R, t = random_perturbation(cfg, rng)
    if cfg.pivot == "sensor":  # turned about the sensor at the origin: still a raw scan, in a turned sensor frame
        T_pert = se3.make_T(R, np.zeros(3))
    else:
        c = base_clean[surface].mean(axis=0) if surface.any() else np.zeros(3)
        T_pert = se3.make_T(R, c + t - R @ c)  # rotate about the centroid, then shift by t
    T_pert_inv = se3.invert(T_pert)
    return ScanPair(
        source=transform(T_pert_inv, base_pts),
        target=view_a.points,
        T_target_source=T_base @ T_pert,
        overlap=overlap,
        family=family,
        part_id=part.part_id,
        seed=int(seed),
        clean_source=transform(T_pert_inv, base_clean),
        clean_target=view_a.clean_points,
        source_outlier=view_b.outlier,
        target_outlier=view_a.outlier,
        target_normals=view_a.normals,
        T_world_target_sensor=T_a,
        T_world_source_sensor=T_b,
        T_perturbation=T_pert,
        view_angle_deg=angle,
        extra={"size_mm": float(part.params["size_mm"]), "tries": tries, "part_params": part.params},
    )


def _part_surface(pair: ScanPair):
    """(the generated part's mesh, a raycasting scene of it for distances), in the part's (world) frame."""
    import open3d as o3d

    part = make_part(pair.family, int(pair.extra["part_params"]["seed"]), float(pair.extra["size_mm"]))
    vertices, triangles = o3d.utility.Vector3dVector(part.vertices), o3d.utility.Vector3iVector(part.triangles)
    mesh = o3d.geometry.TriangleMesh(vertices, triangles)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return mesh, scene


def _distance_mm(scene, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    return scene.compute_distance(o3d.core.Tensor(points.astype(np.float32))).numpy()


def part_symmetry(pair: ScanPair, T_target_source: np.ndarray, tol_mm: float = 0.5, samples: int = 50_000) -> float:
    """The fraction of the generated part's surface that the pose's error (the motion from the truth's placement of
    the source to this pose's) maps within tol_mm of the surface. 1.0: the pose is a symmetry of the part itself,
    so no scan of it, from any side, can tell it from the truth; below that some features break the symmetry."""
    import open3d as o3d

    mesh, scene = _part_surface(pair)
    o3d.utility.random.seed(0)  # the same surface sample every call
    points = np.asarray(mesh.sample_points_uniformly(samples).points)
    # The error in the target's sensor frame, carried into the part's (world) frame.
    T_error = np.asarray(T_target_source, dtype=np.float64) @ se3.invert(pair.T_target_source)
    S = pair.T_world_target_sensor @ T_error @ se3.invert(pair.T_world_target_sensor)
    return float(np.mean(_distance_mm(scene, transform(S, points)) <= tol_mm))


def two_view_consistency(
    pair: ScanPair, T_target_source: np.ndarray, tol_mm: float = 0.5, depth_spacings: float = 3.0,
    samples: int = 20_000,
) -> float:  # fmt: skip
    """The fraction of the source scan that this pose puts on the generated part's surface (within tol_mm) or where
    the target's sensor could not have seen it (behind its nearest return by more than depth_spacings point
    spacings, or off its image). 1.0: the two scans are as consistent with the part under this pose as under the
    truth, so no method given only the two scans can tell the two poses apart. A point on a pixel the target's
    sensor saw through counts as inconsistent, so a pose is called indistinguishable only where it truly is. Needs
    the target as a raw scan in its sensor frame, as the generator makes it."""
    from registration.preprocess import point_spacing_mm, random_subset
    from registration.visibility import RangeImage

    _, scene = _part_surface(pair)
    source = random_subset(np.asarray(pair.source, dtype=np.float64), samples, seed=0)
    T = np.asarray(T_target_source, dtype=np.float64)
    on_part = _distance_mm(scene, transform(pair.T_world_target_sensor @ T, source)) <= tol_mm
    spacing = point_spacing_mm(pair.target)
    image = RangeImage.for_scan(pair.target, spacing)
    if image is None:
        raise ValueError(f"{pair.family} pair: its target is not a raw scan in its sensor frame")
    return float(np.mean(on_part | image.hidden(se3.apply(T, source), depth_spacings * spacing)))
