"""Pure torch training loop for Efficient DCP / DCP-v2 on generated die-cast pairs (the table 1 protocol).

Data: a pool of scan pairs from `registration.synthetic.make_pair` (generated once per split, cached as .npz),
re-posed on the fly each step with a fresh table-1 transform (each Euler angle U[0, 60 deg], translation
U[-150, 150] mm, part scale U[0.95, 1.05]) and freshly subsampled, so an hour sees thousands of distinct pairs.
Splits are disjoint seed ranges: train, val (model selection) and test (benchmarks only).
Loss: DCP's ||R^T R_gt - I||^2 + ||t - t_gt||^2 (normalised units) plus an optional cross-entropy on the soft
pointer toward each source point's true nearest target point, which gives dense supervision per point and is
what lets a CPU hour train a useful model (set corr_weight=0 for DCP's loss alone).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field, field_validator

from registration import metrics, se3
from registration.coarse.model import (
    EfficientDCP,
    HeadConfig,
    NetConfig,
    load_coarse_model,
    normalise_pair,
    normalise_T,
    pair_shapes,
    save_coarse_model,
    subsample_index,
    widen_to,
)
from registration.config import Config

SPLIT_SEEDS = {"train": 1_000_000, "val": 2_000_000, "test": 3_000_000}


class DataConfig(Config):
    """The table 1 protocol and the scans the pool is made of."""

    points_per_view: int = Field(4000, ge=64, description="points per generated view in the pool")
    noise_mm: tuple[float, float] = Field((0.0, 0.3), description="range-noise sigma drawn per pool pair (mm)")
    min_overlap: float = Field(0.85, description="the paper's DieCastCloud overlap (> 85%)")
    max_rotation_deg: float = Field(60.0, description="each Euler angle U[0, this]")
    max_translation_mm: float = Field(150.0, description="each translation component U[-this, this]")
    scale_range: tuple[float, float] = Field((0.95, 1.05))
    centre: str = Field("per_cloud", description="per_cloud or common (see normalise_pair)")
    family_weights: dict[str, float] | None = Field(
        None,
        description="relative weight of each part family in the pool (unlisted: 1); None draws them as make_pair "
        "does, uniformly. Pump bodies, whose turn about the bore shows in few points, carry most of the error.",
    )

    @field_validator("family_weights")
    @classmethod
    def _known_families(cls, v):
        if v is not None:
            families, w = _family_weights(v)
            if set(v) - set(families) or (w < 0).any() or not (w > 0).any():
                raise ValueError(f"family_weights {v}: families are {families}, weights >= 0, not all 0")
        return v


def _family_weights(weights: dict[str, float]) -> tuple[tuple[str, ...], np.ndarray]:
    """The families and each one's weight (unlisted: 1), in FAMILIES order."""
    from registration.synthetic.parts import FAMILIES  # here: the net and loss need no generator

    return FAMILIES, np.array([weights.get(f, 1.0) for f in FAMILIES], dtype=float)


class TrainConfig(Config):
    """One training run: architecture, data, optimiser, budget. Defaults are the shipped CPU recipe."""

    net: NetConfig = Field(
        default_factory=lambda: NetConfig(edge_dims=(32, 32, 64, 128), emb_dims=128, ff_dims=256),
        description="a quarter-width DCP: what a shared 2-core CPU can train in an hour",
    )
    data: DataConfig = Field(default_factory=DataConfig)
    name: str = Field("edcp-v2", description="weights file stem written to the output folder")
    n_points: int = Field(384, ge=16, description="points per cloud in training")
    sampling: Literal["random", "fps"] = Field(
        "random", description="how those points are drawn (training and validation); inference follows it"
    )
    batch_size: int = Field(4, ge=1)
    steps: int = Field(6000, ge=1, description="optimiser steps (the time budget may stop it earlier)")
    minutes: float = Field(60.0, gt=0, description="wall-clock budget; the lr schedule follows whichever ends first")
    lr: float = Field(1e-3, gt=0)
    lr_min: float = Field(2e-5, ge=0)
    warmup_steps: int = Field(50, ge=0)
    weight_decay: float = Field(1e-4, ge=0)
    corr_weight: float = Field(0.5, ge=0, description="weight of the pointer cross-entropy (0 = DCP's loss)")
    corr_radius: float = Field(0.05, gt=0, description="true-match radius for that loss (unit-sphere units)")
    train_pairs: int = Field(1000, ge=1, description="pool size (pairs), train split")
    val_pairs: int = Field(40, ge=1, description="pool size (pairs), val split; each is posed once, fixed")
    val_every: int = Field(200, ge=1)
    checkpoint_every: int = Field(50, ge=1)
    seed: int = 0
    init_weights: str | None = Field(
        None, description="start from these weights (.pt of save_coarse_model) instead of a fresh init: a fine-tune"
    )
    train_head: HeadConfig | None = Field(
        None,
        description="the head the loss is differentiated through and checkpoints are chosen by; None = DCP's head",
    )
    hard_fraction: float = Field(
        0.0,
        ge=0,
        le=1,
        description="share of each batch drawn in proportion to each pool pair's last rotation error (online hard-"
        "example mining: the RMSE is the tail's); the rest uniform. 0 = uniform, the stream of runs before it",
    )
    threads: int = Field(0, ge=0, description="torch threads; 0 = torch's default")


# ---- data ----------------------------------------------------------------------------------------------------


def pool_families(split: str, n: int, data: DataConfig, seed: int = 0) -> list[str | None]:
    """The part family of each pool pair: drawn by `data.family_weights`, or None (make_pair draws it from the
    pair seed, uniformly), so an unweighted pool is the pairs it always was."""
    if data.family_weights is None:
        return [None] * n
    families, w = _family_weights(data.family_weights)
    draw = np.random.default_rng([seed, SPLIT_SEEDS[split], 1]).choice(len(families), n, p=w / w.sum())
    return [families[k] for k in draw]


def make_pool(split: str, n: int, data: DataConfig, cache_dir: Path | None, progress=None, seed: int = 0) -> list:
    """n base pairs of a split as (source_in_target_frame, target) arrays; cached as one .npz per config."""
    from registration.synthetic import make_pair  # imported here: the net and loss need no generator

    if 10 <= seed < 30:
        # Pair seeds are SPLIT_SEEDS[split] + seed * 100,000 + i: these seeds would draw another split's pairs
        # (train seed 20 is the benchmark's test split).
        raise ValueError(f"data seed {seed}: seeds 10-29 overlap the val/test splits; use 0-9 or 30 and up")
    key = f"{split}-{n}-{seed}-{data.fingerprint()}"
    path = cache_dir / f"pool-{key}.npz" if cache_dir else None
    if path is not None and path.is_file():
        z = np.load(path)
        return [(z[f"s{i}"], z[f"t{i}"]) for i in range(n)]
    rng = np.random.default_rng([seed, SPLIT_SEEDS[split]])
    families = pool_families(split, n, data, seed)
    pool = []
    for i in range(n):
        pair = make_pair(
            SPLIT_SEEDS[split] + seed * 100_000 + i,
            family=families[i],
            n_points=data.points_per_view,
            noise_mm=float(rng.uniform(*data.noise_mm)),
            min_overlap=data.min_overlap,
            rotation="none",
            translation="none",
        )
        pool.append((se3.apply(pair.T_target_source, pair.source), np.asarray(pair.target, dtype=np.float64)))
        if progress:
            progress(1)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp.npz")
        np.savez_compressed(
            tmp, **{f"s{i}": s for i, (s, _) in enumerate(pool)}, **{f"t{i}": t for i, (_, t) in enumerate(pool)}
        )
        tmp.replace(path)
    return pool


def pose_sample(
    aligned: np.ndarray,
    target: np.ndarray,
    data: DataConfig,
    n: int,
    rng: np.random.Generator,
    subsample_rng: np.random.Generator | None = None,
    sampling: str = "random",
    shapes: tuple[np.ndarray, np.ndarray] | None = None,
):
    """A fresh table-1 training sample from a base pair: (src_n, tgt_n, T_norm) in the unit sphere.

    `subsample_rng` draws the points apart from the pose, so one pose can be sampled at two point counts (scoring
    networks trained at different counts on the same poses); None draws both from `rng` (the training stream).
    `shapes`: the base pair's per-point `local_shape` (`pool_shapes`), appended to the drawn points' xyz (they are
    rigid- and scale-invariant, so the pose and the part scale leave them as they are)."""
    sub = subsample_rng or rng
    s = float(rng.uniform(*data.scale_range))
    c = target.mean(axis=0)
    # subsample's random draw is the one this made before `sampling` existed, so earlier runs' streams are unchanged.
    i_src, i_tgt = subsample_index(aligned, n, sub, sampling), subsample_index(target, n, sub, sampling)
    src = (aligned[i_src] - c) * s + c
    tgt = (target[i_tgt] - c) * s + c
    R = se3.random_rotation_per_axis(rng, data.max_rotation_deg)
    t = rng.uniform(-data.max_translation_mm, data.max_translation_mm, 3)
    cs = src.mean(axis=0)
    T = se3.make_T(R, cs + t - R @ cs)  # rotate about the source centroid, then shift (as make_pair does)
    src = se3.apply(se3.invert(T), src)
    s_n, t_n, frame = normalise_pair(src, tgt, data.centre)
    if shapes is not None:
        s_n, t_n = np.concatenate([s_n, shapes[0][i_src]], axis=1), np.concatenate([t_n, shapes[1][i_tgt]], axis=1)
    return s_n, t_n, normalise_T(T, frame)


def pool_shapes(pool: list, radii: tuple[float, ...]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each base pair's per-point `pair_shapes`, as inference reads them from a scan of the pool's density."""
    return [pair_shapes(aligned, target, radii) for aligned, target in pool]


def batch(samples) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    src = torch.tensor(np.stack([s.T for s, _, _ in samples]), dtype=torch.float32)
    tgt = torch.tensor(np.stack([t.T for _, t, _ in samples]), dtype=torch.float32)
    T = np.stack([T for _, _, T in samples])
    return src, tgt, torch.tensor(T[:, :3, :3], dtype=torch.float32), torch.tensor(T[:, :3, 3], dtype=torch.float32)


# ---- loss ----------------------------------------------------------------------------------------------------


def dcp_loss(R, t, scores, src, tgt, R_gt, t_gt, corr_weight: float = 0.0, corr_radius: float = 0.05):
    """DCP's ||R^T R_gt - I||^2 + ||t - t_gt||^2, plus corr_weight x pointer cross-entropy; returns (loss, parts)."""
    eye = torch.eye(3, dtype=R.dtype)
    l_r = ((R.transpose(1, 2) @ R_gt - eye) ** 2).sum(dim=(1, 2)).mean()
    l_t = ((t - t_gt) ** 2).sum(dim=1).mean()
    loss = l_r + l_t
    parts = {"rot": float(l_r.detach()), "trans": float(l_t.detach())}
    if corr_weight > 0:
        with torch.no_grad():
            true_pos = (R_gt @ src[:, :3] + t_gt[..., None]).transpose(1, 2)  # (B, N, 3); shape channels after xyz
            d, j = torch.cdist(true_pos, tgt[:, :3].transpose(1, 2)).min(dim=-1)
            mask = (d < corr_radius).float()
        logp = torch.log(scores.gather(-1, j[..., None])[..., 0].clamp_min(1e-9))
        l_c = -(logp * mask).sum() / mask.sum().clamp_min(1.0)
        loss = loss + corr_weight * l_c
        parts["corr"] = float(l_c.detach())
    return loss, parts


def hard_weights(err_deg: list) -> np.ndarray:
    """Draw probabilities over the pool for hard-example mining: each pair's last rotation error in degrees (so a
    pair 20 deg off is drawn 20x as often as one 1 deg off, not 400x as its loss would say); a pair not drawn yet
    counts as the mean of those that were, and 0.1 deg is the floor, so no pair drops out of the stream."""
    e = np.array([np.nan if v is None else v for v in err_deg], dtype=float)
    e[np.isnan(e)] = np.nanmean(e) if np.isfinite(e).any() else 1.0
    e = np.maximum(e, 0.1)
    return e / e.sum()


# ---- the loop ------------------------------------------------------------------------------------------------


def resume_key(cfg: TrainConfig) -> str:
    """Fingerprint of what a checkpoint depends on: the budget (steps, minutes) and threads may change on resume."""
    return cfg.model_copy(update={"steps": 1, "minutes": 1.0, "threads": 0}).fingerprint()


def lr_at(cfg: TrainConfig, progress: float, step: int) -> float:
    """Linear warmup, then cosine from lr to lr_min over the run's progress (0..1)."""
    if step < cfg.warmup_steps:
        return cfg.lr * (step + 1) / cfg.warmup_steps
    return cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * min(progress, 1.0)))


def evaluate(net: EfficientDCP, val: list, batch_size: int = 8, head: HeadConfig | None = None) -> dict:
    """Table 1 metrics (deg, unit-sphere translation) and mean geodesic error on fixed validation samples.

    `head` None is DCP's head (what training differentiates, and selects checkpoints by); a HeadConfig scores the
    net as inference runs it."""
    net.eval()
    est, gt = [], []
    with torch.no_grad():
        for i in range(0, len(val), batch_size):
            src, tgt, R_gt, t_gt = batch(val[i : i + batch_size])
            R, t, _ = net(src, tgt, head)
            est += [se3.make_T(r, v) for r, v in zip(R.double().numpy(), t.double().numpy(), strict=True)]
            gt += [se3.make_T(r, v) for r, v in zip(R_gt.double().numpy(), t_gt.double().numpy(), strict=True)]
    net.train()
    m = metrics.euler_table_metrics(est, gt)
    m["mean_rot_err_deg"] = float(np.mean([metrics.rotation_error_deg(a, b) for a, b in zip(est, gt, strict=True)]))
    return m


def train(
    cfg: TrainConfig,
    out_dir: Path,
    work_dir: Path,
    log: Callable[[dict], None] | None = None,
    progress: Callable[[int], None] | None = None,
    pools: tuple[list, list] | None = None,
) -> dict:
    """Train (resuming from work_dir/<name>/last.pt if present), then write out_dir/<name>.pt + .json.

    `pools` = (train, val) base pairs to skip generation (tests). Returns the written metadata.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    run_dir = work_dir / cfg.name
    run_dir.mkdir(parents=True, exist_ok=True)
    ckpt_path = run_dir / "last.pt"
    torch.manual_seed(cfg.seed)
    t_pool = time.time()
    if pools is None:
        pools = (
            make_pool("train", cfg.train_pairs, cfg.data, work_dir / "pools", seed=cfg.seed),
            # Model selection scores the families as they come, whatever the train pool's weighting.
            make_pool(
                "val",
                cfg.val_pairs,
                cfg.data.model_copy(update={"family_weights": None}),
                work_dir / "pools",
                seed=cfg.seed,
            ),
        )
    train_pool, val_pool = pools
    radii = cfg.net.shape_radii
    train_shapes = pool_shapes(train_pool, radii) if radii else [None] * len(train_pool)
    val_shapes = pool_shapes(val_pool, radii) if radii else [None] * len(val_pool)
    pool_seconds = time.time() - t_pool
    val_rng = np.random.default_rng([cfg.seed, 7])
    val = [
        pose_sample(a, t, cfg.data, cfg.n_points, val_rng, sampling=cfg.sampling, shapes=sh)
        for (a, t), sh in zip(val_pool, val_shapes, strict=True)
    ]

    net = EfficientDCP(cfg.net)
    init_version = None
    if cfg.init_weights:
        init = load_coarse_model(cfg.init_weights)
        if init.net.cfg == cfg.net:
            net.load_state_dict(init.net.state_dict())
        elif init.net.cfg == cfg.net.model_copy(update={"shape_radii": ()}):
            widen_to(net, init.net.state_dict(), init.net.cfg)  # starts as the xyz network, shape columns at zero
        else:
            raise ValueError(f"{cfg.init_weights}: its network {init.net.cfg} is not this run's {cfg.net}")
        init_version = init.version
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng([cfg.seed, 1])
    state = {"step": 0, "elapsed": 0.0, "best": None, "history": []}
    if cfg.hard_fraction > 0:
        state["pair_err_deg"] = [None] * len(train_pool)  # None: not drawn yet
    if ckpt_path.is_file():
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=True)
        if ck["config_fingerprint"] != resume_key(cfg):
            raise ValueError(f"{ckpt_path}: checkpoint is from a different config; use a new --name or work dir")
        net.load_state_dict(ck["net"])
        opt.load_state_dict(ck["opt"])
        torch.set_rng_state(ck["torch_rng"])
        rng.bit_generator.state = json.loads(ck["np_rng"])
        state = json.loads(ck["state"])
    best_path = run_dir / "best.pt"

    def checkpoint() -> None:
        blob = {
            "net": net.state_dict(),
            "opt": opt.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "np_rng": json.dumps(rng.bit_generator.state),
            "state": json.dumps(state),
            "config_fingerprint": resume_key(cfg),
        }
        tmp = ckpt_path.with_suffix(".tmp")
        torch.save(blob, tmp)
        tmp.replace(ckpt_path)

    budget = cfg.minutes * 60.0
    net.train()
    t_start, elapsed0 = time.time(), state["elapsed"]
    while state["step"] < cfg.steps and state["elapsed"] < budget:
        step = state["step"]
        for g in opt.param_groups:
            g["lr"] = lr_at(cfg, max(step / cfg.steps, state["elapsed"] / budget), step)
        picks = rng.integers(len(train_pool), size=cfg.batch_size)
        n_hard = round(cfg.hard_fraction * cfg.batch_size)
        if n_hard:
            picks[:n_hard] = rng.choice(len(train_pool), size=n_hard, p=hard_weights(state["pair_err_deg"]))
        src, tgt, R_gt, t_gt = batch(
            [
                pose_sample(*train_pool[i], cfg.data, cfg.n_points, rng, sampling=cfg.sampling, shapes=train_shapes[i])
                for i in picks
            ]
        )
        R, t, scores = net(src, tgt, cfg.train_head)
        loss, parts = dcp_loss(R, t, scores, src, tgt, R_gt, t_gt, cfg.corr_weight, cfg.corr_radius)
        if n_hard:
            for i, r, r_gt in zip(picks, R.detach().double().numpy(), R_gt.double().numpy(), strict=True):
                state["pair_err_deg"][i] = se3.geodesic_rotation_error_deg(r, r_gt)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 5.0)
        opt.step()
        state["step"] = step + 1
        state["elapsed"] = elapsed0 + time.time() - t_start
        if progress:
            progress(1)
        done = state["step"] >= cfg.steps or state["elapsed"] >= budget
        if state["step"] % cfg.val_every == 0 or done:
            m = evaluate(net, val, head=cfg.train_head)
            rec = {"step": state["step"], "elapsed_s": round(state["elapsed"], 1), "loss": loss.item(), **parts, **m}
            state["history"].append(rec)
            if state["best"] is None or m["rmse_r"] < state["best"]["rmse_r"]:
                state["best"] = rec
                torch.save(net.state_dict(), best_path)
            if log:
                log(rec)
        elif log and state["step"] % 10 == 0:
            log({"step": state["step"], "elapsed_s": round(state["elapsed"], 1), "loss": loss.item(), **parts})
        if state["step"] % cfg.checkpoint_every == 0 or done:
            checkpoint()

    if best_path.is_file():
        net.load_state_dict(torch.load(best_path, map_location="cpu", weights_only=True))
    metadata = {
        "train_config": cfg.model_dump(mode="json"),
        "n_points": cfg.n_points,
        "sampling": cfg.sampling,
        "shape_reference_points": cfg.data.points_per_view,  # the density inference reads shapes at
        "centre": cfg.data.centre,
        "data_seed": cfg.seed,
        "init_version": init_version,  # a fine-tune's starting weights (their file may since have been replaced)
        "split_seeds": SPLIT_SEEDS,
        "steps": state["step"],
        "train_seconds": round(state["elapsed"], 1),
        "pool_seconds": round(pool_seconds, 1),
        "torch_threads": torch.get_num_threads(),
        "val_best": state["best"],
        "history": state["history"],
    }
    metadata["version"] = save_coarse_model(out_dir / f"{cfg.name}.pt", net, metadata)
    return metadata
