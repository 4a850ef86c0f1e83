"""Thin Prefect tasks for the retraining flows: generated pairs, training triples, train, evaluate, register."""

from __future__ import annotations

from datetime import date

import numpy as np

from registration import se3
from registration.results import StageResult
from tasks.pairs import PairData, PairRef
from tasks.stages import RunSpec, pipeline_for, stage_task


def _perturbation(rng: np.random.Generator, max_deg: float, max_mm: float) -> np.ndarray:
    axis = se3.random_unit_vector(rng)
    return se3.make_T(se3.rotation_about_axis(axis, rng.uniform(0, max_deg)), rng.uniform(-max_mm, max_mm, 3))


def triple_pair_config(i: int, noise_levels_mm: tuple[float, ...], points_levels: tuple[int, ...]) -> dict:
    """make_pair settings of training pair i: the noise / density mix of `medpnet train fusion` (every noise at
    every density), posed at the identity (the triple's initial error is added by generated_pair_task)."""
    from registration.fusion import triple_pair_settings

    noise, n_points = triple_pair_settings(i, noise_levels_mm, points_levels)
    return {"n_points": n_points, "noise_mm": noise, "rotation": "none", "translation": "none"}


@stage_task("generate-pair")
def generated_pair_task(
    seed: int, pair_config: dict, init_max_deg: float = 3.0, init_max_mm: float = 3.0, pair_name: str = ""
) -> PairData:
    """A generated pair whose prior is the ground truth off by a coarse-stage-sized error (the channels' start)."""
    from registration.synthetic import PairConfig, make_pair

    pair = make_pair(seed, PairConfig.model_validate(pair_config))
    rng = np.random.default_rng([seed, 17])
    init = _perturbation(rng, init_max_deg, init_max_mm) @ pair.T_target_source
    ref = PairRef(
        pair_id=f"generated/{pair.part_id}/{seed}",
        date=date(1970, 1, 1),
        part_serial=pair.part_id,
        family=pair.family,
        source_path="",
        target_path="",
        source_hash="",
        target_hash="",
    )
    from registration.preprocess import prepare

    # Prepared once here, so the ICP and NDT tasks on this pair share it (through Ray's object store).
    return PairData(ref, pair.source, pair.target, init, pair.T_target_source, prepare(pair.source, pair.target, None))


@stage_task("triple")
def triple_task(pair: PairData, icp: StageResult, ndt: StageResult, spec: RunSpec, pair_name: str = ""):
    """One (ICP, NDT, ground truth) training triple with the features fuse_transforms sees."""
    from registration.fusion import make_triple

    config, _ = pipeline_for(spec)
    return make_triple(pair.source, pair.target, icp, ndt, pair.gt_T_target_source, config.fusion)


@stage_task("fit-fusion")
def fit_fusion_task(train: list, held_out: list, spec: RunSpec, models_root: str, data_info: dict, pair_name: str = ""):
    """Train a challenger MLP, score it and the champion on the same held-out triples, register, promote if better."""
    import tempfile
    from pathlib import Path

    from registration.fusion import evaluate_fusion, load_fusion_model, train_fusion
    from storage.models import ModelRegistry

    config, _ = pipeline_for(spec)
    challenger = train_fusion(train, config.fusion, held_out=held_out, data_info=data_info)
    registry = ModelRegistry(models_root)
    champion_version, champion_path = registry.champion("fusion")
    champion = load_fusion_model(champion_path)
    scores = {
        "challenger": evaluate_fusion(challenger, held_out, config.fusion),
        "champion": evaluate_fusion(champion, held_out, config.fusion),
    }
    better = scores["challenger"]["held_out_loss"] < scores["champion"]["held_out_loss"]
    with tempfile.TemporaryDirectory() as tmp:
        weights = challenger.save(Path(tmp) / "fusion-mlp.pt")
        metadata = {**challenger.metadata, "parent": champion_version, "held_out_vs_champion": scores}
        version = registry.register("fusion", weights, metadata)
    if better:
        registry.promote("fusion", version)
    return {
        "version": version,
        "champion_before": champion_version,
        "promoted": bool(better),
        "scores": scores,
        "n_train": len(train),
        "n_held_out": len(held_out),
    }


@stage_task("fit-coarse")
def fit_coarse_task(
    train_config: dict, work_dir: str, models_root: str, from_champion: bool = False, pair_name: str = ""
) -> dict:
    """Train Efficient DCP within its budget, score it and the champion on the same held-out poses, register.

    `from_champion`: fine-tune the champion (its network and point count, through the inference head) instead of
    training `train_config`'s network from scratch."""
    import tempfile
    from pathlib import Path

    from registration.coarse.model import HeadConfig, load_coarse_model
    from registration.coarse.train import TrainConfig, evaluate, make_pool, pose_sample, train
    from storage.models import ModelRegistry

    cfg = TrainConfig.model_validate(train_config)
    registry = ModelRegistry(models_root)
    champion_version, champion_path = registry.champion("coarse")
    champion = load_coarse_model(champion_path)
    if from_champion:
        cfg = cfg.model_copy(
            update={
                "net": champion.net.cfg,
                "n_points": int(champion.metadata.get("n_points", cfg.n_points)),
                "sampling": champion.sampling,
                "init_weights": str(champion_path),
                "train_head": cfg.train_head or HeadConfig(),
            }
        )
    with tempfile.TemporaryDirectory() as tmp:
        meta = train(cfg, Path(tmp), Path(work_dir))
        weights = Path(tmp) / f"{cfg.name}.pt"
        challenger = load_coarse_model(weights)
        # The same fixed held-out poses for both (the val split: parts never seen in training).
        val_pool = make_pool("val", cfg.val_pairs, cfg.data, Path(work_dir) / "pools", seed=cfg.seed)

        def held_out(model) -> list:
            # The same poses for both, each model at the point count and sampling it was trained at (and infers at).
            pose_rng, points_rng = np.random.default_rng([cfg.seed, 99]), np.random.default_rng([cfg.seed, 98])
            n, how = int(model.metadata.get("n_points", cfg.n_points)), model.sampling
            return [pose_sample(a, t, cfg.data, n, pose_rng, points_rng, how) for a, t in val_pool]

        # Scored through the head inference uses, so the promotion follows what the coarse stage will get.
        scores = {
            "challenger": evaluate(challenger.net, held_out(challenger), head=HeadConfig()),
            "champion": evaluate(champion.net, held_out(champion), head=HeadConfig()),
        }
        better = scores["challenger"]["mean_rot_err_deg"] < scores["champion"]["mean_rot_err_deg"]
        version = registry.register("coarse", weights, {**meta, "parent": champion_version, "held_out": scores})
    if better:
        registry.promote("coarse", version)
    return {
        "version": version,
        "champion_before": champion_version,
        "promoted": bool(better),
        "scores": scores,
        "fine_tuned_from": champion_version if from_champion else None,
        "seed": cfg.seed,
    }
