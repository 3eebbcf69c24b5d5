"""The latent flow transformer: conditioning matters, a few steps fit one latent (CPU)."""

import torch

from triflow.model import flow
from triflow.model.flownet import LatentFlow
from triflow.model.sparse import SparseVoxels


def _latent(gen, n=40, R=8, C=4):
    flat = torch.randperm(2 * R ** 3, generator=gen)[:n]
    coords = torch.stack([flat // R ** 3, (flat // R ** 2) % R, (flat // R) % R, flat % R], 1)
    return SparseVoxels.create(coords, torch.randn(n, C, generator=gen), R)


def test_shapes_conditioning_and_fit():
    gen = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    z0 = _latent(gen)
    sdf = torch.randn(len(z0.coords), 4, generator=gen)
    net = LatentFlow(latent_channels=4, sdf_channels=4, width=32, depth=2, heads=2, window=4)
    faces = torch.tensor([500.0, 4000.0])
    quad = torch.tensor([0.9, 0.5])
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    losses = []
    for _ in range(150):
        zi, ib, v = flow.training_pair(z0.feats, gen, batch_index=z0.coords[:, 0])
        assert ib.shape == (2,)
        pred = net(z0.with_feats(zi), sdf, ib, faces, quad)
        loss = (pred - v).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert pred.shape == z0.feats.shape
    assert sum(losses[-20:]) / 20 < 0.8 * sum(losses[:20]) / 20
    a = net(z0, sdf, torch.tensor([0.5, 0.5]), faces, quad)
    b = net(z0, sdf, torch.tensor([0.5, 0.5]), torch.tensor([100.0, 100.0]), quad)
    assert not torch.allclose(a, b)
