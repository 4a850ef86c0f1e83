"""Config sections of the synthetic data (light: no Open3D import, so settings load fast)."""

from __future__ import annotations

from pydantic import Field, field_validator

from registration.config import Config
from registration.synthetic.parts import FAMILIES, SIZE_RANGE_MM


class ScannerConfig(Config):
    """How the simulated scanner samples a part and which sensor effects it adds."""

    n_points: int = Field(30_000, ge=100, le=20_000_000, description="points per view (the ray grid follows)")
    standoff_factor: float = Field(2.5, gt=1.05, description="sensor distance / part bounding radius")
    look_jitter: float = Field(0.15, ge=0, le=1, description="aim-point offset, fraction of the part radius")
    elevation_deg: tuple[float, float] = Field((10.0, 75.0), description="sensor elevation above the part")
    view_step_deg: tuple[float, float] = Field((15.0, 35.0), description="angle between consecutive views")
    noise_mm: float = Field(0.0, ge=0, description="range noise sigma along each beam (mm)")
    grazing_start_deg: float = Field(72.0, ge=0, le=90, description="incidence where drop-outs start")
    grazing_end_deg: float = Field(88.0, ge=0, le=90, description="incidence where every return is lost")
    shiny_patches: int = Field(0, ge=0, description="shiny areas on the part that lose returns")
    shiny_radius: float = Field(0.12, gt=0, description="shiny patch radius, fraction of the part radius")
    shiny_dropout: float = Field(0.85, ge=0, le=1, description="probability a return on a shiny patch is lost")
    outlier_fraction: float = Field(0.0, ge=0, le=1, description="stray returns at wrong ranges, per surface point")
    clumps: int = Field(0, ge=0, description="small point clumps off the surface (oil drops, chips)")
    clump_points: int = Field(40, ge=1, description="points in each clump")
    clump_size_mm: float = Field(1.5, gt=0, description="clump sigma (mm); clumps sit 1-3 sigma off the surface")
    erasure_regions: int = Field(0, ge=0, description="random round holes in the view (fixtures, occlusion)")
    erasure_radius: float = Field(0.1, gt=0, description="erased region radius, fraction of the part radius")


class SynthConfig(Config):
    """`medpnet synth`: how many parts and views, which families, scanner and robot settings."""

    parts: int = Field(10, ge=1, description="parts to generate (families take turns)")
    views: int = Field(4, ge=1, description="scans per part along the robot path")
    seed: int = Field(0, description="dataset seed: part i is a pure function of (seed, i)")
    families: list[str] = Field(default_factory=lambda: list(FAMILIES), description="families, taking turns")
    size_range_mm: tuple[float, float] = Field(SIZE_RANGE_MM, description="largest part extent, log-uniform")
    scale_range: tuple[float, float] = Field((1.0, 1.0), description="scale augmentation on the part")
    min_overlap: float = Field(0.85, ge=0, le=1, description="each view overlaps the previous one this much")
    test_fraction: float = Field(0.2, ge=0, le=1, description="parts in the test split, stratified by family")
    scanner: ScannerConfig = Field(default_factory=ScannerConfig)
    station: str = Field("cell-1", description="station name written to the pose files")
    robot_translation_noise_mm: float = Field(0.25, ge=0, description="sigma of the reported TCP position (mm)")
    robot_rotation_noise_deg: float = Field(0.02, ge=0, description="sigma of the reported TCP orientation (deg)")
    hand_eye_offset_mm: tuple[float, float, float] = Field(
        (35.0, 0.0, 140.0), description="scanner origin in the tool-flange frame (mm)"
    )
    hand_eye_rpy_deg: tuple[float, float, float] = Field(
        (0.0, 8.0, 90.0), description="scanner orientation on the flange, roll/pitch/yaw (deg)"
    )
    fixture_distance_mm: tuple[float, float] = Field((900.0, 1300.0), description="robot base to part (mm)")
    scan_interval_s: float = Field(2.5, gt=0, description="time between consecutive scans of a part")

    @field_validator("families")
    @classmethod
    def _known(cls, v: list[str]) -> list[str]:
        bad = [f for f in v if f not in FAMILIES]
        if bad or not v:
            raise ValueError(f"unknown families {bad}; choose from {FAMILIES}" if bad else "families is empty")
        return v
