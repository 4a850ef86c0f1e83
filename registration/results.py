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
