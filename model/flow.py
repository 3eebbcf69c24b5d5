"""The flow-matching path, defined once for the trainer and the sampler (paper §3.2).

Data form: latents ``z (..., C) float`` tensors; times ``i (B,) float`` in [0, 1]
(0 = data, 1 = noise). The path is linear, ``z(i) = (1 − i)·z0 + i·ε``, so the target
velocity is ``ε − z0``; training times are drawn logit-normally (mean 0, std 1, as in
TRELLIS/SD3) and the sampler integrates with Euler steps from i = 1 to 0 on the
uniform grid (:func:`integrate`, array-agnostic: the torch sampler here and the numpy
runtime's, :mod:`.generate`, both step with it). Every random draw takes an explicit
generator. Importing this module needs no torch; the training half imports it itself.
"""

from __future__ import annotations

import numpy as np


def interpolate(z0, eps, i):
    """``z(i) = (1 − i)·z0 + i·ε``; ``i`` broadcasts over trailing dimensions."""
    i = i.reshape(i.shape + (1,) * (z0.ndim - i.ndim))
    return (1.0 - i) * z0 + i * eps


def target_velocity(z0, eps):
    """d z(i) / d i = ε − z0."""
    return eps - z0


def sample_times(n: int, generator, device=None):
    """``(n,)`` training times, logit-normal(0, 1) (torch, a ``torch.Generator``)."""
    import torch

    g = torch.randn(n, generator=generator, device=generator.device)
    return torch.sigmoid(g).to(device or generator.device)


def time_grid(steps: int) -> list[float]:
    """``steps + 1`` times from 1 (noise) to 0 (data)."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return [float(t) for t in np.linspace(1.0, 0.0, steps + 1, dtype=np.float32)]


def integrate(velocity, z, steps: int):
    """Euler from ``z`` at i = 1 to i = 0: ``z ← z + (b − a)·velocity(z, a)`` over
    :func:`time_grid`; ``velocity(z, i)`` takes the time as a float. Any array type."""
    ts = time_grid(steps)
    for a, b in zip(ts[:-1], ts[1:]):
        z = z + (b - a) * velocity(z, a)
    return z


def training_pair(z0, generator, batch_index=None):
    """``(z_i, i, v)`` for one training step: noisy latents, their times and the
    target velocity. Without ``batch_index`` each leading row gets its own time; with
    ``batch_index (N,)`` (sparse latents) each batch item does, and ``i`` is per item."""
    import torch

    eps = torch.randn(z0.shape, generator=generator, device=generator.device).to(z0)
    if batch_index is None:
        i = sample_times(z0.shape[0], generator).to(z0)
        return interpolate(z0, eps, i), i, target_velocity(z0, eps)
    i = sample_times(int(batch_index.max()) + 1, generator).to(z0)
    return interpolate(z0, eps, i[batch_index]), i, target_velocity(z0, eps)


def sample(velocity, shape, steps: int, generator, device=None, dtype=None, items: int | None = None,
           temperature: float = 1.0):
    """Euler integration (:func:`integrate`) of ``velocity(z, i) → dz/di`` from noise
    (i = 1) to data (i = 0), in torch with a ``torch.Generator``.

    ``velocity`` is any callable (a model with its conditioning bound); ``shape`` the
    latent shape; ``i`` has one entry per leading row, or ``items`` entries (one per
    batch item of a sparse latent). ``temperature`` scales the starting noise (1: the
    trained path; below 1 trades diversity for samples nearer the conditional mean; 0
    integrates from zero and ignores the generator). Same generator state → same result."""
    import torch

    if not 0.0 <= temperature <= 1.0:
        raise ValueError(f"temperature must be in [0, 1], got {temperature}")
    dtype = dtype or torch.float32
    z = torch.randn(shape, generator=generator, device=generator.device).to(device=device, dtype=dtype)
    n = shape[0] if items is None else items
    with torch.no_grad():
        return integrate(lambda x, a: velocity(x, torch.full((n,), a, device=x.device, dtype=dtype)),
                         z * temperature, steps)
