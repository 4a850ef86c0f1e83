"""DieCastCloud-like synthetic data: die-cast part families, a laser-scanner simulator, a pair sampler.

Names are imported lazily (PEP 562), so loading a config section does not pull in Open3D.
"""

from __future__ import annotations

import importlib

_EXPORTS = {
    "FAMILIES": "parts",
    "PartMesh": "parts",
    "make_part": "parts",
    "ScannerConfig": "config",
    "SynthConfig": "config",
    "PartScanner": "scanner",
    "View": "scanner",
    "scan_views": "scanner",
    "PairConfig": "pairs",
    "ScanPair": "pairs",
    "make_pair": "pairs",
    "overlap_fraction": "overlap",
    "point_spacing_mm": "overlap",
    "SynthPart": "dataset",
    "synth_part": "dataset",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'registration.synthetic' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"registration.synthetic.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return __all__
