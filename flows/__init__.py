"""Prefect flows: wiring only (nightly reprocess, backfill, training, deployments)."""
