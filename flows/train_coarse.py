"""Retrain Efficient DCP on generated pairs within a small budget; register it, promote it only if it is better."""

from __future__ import annotations

from prefect import flow
from prefect.artifacts import create_markdown_artifact
from prefect_ray.context import remote_options

from flows.reprocess import _section, _settings
from flows.runtime import settings_task_runner
from tasks.training import fit_coarse_task

ARTIFACT_KEY = "train-coarse-report"


@flow(name="train-coarse", task_runner=settings_task_runner(), description="Retrain Efficient DCP; promote if better.")
def train_coarse(
    minutes: float = 30.0,
    steps: int = 2000,
    train_pairs: int = 200,
    seed: int | None = None,
    fine_tune: bool = True,
    workdir: str | None = None,
) -> dict:
    """Train on Ray (one task with the CPUs of a worker), evaluate against the champion, register, maybe promote.

    `fine_tune` (the schedule's default) continues the champion on fresh pairs, the way the shipped weights were
    made; False trains a wider network from scratch. `seed` None: a new pool each day (100 + days since 2026-01-01).
    """
    from datetime import date

    from registration.coarse.model import NetConfig
    from registration.coarse.train import TrainConfig
    from storage.config import StorageConfig

    settings = _settings(workdir)
    storage = _section(settings, "storage", StorageConfig).resolved(settings.workdir)
    if seed is None:
        seed = 100 + (date.today() - date(2026, 1, 1)).days
    budget = dict(minutes=minutes, steps=steps, train_pairs=train_pairs, seed=seed)
    if fine_tune:
        cfg = TrainConfig(name="edcp-ft", lr=3e-4, lr_min=1e-5, **budget)  # network and points: the champion's
    else:
        cfg = TrainConfig(net=NetConfig(emb_dims=256, ff_dims=512), **budget)
    work_dir = str(settings.workdir / "train-coarse")
    with remote_options(num_cpus=1, max_retries=0):
        fut = fit_coarse_task.submit(
            cfg.model_dump(mode="json"), work_dir, str(storage.models_root), fine_tune, pair_name="edcp"
        )
    report = fut.result()
    ch, cp = report["scores"]["challenger"], report["scores"]["champion"]
    create_markdown_artifact(
        f"# Coarse retraining: {report['version']}\n\n"
        "| held-out | challenger | champion |\n| --- | ---: | ---: |\n"
        f"| mean rotation error (deg) | {ch['mean_rot_err_deg']:.3f} | {cp['mean_rot_err_deg']:.3f} |\n\n"
        f"Promoted: **{report['promoted']}** (champion before: {report['champion_before']}; fine-tuned from: "
        f"{report['fine_tuned_from'] or 'none, trained from scratch'}; data seed {report['seed']}).\n",
        key=ARTIFACT_KEY,
    )
    return report
