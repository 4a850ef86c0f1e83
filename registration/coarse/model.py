"""Efficient DCP: DGCNN embedding, one Transformer block (efficient or dot attention), soft pointer, Procrustes head.

Tensors inside the network are channels-first, (B, 3, N) points in the unit sphere; `CoarseModel` wraps the net
for millimetre clouds: it subsamples, centres and scales on the way in and maps the transform back on the way out.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
from importlib import resources
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from pydantic import Field
from torch import nn

from registration import se3
from registration.coarse.attention import ATTENTIONS
from registration.config import Config


class NetConfig(Config):
    """Architecture of the network (stored with the weights: a checkpoint rebuilds exactly its own net)."""

    attention: Literal["efficient", "dot"] = Field("efficient", description="efficient = Efficient DCP; dot = DCP-v2")
    k: int = Field(20, ge=2, description="neighbours in the DGCNN graph, built once on the input xyz")
    edge_dims: tuple[int, int, int, int] = Field((64, 64, 128, 256), description="the four EdgeConv widths")
    emb_dims: int = Field(512, ge=8, description="embedding width after the EdgeConv concat")
    heads: int = Field(4, ge=1)
    ff_dims: int = Field(1024, ge=8, description="feed-forward width in the Transformer block")
    groups: int = Field(8, ge=1, description="GroupNorm groups (per-sample statistics: no batch-size dependence)")
    shape_radii: tuple[float, ...] = Field(
        (),
        description="radii (fractions of the pair's extent) at which each point's local shape in the dense scan "
        "(`local_shape`) joins its xyz as EdgeConv input; () = xyz alone, as DCP",
    )

    @property
    def shape_channels(self) -> int:
        return SHAPE_FEATURES * len(self.shape_radii)


# Per radius: surface variation, planarity, linearity (`local_shape`).
SHAPE_FEATURES = 3
# The dense scan the shape features are read from is this many points drawn at random, whatever the scan's density
# (the weights' `shape_reference_points`: their pool's points per view), so a 200k-point scan gives the network
# the shapes it learnt; weights that record none were trained on the default pool's 4,000.
SHAPE_REFERENCE_POINTS = 4000


def shape_extent(source: np.ndarray, target: np.ndarray) -> float:
    """The length the shape radii are fractions of: the larger cloud's largest distance from its own centroid."""
    return float(max(np.linalg.norm(c - c.mean(axis=0), axis=1).max() for c in (source, target)))


def local_shape(points: np.ndarray, radii_mm) -> np.ndarray:
    """(N, 3 x len(radii)) rigid-invariant shape of each point's neighbourhood within each radius (mm).

    The eigenvalues l0 <= l1 <= l2 of the neighbourhood's covariance give surface variation sqrt(3 l0 / sum) (0 on
    a plane, 1 isotropic; the root spreads the small values that edges and holes give), planarity (l1 - l0) / l2
    and linearity (l2 - l1) / l2: what a bolt hole, a rib's edge or a boss looks like at a scale the network's 640
    points cannot resolve. A neighbourhood of fewer than 3 points reads 0."""
    import open3d as o3d  # here: the network itself needs only torch

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    out = []
    for r in radii_mm:
        cloud.estimate_covariances(o3d.geometry.KDTreeSearchParamRadius(float(r)))
        lam = np.clip(np.nan_to_num(np.linalg.eigvalsh(np.asarray(cloud.covariances))), 0.0, None)
        total, top = lam.sum(axis=1), lam[:, 2]
        ok = top > 1e-12 * max(float(r) ** 2, 1e-30)
        safe_total, safe_top = np.where(ok, total, 1.0), np.where(ok, top, 1.0)
        out += [
            np.where(ok, np.sqrt(3 * lam[:, 0] / safe_total), 0.0),
            np.where(ok, (lam[:, 1] - lam[:, 0]) / safe_top, 0.0),
            np.where(ok, (lam[:, 2] - lam[:, 1]) / safe_top, 0.0),
        ]
    return np.stack(out, axis=1).astype(np.float32)


def pair_shapes(source: np.ndarray, target: np.ndarray, radii) -> tuple[np.ndarray, np.ndarray]:
    """Both clouds' `local_shape` at `radii` (fractions of the pair's `shape_extent`): one radius in mm for both, so
    their shapes compare. Training's pool and inference read them by this one function."""
    radii_mm = np.asarray(radii) * shape_extent(source, target)
    return local_shape(source, radii_mm), local_shape(target, radii_mm)


def knn(x: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (B, N, k) of the k nearest points (self included) of each point of x (B, 3, N)."""
    xt = x.transpose(1, 2)
    d2 = torch.cdist(xt, xt)
    return d2.topk(k=min(k, x.shape[2]), dim=-1, largest=False).indices


def edge_features(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """EdgeConv input (B, 2C, N, k): cat(x_j - x_i, x_i) over each point's neighbours j, for x (B, C, N)."""
    B, C, N = x.shape
    k = idx.shape[-1]
    xt = x.transpose(1, 2)  # (B, N, C)
    flat = idx.reshape(B, N * k) + (torch.arange(B, device=x.device) * N)[:, None]
    neigh = xt.reshape(B * N, C)[flat.reshape(-1)].reshape(B, N, k, C)
    centre = xt[:, :, None, :].expand(B, N, k, C)
    return torch.cat([neigh - centre, centre], dim=-1).permute(0, 3, 1, 2).contiguous()


class DGCNN(nn.Module):
    """DCP's DGCNN: the graph is built once on xyz and four EdgeConvs run in series; max over k after each."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        self.k = cfg.k
        layers, c_in = [], 2 * (3 + cfg.shape_channels)
        for c in cfg.edge_dims:
            layers.append(
                nn.Sequential(nn.Conv2d(c_in, c, 1, bias=False), nn.GroupNorm(cfg.groups, c), nn.LeakyReLU(0.2))
            )
            c_in = c
        self.edge = nn.ModuleList(layers)
        self.project = nn.Sequential(
            nn.Conv1d(sum(cfg.edge_dims), cfg.emb_dims, 1, bias=False),
            nn.GroupNorm(cfg.groups, cfg.emb_dims),
            nn.LeakyReLU(0.2),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, 3 + shape channels, N); the graph is built on xyz alone."""
        h = edge_features(x, knn(x[:, :3], self.k))
        pooled = []
        for layer in self.edge:
            h = layer(h)
            pooled.append(h.max(dim=-1).values)
        return self.project(torch.cat(pooled, dim=1))  # (B, emb, N)


class MultiHeadAttention(nn.Module):
    """Multi-head attention whose kernel is `efficient_attention` or `dot_product_attention`."""

    def __init__(self, dims: int, heads: int, kind: str):
        super().__init__()
        if dims % heads:
            raise ValueError(f"emb_dims {dims} is not divisible by heads {heads}")
        self.heads, self.kernel = heads, ATTENTIONS[kind]
        self.q, self.k, self.v, self.out = (nn.Linear(dims, dims) for _ in range(4))

    def forward(self, x: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        B, N, D = x.shape
        M = memory.shape[1]

        def split(t: torch.Tensor, n: int) -> torch.Tensor:
            return t.reshape(B, n, self.heads, D // self.heads).transpose(1, 2)

        o = self.kernel(split(self.q(x), N), split(self.k(memory), M), split(self.v(memory), M))
        return self.out(o.transpose(1, 2).reshape(B, N, D))


class TransformerBlock(nn.Module):
    """DCP-v2's one-layer encoder/decoder (pre-norm): decode(encode(x), y) is y's embedding conditioned on x."""

    def __init__(self, cfg: NetConfig):
        super().__init__()
        d = cfg.emb_dims

        def ff() -> nn.Module:
            return nn.Sequential(nn.Linear(d, cfg.ff_dims), nn.ReLU(), nn.Linear(cfg.ff_dims, d))

        self.enc_attn, self.enc_ff = MultiHeadAttention(d, cfg.heads, cfg.attention), ff()
        self.dec_self, self.dec_cross = (MultiHeadAttention(d, cfg.heads, cfg.attention) for _ in range(2))
        self.dec_ff = ff()
        self.norms = nn.ModuleList(nn.LayerNorm(d) for _ in range(7))

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        n = self.norms
        h = n[0](x)
        x = x + self.enc_attn(h, h)
        x = x + self.enc_ff(n[1](x))
        return n[2](x)

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        n, memory = self.norms, self.encode(x)
        h = n[3](y)
        y = y + self.dec_self(h, h)
        y = y + self.dec_cross(n[4](y), memory)
        y = y + self.dec_ff(n[5](y))
        return n[6](y)


class _TopEigenvector(torch.autograd.Function):
    """Eigenvector of the largest eigenvalue of a symmetric (B, 4, 4) matrix, with a guarded backward.

    d v1 = sum_j v_j v_j^T dA v1 / (l1 - l_j): the gap is clamped, so a (near-)degenerate top eigenvalue,
    which is what makes SVD/eigh backward return inf/NaN, gives a bounded gradient instead.
    """

    @staticmethod
    def forward(ctx, A: torch.Tensor) -> torch.Tensor:
        evals, evecs = torch.linalg.eigh(A)
        ctx.save_for_backward(evals, evecs)
        return evecs[..., -1]

    @staticmethod
    def backward(ctx, grad_v: torch.Tensor) -> torch.Tensor:
        evals, evecs = ctx.saved_tensors
        v1, others = evecs[..., -1], evecs[..., :-1]  # (B, 4), (B, 4, 3)
        scale = evals.abs().amax(dim=-1, keepdim=True).clamp_min(1e-12)
        gaps = (evals[..., -1:] - evals[..., :-1]).clamp_min(1e-6 * scale)  # (B, 3)
        coeff = (others * grad_v[..., :, None]).sum(dim=-2) / gaps  # (B, 3)
        grad_A = (others * coeff[..., None, :]).sum(dim=-1)[..., :, None] * v1[..., None, :]
        grad_A = 0.5 * (grad_A + grad_A.transpose(-1, -2))
        return torch.nan_to_num(grad_A, nan=0.0, posinf=0.0, neginf=0.0)


def _quaternion_to_matrix(q: torch.Tensor) -> torch.Tensor:
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            torch.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            torch.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        -2,
    )


def procrustes(src: torch.Tensor, dst: torch.Tensor, weights: torch.Tensor | None = None):
    """Weighted least-squares rigid fit dst ~ R src + t for (B, N, 3) pairs; returns R (B, 3, 3), t (B, 3).

    The SVD head of DCP (Kabsch with the reflection fix), solved as Horn's quaternion eigenproblem, which gives
    the same optimal proper rotation and always has det(R) = +1 (no reflection case to patch). Runs in float64.
    """
    dtype = src.dtype
    src, dst = src.double(), dst.double()
    if weights is None:
        w = torch.full(src.shape[:2], 1.0 / src.shape[1], dtype=torch.float64, device=src.device)
    else:
        w = weights.double() / weights.double().sum(dim=1, keepdim=True).clamp_min(1e-12)
    cs = (w[..., None] * src).sum(1)
    cd = (w[..., None] * dst).sum(1)
    S = torch.einsum("bn,bni,bnj->bij", w, src - cs[:, None], dst - cd[:, None])  # S_ab = sum w x_a y_b
    Sxx, Sxy, Sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    Syx, Syy, Syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    Szx, Szy, Szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    Nm = torch.stack(
        [
            torch.stack([Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx], -1),
            torch.stack([Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz], -1),
            torch.stack([Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy], -1),
            torch.stack([Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz], -1),
        ],
        -2,
    )
    R = _quaternion_to_matrix(_TopEigenvector.apply(Nm))
    t = cd - (R @ cs[..., None])[..., 0]
    return R.to(dtype), t.to(dtype)


class HeadConfig(Config):
    """How the pointer becomes a pose at inference. DCP's head (`DCP_HEAD`) fits every source point's soft match
    with equal weight; on partial scans the points without a partner in the other view pull the fit, which was
    the larger part of the network's rotation error. The robust head sharpens the pointer, keeps the source
    points whose match is most confident and re-weights them by their residual (Cauchy IRLS).

    Chosen with the v2 weights on 50 validation pairs (table 1 protocol): RMSE(R) 7.33 -> 4.82 deg and MAE(R)
    4.57 -> 2.73; on bench coarse's 50 test pairs 6.22 -> 4.26 and 4.18 -> 2.71. The v3 weights are fine-tuned
    through this head (`TrainConfig.train_head`).
    """

    temperature: float = Field(0.5, gt=0, description="softmax temperature of the pointer (1 = as trained)")
    keep: float = Field(0.5, gt=0, le=1, description="fraction of source points kept, by pointer confidence")
    irls: int = Field(5, ge=0, description="Cauchy re-weighting passes on the kept points' residuals")


DCP_HEAD = HeadConfig(temperature=1.0, keep=1.0, irls=0)


def robust_procrustes(src: torch.Tensor, corr: torch.Tensor, confidence: torch.Tensor, head: HeadConfig):
    """Procrustes on the most confident `head.keep` of the (B, N, 3) matches, then Cauchy IRLS on the residuals.

    The Cauchy scale is the kept residuals' median, so it follows the network's own precision on the pair.
    """
    k = max(3, round(head.keep * src.shape[1]))
    threshold = confidence.topk(min(k, src.shape[1]), dim=1).values[:, -1:]
    keep = (confidence >= threshold).double()
    R, t = procrustes(src, corr, keep)
    for _ in range(head.irls):
        # The weights are constants to the gradient (as IRLS is usually differentiated): trained through this head,
        # the net learns better matches, not how to move a pass's weights.
        with torch.no_grad():
            r = (src.double() @ R.double().transpose(1, 2) + t.double()[:, None] - corr.double()).norm(dim=-1)
            big = torch.where(keep > 0, r, torch.full_like(r, float("inf")))
            scale = big.kthvalue(max(1, (k + 1) // 2), dim=1, keepdim=True).values.clamp_min(1e-9)
            w = keep / (1.0 + (r / scale) ** 2)
        R, t = procrustes(src, corr, w)
    return R, t


class ConsensusConfig(Config):
    """The pose most of the network's matches agree on, where the robust head fits their weighted mean.

    On a part that is near-symmetric about an axis (a pump body about its bore) the pointer spreads a source point's
    weight over the places a turn would take it; the robust head's fit averages them and lands between the turns.
    Here each source point offers its `matches` highest pointer entries, the most confident `keep` of those are
    sampled three at a time (by weight), and the fit whose inliers carry the most pointer weight wins, refitted on
    its inliers. It reads nothing but the network's own output, so table 1's "network alone" rows keep their sense.

    Chosen on the 100 validation pairs of the v6 weights (table 1 protocol, one pass; RMSE / MAE of R, deg):
    robust head 3.64 / 1.76; 1 match a point 3.38 / 1.22; 2 matches 3.04 / 1.06 (3: 3.28 / 1.21; 4: 3.55 / 1.33);
    inlier 0.04 3.12 / 1.09, 0.08 3.38 / 1.40; keep 0.3 3.07 / 1.08, 0.7 3.31 / 1.22; 1,000 trials as 400.
    On the pairs still off (all pump bodies) the truth carries less inlier weight than the pose chosen: no head
    mends those, only better matches.
    """

    trials: int = Field(1000, ge=0, description="three-match samples drawn; 0 = the robust head's pose as it is")
    matches: int = Field(2, ge=1, description="candidate matches a source point offers: its top pointer entries")
    keep: float = Field(0.5, gt=0, le=1, description="fraction of the candidate matches sampled, by pointer weight")
    inlier: float = Field(0.05, gt=0, description="inlier distance, in the unit sphere the clouds are scaled into")
    refine: int = Field(3, ge=0, description="refits on the winning pose's inliers")


NO_CONSENSUS = ConsensusConfig(trials=0)


def consensus_pose(
    src: torch.Tensor, tgt: torch.Tensor, scores: torch.Tensor, R: torch.Tensor, t: torch.Tensor,
    cfg: ConsensusConfig, rng: np.random.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
    """src (N, 3), tgt (M, 3), scores (N, M) of one pair and the head's R (3, 3), t (3,) -> the consensus R, t."""
    if cfg.trials == 0:
        return R, t
    src, tgt, scores = src.double(), tgt.double(), scores.double()
    weight, j = scores.topk(min(cfg.matches, scores.shape[1]), dim=1)
    a, b, c = src.repeat_interleave(j.shape[1], dim=0), tgt[j.reshape(-1)], weight.reshape(-1)
    kept = c >= torch.quantile(c, 1.0 - cfg.keep)
    a, b, c = a[kept], b[kept], c[kept]
    if len(a) < 3:
        return R, t
    p = (c / c.sum()).numpy()
    triples = rng.choice(len(a), (cfg.trials, 3), p=p)
    distinct = (triples[:, 0] != triples[:, 1]) & (triples[:, 1] != triples[:, 2]) & (triples[:, 0] != triples[:, 2])
    triples = triples[distinct]
    if len(triples) == 0:  # three matches, one carrying nearly all the weight: nothing to sample
        return R, t
    Rs, ts = procrustes(a[triples], b[triples])
    Rs, ts = torch.cat([Rs, R.double()[None]]), torch.cat([ts, t.double()[None]])  # the head's pose competes too

    def support(R_, t_):
        inlier = (a @ R_.transpose(-1, -2) + t_[..., None, :] - b).norm(dim=-1) < cfg.inlier
        return c * inlier

    best = int(support(Rs, ts).sum(dim=-1).argmax())
    R_best, t_best = Rs[best], ts[best]
    for _ in range(cfg.refine):
        w = support(R_best, t_best)
        if int((w > 0).sum()) < 3:
            break
        R1, t1 = procrustes(a[None], b[None], w[None])
        R_best, t_best = R1[0], t1[0]
    return R_best.to(R.dtype), t_best.to(t.dtype)


class EfficientDCP(nn.Module):
    """DCP-v2 with a switchable attention kernel; forward(src, tgt) gives R, t (tgt ~ R src + t) and the pointer."""

    def __init__(self, cfg: NetConfig | None = None):
        super().__init__()
        self.cfg = cfg or NetConfig()
        self.embed = DGCNN(self.cfg)
        self.block = TransformerBlock(self.cfg)

    def forward(self, src: torch.Tensor, tgt: torch.Tensor, head: HeadConfig | None = None):
        """src (B, 3, N), tgt (B, 3, M) in the unit sphere -> R (B, 3, 3), t (B, 3), scores (B, N, M).

        With `cfg.shape_radii` each cloud carries its points' `local_shape` as channels after xyz, (B, 3 + F, N).

        `head` None is DCP's head (the base run's training head); a HeadConfig is the inference head, which training
        can also differentiate (`TrainConfig.train_head`, as the v3 fine-tune did).
        """
        e_src = self.embed(src).transpose(1, 2)  # (B, N, D)
        e_tgt = self.embed(tgt).transpose(1, 2)
        # Each cloud's embedding, conditioned on the other, added as a residual (DCP-v2).
        e_src, e_tgt = e_src + self.block(e_tgt, e_src), e_tgt + self.block(e_src, e_tgt)
        logits = e_src @ e_tgt.transpose(1, 2) / e_src.shape[-1] ** 0.5
        head = head or DCP_HEAD
        scores = torch.softmax(logits / head.temperature, dim=-1)
        corr = scores @ tgt[:, :3].transpose(1, 2)  # soft pointer: each source point's expected match (B, N, 3)
        R, t = robust_procrustes(src[:, :3].transpose(1, 2), corr, scores.max(dim=-1).values, head)
        return R, t, scores


# ---- millimetre clouds in and out ---------------------------------------------------------------------------


def normalise_pair(source: np.ndarray, target: np.ndarray, centre: str = "per_cloud"):
    """Centre each cloud (or both on one common centre) and scale both by one factor into the unit sphere.

    Returns (src_n, tgt_n, (c_s, c_t, scale)); `denormalise_T` maps a normalised transform back to mm exactly.
    """
    if centre == "common":
        c = np.concatenate([source, target]).mean(axis=0)
        c_s = c_t = c
    else:
        c_s, c_t = source.mean(axis=0), target.mean(axis=0)
    s, t = source - c_s, target - c_t
    scale = float(max(np.linalg.norm(s, axis=1).max(), np.linalg.norm(t, axis=1).max(), 1e-9))
    return s / scale, t / scale, (c_s, c_t, scale)


def normalise_T(T_target_source: np.ndarray, frame) -> np.ndarray:
    """The mm transform expressed between the normalised clouds of `normalise_pair`."""
    c_s, c_t, scale = frame
    R, t = T_target_source[:3, :3], T_target_source[:3, 3]
    return se3.make_T(R, (R @ c_s + t - c_t) / scale)


def denormalise_T(T_norm: np.ndarray, frame) -> np.ndarray:
    """Inverse of `normalise_T`: tgt = R (src - c_s)/s * s + ... back in millimetres."""
    c_s, c_t, scale = frame
    R, t = T_norm[:3, :3], T_norm[:3, 3]
    return se3.make_T(R, scale * t + c_t - R @ c_s)


def subsample(points: np.ndarray, n: int, rng: np.random.Generator, method: str = "random") -> np.ndarray:
    """n points of a cloud: random (with replacement only if the cloud is smaller) or farthest-point."""
    points = np.asarray(points, dtype=np.float64)
    return points[subsample_index(points, n, rng, method)]


def subsample_index(points: np.ndarray, n: int, rng: np.random.Generator, method: str = "random") -> np.ndarray:
    """The indices of `subsample`'s n points (the same draw from the same rng)."""
    if len(points) == 0:
        raise ValueError("cannot subsample an empty cloud")
    if method == "fps" and len(points) > n:
        pre = rng.choice(len(points), min(len(points), 8 * n), replace=False)
        return pre[farthest_point_index(np.asarray(points, dtype=np.float64)[pre], n, int(rng.integers(len(pre))))]
    return rng.choice(len(points), n, replace=len(points) < n)


def farthest_point_sample(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """Greedy farthest-point subsampling to n points (O(n N))."""
    return points[farthest_point_index(points, n, start)]


def farthest_point_index(points: np.ndarray, n: int, start: int = 0) -> np.ndarray:
    """The indices of `farthest_point_sample`'s points.

    Coordinates as rows and buffers reused: 8x faster than per-point norms, which training (8 clouds a step) needs."""
    P = np.ascontiguousarray(np.asarray(points, dtype=np.float64).T)
    chosen = np.empty(n, dtype=np.int64)
    chosen[0] = start
    d = ((P - P[:, start : start + 1]) ** 2).sum(axis=0)
    diff, d_new = np.empty_like(P), np.empty_like(d)
    for i in range(1, n):
        c = int(d.argmax())
        chosen[i] = c
        np.subtract(P, P[:, c : c + 1], out=diff)
        np.multiply(diff, diff, out=diff)
        np.add(diff[0], diff[1], out=d_new)
        np.add(d_new, diff[2], out=d_new)
        np.minimum(d, d_new, out=d)
    return chosen


# Three passes, the first pass's pose where the third still turned it by more than 2 deg: chosen on the 50
# validation pairs the head was chosen on (thresholds 0.5-8 deg; table 1 protocol, v3 weights): RMSE(R) / MAE(R)
# 4.56 / 2.43 -> 4.13 / 1.95 deg for Efficient DCP and 4.66 / 2.53 -> 4.50 / 2.02 for DCP-v2. Two passes
# unguarded went to 7.65 / 2.85 (Efficient DCP): the second pass walked two pump bodies and a manifold 17-30 deg.
SETTLED_PASSES = {"iterations": 3, "settle_deg": 2.0}


class CoarseModel:
    """A trained network with its version and metadata: predict(source, target) -> T_target_source in mm."""

    def __init__(self, net: EfficientDCP, version: str, metadata: dict | None = None):
        self.net = net.eval()
        self.version = version
        self.metadata = metadata or {}

    @property
    def attention(self) -> str:
        return self.net.cfg.attention

    @property
    def sampling(self) -> str:
        """How the network's points were drawn in training (weights before v6 record none: random)."""
        return self.metadata.get("sampling", "random")

    def inputs(
        self,
        source: np.ndarray,
        target: np.ndarray,
        n_points: int | None = None,
        sampling: str | None = None,
        rng: np.random.Generator | int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The points `predict` gives the network (mm): `n_points` of each cloud (None: as trained), drawn by
        `sampling` (None: as trained) from `rng` (a seed: predict's `seed`)."""
        return self._inputs(source, target, n_points, sampling, rng)[:2]

    def _inputs(self, source, target, n_points, sampling, rng):
        """`inputs`, and each point's `local_shape` channels (None for a network on xyz alone)."""
        source, target = _check_cloud(source, "source"), _check_cloud(target, "target")
        n = n_points or int(self.metadata.get("n_points", 1024))
        sampling = sampling or self.sampling
        rng = np.random.default_rng(rng)
        radii = self.net.cfg.shape_radii
        if not radii:
            return subsample(source, n, rng, sampling), subsample(target, n, rng, sampling), None, None
        # The shapes are read from a reference of the density the network was trained on, its points drawn from it.
        n_ref = int(self.metadata.get("shape_reference_points", SHAPE_REFERENCE_POINTS))
        ref_s, ref_t = (c[rng.choice(len(c), min(len(c), n_ref), replace=False)] for c in (source, target))
        i_s, i_t = subsample_index(ref_s, n, rng, sampling), subsample_index(ref_t, n, rng, sampling)
        f_s, f_t = pair_shapes(ref_s, ref_t, radii)
        return ref_s[i_s], ref_t[i_t], f_s[i_s], f_t[i_t]

    def predict(
        self,
        source: np.ndarray,
        target: np.ndarray,
        n_points: int | None = None,
        iterations: int = 1,
        sampling: str | None = None,
        centre: str | None = None,
        seed: int = 0,
        threads: int | None = 1,
        T_init: np.ndarray | None = None,
        head: HeadConfig | None = None,
        settle_deg: float | None = None,
        consensus: ConsensusConfig | None = None,
    ) -> np.ndarray:
        """T_target_source (4x4, mm) from the network; `iterations` > 1 re-runs it on the re-posed source.

        `settle_deg`: where the last of the passes still turned the pose by more than this, the iteration did not
        settle and the first pass's pose is returned. A pass that lands near the truth moves the next one by a
        fraction of its error; on a near-symmetric part (a pump body about its bore) the passes walk along the
        symmetry instead, each as far as the one before (`SETTLED_PASSES`).

        `sampling` None is what the network was trained on (its metadata; random where that names none).
        `T_init` poses the source before the first pass (the network then predicts the rest of the way).
        `head` None is the robust inference head (`HeadConfig()`); `DCP_HEAD` is DCP's own.
        `consensus` None is `ConsensusConfig()`, the pose most of the pointer's matches agree on; `NO_CONSENSUS` keeps
        the head's fit as it is.

        One torch thread by default: on shared cores two OpenMP threads spin-waiting were measured 30x slower.
        """
        centre = centre or self.metadata.get("centre", "per_cloud")
        rng = np.random.default_rng(seed)
        src, tgt, f_src, f_tgt = self._inputs(source, target, n_points, sampling, rng)
        T = np.eye(4) if T_init is None else np.asarray(T_init, dtype=np.float64)
        T_first, step_deg = T, 0.0
        for k in range(max(1, iterations)):
            s_n, t_n, frame = normalise_pair(se3.apply(T, src), tgt, centre)
            with torch.no_grad(), torch_threads(threads):
                s_t, t_t = _as_tensor(s_n, f_src), _as_tensor(t_n, f_tgt)
                R, t, scores = self.net(s_t, t_t, head or HeadConfig())
                s_t, t_t = s_t[:, :3], t_t[:, :3]
                R, t = consensus_pose(s_t[0].T, t_t[0].T, scores[0], R[0], t[0], consensus or ConsensusConfig(), rng)
            T_step = denormalise_T(se3.make_T(R.double().numpy(), t.double().numpy()), frame)
            T = se3.compose(T_step, T)
            step_deg = se3.rotation_angle_deg(T_step[:3, :3])
            if k == 0:
                T_first = T
        if settle_deg is not None and iterations > 1 and step_deg > settle_deg:
            return T_first
        return T


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run a block with n torch threads (None or 0: leave as is), then restore the previous count."""
    before = torch.get_num_threads()
    if n:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def _as_tensor(points: np.ndarray, shape: np.ndarray | None = None) -> torch.Tensor:
    """(1, 3 [+ F], N) for the network: xyz, then the points' shape channels if it reads them."""
    x = points if shape is None else np.concatenate([points, shape], axis=1)
    return torch.from_numpy(np.ascontiguousarray(x.T, dtype=np.float32))[None]


def _check_cloud(points, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 3 or not np.all(np.isfinite(points)):
        raise ValueError(f"{name}: expected a finite (N, 3) cloud with N >= 3, got shape {points.shape}")
    return points


# ---- weights on disk -----------------------------------------------------------------------------------------

SHIPPED_NAME = "edcp-v6.pt"
# The DCP-v2 baseline trained on the same budget and recipe (bench coarse's ablation): bumped with SHIPPED_NAME.
BASELINE_NAME = "dcpv2-v6.pt"


def shipped_weights_path() -> Path:
    """registration/weights/<SHIPPED_NAME> inside the installed package (no setup needed)."""
    return Path(str(resources.files("registration") / "weights" / SHIPPED_NAME))


def save_coarse_model(path: str | Path, net: EfficientDCP, metadata: dict, half: bool = True) -> str:
    """Write `path` (.pt, tensors only) and its .json metadata next to it; return the version string."""
    path = Path(path)
    state = {k: (v.half() if half and v.is_floating_point() else v).contiguous() for k, v in net.state_dict().items()}
    digest = hashlib.sha256()
    for k in sorted(state):
        digest.update(k.encode())
        digest.update(state[k].float().numpy().tobytes())
    version = f"{path.stem}-{digest.hexdigest()[:8]}"
    meta = {**metadata, "version": version, "net": net.cfg.model_dump(mode="json")}
    blob = {"state_dict": state, "metadata_json": json.dumps(meta, sort_keys=True)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    json_path = path.with_suffix(".json")
    json_tmp = json_path.with_suffix(".json.tmp")
    json_tmp.write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    json_tmp.replace(json_path)
    return version


def widen_to(net: EfficientDCP, state: dict[str, torch.Tensor], cfg: NetConfig) -> EfficientDCP:
    """Load `state` (a network on xyz alone, otherwise `net.cfg`) into `net`, which also reads shape channels.

    The first EdgeConv's new input columns start at zero, so the widened network predicts exactly what `state`
    did until a fine-tune teaches it to read them."""
    if cfg != net.cfg.model_copy(update={"shape_radii": ()}):
        raise ValueError(f"cannot widen a network {cfg} to {net.cfg}: only shape channels may be added")
    key, F = "embed.edge.0.0.weight", net.cfg.shape_channels
    old = state[key]
    new = torch.zeros(old.shape[0], 2 * (3 + F), *old.shape[2:], dtype=old.dtype)
    new[:, :3], new[:, 3 + F : 6 + F] = old[:, :3], old[:, 3:6]  # edge_features' (x_j - x_i, x_i) xyz columns
    net.load_state_dict({**state, key: new})
    return net


def load_coarse_model(path: str | Path | None = None) -> CoarseModel:
    """Load a coarse model (path None = the shipped weights); a missing or corrupt file raises naming it."""
    path = Path(path) if path is not None else shipped_weights_path()
    if not path.is_file():
        raise FileNotFoundError(f"{path}: coarse model weights not found")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
        meta = json.loads(blob["metadata_json"])
        net = EfficientDCP(NetConfig(**meta["net"]))
        net.load_state_dict({k: v.float() for k, v in blob["state_dict"].items()})
    except Exception as exc:  # torch/pickle/json/key errors all mean the same thing to the caller
        raise ValueError(f"{path}: not a valid coarse model weights file ({type(exc).__name__}: {exc})") from exc
    return CoarseModel(net, meta.get("version", path.stem), meta)
