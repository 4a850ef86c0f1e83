"""What every benchmark shares: writing its JSON atomically, and what counts as a registered pair."""

from __future__ import annotations

import json
from pathlib import Path

from storage.clouds import atomic_path

# Recall: a pair is registered when its rotation and ground-truth point RMSE are both within these.
RECALL_ROT_DEG = 1.0
RECALL_RMSE_MM = 1.0


def write_results(out: str | Path, result: dict) -> dict:
    """Write a benchmark's JSON (temp + rename, numpy scalars as plain numbers); returns the result unchanged."""
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2, default=_plain) + "\n")
    return result


def _plain(value):
    # numpy scalars and 0-d arrays become Python numbers (ints stay ints)
    return value.item() if hasattr(value, "item") else float(value)
