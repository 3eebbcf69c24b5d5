"""The latent flow model: a TRELLIS-style transformer over the sparse latent (paper §3.2).

Data form: the noisy NVF latent ``z (N,C)`` and the SDF latent ``c (N,C_sdf)`` on the
same latent voxels (a :class:`~.sparse.SparseVoxels` gives their coordinates), times
``i (B,)``, target face counts ``faces (B,)`` (embedded as ``log(faces)``) and quad
ratios ``quad (B,)``. The flow runs on latents normalised per channel
(``latent_mean``/``latent_std``, measured by the trainer and kept in the args). Out: the
velocity ``(N,C)``. Every block is shifted-window
self-attention plus an MLP, both modulated (AdaLN: scale, shift, gate) by the sum of
the time, face-count and quad-ratio embeddings of each voxel's batch item.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .sparse import SparseVoxels, WindowAttention
from .weights import register


def fourier(x: torch.Tensor, dim: int, max_period: float = 1e4) -> torch.Tensor:
    """Sinusoidal embedding ``(B, dim)`` of scalars ``x (B,)``."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=x.device) / half)
    a = x[:, None].float() * freqs[None]
    return torch.cat([a.cos(), a.sin()], 1)


class _Block(nn.Module):
    def __init__(self, c, heads, window, shift):
        super().__init__()
        self.n1 = nn.LayerNorm(c, elementwise_affine=False)
        self.n2 = nn.LayerNorm(c, elementwise_affine=False)
        self.att = WindowAttention(c, heads, window, shift)
        self.mlp = nn.Sequential(nn.Linear(c, 4 * c), nn.GELU(), nn.Linear(4 * c, c))
        self.ada = nn.Linear(c, 6 * c)
        nn.init.zeros_(self.ada.weight)
        nn.init.zeros_(self.ada.bias)

    def forward(self, x: SparseVoxels, cond: torch.Tensor) -> SparseVoxels:
        s1, b1, g1, s2, b2, g2 = self.ada(cond).chunk(6, dim=1)
        h = self.n1(x.feats) * (1 + s1) + b1
        h = x.feats + g1 * self.att(x.with_feats(h)).feats
        h2 = self.n2(h) * (1 + s2) + b2
        return x.with_feats(h + g2 * self.mlp(h2))


@register
class LatentFlow(nn.Module):
    def __init__(self, latent_channels: int = 8, sdf_channels: int = 8, width: int = 64,
                 depth: int = 4, heads: int = 4, window: int = 8, latent_mean=None, latent_std=None):
        super().__init__()
        mean = torch.zeros(latent_channels) if latent_mean is None else torch.tensor(latent_mean, dtype=torch.float32)
        std = torch.ones(latent_channels) if latent_std is None else torch.tensor(latent_std, dtype=torch.float32)
        self.register_buffer("latent_mean", mean)
        self.register_buffer("latent_std", std)
        self.inp = nn.Linear(latent_channels + sdf_channels, width)
        self.pos = nn.Linear(3 * 16, width)
        self.t_emb = nn.Sequential(nn.Linear(64, width), nn.SiLU(), nn.Linear(width, width))
        self.f_emb = nn.Sequential(nn.Linear(64, width), nn.SiLU(), nn.Linear(width, width))
        self.q_emb = nn.Sequential(nn.Linear(64, width), nn.SiLU(), nn.Linear(width, width))
        self.blocks = nn.ModuleList([_Block(width, heads, window, (window // 2) * (k % 2))
                                     for k in range(depth)])
        self.norm = nn.LayerNorm(width)
        self.out = nn.Linear(width, latent_channels)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def normalise(self, z: torch.Tensor) -> torch.Tensor:
        """NVF-VAE latent → the unit-scale latent the flow runs on."""
        return (z - self.latent_mean) / self.latent_std

    def denormalise(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.latent_std + self.latent_mean

    def forward(self, z: SparseVoxels, sdf_latent: torch.Tensor, i: torch.Tensor,
                faces: torch.Tensor, quad: torch.Tensor) -> torch.Tensor:
        b = z.coords[:, 0]
        xyz = z.coords[:, 1:].float() / max(z.resolution, 1)
        pos = torch.cat([fourier(xyz[:, k] * 100.0, 16) for k in range(3)], 1)
        h = self.inp(torch.cat([z.feats, sdf_latent], 1)) + self.pos(pos)
        cond = (self.t_emb(fourier(i * 1000.0, 64)) + self.f_emb(fourier(torch.log(faces.float()) * 100.0, 64))
                + self.q_emb(fourier(quad * 1000.0, 64)))[b]
        x = z.with_feats(h)
        for blk in self.blocks:
            x = blk(x, cond)
        return self.out(self.norm(x.feats))
