"""Sampling a nearest-vertex field for a mesh with the trained networks (paper §3.2).

Data form: the input's band :class:`~triflow.extraction.sdf.SparseSDF` at the model
grid in; an :class:`~triflow.extraction.field.NVFGrid` out (target *positions* in that
grid's voxel units, on the same band voxels). The SDF autoencoder encodes the band
into the latent grid, the flow model integrates the NVF latent from noise under the
conditions (face count, quad ratio), and the NVF VAE decodes it onto the *known* band
(``t = d̂·ŝ²``). Same generator seed → same field.

*Views* (test-time symmetry): with ``views = k > 1`` the band is also mirrored in x, in
y and in both (the first ``k`` of :data:`MIRRORS`; z is never mirrored), each mirror is
sampled, its offsets mirrored back, and the ``k`` offset fields are averaged voxel by
voxel — what the networks know from each side of a shape, combined; ``k`` times the
networks' time. The training meshes are y-up, so for them the y mirror is upside down:
what was measured and shipped (README, model card).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from ..errors import TriflowError
from ..extraction.field import NVFGrid
from . import flow, flownet, nets  # noqa: F401  (registers the model classes)
from .sparse import SparseVoxels
from .train import SDF_SCALE, sdf_features
from .weights import load

#: The bundled weights (``sdf_ae``, ``nvf_vae``, ``flow``) ship in the package.
BUNDLED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "weights")
NAMES = ("sdf_ae", "nvf_vae", "flow")
#: Axes mirrored by each view (module doc): none, x, y, x and y.
MIRRORS = ((), (0,), (1,), (0, 1))


def pick_device(name: str = "auto") -> torch.device:
    """``auto`` → CUDA if available, else MPS, else CPU; a named device must exist."""
    name = (name or "auto").lower()
    cuda = torch.cuda.is_available()
    mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    if name == "auto":
        return torch.device("cuda" if cuda else "mps" if mps else "cpu")
    if name not in ("cpu", "cuda", "mps"):
        raise TriflowError(f"device must be auto, cpu, cuda or mps, got {name!r}")
    if (name == "cuda" and not cuda) or (name == "mps" and not mps):
        raise TriflowError(f"device {name!r} is not available in this torch "
                           f"({torch.__version__}); use --device cpu or auto")
    return torch.device(name)


@dataclass
class Models:
    sdf_ae: torch.nn.Module
    nvf_vae: torch.nn.Module
    flow: torch.nn.Module
    resolution: int
    faces_range: tuple[int, int]   # face counts the flow model was trained on (1st–99th pct)
    device: torch.device
    configs: dict
    temperature: float = 1.0       # the flow weights' measured sampling temperature
    steps: int = 25                # ... and sampling steps (what they were trained for)
    views: int = 1                 # ... and mirrored views averaged (module doc)


def load_models(directory: str | None = None, device: str = "auto") -> Models:
    """The three networks from ``directory`` (default: the bundled weights), sha256-checked."""
    directory = directory or BUNDLED
    dev = pick_device(device)
    got = {n: load(directory, n, device=dev) for n in NAMES}
    res = {n: c.get("resolution") for n, (_, c) in got.items()}
    if len(set(res.values())) != 1:
        raise TriflowError(f"the models in {directory} were trained at different resolutions: {res}")
    if got["sdf_ae"][0].levels != got["nvf_vae"][0].levels:
        raise TriflowError(f"the models in {directory} do not share a latent grid")
    fr = got["flow"][1].get("faces_range", [1, 10 ** 9])
    return Models(got["sdf_ae"][0], got["nvf_vae"][0], got["flow"][0], int(res["flow"]),
                  (int(fr[0]), int(fr[1])), dev, {n: c for n, (_, c) in got.items()},
                  float(got["flow"][1].get("temperature", 1.0)), int(got["flow"][1].get("sampling_steps", 25)),
                  check_views(got["flow"][1].get("views", 1)))


def check_views(views) -> int | None:
    """``None`` (the weights' own) or ``views`` as an int in 1…len(MIRRORS), else a
    :class:`TriflowError`."""
    if views is None:
        return None
    if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or not 1 <= views <= len(MIRRORS):
        raise TriflowError(f"views must be an integer from 1 to {len(MIRRORS)}, got {views!r}")
    return int(views)


@torch.no_grad()
def sample_offsets(models: Models, coords: np.ndarray, sdf_values: np.ndarray, faces: int,
                   quad_ratio: float, steps: int | None, generator: torch.Generator,
                   temperature: float | None = None, views: int | None = None) -> np.ndarray:
    """Sampled NVF offsets ``t (n,3) float64`` (voxel units, target − centre) at band
    voxels ``coords (n,3) int`` with signed distances ``sdf_values (n,)`` (voxels, at
    ``models.resolution``), in the order of ``coords``.

    ``generator`` is a CPU ``torch.Generator``: the noise is drawn on the CPU, so one
    seed gives the same field on every device (up to floating-point differences).
    ``steps`` (Euler steps), ``temperature`` (the starting noise's scale,
    :func:`.flow.sample`) and ``views`` (mirrored views averaged, module doc) default,
    as ``None``, to the ones recorded with the flow weights (``models.steps``,
    ``models.temperature``, ``models.views``); each view draws its own noise."""
    R = models.resolution
    views = check_views(views) or models.views
    steps = models.steps if steps is None else int(steps)
    temperature = models.temperature if temperature is None else float(temperature)
    coords = np.asarray(coords, np.int64)
    total = np.zeros((len(coords), 3))
    for axes in MIRRORS[:views]:
        c = coords.copy()
        c[:, list(axes)] = R - 1 - c[:, list(axes)]          # centre p → R − p on those axes
        t = _sample_view(models, c, sdf_values, faces, quad_ratio, steps, generator, temperature)
        t[:, list(axes)] *= -1.0
        total += t
    return total / views


def _sample_view(models, coords, sdf_values, faces, quad_ratio, steps, generator, temperature):
    """:func:`sample_offsets` of one view (``steps``, ``temperature`` given), in the order
    of ``coords``."""
    R, dev = models.resolution, models.device
    c = torch.from_numpy(coords)
    cs = torch.cat([torch.zeros(len(c), 1, dtype=torch.long), c], 1)
    x = SparseVoxels.create(cs, sdf_features(torch.from_numpy(np.asarray(sdf_values, np.float32))), R)
    x = SparseVoxels(x.coords.to(dev), x.feats.to(dev), R)
    lat, pyr = models.sdf_ae.encode(x)
    f = torch.tensor([float(faces)], device=dev)
    q = torch.tensor([float(quad_ratio)], device=dev)

    def velocity(z, i):
        return models.flow(lat.with_feats(z), lat.feats, i, f, q)

    shape = (len(lat.coords), models.flow.latent_mean.shape[0])
    z = flow.sample(velocity, shape, steps, generator, device=dev, items=1, temperature=temperature)
    d, s = models.nvf_vae.decode(lat.with_feats(models.flow.denormalise(z)), pyr, x.feats[:, 0] * SDF_SCALE)
    t = (d * (s ** 2)[:, None]).double().cpu().numpy()
    return reorder(t, x.coords[:, 1:].cpu().numpy(), coords)


def reorder(values: np.ndarray, have: np.ndarray, want: np.ndarray) -> np.ndarray:
    """``values (n,…)`` given at voxels ``have (n,3)``, returned in the order of
    ``want (n,3)`` (the same voxels, e.g. a sparse tensor's sorted order → a band's)."""
    out = np.empty_like(values)
    out[np.lexsort((want[:, 2], want[:, 1], want[:, 0]))] = \
        values[np.lexsort((have[:, 2], have[:, 1], have[:, 0]))]
    return out


def predict_nvf(models: Models, sdf, faces: int, quad_ratio: float, steps: int | None,
                generator: torch.Generator, temperature: float | None = None,
                views: int | None = None) -> NVFGrid:
    """NVF grid for band ``sdf`` (at ``models.resolution``) under the conditions
    (:func:`sample_offsets` at the band's voxels)."""
    R = models.resolution
    if sdf.frame.resolution != R:
        raise TriflowError(f"the band is at {sdf.frame.resolution}³ but the model at {R}³")
    t = sample_offsets(models, sdf.coords, sdf.values, faces, quad_ratio, steps, generator, temperature, views)
    P = np.asarray(sdf.coords, np.float64) + 0.5
    return NVFGrid(np.asarray(sdf.coords, np.int32), P + t, sdf.frame, None)
