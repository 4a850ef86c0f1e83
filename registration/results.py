"""Result types shared by every registration stage (small_gicp's result object, frames in the names)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np

from registration import se3


@dataclass
class StageResult:
    """What one stage (coarse, icp, ndt, fused) found for one pair.

    `converged` is False when the stage could not find a trustworthy alignment (low fitness, no
    overlap, diverged); stages report that here instead of raising for a bad pair.
    """

    method: str
    T_target_source: np.ndarray
    fitness: float = 0.0  # inlier fraction of the source within the stage's final correspondence distance
    rmse_mm: float = float("inf")  # residual RMSE of those inliers to the target (mm)
    converged: bool = False
    seconds: float = 0.0
    iterations: list[int] = field(default_factory=list)  # per scale, coarse to fine
    message: str = ""
    extra: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """JSON-ready dict: the transform as a 4x4 row-major nested list."""
        d = asdict(self)
        d["T_target_source"] = se3.as_list(self.T_target_source)
        for k in ("fitness", "rmse_mm", "seconds"):
            v = float(d[k])
            d[k] = v if np.isfinite(v) else None
        return d

    @classmethod
    def from_json(cls, d: dict) -> StageResult:
        d = dict(d)
        d["T_target_source"] = se3.from_list(d["T_target_source"])
        for k in ("fitness", "rmse_mm"):
            if d.get(k) is None:
                d[k] = float("inf") if k == "rmse_mm" else 0.0
        return cls(**d)


STAGES = ("coarse", "icp", "ndt", "fused")


def _final_follows(icp: StageResult, fused: StageResult | None, ndt: StageResult | None) -> bool:
    """Whether the final pose stayed nearer ICP's than NDT's (True where it cannot be told)."""
    extent = icp.extra.get("extent_mm")
    if fused is None or ndt is None or not extent:
        return True
    T = fused.T_target_source
    return se3.max_motion_mm(T, icp.T_target_source, extent) <= se3.max_motion_mm(T, ndt.T_target_source, extent)


def weakly_held(
    icp: StageResult | None, fused: StageResult | None = None, ndt: StageResult | None = None
) -> str | None:
    """Why the overlap holds the pose weakly, or None: an ICP level found its point-to-plane normal equations near
    rank deficient (`registration.icp.ICPConfig.review_eigen_ratio`; below `degenerate_eigen_ratio` the level also
    holds the free directions with a point-to-point term). The final position along them then rests on few points:
    `make demo`'s gearbox housing, whose overlap is mostly one face, ended 0.15 mm off unflagged before this reason,
    and of the 64 table 4 pairs of `bench medpnet` (at 200k points) one level tested below 1e-3, on a cover already
    marked ambiguous. That describes the overlap, so it holds whichever channel the fusion took. Or: ICP's finest
    level was still moving at its last iteration, and the final pose (`fused`) stayed nearer ICP's than NDT's
    (`ndt`), so the slide may have carried into it."""
    if icp is None:
        return None
    # "weakly_held" is recorded since the review threshold (2026-12-22); older archived results carry "degenerate".
    levels = [lv for lv in icp.extra.get("levels", []) if lv.get("weakly_held", lv.get("degenerate"))]
    finest = (icp.extra.get("levels") or [{}])[-1]
    if not levels and icp.converged and finest.get("converged") is False and _final_follows(icp, fused, ndt):
        # A good fit whose finest level still moves at its last iteration is sliding where the fit is flat: of 288
        # `make demo` pairs (seeds 0 and 1) 17 ended so, and ICP ended past 0.1 mm GT RMS on 14 of them (at 0.014-0.032
        # mm on the other 3), against 4 of the other 271. Only where the final pose kept to ICP's: at 200k points with
        # a robot prior 10 of 160 pairs' ICP slid 0.4-8.7 mm so while NDT and the fusion ended 0.002-0.09 mm off.
        n_iter = icp.iterations[-1] if icp.iterations else 0
        return (
            f"overlap weakly held: ICP's finest level ({finest['voxel_mm']:.2f} mm) was still moving after {n_iter} "
            "iterations (sliding along a surface?): its position may be off"
        )
    if not levels:
        return None
    worst = min(levels, key=lambda lv: lv.get("eigen_ratio") or 0.0)
    ratio = worst.get("eigen_ratio")
    ratio_text = f", smallest / largest eigenvalue {ratio:.1e}" if ratio is not None else ""
    return (
        f"overlap weakly held: ICP's point-to-plane fit at the {worst['voxel_mm']:.2f} mm level leaves a direction "
        f"nearly free{ratio_text} (mostly one surface?): the position along it may be off"
    )


@dataclass
class RegistrationResult:
    """The whole pipeline's answer for one pair: the fused transform plus every stage's own result."""

    T_target_source: np.ndarray  # the final transform (the fused stage's)
    fitness: float
    rmse_mm: float
    seconds: float  # end to end, models loaded
    stages: dict[str, StageResult]  # keys from STAGES
    fusion_weights: dict[str, float] = field(default_factory=dict)  # e.g. {"icp": w1, "ndt": w2, "epsilon": e}
    model_versions: dict[str, str] = field(default_factory=dict)  # e.g. {"coarse": "...", "fusion": "..."}
    config_fingerprint: str = ""
    error: str | None = None

    @property
    def review(self) -> str | None:
        """Why a person should look at this registered pair, or None: the coarse pose was not unique (a
        near-symmetric part without a prior), the target's sensor rules the final pose out, the two channels ended
        far apart with fits no residual can rank, the polish moved the pose far on a sparse scan, neither channel
        converged on a pose that still fits, every channel turned off a robot pose held against a turn (the robot's
        pose returned), or the overlap leaves the pose weakly held (mostly one surface)."""
        coarse, fused = self.stages.get("coarse"), self.stages.get("fused")
        reasons = [
            f"coarse pose ambiguous: {coarse.extra['ambiguous']}" if coarse and coarse.extra.get("ambiguous") else None,
            f"visibility: {fused.extra['review']}" if fused and fused.extra.get("review") else None,
            f"fusion: {fused.extra['channels_review']}" if fused and fused.extra.get("channels_review") else None,
            f"fusion: {fused.extra['polish_review']}" if fused and fused.extra.get("polish_review") else None,
            f"fusion: {fused.extra['unconverged_review']}" if fused and fused.extra.get("unconverged_review") else None,
            f"fusion: {fused.extra['held_review']}" if fused and fused.extra.get("held_review") else None,
            weakly_held(self.stages.get("icp"), self.stages.get("fused"), self.stages.get("ndt")),
        ]
        return "; ".join(r for r in reasons if r) or None

    def to_json(self) -> dict:
        """The `medpnet register` JSON: T_target_source, fitness, rmse_mm, seconds, stages, ..."""
        return {
            "T_target_source": se3.as_list(self.T_target_source),
            "fitness": float(self.fitness),
            "rmse_mm": float(self.rmse_mm) if np.isfinite(self.rmse_mm) else None,
            "seconds": float(self.seconds),
            "stages": {name: stage.to_json() for name, stage in self.stages.items()},
            "fusion_weights": {k: float(v) for k, v in self.fusion_weights.items()},
            "model_versions": dict(self.model_versions),
            "config_fingerprint": self.config_fingerprint,
            "error": self.error,
            "review": self.review,
        }

    @classmethod
    def from_json(cls, d: dict) -> RegistrationResult:
        return cls(
            T_target_source=se3.from_list(d["T_target_source"]),
            fitness=d["fitness"],
            rmse_mm=float("inf") if d.get("rmse_mm") is None else d["rmse_mm"],
            seconds=d["seconds"],
            stages={k: StageResult.from_json(v) for k, v in d["stages"].items()},
            fusion_weights=d.get("fusion_weights", {}),
            model_versions=d.get("model_versions", {}),
            config_fingerprint=d.get("config_fingerprint", ""),
            error=d.get("error"),
        )
