"""Sparse voxel tensor operations against dense PyTorch references (CPU; CUDA/MPS when present)."""

import pytest
import torch
import torch.nn.functional as Fn

from triflow.model.sparse import (SparseConv3d, SparseVoxels, WindowAttention, downsample,
                                  gradient, neighbour_map, upsample)

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else []) + \
    (["mps"] if torch.backends.mps.is_available() else [])


def _random_voxels(gen, R=8, B=2, n=120, C=5, device="cpu"):
    flat = torch.randperm(B * R ** 3, generator=gen)[:n]
    coords = torch.stack([flat // R ** 3, (flat // R ** 2) % R, (flat // R) % R, flat % R], 1)
    feats = torch.randn(n, C, generator=gen)
    return SparseVoxels.create(coords.to(device), feats.to(device), R)


def _dense(x, B):
    R = x.resolution
    d = x.feats.new_zeros(B, x.feats.shape[1], R, R, R)
    c = x.coords
    d[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = x.feats
    return d


@pytest.mark.parametrize("device", DEVICES)
def test_sparse_conv_equals_dense_conv_at_active_sites(device):
    gen = torch.Generator().manual_seed(0)
    x = _random_voxels(gen, device=device)
    conv = SparseConv3d(5, 7).to(device)
    y = conv(x)
    W = conv.weight.detach().view(3, 3, 3, 5, 7).permute(4, 3, 0, 1, 2)   # (out, in, 3, 3, 3)
    ref = Fn.conv3d(_dense(x, 2), W, conv.bias.detach(), padding=1)
    c = x.coords
    expect = ref[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]
    torch.testing.assert_close(y.feats, expect, rtol=1e-4, atol=1e-5)


def test_neighbour_map_and_errors():
    coords = torch.tensor([[0, 1, 1, 1], [0, 1, 1, 2], [1, 1, 1, 2]])
    x = SparseVoxels.create(coords, torch.zeros(3, 1), 4)
    nm = neighbour_map(x)
    centre = 13                                   # offset (0, 0, 0)
    assert nm[centre].tolist() == [0, 1, 2]
    assert nm[14].tolist() == [1, -1, -1]         # offset (0, 0, +1): batches never mix
    with pytest.raises(ValueError, match="unique"):
        SparseVoxels.create(torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), torch.zeros(2, 1), 4)
    with pytest.raises(ValueError, match="lie in"):
        SparseVoxels.create(torch.tensor([[0, 4, 0, 0]]), torch.zeros(1, 1), 4)


def test_gradient_of_a_sphere_band_points_outwards():
    # a 2-voxel band around a sphere of radius 9 voxels on a 32³ grid: the SDF's
    # finite-difference gradient is the unit radial direction (central differences
    # inside the band, one-sided at its rims), and a lone voxel gets 0
    R, r = 32, 9.0
    g = torch.stack(torch.meshgrid(*[torch.arange(R)] * 3, indexing="ij"), -1).reshape(-1, 3)
    p = g.double() + 0.5 - R / 2
    sdf = p.norm(dim=1) - r
    band = sdf.abs() <= 2.0
    coords = torch.cat([torch.zeros(int(band.sum()), 1, dtype=torch.long), g[band]], 1)
    x = SparseVoxels.create(coords, sdf[band][:, None], R)
    n = gradient(x.feats[:, 0], neighbour_map(x))
    radial = x.coords[:, 1:].double() + 0.5 - R / 2
    radial = radial / radial.norm(dim=1, keepdim=True)
    cos = (n / n.norm(dim=1, keepdim=True) * radial).sum(1)
    assert cos.min() > 0.95 and cos.mean() > 0.995
    assert torch.allclose(n.norm(dim=1), torch.ones(len(n), dtype=n.dtype), atol=0.1)
    one = SparseVoxels.create(torch.tensor([[0, 3, 3, 3]]), torch.ones(1, 1), 8)
    assert gradient(one.feats[:, 0], neighbour_map(one)).tolist() == [[0.0, 0.0, 0.0]]


def test_down_then_up_keeps_only_known_fine_voxels():
    gen = torch.Generator().manual_seed(1)
    x = _random_voxels(gen, R=8, n=200, C=3)
    coarse, parent = downsample(x)
    assert coarse.resolution == 4
    # every coarse voxel is the mean of its children
    for j in range(len(coarse.coords)):
        kids = x.feats[parent == j]
        torch.testing.assert_close(coarse.feats[j], kids.mean(0))
        assert (x.coords[parent == j][:, 1:] // 2 == coarse.coords[j, 1:]).all()
    up = upsample(coarse, x.coords, 8)
    assert torch.equal(up.coords, x.coords)
    torch.testing.assert_close(up.feats, coarse.feats[parent])


def test_window_attention_equals_full_attention_in_one_window():
    gen = torch.Generator().manual_seed(2)
    x = _random_voxels(gen, R=8, B=2, n=60, C=8)
    att = WindowAttention(8, heads=2, window=8)
    y = att(x)
    for b in (0, 1):
        rows = x.coords[:, 0] == b
        f = x.feats[rows]
        q, k, v = att.qkv(f).view(-1, 3, 2, 4).permute(1, 2, 0, 3)
        ref = att.proj(Fn.scaled_dot_product_attention(q, k, v).transpose(0, 1).reshape(-1, 8))
        torch.testing.assert_close(y.feats[rows], ref, rtol=1e-4, atol=1e-5)
    # small windows: each voxel only sees its own window
    small = WindowAttention(8, heads=2, window=2, shift=1)
    z = small(x)
    assert z.feats.shape == x.feats.shape and torch.isfinite(z.feats).all()
