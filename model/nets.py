"""The two sparse autoencoders of TriFlow (paper §3.2), built by name from a config.

Data form: a :class:`~.sparse.SparseVoxels` band at the model resolution ``R`` in;
latents are SparseVoxels at ``R / 2**levels`` (``levels = 2`` → 1/4) with
``latent_channels`` features. The decoders up-sample onto the *known* fine band (the
coordinate pyramid of the input), so they never invent voxels.

* :class:`SDFAutoencoder`: features ``sdf / half_width`` (1 channel) → latent → sdf; L1.
* :class:`NVFVAE`: features ``(d, s)`` — unit direction and ``s = sqrt(|t|)`` — plus
  the SDF as geometry → Gaussian latent (mean, log-variance) → ``(d̂, ŝ)``; loss
  ``L1(d) + L1(s) + λ_KL·KL`` with λ_KL = 1e-3. With ``geometry=True`` the decoder
  also sees the band's SDF (``sdf (N,)`` in voxels, on the fine rows): a small
  encoder of it adds skip features at every level (a U-Net), so the free geometry —
  the closest-point vector, normals, curvature — need not pass through the latent,
  which is left with where the artist put the vertices. ``latent_drop`` (training only):
  the share of batch items whose latent is replaced by zeros, so that the decoder also
  learns the field the geometry alone gives (its conditional mean) and a latent that
  carries nothing (``z = 0``) decodes to that instead of noise.
"""

from __future__ import annotations

import torch
from torch import nn

from .sparse import SparseConv3d, SparseVoxels, downsample, neighbour_map, upsample
from .weights import register

SDF_SCALE = 1.75   # SDF features are sdf / SDF_SCALE (the band half-width at 64–256³)


class ResBlock(nn.Module):
    """x + conv(SiLU(norm(conv(SiLU(norm(x)))))) on the active voxels."""

    def __init__(self, c: int):
        super().__init__()
        self.n1, self.n2 = nn.LayerNorm(c), nn.LayerNorm(c)
        self.c1, self.c2 = SparseConv3d(c, c), SparseConv3d(c, c)

    def forward(self, x: SparseVoxels, nmap) -> SparseVoxels:
        h = self.c1(x.with_feats(nn.functional.silu(self.n1(x.feats))), nmap)
        h = self.c2(h.with_feats(nn.functional.silu(self.n2(h.feats))), nmap)
        return x.with_feats(x.feats + h.feats)


def pyramid(x: SparseVoxels, levels: int):
    """Coordinates and neighbour maps of ``x`` and its ``levels`` stride-2 parents, plus
    the child→parent index of each level."""
    out = [(x, neighbour_map(x), None)]
    cur = x
    for _ in range(levels):
        coarse, parent = downsample(cur.with_feats(cur.feats[:, :1]))
        out.append((coarse, neighbour_map(coarse), parent))
        cur = coarse
    return out


class _Encoder(nn.Module):
    def __init__(self, c_in, widths, c_out):
        super().__init__()
        self.inp = nn.Linear(c_in, widths[0])
        self.blocks = nn.ModuleList([ResBlock(w) for w in widths])
        self.down = nn.ModuleList([nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.out = nn.Linear(widths[-1], c_out)

    def forward(self, x: SparseVoxels, pyr):
        h = x.with_feats(self.inp(x.feats))
        for lvl, block in enumerate(self.blocks):
            h = block(h, pyr[lvl][1])
            if lvl < len(self.down):
                coarse, parent = downsample(h)
                h = coarse.with_feats(self.down[lvl](coarse.feats))
        return h.with_feats(self.out(h.feats))


class _Decoder(nn.Module):
    def __init__(self, c_lat, widths, c_out):
        super().__init__()
        widths = list(widths)[::-1]                        # coarse → fine
        self.inp = nn.Linear(c_lat, widths[0])
        self.blocks = nn.ModuleList([ResBlock(w) for w in widths])
        self.up = nn.ModuleList([nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:])])
        self.out = nn.Linear(widths[-1], c_out)

    def forward(self, z: SparseVoxels, pyr, skips=None):
        h = z.with_feats(self.inp(z.feats))
        levels = len(pyr) - 1
        for j, block in enumerate(self.blocks):
            lvl = levels - j
            if skips is not None:
                h = h.with_feats(h.feats + skips[lvl])
            h = block(h, pyr[lvl][1])
            if j < len(self.up):
                fine = pyr[lvl - 1][0]
                h = upsample(h, fine.coords, fine.resolution)
                h = h.with_feats(self.up[j](h.feats))
        return h.with_feats(self.out(h.feats))


class _Skips(nn.Module):
    """Per-level features ``[(N_l, widths[l])]`` of a 1-channel fine signal, on the
    rows of each pyramid level (the geometry path of :class:`NVFVAE`)."""

    def __init__(self, widths):
        super().__init__()
        self.inp = nn.Linear(1, widths[0])
        self.blocks = nn.ModuleList([ResBlock(w) for w in widths])
        self.down = nn.ModuleList([nn.Linear(a, b) for a, b in zip(widths[:-1], widths[1:])])

    def forward(self, x: SparseVoxels, pyr):
        h, out = x.with_feats(self.inp(x.feats)), []
        for lvl, block in enumerate(self.blocks):
            h = block(h, pyr[lvl][1])
            out.append(h.feats)
            if lvl < len(self.down):
                coarse, _ = downsample(h)
                h = coarse.with_feats(self.down[lvl](coarse.feats))
        return out


@register
class SDFAutoencoder(nn.Module):
    def __init__(self, widths=(16, 32, 48), latent_channels: int = 8):
        super().__init__()
        self.levels = len(widths) - 1
        self.enc = _Encoder(1, widths, latent_channels)
        self.dec = _Decoder(latent_channels, widths, 1)

    def encode(self, x: SparseVoxels, pyr=None):
        pyr = pyr or pyramid(x, self.levels)
        return self.enc(x, pyr), pyr

    def forward(self, x: SparseVoxels):
        z, pyr = self.encode(x)
        return self.dec(z, pyr), z

    def loss(self, x: SparseVoxels, mask: torch.Tensor | None = None):
        """L1 of the reconstruction, over the rows ``mask (N,) bool`` (a crop's core) or all."""
        y, _ = self(x)
        err = (y.feats - x.feats).abs()
        return err.mean() if mask is None else err[mask].mean()


@register
class NVFVAE(nn.Module):
    def __init__(self, widths=(16, 32, 48), latent_channels: int = 8, kl_weight: float = 1e-3,
                 geometry: bool = False, latent_drop: float = 0.0):
        super().__init__()
        if latent_drop and not geometry:
            raise ValueError("latent_drop needs geometry=True: without the SDF a dropped latent decodes to nothing")
        self.levels = len(widths) - 1
        self.kl_weight, self.latent_drop = kl_weight, float(latent_drop)
        self.enc = _Encoder(5, widths, 2 * latent_channels)    # (d, s, sdf) → (mean, logvar)
        self.dec = _Decoder(latent_channels, widths, 4)        # → (d, s)
        self.geo = _Skips(widths) if geometry else None

    @staticmethod
    def features(nvf: torch.Tensor, sdf: torch.Tensor) -> torch.Tensor:
        """``(N,5)`` encoder input from vectors ``nvf (N,3)`` and ``sdf (N,)`` (voxel units)."""
        n = nvf.norm(dim=1, keepdim=True)
        d = nvf / n.clamp_min(1e-6)
        return torch.cat([d, n.sqrt(), sdf[:, None]], 1)

    def encode(self, x: SparseVoxels, pyr=None):
        pyr = pyr or pyramid(x, self.levels)
        h = self.enc(x, pyr)
        mean, logvar = h.feats.chunk(2, dim=1)
        return mean, logvar.clamp(-20, 10), h, pyr

    def decode(self, z: SparseVoxels, pyr, sdf: torch.Tensor | None = None):
        """``(d̂ (N,3), ŝ (N,))`` on the fine rows ``pyr[0]``; ``sdf (N,)`` (voxels, same
        rows) is required when the decoder sees the geometry."""
        skips = None
        if self.geo is not None:
            if sdf is None:
                raise ValueError("this NVF VAE decodes with the band's SDF; pass sdf")
            fine = pyr[0][0]
            skips = self.geo(fine.with_feats(sdf.to(z.feats)[:, None] / SDF_SCALE), pyr)
        y = self.dec(z, pyr, skips).feats
        d = y[:, :3] / y[:, :3].norm(dim=1, keepdim=True).clamp_min(1e-6)
        return d, nn.functional.softplus(y[:, 3])

    def loss(self, x: SparseVoxels, generator: torch.Generator, mask: torch.Tensor | None = None):
        """``(loss, reconstruction)``: L1 of direction and ``s`` over the rows ``mask (N,)
        bool`` (a crop's core) or all, plus the KL term over every latent row."""
        mean, logvar, h, pyr = self.encode(x)
        eps = torch.randn(mean.shape, generator=generator, device=generator.device).to(mean)
        z = mean + (0.5 * logvar).exp() * eps
        if self.latent_drop > 0:
            b = h.coords[:, 0]
            keep = torch.rand(int(b.max()) + 1, generator=generator, device=generator.device).to(z.device)
            z = z * (keep >= self.latent_drop).to(z)[b][:, None]
        d, s = self.decode(h.with_feats(z), pyr, x.feats[:, 4])
        kl = 0.5 * (mean ** 2 + logvar.exp() - 1.0 - logvar).sum(1).mean()
        if mask is not None:
            d, s, x = d[mask], s[mask], x.with_feats(x.feats[mask])
        rec = (d - x.feats[:, :3]).abs().mean() + (s - x.feats[:, 3]).abs().mean()
        return rec + self.kl_weight * kl, rec
