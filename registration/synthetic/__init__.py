"""DieCastCloud-like synthetic data: die-cast part families, a laser-scanner simulator, a pair sampler."""

from registration.synthetic.overlap import overlap_fraction, point_spacing_mm
from registration.synthetic.pairs import PairConfig, ScanPair, make_pair
from registration.synthetic.parts import FAMILIES, PartMesh, make_part
from registration.synthetic.scanner import PartScanner, ScannerConfig, View, scan_views

__all__ = [
    "FAMILIES",
    "PairConfig",
    "PartMesh",
    "PartScanner",
    "ScanPair",
    "ScannerConfig",
    "View",
    "make_pair",
    "make_part",
    "overlap_fraction",
    "point_spacing_mm",
    "scan_views",
]
