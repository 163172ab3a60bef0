"""Point-cloud branch of the real-robot config (App. D.2): 512 points sampled from the head
pointmap, encoded by a PointNet.

    f = Linear(max_i MLP(p_i)),   p_i ∈ ℝ³, i = 1..N,

a shared per-point MLP (Linear → LayerNorm → ReLU) and a max over points: the feature is
invariant to the order of the points. Sampling (`sample_points`) draws N points without
replacement per cloud during training and takes N evenly strided points at inference (a fixed,
reproducible subset). Non-finite points (holes in a pointmap) are dropped before sampling by
giving them the lowest priority; a cloud with fewer than N finite points is an error.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


def sample_points(points: torch.Tensor, n: int, random: bool, generator: torch.Generator | None = None) -> torch.Tensor:
    """(M, P, 3) clouds → (M, n, 3) finite points."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"point clouds must be (M, P, 3), got {tuple(points.shape)}")
    m, p, _ = points.shape
    finite = torch.isfinite(points).all(dim=-1)  # (M, P)
    n_finite = finite.sum(dim=-1)
    if bool((n_finite < n).any()):
        raise ValueError(f"a point cloud has only {int(n_finite.min())} finite points, {n} are needed")
    if random:
        score = torch.rand(m, p, generator=generator, device="cpu").to(points.device)
    else:
        # evenly strided ranks among the finite points: score = position in cloud order
        score = -torch.arange(p, device=points.device, dtype=torch.float32).expand(m, p)
    score = torch.where(finite, score, torch.full_like(score, -float("inf")))
    if random:
        idx = score.topk(n, dim=-1).indices
    else:
        order = score.argsort(dim=-1, descending=True)  # finite points first, in cloud order
        stride = (n_finite.to(torch.float32) / n)[:, None]
        pick = (torch.arange(n, device=points.device, dtype=torch.float32)[None] * stride).long()
        idx = order.gather(1, pick)
    return points.gather(1, idx[..., None].expand(m, n, 3))


class PointNetEncoder(nn.Module):
    """(M, N, 3) → (M, feature_dim), permutation invariant."""

    def __init__(self, feature_dim: int = 128, hidden: Sequence[int] = (64, 128, 256)) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        width = 3
        for h in hidden:
            layers += [nn.Linear(width, h), nn.LayerNorm(h), nn.ReLU()]
            width = h
        self.mlp = nn.Sequential(*layers)
        self.proj = nn.Linear(width, feature_dim)
        self.feature_dim = feature_dim

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"PointNetEncoder expects (M, N, 3), got {tuple(points.shape)}")
        return self.proj(self.mlp(points).amax(dim=1))
