"""The whole MEDPNet pipeline for one pair: coarse (Efficient DCP) -> ICP || NDT (MDR) -> fusion (MLP + epsilon).

`register` never raises for a bad *pair* (no overlap, a stage that diverged): it returns a result with
`error` set and `converged` False on the fused stage. It raises ValueError for bad *input* (empty, NaN,
wrong shape), naming which cloud, before any stage runs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import open3d as o3d
from pydantic import Field

from registration import se3
from registration.channels import channel_pool, collect_channels, run_channels, submit_channels
from registration.coarse import CoarseConfig, coarse_align, load_coarse_model
from registration.config import Config
from registration.fusion import (
    ACCURACY_SETTING,
    FusionConfig,
    FusionModel,
    fuse_transforms,
    load_fusion_model,
    prefetch_polish_normals,
    residual_surface,
)
from registration.icp import ICPConfig
from registration.ndt import NDTConfig
from registration.preprocess import Prepared, as_points, knn_index, nearest, prepare
from registration.results import RegistrationResult, StageResult
from registration.visibility import VisibilityConfig, pose_violations, prefetch_scan_view


class PipelineConfig(Config):
    """Every stage's section, plus what the pipeline itself decides (mesh targets, when a result is trusted)."""

    coarse: CoarseConfig = Field(default_factory=CoarseConfig)
    icp: ICPConfig = Field(default_factory=ICPConfig)
    ndt: NDTConfig = Field(default_factory=NDTConfig)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    parallel: bool = Field(True, description="run the ICP and NDT channels in parallel threads")
    prefetch_polish_normals: bool = Field(
        True, description="with parallel: estimate the target's polish normals on the channel thread NDT frees"
    )
    min_points: int = Field(50, ge=3, description="fewer points in a cloud than this is bad input")
    min_fitness: float = Field(
        0.15, ge=0, le=1, description="fused inlier fraction below this: no overlap, the pair fails"
    )
    # Each channel's convergence test is its own (ICP: its final residual within 0.4 of its gate; NDT: its fitness),
    # and on a small bracket at 20k points both failed on a pose 0.006 mm off whose fused fit paired 94 % of the source
    # (`bench days`, seed 0): the pair was reported failed, "the clouds may not overlap". Such a pose is kept and marked
    # for review; below this it fails as before (a small-overlap bracket at 0.46, 0.55 mm off).
    unconverged_min_fitness: float = Field(
        0.5, ge=0, le=1, description="channels unconverged: a fused fit pairing at least this much is kept, for review"
    )
    mesh_spacing_factor: float = Field(0.7, gt=0, description="mesh target sampled at this x the source spacing")
    mesh_max_points: int = Field(400_000, ge=1000, description="cap on the points sampled from a mesh target")
    mesh_min_points: int = Field(5_000, ge=100)
    prior_fitness_slack: float = Field(
        0.02, ge=0, le=1, description="keep a given prior when it verifies within this fitness of the best hypothesis"
    )
    # A robot reports the view pose to a degree or so; a winner a quarter turn away is a symmetry of the part, not the
    # pose (a pump body: the truth verified at 0.75 fitness from its view overlap, the quarter turn at 0.91).
    prior_max_rotation_deg: float | None = Field(
        10.0, gt=0, description="a winner further than this from a prior that verifies is a symmetry: keep the prior"
    )
    prior_min_fitness_ratio: float = Field(
        0.7, ge=0, le=1, description="the prior verifies when its fitness is at least this x the winner's"
    )
    # A robot reports the view to a degree or two: a winner 9.4 deg from a prior that verified in place was a 6k-point
    # pump body 14.7 deg off the truth (the prior 0.5 deg), so between this and prior_max_rotation_deg the prior wins
    # too, and only a winner within this of it "agrees" (its ambiguity flag is cleared).
    prior_agree_deg: float = Field(
        5.0, gt=0, description="a winner within this of the prior agrees with it; further, a prior that verifies wins"
    )
    # Off by default. The ICP channel's wide first level (0.04 of the diagonal, point-to-point) is for coarse poses
    # 10-20 deg off; from a kept robot pose 2 deg off it turned 200k-point pump bodies about the bore (17, 61 and 4.5
    # deg; NDT held the truth). Started at the verified voxel (1.0) ICP ended within 0.01 deg on those, but over 60
    # uniform-SO(3) pairs with priors the flat covers ended further off (GT RMS 18.4 -> 28.1 um, a gearbox housing
    # 76 -> 178 um): the wide level pulls their in-plane offsets in. `prior_max_rotation_deg` rules out a channel that
    # turns that far instead (`prior_walk_offs`).
    prior_start_voxels: float = Field(
        0.0, ge=0, description="ICP first voxel / the verified voxel when the coarse stage kept the prior; 0 = off"
    )

    def accuracy(self) -> PipelineConfig:
        """This config with the fusion's accuracy setting (`ACCURACY_SETTING`: the symmetric polish on every dense
        pair), as `medpnet register --accuracy` and `medpnet bench days --accuracy` run it."""
        return self.model_copy(update={"fusion": self.fusion.model_copy(update=ACCURACY_SETTING)})


@dataclass
class Models:
    """The loaded models, once per process: the coarse network and the fusion MLP."""

    coarse: object | None
    fusion: FusionModel | None
    extra: dict = field(default_factory=dict)  # other loaded models, e.g. a DCP-v2 for the ablation

    @property
    def versions(self) -> dict[str, str]:
        out = {}
        if self.coarse is not None:
            out["coarse"] = str(getattr(self.coarse, "version", "unknown"))
        if self.fusion is not None:
            out["fusion"] = self.fusion.version
        return out


def load_models(config: PipelineConfig | None = None) -> Models:
    """Load the coarse and fusion models named by the config (the shipped ones by default)."""
    config = config or PipelineConfig()
    coarse = load_coarse_model(config.coarse.model_path) if config.coarse.use_network else None
    fusion = load_fusion_model(config.fusion.model_path) if config.fusion.use_model else None
    return Models(coarse=coarse, fusion=fusion)


def point_spacing_mm(points: np.ndarray, n_probe: int = 2000, seed: int = 0) -> float:
    """Median nearest-neighbour distance (mm), estimated on a sample of the points."""
    points = np.asarray(points, dtype=np.float64)
    rng = np.random.default_rng(seed)
    probe = points[rng.choice(len(points), min(n_probe, len(points)), replace=False)]
    _, d2 = nearest(knn_index(points), probe, 2)
    return float(np.median(np.sqrt(d2[:, 1])))


def sample_mesh(
    vertices: np.ndarray, triangles: np.ndarray, spacing_mm: float, config: PipelineConfig | None = None
) -> np.ndarray:
    """Points on a CAD mesh at about `spacing_mm` apart (uniform by area), so a scan can register to its model."""
    config = config or PipelineConfig()
    mesh = o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(np.asarray(vertices, dtype=np.float64)),
        o3d.utility.Vector3iVector(np.asarray(triangles, dtype=np.int32)),
    )
    spacing = max(spacing_mm * config.mesh_spacing_factor, 1e-6)
    n = int(np.clip(mesh.get_surface_area() / spacing**2, config.mesh_min_points, config.mesh_max_points))
    o3d.utility.random.seed(config.fusion.seed)
    return np.asarray(mesh.sample_points_uniformly(n).points)


def _prior_hypothesis(coarse: StageResult) -> dict | None:
    """The coarse stage's record of the robot-pose prior (`T_initial`: the pose as given), if one was passed."""
    return next((h for h in coarse.extra.get("hypotheses", []) if h.get("name") == "prior"), None)


def _prefer_prior(coarse: StageResult, config: PipelineConfig) -> None:
    """Keep the robot-pose hypothesis when it verifies within `prior_fitness_slack` of the winner, or when the winner
    is further than `prior_max_rotation_deg` from it and the prior verified in place (its short ICP moved it less
    than that) with at least `prior_min_fitness_ratio` of the winner's fitness, and also when the winner is further
    than `prior_agree_deg` from it on those terms. A winner within `prior_agree_deg` of the prior is what the robot
    reports: it stays, no longer ambiguous; so does one within that of the prior as given where the prior's own
    verification turned it further than that.

    A one-sided scan of a near-symmetric part fits its flip as well (measured: 180 deg off at the same fitness
    against a CAD model) or better (a quarter turn of a pump body); geometry cannot tell them apart, the robot pose
    can. A prior that fits far worse than the winner (a wrong pose reported, another fixture) leaves the geometry's
    choice.
    """
    prior = _prior_hypothesis(coarse)
    if prior is None or coarse.extra.get("chosen") == "prior":
        return
    # Its finest pose and fitness: where the stage re-scored the prior among the finalists, that pose (on a 200k-point
    # cover the verification left the prior 10.7 deg off, the finer one took it to 0.1) and a fitness at the same
    # voxel as the winner's.
    rescored = "fine_T_target_source" in prior
    T_prior = se3.from_list(prior["fine_T_target_source"] if rescored else prior["T_target_source"])
    prior_fitness = float(prior["fine_fitness"] if rescored else prior["fitness"])
    prior_rmse = float(prior["fine_rmse_mm"] if rescored else prior["rmse_mm"])
    gate = config.prior_max_rotation_deg
    # A prior verifies in place: its short ICP moved it by about the robot's error, not off to another fit.
    R_given = se3.from_list(prior["T_initial"])[:3, :3]
    moved = se3.geodesic_rotation_error_deg(T_prior[:3, :3], R_given)
    apart = se3.geodesic_rotation_error_deg(coarse.T_target_source[:3, :3], T_prior[:3, :3])
    agree = se3.geodesic_rotation_error_deg(coarse.T_target_source[:3, :3], R_given)  # the winner from the robot's
    fits = prior_fitness >= config.prior_min_fitness_ratio * coarse.fitness
    if moved > config.prior_agree_deg and agree <= config.prior_agree_deg:
        # The prior's verification turned it off what the robot reported and the winner is where the robot says: the
        # winner is the robot's pose, verified. (A held-out `make demo` pump body, 20k points: the robot pose 0.05 deg
        # off verified to 24.7 deg, within the fitness slack of the winner, the truth 0.03 deg off; keeping the slid
        # prior left the pair 48 mm GT RMS off.)
        coarse.extra["ambiguous"] = None
        coarse.message += (
            f"; the robot-pose prior agrees ({agree:.1f} deg from the chosen pose; its own verification turned it"
            f" {moved:.0f} deg)"
        )
        return
    if prior_fitness >= coarse.fitness - config.prior_fitness_slack:
        why = f"within {config.prior_fitness_slack} of the best"
    elif gate is not None and moved <= gate and fits and apart > min(gate, config.prior_agree_deg):
        why = f"the winner is {apart:.0f} deg from it: a symmetry, or a turn the geometry does not hold"
    elif apart <= config.prior_agree_deg:
        # The geometry's choice is where the robot says the part is: the prior settles the ambiguity for it.
        if coarse.extra.get("ambiguous"):
            coarse.extra["ambiguous"] = None
            coarse.message += f"; the robot-pose prior agrees ({apart:.1f} deg from the chosen pose)"
        return
    else:
        if coarse.extra.get("ambiguous"):  # it says "pass a prior": one was passed, say why it did not settle it
            coarse.extra["ambiguous"] += (
                f" (the prior given was not kept: verified fitness {prior_fitness:.3f} against the winner's "
                f"{coarse.fitness:.3f}, its short ICP turned it {moved:.0f} deg)"
            )
        return
    coarse.T_target_source = T_prior
    coarse.fitness, coarse.rmse_mm = prior_fitness, prior_rmse
    coarse.extra["chosen"] = "prior"
    coarse.extra["ambiguous"] = None  # the robot pose settles what the geometry could not
    coarse.message += f"; kept the prior instead (fitness {prior_fitness:.3f}, {why})"


def fine_start(
    prepared: Prepared, coarse: StageResult, config: PipelineConfig, target_is_scan: bool = True
) -> tuple[Prepared, ICPConfig]:
    """The fine channels' start from the coarse stage's result: the pair posed at its transform, with the voxel it
    verified at (unless the stage found it ambiguous), and the ICP config (a kept robot-pose prior starts ICP at that
    voxel: `prior_start_voxels`).

    Against a CAD model (`target_is_scan` False) ICP keeps its wide first level from any start: the model holds every
    point the scan saw, so its point-to-point pairs carry none of the partial-overlap pull that slides a view pair,
    and its basin is wider (a 5000-point scan verified 2.4 deg off its model stayed 2.1 deg off from v / 2; the wide
    level ended 0.001 deg off)."""
    # An ambiguous pose (another fitted nearly as well, or a turn barely moves the fit) is not a verified start: from
    # a `bench medpnet` pump body 14 deg off about its bore, flagged so, the wide level found the truth, v / 2 did not.
    verified = coarse.converged and not coarse.extra.get("ambiguous")
    start = prepared.with_init(coarse.T_target_source, coarse.extra.get("voxel_mm") if verified else None)
    icp = config.icp
    if not target_is_scan:
        return start, icp.model_copy(update={"verified_start_voxels": 0.0})
    if coarse.extra.get("chosen") == "prior" and config.prior_start_voxels > 0 and icp.verified_start_voxels <= 0:
        icp = icp.model_copy(update={"verified_start_voxels": config.prior_start_voxels})
    return start, icp


def held_robot_pose(coarse: StageResult) -> bool:
    """Whether the coarse pose is the robot pose the coarse stage held against a turn: its verification or finer
    re-score turned it further than a robot errs (`coarse.prior_max_turn_deg`), so the geometry is known not to hold
    that turn on this pair."""
    prior = _prior_hypothesis(coarse) if coarse.extra.get("chosen") == "prior" else None
    return prior is not None and any(
        str(prior.get(k) or "").startswith("turned") for k in ("kept_as_given_why", "rescore_kept_why")
    )


def prior_walk_offs(coarse: StageResult, channels: dict[str, StageResult], config: PipelineConfig) -> dict[str, str]:
    """The fine channels that turned further than `prior_max_rotation_deg` from a coarse pose the robot vouches for
    (the kept robot-pose prior, or a winner within `prior_agree_deg` of the robot pose as given), with why: the fusion
    leaves them out. A robot reports the view to a degree or two, so a channel 60 deg off it walked along a turn the
    geometry does not hold (a pump body about its bore), where the fusion's residual cannot tell the two apart. When
    every channel walked off there is nothing to prefer: none is left out.

    From a robot pose held against a turn (`held_robot_pose`) the gate is the coarse stage's own,
    `coarse.prior_max_turn_deg`, and every channel may be left out: the fusion then returns that pose, marked
    (`fuse_transforms`' `held_T_target_source`). The coarse stage already saw the geometry turn this pose; a channel
    that turns it as far walked the same way. On `bench days` (seeds 0 and 3) two sparse pump bodies' channels turned
    8-21 deg about the bore from robot poses 0.02-0.06 deg off and the pairs ended 17 and 77 mm off, marked; held
    (the robot's rotation, the translation fitted to the scan), 0.048 and 0.27 mm, marked."""
    gate = config.prior_max_rotation_deg
    if gate is None:
        return {}
    R_coarse = coarse.T_target_source[:3, :3]
    held = held_robot_pose(coarse)
    if held:
        gate, what = min(gate, config.coarse.prior_max_turn_deg), "the robot pose held as given"
    elif coarse.extra.get("chosen") == "prior":
        what = "the kept robot-pose prior"
    else:
        # A winner where the robot says (a held-out demo pump body: the network 0.03 deg off, agreeing with the robot
        # pose as given): NDT from there turns 20 deg about the bore (30 mm GT RMS off), and on voxel levels summed
        # another way it walked 79 mm and out-scored ICP's 0.02 mm pose.
        prior = _prior_hypothesis(coarse)
        if prior is None:
            return {}
        agree = se3.geodesic_rotation_error_deg(R_coarse, se3.from_list(prior["T_initial"])[:3, :3])
        if agree > config.prior_agree_deg:
            return {}
        what = "the coarse pose the robot pose agrees with"
    out = {}
    for name, stage in channels.items():
        T = stage.T_target_source
        if se3.is_rigid(T, 1e-4):
            turn = se3.geodesic_rotation_error_deg(T[:3, :3], R_coarse)
            if turn > gate:
                out[name] = f"turned {turn:.0f} deg from {what} (more than {gate:.0f})"
    return out if len(out) < len(channels) or held else {}


def prior_fusion_args(coarse: StageResult, channels: dict[str, StageResult], config: PipelineConfig) -> dict:
    """What the robot-pose prior tells `fuse_transforms`: the channels to leave out (`prior_walk_offs`) and, from a
    robot pose held against a turn, that pose to return where every channel is left out (`held_robot_pose`)."""
    held = coarse.T_target_source if held_robot_pose(coarse) else None
    return {"ruled_out": prior_walk_offs(coarse, channels, config), "held_T_target_source": held}


def coarse_stage(
    source: np.ndarray,
    target: np.ndarray,
    config: PipelineConfig,
    models: Models,
    prior_T_target_source: np.ndarray | None = None,
    prepared: Prepared | None = None,
    target_is_scan: bool = True,
) -> StageResult:
    """The pipeline's coarse stage: `coarse_align`, then the robot-pose prior kept when it verifies nearly as well.

    One function for `register` and the flow's coarse task, so both pick the same hypothesis for the same pair.
    """
    coarse = coarse_align(
        source, target, config.coarse, model=models.coarse, prior_T_target_source=prior_T_target_source,
        prepared=prepared, target_is_scan=target_is_scan,
    )  # fmt: skip
    if prior_T_target_source is not None:
        _prefer_prior(coarse, config)
    return coarse


def review_visibility(
    prepared: Prepared, fused: StageResult, config: VisibilityConfig, target_is_scan: bool = True
) -> None:
    """Test the final pose against the target's range image: `fused.extra` gets `visibility_violation` and, where
    the target's sensor rules the pose out, a `review` note. The coarse stage's scores could not tell that pose
    from the truth (a gearbox housing slid 6 mm along its faces: 2.7 % of its points in the target's free space), so
    the pair is registered and marked for a person's look, not failed."""
    if not target_is_scan or not fused.converged:
        return
    forward, reverse = pose_violations(prepared, fused.T_target_source, config)
    if forward is None:
        return
    violation = forward if reverse is None else max(forward, reverse)
    fused.extra["visibility_violation"] = violation
    if violation > config.max_violation:
        which, sensor, flag = (
            ("source", "target", "enabled") if violation == forward else ("target", "source", "source_is_scan")
        )
        fused.extra["review"] = (
            f"the final pose puts {100 * violation:.1f} % of the {which} where the {sensor}'s sensor saw through (free "
            f"space, or beyond the part's silhouette; at most {100 * config.max_violation:.1f} % for a right pose): a "
            f"pose slid along a face or flipped, or the {sensor} is not a raw scan in its sensor frame "
            f"(coarse.visibility.{flag}: false)"
        )


def _is_mesh(target) -> bool:
    return hasattr(target, "vertices") and hasattr(target, "triangles")


def _prefetch_normals(surface_future, ndt_future, source, target, config: PipelineConfig) -> bool:
    try:
        T_ndt = ndt_future.result().T_target_source
    except Exception:
        return False  # the channel's failure is reported where the channels are collected
    return prefetch_polish_normals(surface_future.result(), source, target, T_ndt, config.fusion)


def register(
    source: np.ndarray,
    target,
    config: PipelineConfig | None = None,
    models: Models | None = None,
    prior_T_target_source: np.ndarray | None = None,
) -> RegistrationResult:
    """Register source to target (points, or a mesh with .vertices/.triangles): coarse, ICP || NDT, fusion."""
    t0 = time.perf_counter()
    config = config or PipelineConfig()
    source = as_points(source, "source", config.min_points)
    target_is_scan = not _is_mesh(target)  # a CAD model's sample has no sensor: no visibility test
    if not target_is_scan:
        as_points(target.vertices, "target mesh", 3)
        target = sample_mesh(target.vertices, target.triangles, point_spacing_mm(source), config)
    target = as_points(target, "target", config.min_points)
    if prior_T_target_source is not None and not se3.is_rigid(prior_T_target_source, 1e-4):
        raise ValueError("prior_T_target_source: not a finite rigid 4x4 transform")
    models = models or load_models(config)

    # One preparation (stray removal, scale, voxel levels with normals) serves the coarse verification and
    # both fine channels.
    prepared = prepare(source, target, None)
    if config.parallel and target_is_scan:
        # The target's range image (~0.17 s at 200k points) on the channel threads while the network runs on one
        # core: the coarse stage tests its poses against it, the final review the fused pose.
        prefetch_scan_view(prepared, config.coarse.visibility, channel_pool())
    coarse = coarse_stage(source, target, config, models, prior_T_target_source, prepared, target_is_scan)
    surface, normals_future = None, None
    # The voxel the coarse stage verified its pose at travels with it (ICPConfig.verified_start_voxels may use it).
    prepared, icp_config = fine_start(prepared, coarse, config, target_is_scan)
    if config.parallel:
        futures = submit_channels(source, target, coarse.T_target_source, icp_config, config.ndt, prepared)
        # Queued behind the channels: the fusion's residual surface (a kNN index over the whole target, 0.02 s
        # at 200k points) is built on the thread NDT frees, while ICP still runs.
        surface_future = channel_pool().submit(residual_surface, target, config.fusion)
        # Then, on a noisy dense scan, the whole target's normals for the polish or the referee (~0.27 s at 200k
        # points, one core) while ICP may still run; the fusion waits for them only where it uses them.
        if config.prefetch_polish_normals:
            normals_future = channel_pool().submit(
                _prefetch_normals, surface_future, futures[1], source, target, config
            )
        icp, ndt = collect_channels(futures, coarse.T_target_source)
        surface = surface_future.result()
    else:
        icp, ndt = run_channels(
            source, target, coarse.T_target_source, icp_config=icp_config, ndt_config=config.ndt,
            parallel=False, prepared=prepared,
        )  # fmt: skip
    fused = fuse_transforms(
        source, target, icp, ndt, config.fusion, model=models.fusion, surface=surface, target_is_scan=target_is_scan,
        **prior_fusion_args(coarse, {"icp": icp, "ndt": ndt}, config),
    )  # fmt: skip
    if normals_future is not None:
        normals_future.cancel()  # not started: the fusion did without them; nothing else waits on it
    review_visibility(prepared, fused, config.coarse.visibility, target_is_scan)

    error = None
    failure = fused_failure(fused, config)
    if failure:
        fused.converged = False
        error = f"no trustworthy alignment: {failure}; coarse fitness {coarse.fitness:.3f}"
    weights = dict(fused.extra.get("weights", {}))
    flt = fused.extra.get("filter", {})
    if "epsilon_trans_mm" in flt:
        weights["epsilon_rot_deg"] = flt["epsilon_rot_deg"]
        weights["epsilon_trans_mm"] = flt["epsilon_trans_mm"]
    return RegistrationResult(
        T_target_source=fused.T_target_source,
        fitness=fused.fitness,
        rmse_mm=fused.rmse_mm,
        seconds=time.perf_counter() - t0,
        stages={"coarse": coarse, "icp": icp, "ndt": ndt, "fused": fused},
        fusion_weights=weights,
        model_versions=models.versions,
        config_fingerprint=config.fingerprint(),
        error=error,
    )


def fused_failure(fused: StageResult, config: PipelineConfig) -> str | None:
    """Why the pair fails on its fused pose, or None: it pairs under `min_fitness` of the source (no overlap), or
    neither channel converged and it pairs under `unconverged_min_fitness`. An unconverged pose that pairs more is
    kept and marked for review (`fused.extra["unconverged_review"]`, read by `RegistrationResult.review`)."""
    trunc = f"inlier fraction within {fused.extra.get('trunc_mm', float('nan')):.2f} mm"
    if fused.fitness < config.min_fitness:
        return f"fused fitness {fused.fitness:.3f} ({trunc}; need >= {config.min_fitness}): the clouds may not overlap"
    if fused.converged:
        return None
    if fused.fitness < config.unconverged_min_fitness:
        return (
            f"neither fine channel converged, and the fused pose pairs only {fused.fitness:.3f} ({trunc}; need >= "
            f"{config.unconverged_min_fitness} then)"
        )
    fused.extra["unconverged_review"] = (
        f"neither fine channel met its convergence test, though the fused pose pairs {fused.fitness:.0%} of the "
        "source: its position may be off"
    )
    return None


def failed_result(message: str, config: PipelineConfig | None = None) -> RegistrationResult:
    """A result for a pair that could not run at all (bad input): identity, no stages, the error set."""
    stage = StageResult("fused", np.eye(4), message=message)
    return RegistrationResult(
        T_target_source=np.eye(4),
        fitness=0.0,
        rmse_mm=float("inf"),
        seconds=0.0,
        stages={"fused": stage},
        config_fingerprint=(config or PipelineConfig()).fingerprint(),
        error=message,
    )
