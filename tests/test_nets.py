"""Tiny configs of the sparse autoencoders: shapes, latents at 1/4, losses fall (CPU)."""

import numpy as np
import pytest
import torch

import meshes
from triflow.model import weights
from triflow.training.data import prepare_sample
from triflow.model.nets import NVFVAE, SDFAutoencoder
from triflow.model.sparse import SparseVoxels


def _batch(R=32):
    V, F = meshes.torus()
    s = prepare_sample(V, F, R)
    c = torch.from_numpy(s["coords"].astype(np.int64))
    coords = torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1)
    sdf = torch.from_numpy(s["sdf"].astype(np.float32))
    nvf = torch.from_numpy(s["nvf"].astype(np.float32))
    return coords, sdf, nvf, R


def test_sdf_autoencoder_learns_and_reaches_a_quarter_resolution_latent(tmp_path):
    torch.manual_seed(0)
    coords, sdf, nvf, R = _batch()
    x = SparseVoxels.create(coords, sdf[:, None] / 1.75, R)
    ae = SDFAutoencoder(widths=(8, 16, 16), latent_channels=4)
    y, z = ae(x)
    assert y.feats.shape == (len(coords), 1) and z.resolution == R // 4
    assert len(z.coords) < len(coords) / 8
    opt = torch.optim.Adam(ae.parameters(), lr=3e-3)
    first = ae.loss(x).item()
    for _ in range(40):
        loss = ae.loss(x)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.5 * first
    weights.save(ae, str(tmp_path), "sdf_ae", {"widths": [8, 16, 16], "latent_channels": 4})
    back, _ = weights.load(str(tmp_path), "sdf_ae")
    torch.testing.assert_close(back(x)[0].feats, ae.eval()(x)[0].feats)


@pytest.mark.parametrize("geometry", [False, True])
def test_nvf_vae_reconstruction_falls(geometry):
    torch.manual_seed(0)
    coords, sdf, nvf, R = _batch()
    x = SparseVoxels.create(coords, NVFVAE.features(nvf, sdf), R)
    vae = NVFVAE(widths=(8, 16, 16), latent_channels=4, geometry=geometry)
    g = torch.Generator().manual_seed(0)
    opt = torch.optim.Adam(vae.parameters(), lr=3e-3)
    _, rec0 = vae.loss(x, g)
    for _ in range(40):
        loss, rec = vae.loss(x, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert rec.item() < 0.8 * rec0.item()
    mean, logvar, h, pyr = vae.encode(x)
    d, s = vae.decode(h.with_feats(mean), pyr, x.feats[:, 4])
    assert torch.allclose(d.norm(dim=1), torch.ones(len(d)), atol=1e-4) and (s >= 0).all()


def test_geometry_decoder_reads_the_sdf_and_needs_it():
    torch.manual_seed(0)
    coords, sdf, nvf, R = _batch()
    x = SparseVoxels.create(coords, NVFVAE.features(nvf, sdf), R)
    plain, geo = NVFVAE(widths=(8, 16, 16), latent_channels=4), NVFVAE(widths=(8, 16, 16), latent_channels=4,
                                                                         geometry=True)
    assert sum(p.numel() for p in geo.parameters()) > sum(p.numel() for p in plain.parameters())
    _, _, h, pyr = geo.encode(x)
    z = h.with_feats(torch.zeros(len(h.coords), 4))
    d1, _ = geo.decode(z, pyr, x.feats[:, 4])
    d2, _ = geo.decode(z, pyr, -x.feats[:, 4])         # inside and outside swapped
    assert (d1 - d2).abs().max() > 1e-3
    d3, _ = plain.decode(z, pyr, -x.feats[:, 4])       # the plain decoder ignores it
    torch.testing.assert_close(d3, plain.decode(z, pyr)[0])
    with pytest.raises(ValueError, match="decodes with the band's SDF; pass sdf"):
        geo.decode(z, pyr)
