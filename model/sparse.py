"""Sparse voxel tensors in plain PyTorch (CPU, CUDA and MPS alike).

Data form: a :class:`SparseVoxels` holds ``coords (N,4) int64`` rows ``(batch, x, y, z)``
on a grid of resolution ``R`` and ``feats (N,C) float``; rows are kept sorted by their
linear key ``((b·R + x)·R + y)·R + z`` so neighbour look-ups are binary searches.

Operations: neighbour maps (``torch.searchsorted``), a 3×3×3 sparse convolution as a
sum of gathered matrix products, stride-2 down-sampling (mean of children) and
up-sampling onto *known* fine coordinates (only children that exist in the fine band
are kept, as the NVF lives on the input's own band), and windowed attention through
``scaled_dot_product_attention``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as Fn
from torch import nn

from .runtime import group_windows


@dataclass
class SparseVoxels:
    coords: torch.Tensor   # (N,4) int64, sorted by key
    feats: torch.Tensor    # (N,C)
    resolution: int

    @classmethod
    def create(cls, coords: torch.Tensor, feats: torch.Tensor, resolution: int) -> "SparseVoxels":
        """Sort rows by key; ``coords (N,4)`` must be unique and inside the grid."""
        coords = coords.long()
        if coords.ndim != 2 or coords.shape[1] != 4 or feats.shape[0] != coords.shape[0]:
            raise ValueError(f"coords must be (N,4) and feats (N,C), got {tuple(coords.shape)} "
                             f"and {tuple(feats.shape)}")
        if len(coords) and (coords[:, 1:].min() < 0 or coords[:, 1:].max() >= resolution):
            raise ValueError(f"coordinates must lie in [0, {resolution})")
        k = keys(coords, resolution)
        order = torch.argsort(k)
        k = k[order]
        if len(k) > 1 and bool((k[1:] == k[:-1]).any()):
            raise ValueError("coordinates must be unique")
        return cls(coords[order], feats[order], resolution)

    def with_feats(self, feats: torch.Tensor) -> "SparseVoxels":
        return SparseVoxels(self.coords, feats, self.resolution)

    def keys(self) -> torch.Tensor:
        return keys(self.coords, self.resolution)


def keys(coords: torch.Tensor, R: int) -> torch.Tensor:
    """Linear keys ``(N,) int64`` of ``coords (N,4)``."""
    c = coords.long()
    return ((c[:, 0] * R + c[:, 1]) * R + c[:, 2]) * R + c[:, 3]


def lookup(sorted_keys: torch.Tensor, query: torch.Tensor) -> torch.Tensor:
    """Row of each ``query`` key in ``sorted_keys``, or −1 where it is absent."""
    if len(sorted_keys) == 0:
        return torch.full_like(query, -1)
    pos = torch.searchsorted(sorted_keys, query).clamp_max(len(sorted_keys) - 1)
    return torch.where(sorted_keys[pos] == query, pos, torch.full_like(pos, -1))


_OFFSETS = torch.tensor([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1)
                         for dz in (-1, 0, 1)], dtype=torch.long)


def neighbour_map(x: SparseVoxels) -> torch.Tensor:
    """``(27, N) int64``: for each 3×3×3 offset (x-major, as in ``conv3d`` weights) the
    row of the neighbour of every voxel, −1 where there is none."""
    off = _OFFSETS.to(x.coords.device)
    sk = x.keys()
    R = x.resolution
    out = []
    for o in off:
        c = x.coords.clone()
        c[:, 1:] += o
        inside = ((c[:, 1:] >= 0) & (c[:, 1:] < R)).all(dim=1)
        q = keys(c.clamp(0, R - 1), R)
        idx = lookup(sk, q)
        out.append(torch.where(inside, idx, torch.full_like(idx, -1)))
    return torch.stack(out)


def gradient(values: torch.Tensor, nmap: torch.Tensor) -> torch.Tensor:
    """``(N,3)`` finite-difference gradient of ``values (N,)`` on the voxels of ``nmap``
    (:func:`neighbour_map`): central differences where both axis neighbours exist,
    one-sided where one does, 0 where neither."""
    pad = torch.cat([values, values.new_zeros(1)])
    out = []
    for plus, minus in ((22, 4), (16, 10), (14, 12)):      # ±x, ±y, ±z in the x-major order
        hp, hm = nmap[plus] >= 0, nmap[minus] >= 0
        vp, vm = pad[nmap[plus]], pad[nmap[minus]]
        g = torch.where(hp & hm, 0.5 * (vp - vm), torch.where(hp, vp - values, torch.where(hm, values - vm, 0.0)))
        out.append(g)
    return torch.stack(out, 1)


class SparseConv3d(nn.Module):
    """3×3×3 convolution evaluated at the active voxels only ("submanifold").

    ``weight (27, C_in, C_out)``: offset ``k`` of :func:`neighbour_map` pairs with
    ``conv3d`` weight ``[:, :, dx+1, dy+1, dz+1]``."""

    def __init__(self, c_in: int, c_out: int, bias: bool = True):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(27, c_in, c_out))
        nn.init.kaiming_uniform_(self.weight.view(27 * c_in, c_out).T, a=5 ** 0.5)
        self.bias = nn.Parameter(torch.zeros(c_out)) if bias else None

    def forward(self, x: SparseVoxels, nmap: torch.Tensor | None = None) -> SparseVoxels:
        if nmap is None:
            nmap = neighbour_map(x)
        f = x.feats
        pad = torch.cat([f, f.new_zeros(1, f.shape[1])])     # row −1 → zeros
        # one gather of all 27 neighbours and one GEMM (implicit-GEMM convolution)
        cols = pad[nmap.T.reshape(-1)].view(f.shape[0], 27 * f.shape[1])
        out = cols @ self.weight.view(27 * f.shape[1], self.weight.shape[2])
        if self.bias is not None:
            out = out + self.bias
        return x.with_feats(out)


def downsample(x: SparseVoxels) -> tuple[SparseVoxels, torch.Tensor]:
    """Stride-2 parents: ``coarse`` (features = mean of children, grid ``R//2``) and
    ``parent (N,) int64``, the coarse row of each fine voxel."""
    R2 = (x.resolution + 1) // 2
    pc = x.coords.clone()
    pc[:, 1:] //= 2
    pk = keys(pc, R2)
    uk, parent = torch.unique(pk, sorted=True, return_inverse=True)
    n = len(uk)
    summed = x.feats.new_zeros(n, x.feats.shape[1]).index_add_(0, parent, x.feats)
    count = x.feats.new_zeros(n).index_add_(0, parent, x.feats.new_ones(len(parent)))
    coarse_coords = torch.stack([uk // R2 ** 3, (uk // R2 ** 2) % R2, (uk // R2) % R2, uk % R2], 1)
    return SparseVoxels(coarse_coords, summed / count[:, None], R2), parent


def upsample(coarse: SparseVoxels, fine_coords: torch.Tensor, fine_resolution: int) -> SparseVoxels:
    """Features of the known fine voxels ``fine_coords (M,4)`` (sorted by key) taken from
    their parents; fine voxels without a coarse parent get zeros."""
    pc = fine_coords.clone()
    pc[:, 1:] //= 2
    idx = lookup(coarse.keys(), keys(pc, coarse.resolution))
    pad = torch.cat([coarse.feats, coarse.feats.new_zeros(1, coarse.feats.shape[1])])
    return SparseVoxels(fine_coords, pad[idx], fine_resolution)


class WindowAttention(nn.Module):
    """Multi-head self-attention within non-overlapping cubic windows of ``window``
    voxels (per batch item), via ``scaled_dot_product_attention`` on padded windows;
    ``shift`` offsets the window grid (Swin-style) so information crosses windows."""

    def __init__(self, channels: int, heads: int, window: int, shift: int = 0):
        super().__init__()
        if channels % heads:
            raise ValueError(f"channels ({channels}) must be divisible by heads ({heads})")
        self.heads, self.window, self.shift = heads, window, shift
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, x: SparseVoxels) -> SparseVoxels:
        """Windows numbered from the fullest down and attended a run of similar fullness at
        a time, as the numpy runtime does (:func:`.runtime.group_windows`)."""
        N, C = x.feats.shape
        w = self.window
        c = x.coords.clone()
        c[:, 1:] = (c[:, 1:] + self.shift) // w
        Rw = (x.resolution + self.shift) // w + 1
        wid = torch.unique(keys(c, Rw), return_inverse=True)[1]
        order, ws, slot, start, chunks = group_windows(wid.cpu().numpy())
        order, ws, slot = (torch.as_tensor(a, device=wid.device) for a in (order, ws, slot))
        h, d = self.heads, C // self.heads
        qkv = self.qkv(x.feats[order]).view(N, 3, h, d)
        parts = []
        for a, b, L in chunks:
            r0, r1 = int(start[a]), int(start[b])
            cw, cs = ws[r0:r1] - a, slot[r0:r1]
            padded = qkv.new_zeros(b - a, L, 3, h, d)
            padded[cw, cs] = qkv[r0:r1]
            mask = torch.zeros(b - a, L, dtype=torch.bool, device=ws.device)
            mask[cw, cs] = True
            q, k, v = (padded[:, :, i].transpose(1, 2) for i in range(3))   # (windows, h, L, d)
            att = Fn.scaled_dot_product_attention(q, k, v, attn_mask=mask[:, None, None, :])
            parts.append(att.transpose(1, 2).reshape(b - a, L, C)[cw, cs])
        out = torch.cat(parts) if parts else x.feats.new_zeros(0, C)
        res = torch.empty_like(out)
        res[order] = out
        return x.with_feats(self.proj(res))
