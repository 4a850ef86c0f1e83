"""Retrain the fusion MLP: (ICP, NDT, ground truth) triples fanned out on Ray, train, compare, register, promote."""

from __future__ import annotations

import json

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from prefect_ray.context import remote_options

from flows.reprocess import _section, _settings, run_spec
from flows.runtime import settings_task_runner
from tasks.stages import icp_task, ndt_task
from tasks.training import fit_fusion_task, generated_pair_task, triple_pair_config, triple_task

ARTIFACT_KEY = "train-fusion-report"
HELD_OUT_SEED_OFFSET = 10_000_000  # held-out pairs never share a seed (part) with training pairs


def _submit_triple(seed: int, pair_config: dict, spec, config):
    name = f"seed {seed}"
    with remote_options(**config.load.remote_options()):
        pair = generated_pair_task.submit(seed, pair_config, pair_name=name)
    # ICP and NDT at once on the pair, as in the nightly flow.
    with remote_options(**config.icp.remote_options()):
        icp = icp_task.submit(pair, None, spec, pair_name=name)
    with remote_options(**config.ndt.remote_options()):
        ndt = ndt_task.submit(pair, None, spec, pair_name=name)
    with remote_options(**config.fuse.remote_options()):
        return triple_task.submit(pair, icp, ndt, spec, pair_name=name)


@flow(name="train-fusion", task_runner=settings_task_runner(), description="Retrain the fusion MLP; promote if better.")
def train_fusion(
    n_triples: int = 300,
    held_out: int = 60,
    points_per_view: int | list[int] = [20_000, 60_000, 200_000],  # noqa: B006 - Prefect shows the default
    noise_mm: float | list[float] = [0.0, 0.05, 0.1],  # noqa: B006
    seed: int = 0,
    workdir: str | None = None,
) -> dict:
    """Build n_triples training + held_out evaluation triples on Ray, then fit, compare with the champion, register."""
    from flows.config import FlowsConfig
    from storage.config import StorageConfig

    logger = get_run_logger()
    settings = _settings(workdir)
    config = _section(settings, "flows", FlowsConfig)
    storage = _section(settings, "storage", StorageConfig).resolved(settings.workdir)
    spec = run_spec(settings)
    # The mix the shipped model was trained on (`medpnet train fusion`): a challenger trained and scored on one
    # density only could beat the champion there and be promoted while worse at the scanner's 200k points.
    points = tuple(points_per_view) if isinstance(points_per_view, list) else (points_per_view,)
    noises = tuple(noise_mm) if isinstance(noise_mm, list) else (noise_mm,)

    seeds = [seed * 100_000 + i for i in range(n_triples)]
    held_seeds = [HELD_OUT_SEED_OFFSET + seed * 100_000 + i for i in range(held_out)]
    configs = [triple_pair_config(i, noises, points) for i in range(n_triples)]
    configs += [triple_pair_config(i, noises, points) for i in range(held_out)]
    futures = [_submit_triple(s, c, spec, config) for s, c in zip(seeds + held_seeds, configs, strict=True)]
    triples, failed = [], []
    for s, fut in zip(seeds + held_seeds, futures, strict=True):
        fut.wait()
        if fut.state.is_completed():
            triples.append((s, fut.result()))
        else:
            failed.append((s, fut.state.message))
    train = [t for s, t in triples if s < HELD_OUT_SEED_OFFSET]
    held = [t for s, t in triples if s >= HELD_OUT_SEED_OFFSET]
    logger.info(f"{len(train)} training and {len(held)} held-out triples ({len(failed)} pairs failed)")
    data_info = {
        "generator": "registration.synthetic.make_pair",
        "points_per_view": list(points),
        "noise_levels_mm": list(noises),
        "seeds": [seed, n_triples],
    }
    with remote_options(num_cpus=1, max_retries=0):
        report = fit_fusion_task.submit(train, held, spec, str(storage.models_root), data_info, pair_name="fusion")
    report = report.result()
    report["failed_pairs"] = failed
    ch, cp = report["scores"]["challenger"], report["scores"]["champion"]
    create_markdown_artifact(
        "\n".join(
            [
                f"# Fusion retraining: {report['version']}",
                "",
                f"{report['n_train']} training triples, {report['n_held_out']} held-out, {len(failed)} pairs failed.",
                "",
                "| held-out | challenger | champion |",
                "| --- | ---: | ---: |",
                f"| Huber loss | {ch['held_out_loss']:.5f} | {cp['held_out_loss']:.5f} |",
                f"| mean point error (mm) | {ch['held_out_error_mm']:.4f} | {cp['held_out_error_mm']:.4f} |",
                f"| equal weights (mm) | {ch['held_out_error_mm_equal_weights']:.4f} | - |",
                "",
                f"Promoted: **{report['promoted']}** (champion before: {report['champion_before']}).",
            ]
        )
        + "\n",
        key=ARTIFACT_KEY,
    )
    logger.info(json.dumps({k: report[k] for k in ("version", "promoted", "champion_before")}))
    return report
