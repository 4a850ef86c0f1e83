"""What every benchmark shares: writing its JSON atomically."""

from __future__ import annotations

import json
from pathlib import Path

from storage.clouds import atomic_path


def write_results(out: str | Path, result: dict) -> dict:
    """Write a benchmark's JSON (temp + rename, numpy scalars as plain numbers); returns the result unchanged."""
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2, default=_plain) + "\n")
    return result


def _plain(value):
    # numpy scalars and 0-d arrays become Python numbers (ints stay ints)
    return value.item() if hasattr(value, "item") else float(value)
