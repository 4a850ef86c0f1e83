"""Coarse alignment: Efficient DCP (and DCP-v2), the FPFH + RANSAC / FGR fallback, and hypothesis verification."""

from registration.coarse.attention import dot_product_attention, efficient_attention
from registration.coarse.fallback import FallbackConfig, global_register
from registration.coarse.model import (
    DCP_HEAD,
    NO_CONSENSUS,
    CoarseModel,
    ConsensusConfig,
    EfficientDCP,
    HeadConfig,
    NetConfig,
    load_coarse_model,
    save_coarse_model,
)
from registration.coarse.stage import CoarseConfig, coarse_align

__all__ = [
    "CoarseConfig",
    "FallbackConfig",
    "coarse_align",
    "global_register",
    "CoarseModel",
    "ConsensusConfig",
    "NO_CONSENSUS",
    "DCP_HEAD",
    "HeadConfig",
    "EfficientDCP",
    "NetConfig",
    "dot_product_attention",
    "efficient_attention",
    "load_coarse_model",
    "save_coarse_model",
]
