"""Attention for the Transformer block: Efficient Attention (Shen et al. 2021) and DCP-v2's dot-product attention.

Both take multi-head tensors q (B, H, N, d), k (B, H, M, d), v (B, H, M, d) and return (B, H, N, d).
"""

from __future__ import annotations

import math

import torch


def efficient_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """E(Q, K, V) = rho_q(Q) (rho_k(K)^T V): softmax of queries over channels, of keys over positions.

    The context rho_k(K)^T V is (d, d) per head, so memory is O((N + M) d) instead of the O(N M) attention map.
    """
    q = torch.softmax(q, dim=-1)  # each query: a distribution over the d global context vectors
    k = torch.softmax(k, dim=-2)  # each key channel: a global attention map over the M positions
    context = k.transpose(-2, -1) @ v  # (B, H, d, d)
    return q @ context


def dot_product_attention(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """softmax(Q K^T / sqrt(d)) V, the Transformer's (and DCP-v2's) attention: an (N, M) map per head."""
    scores = q @ k.transpose(-2, -1) / math.sqrt(q.shape[-1])
    return torch.softmax(scores, dim=-1) @ v


ATTENTIONS = {"efficient": efficient_attention, "dot": dot_product_attention}
