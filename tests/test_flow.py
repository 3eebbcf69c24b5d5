"""The flow path and Euler sampler (torch, CPU)."""

import torch

from triflow.model import flow


def test_oracle_velocity_sampler_recovers_the_data_point():
    # for a data distribution that is a single point z*, the exact velocity field is
    # (z − z*)/i (straight lines to noise), and Euler is exact on straight lines
    zstar = torch.tensor([[1.5, -2.0, 0.25]])

    def v(z, i):
        return (z - zstar) / i[:, None]

    g = torch.Generator().manual_seed(0)
    z = flow.sample(v, (1, 3), steps=7, generator=g)
    torch.testing.assert_close(z, zstar)


def test_sampler_is_deterministic_per_seed():
    lin = torch.nn.Linear(3, 3)

    def v(z, i):
        return lin(z) * i[:, None]

    a = flow.sample(v, (4, 3), 10, torch.Generator().manual_seed(3))
    b = flow.sample(v, (4, 3), 10, torch.Generator().manual_seed(3))
    c = flow.sample(v, (4, 3), 10, torch.Generator().manual_seed(4))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_path_and_target_agree():
    g = torch.Generator().manual_seed(1)
    z0 = torch.randn(5, 4, generator=g)
    zi, i, vel = flow.training_pair(z0, g)
    eps = z0 + vel
    torch.testing.assert_close(zi, flow.interpolate(z0, eps, i))
    assert ((i > 0) & (i < 1)).all()
    h = 1e-3
    num = (flow.interpolate(z0, eps, i + h) - flow.interpolate(z0, eps, i)) / h
    torch.testing.assert_close(num, vel, rtol=1e-2, atol=1e-2)


def test_a_tiny_model_learns_a_shifted_gaussian():
    g = torch.Generator().manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 64), torch.nn.SiLU(), torch.nn.Linear(64, 64),
                              torch.nn.SiLU(), torch.nn.Linear(64, 2))
    opt = torch.optim.Adam(net.parameters(), lr=3e-3)
    mu = torch.tensor([2.0, -1.0])
    losses = []
    for step in range(800):
        z0 = mu + 0.1 * torch.randn(256, 2, generator=g)
        zi, i, vel = flow.training_pair(z0, g)
        loss = (net(torch.cat([zi, i[:, None]], 1)) - vel).abs().mean()   # L1, as the paper
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert sum(losses[-50:]) / 50 < 0.8 * sum(losses[:50]) / 50
    z = flow.sample(lambda z, i: net(torch.cat([z, i[:, None]], 1)), (512, 2), 25,
                    torch.Generator().manual_seed(5))
    assert torch.linalg.norm(z.mean(0) - mu) < 0.3
    assert z.std(0).max() < 0.5
