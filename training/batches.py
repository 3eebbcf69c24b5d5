"""Batches of prepared samples and crops as the networks take them, and their latents.

Data form: prepared samples (:mod:`.data`: ``coords (k,3) int16``, ``sdf (k,)``, ``nvf
(k,3)``, labels) or crops (:func:`.crops.crop`, with ``core (k,) bool``) in; sparse
batches out — :class:`~..model.sparse.SparseVoxels` of SDF features and of NVF-VAE
features on the same sorted voxels (a batch column first), the labels, and for crops the
core mask — and :func:`encode_latents`, the frozen encoders' latents of a batch. Shared by
the trainer (:mod:`.train`), the latent files (:mod:`.latents`) and the evaluation.
"""

from __future__ import annotations

import numpy as np
import torch

from ..model import nets
from ..model.sparse import SparseVoxels
from .data import augment

SDF_SCALE = nets.SDF_SCALE   # SDF features are sdf / SDF_SCALE (the band half-width at 64–256³)


def sdf_features(sdf: torch.Tensor) -> torch.Tensor:
    return (sdf / SDF_SCALE)[:, None]


def _stacked(samples, extra: str | None = None):
    """Coordinates ``(N,4)`` (a batch column first), SDF ``(N,)`` and NVF ``(N,3)`` of
    ``samples`` one after another, and their per-voxel ``extra`` key (or ``None``)."""
    coords, sdfs, nvfs, more = [], [], [], []
    for b, s in enumerate(samples):
        c = torch.from_numpy(s["coords"].astype(np.int64))
        coords.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.long), c], 1))
        sdfs.append(torch.from_numpy(s["sdf"].astype(np.float32)))
        nvfs.append(torch.from_numpy(s["nvf"].astype(np.float32)))
        if extra is not None:
            more.append(torch.from_numpy(s[extra].astype(np.float32)))
    return torch.cat(coords), torch.cat(sdfs), torch.cat(nvfs), torch.cat(more) if extra else None


def batch(samples, indices, model_name: str, resolution: int, rng: np.random.Generator | None = None,
          augment_p: float = 0.0) -> tuple[SparseVoxels, SparseVoxels | None, dict]:
    """The sparse batch of ``samples[indices]``: SDF features, NVF-VAE features (or
    ``None``) on the same sorted voxels, and labels ``faces``/``quad (B,)``."""
    drawn = [samples[i] for i in indices]
    if rng is not None and augment_p > 0:
        drawn = [augment(s, rng) if rng.random() < augment_p else s for s in drawn]
    coords, sdf, nvf, _ = _stacked(drawn)
    x_sdf = SparseVoxels.create(coords, sdf_features(sdf), resolution)
    x_nvf = None
    if model_name != "SDFAutoencoder":
        x_nvf = SparseVoxels.create(coords, nets.NVFVAE.features(nvf, sdf), resolution)
    labels = {"faces": torch.tensor([float(s["faces"]) for s in drawn]),
              "quad": torch.tensor([float(s["quad_ratio"]) for s in drawn])}
    return x_sdf, x_nvf, labels


def crop_batch(crops, model_name: str, resolution: int):
    """The sparse batch of ``crops`` (:func:`.crops.crop`: global coordinates): as
    :func:`batch`, plus the core mask ``(N,) bool`` on the same sorted rows."""
    coords, sdf, nvf, core = _stacked(crops, "core")
    feats = nets.NVFVAE.features(nvf, sdf) if model_name != "SDFAutoencoder" else sdf_features(sdf)
    x = SparseVoxels.create(coords, torch.cat([feats, core[:, None]], 1), resolution)   # rows sorted alike
    mask = x.feats[:, -1] > 0.5
    x = x.with_feats(x.feats[:, :-1])
    if model_name == "SDFAutoencoder":
        return x, None, mask
    return x.with_feats(sdf_features(x.feats[:, 4])), x, mask


@torch.no_grad()
def encode_latents(sdf_ae, vae, x_sdf: SparseVoxels, x_nvf: SparseVoxels):
    """``(z, c)``: the NVF VAE's posterior mean as SparseVoxels on the latent grid and
    the SDF autoencoder's latent features on the same rows."""
    c, _ = sdf_ae.encode(x_sdf)
    mean, _, h, _ = vae.encode(x_nvf)
    return h.with_feats(mean), c.feats


def to_device(x: SparseVoxels | None, device) -> SparseVoxels | None:
    return None if x is None else SparseVoxels(x.coords.to(device), x.feats.to(device), x.resolution)
