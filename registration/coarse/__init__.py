"""Coarse alignment: Efficient DCP (and DCP-v2), the FPFH + RANSAC / FGR fallback, and hypothesis verification."""

from registration.coarse.attention import dot_product_attention, efficient_attention
from registration.coarse.fallback import FallbackConfig, global_register
from registration.coarse.model import CoarseModel, EfficientDCP, NetConfig, load_coarse_model, save_coarse_model
from registration.coarse.stage import CoarseConfig, coarse_align

__all__ = [
    "CoarseConfig",
    "FallbackConfig",
    "coarse_align",
    "global_register",
    "CoarseModel",
    "EfficientDCP",
    "NetConfig",
    "dot_product_attention",
    "efficient_attention",
    "load_coarse_model",
    "save_coarse_model",
]
