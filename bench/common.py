"""What every benchmark shares: writing its JSON atomically, the machine it ran on, what counts as a registered
pair, and the uncertainty of a rate measured on a few hundred pairs."""

from __future__ import annotations

import json
import math
import os
import platform
from datetime import UTC, datetime
from pathlib import Path

from storage.clouds import atomic_path

# Recall: a pair is registered when its rotation and ground-truth point RMSE are both within these.
RECALL_ROT_DEG = 1.0
RECALL_RMSE_MM = 1.0
# The fine stage's basin: a coarse pose within this rotation error is a hit (issue 5's SO(3) target), beyond it a miss.
BASIN_DEG = 10.0


def now_utc() -> str:
    """When a bench starts, as every bench records it ("started")."""
    return datetime.now(UTC).isoformat(timespec="seconds")


def cpus() -> int:
    """The cores this process may run on (the affinity mask, which a container narrows), else the machine's."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 0)


def machine(**extra) -> dict:
    """The "machine" record of a bench's JSON: cores, platform, Python, load now; `extra` adds bench-specific keys."""
    return {
        "cpus": cpus(),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()),
        **extra,
    }


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95 % (z = 1.96) Wilson score interval of a rate: what `successes` of `n` pairs says about the true rate.

    A target such as 99.5 % is met only if the interval's lower end clears it, and excluded only if its upper end
    falls short; on 160 pairs 160/160 gives a lower end of 97.7 %, so a run of that size cannot prove 99.5 %.
    """
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


def write_results(out: str | Path, result: dict) -> dict:
    """Write a benchmark's JSON (temp + rename, numpy scalars as plain numbers); returns the result unchanged."""
    with atomic_path(out) as tmp:
        tmp.write_text(json.dumps(result, indent=2, default=_plain) + "\n")
    return result


def _plain(value):
    # numpy scalars and 0-d arrays become Python numbers (ints stay ints)
    return value.item() if hasattr(value, "item") else float(value)
