"""Sampling a nearest-vertex field for a mesh with the trained networks (paper §3.2).

Data form: the input's band :class:`~triflow.extraction.sdf.SparseSDF` at the model
grid in; an :class:`~triflow.extraction.field.NVFGrid` out (target *positions* in that
grid's voxel units, on the same band voxels). The SDF autoencoder encodes the band
into the latent grid, the flow model integrates the NVF latent from noise under the
conditions (face count, quad ratio), and the NVF VAE decodes it onto the *known* band
(``t = d̂·ŝ²``). Same generator seed → same field.

Two runtimes run the same checkpoints: on the CPU the bundled numpy runtime
(:mod:`.runtime`, what Blender runs: no torch needed), on ``cuda``/``mps`` torch (a torch
the user has; ``torch-cpu`` is torch on the CPU, the reference). The noise is drawn on
the CPU with a ``numpy.random.Generator``, so one seed gives the same field on every
runtime and device (up to floating-point differences). Importing this module imports
neither torch nor the trainer.

*Views* (test-time symmetry): with ``views = k > 1`` the band is also mirrored in x, in
y and in both (the first ``k`` of :data:`MIRRORS`; z is never mirrored), each mirror is
sampled, its offsets mirrored back, and the ``k`` offset fields are averaged voxel by
voxel — what the networks know from each side of a shape, combined; ``k`` times the
networks' time. The training meshes are y-up, so for them the y mirror is upside down.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from dataclasses import dataclass

import numpy as np

from ..errors import TriflowError
from ..extraction.field import NVFGrid
from ..options import (DEVICES, MIRRORS, WEIGHT_SETS, check_device, check_temperature,  # noqa: F401  (re-exported)
                       check_views)
from . import flow, runtime
from .weights import checked_files

#: The bundled weights (``sdf_ae``, ``nvf_vae``, ``flow``) ship in the package: the default
#: set here, the draft set in its ``draft`` folder.
BUNDLED = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "weights")
#: The bundled sets by the name ``RetopoOptions.weights`` gives them (:data:`~..options.WEIGHT_SETS`):
#: ``fine`` (the default) predicts the field on the extraction's own 256³ grid; ``draft`` on a
#: 64³ grid, the band 16× smaller and the surface coarser (docs/model-card.md).
SETS = dict(zip(WEIGHT_SETS, (BUNDLED, os.path.join(BUNDLED, "draft"))))
NAMES = ("sdf_ae", "nvf_vae", "flow")
CLASSES = {"sdf_ae": "SDFAutoencoder", "nvf_vae": "NVFVAE", "flow": "LatentFlow"}


def _torch_gpus() -> list[str]:
    """The torch GPU devices usable here (none where torch is not installed)."""
    if importlib.util.find_spec("torch") is None:
        return []
    import torch
    mps = getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available()
    return (["cuda"] if torch.cuda.is_available() else []) + (["mps"] if mps else [])


def pick_device(name: str = "auto") -> str:
    """``auto`` → ``cuda``, else ``mps`` where a torch with one is installed, else ``cpu``
    (the numpy runtime); a named GPU must exist."""
    name = check_device(name or "auto")
    if name in ("cpu", "torch-cpu"):
        return name
    gpus = _torch_gpus()
    if name == "auto":
        return gpus[0] if gpus else "cpu"
    if name not in gpus:
        raise TriflowError(f"device {name!r} is not available here (it needs a torch built with it); "
                           f"use --device cpu or auto")
    return name


def set_threads(n: int) -> None:
    """Run the CPU work on ``n`` threads: numba's kernels, the extractions a budget runs at
    once (:data:`triflow.options.WORKERS`) and, where torch is loaded, torch's (it is not
    imported for this). The numpy runtime's BLAS reads ``OMP_NUM_THREADS`` once, when numpy
    loads: the worker process gets it in its environment (``triflow_addon/operators.py``)."""
    import numba

    from .. import options
    n = max(1, int(n))
    numba.set_num_threads(min(n, numba.config.NUMBA_NUM_THREADS))
    options.WORKERS = n
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(n)


class TorchNetworks:
    """The three torch modules on a device, with the numpy runtime's three calls."""

    def __init__(self, directory: str, device: str, checked: dict | None = None):
        """``checked``: ``{name: (config, safetensors path)}`` already checked
        (:func:`.weights.checked_files`), so the files are not hashed twice."""
        import torch

        from . import flownet, nets  # noqa: F401  (registers the model classes)
        from .weights import build
        self.torch = torch
        self.device = torch.device("cpu" if device == "torch-cpu" else device)
        checked = checked or {n: checked_files(directory, n) for n in NAMES}
        self.sdf_ae, self.nvf_vae, self.flow = (build(n, *checked[n], device=self.device) for n in NAMES)
        self.latent_channels = int(self.flow.latent_mean.shape[0])

    def array(self, a):
        return self.torch.as_tensor(a, device=self.device)

    def encode_sdf(self, coords, R, sdf):
        from .sparse import SparseVoxels
        t = self.torch
        c = t.cat([t.zeros(len(coords), 1, dtype=t.long), t.from_numpy(coords)], 1).to(self.device)
        x = SparseVoxels(c, self.array(np.asarray(sdf, np.float32) / np.float32(runtime.SDF_SCALE))[:, None], R)
        with t.no_grad():
            lat, pyr = self.sdf_ae.encode(x)
        return (lat, pyr), lat.feats

    def velocity(self, z, latent, band, i, faces, quad):
        t, lat = self.torch, band[0]
        with t.no_grad():
            return self.flow(lat.with_feats(z), latent, self.array(np.float32([i])),
                             self.array(np.float32([faces])), self.array(np.float32([quad])))

    def decode_offsets(self, z, band, sdf):
        lat, pyr = band
        with self.torch.no_grad():
            d, s = self.nvf_vae.decode(lat.with_feats(self.flow.denormalise(z)), pyr,
                                       self.array(np.asarray(sdf, np.float32)))
        return (d * (s ** 2)[:, None]).double().cpu().numpy()


@dataclass
class Models:
    nets: object                   # runtime.Networks (cpu) or TorchNetworks
    resolution: int
    faces_range: tuple[int, int]   # face counts the flow model was trained on (1st–99th pct)
    device: str
    configs: dict
    temperature: float = 1.0       # the flow weights' measured sampling temperature
    steps: int = 25                # ... and sampling steps (what they were trained for)
    views: int = 1                 # ... and mirrored views averaged (module doc)
    directory: str = BUNDLED       # where the weights were read

    def torch_networks(self) -> "TorchNetworks":
        """The torch modules of these weights (the trainer's tools need them): this
        runtime's own on a torch device, else loaded on the CPU."""
        return self.nets if isinstance(self.nets, TorchNetworks) else TorchNetworks(self.directory, "torch-cpu")


def weights_dir(weights: str | None) -> str:
    """The folder of ``weights``: a bundled set's name (:data:`SETS`; ``None``: ``fine``) or a
    folder of other weights; a :class:`TriflowError` for a name that is neither."""
    d = SETS.get(weights or "fine", weights)
    if not os.path.isdir(d):
        raise TriflowError(f"weights {weights!r} is neither a bundled set ({', '.join(SETS)}) nor a folder")
    return d


def load_models(directory: str | None = None, device: str = "auto") -> Models:
    """The three networks from ``directory`` (a bundled set's name, :data:`SETS`, or a folder;
    default: the ``fine`` set), sha256-checked, on the runtime of ``device`` (:func:`pick_device`)."""
    directory = weights_dir(directory)
    dev = pick_device(device)
    configs, files = {}, {}
    for n in NAMES:
        configs[n], files[n] = checked_files(directory, n)
        if configs[n]["class"] != CLASSES[n]:
            raise TriflowError(f"model '{n}': unknown model class {configs[n]['class']!r} (expected {CLASSES[n]})")
    res = {n: c.get("resolution") for n, c in configs.items()}
    if len(set(res.values())) != 1:
        raise TriflowError(f"the models in {directory} were trained at different resolutions: {res}")
    levels = {n: len(configs[n]["args"].get("widths", (16, 32, 48))) - 1 for n in ("sdf_ae", "nvf_vae")}
    if levels["sdf_ae"] != levels["nvf_vae"]:
        raise TriflowError(f"the models in {directory} do not share a latent grid")
    nets = (runtime.load_networks(files, configs) if dev == "cpu"
            else TorchNetworks(directory, dev, {n: (configs[n], files[n]) for n in NAMES}))
    f = configs["flow"]
    fr = f.get("faces_range", [1, 10 ** 9])
    return Models(nets, int(res["flow"]), (int(fr[0]), int(fr[1])), dev, configs,
                  float(f.get("temperature", 1.0)), int(f.get("sampling_steps", 25)),
                  check_views(f.get("views", 1)), directory)


def sample_offsets(models: Models, coords: np.ndarray, sdf_values: np.ndarray, faces: int,
                   quad_ratio: float, steps: int | None, generator: np.random.Generator,
                   temperature: float | None = None, views: int | None = None) -> np.ndarray:
    """Sampled NVF offsets ``t (n,3) float64`` (voxel units, target − centre) at band
    voxels ``coords (n,3) int`` with signed distances ``sdf_values (n,)`` (voxels, at
    ``models.resolution``), in the order of ``coords``.

    ``generator`` (a ``numpy.random.Generator``) draws the starting noise on the CPU,
    whatever the runtime. ``steps`` (Euler steps), ``temperature`` (the starting noise's
    scale, :func:`.flow.sample`) and ``views`` (mirrored views averaged, module doc)
    default, as ``None``, to the ones recorded with the flow weights (``models.steps``,
    ``models.temperature``, ``models.views``); each view draws its own noise."""
    if not isinstance(generator, np.random.Generator):
        raise TriflowError(f"generator must be a numpy.random.Generator, got {type(generator).__name__}")
    R = models.resolution
    views = check_views(views) or models.views
    steps = models.steps if steps is None else int(steps)
    temperature = check_temperature(temperature)
    temperature = models.temperature if temperature is None else temperature
    coords = np.asarray(coords, np.int64)
    sdf_values = np.asarray(sdf_values, np.float64)
    total = np.zeros((len(coords), 3))
    for axes in MIRRORS[:views]:
        c = coords.copy()
        c[:, list(axes)] = R - 1 - c[:, list(axes)]          # centre p → R − p on those axes
        order = runtime.sort_band(c, R)
        t = np.empty((len(c), 3))
        t[order] = _sample_view(models.nets, c[order], R, sdf_values[order], faces, quad_ratio, steps,
                                generator, temperature)
        t[:, list(axes)] *= -1.0
        total += t
    return total / views


def _sample_view(nets, coords, R, sdf, faces, quad_ratio, steps, generator, temperature):
    """Offsets ``(n,3) float64`` of one view on band voxels ``coords`` sorted by key."""
    band, latent = nets.encode_sdf(coords, R, sdf)
    noise = generator.standard_normal((len(latent), nets.latent_channels), dtype=np.float32)
    z = flow.integrate(lambda z, i: nets.velocity(z, latent, band, i, faces, quad_ratio),
                       nets.array(noise * np.float32(temperature)), steps)
    return nets.decode_offsets(z, band, sdf)


def reorder(values: np.ndarray, have: np.ndarray, want: np.ndarray) -> np.ndarray:
    """``values (n,…)`` given at voxels ``have (n,3)``, returned in the order of
    ``want (n,3)`` (the same voxels, e.g. a sparse tensor's sorted order → a band's)."""
    out = np.empty_like(values)
    out[np.lexsort((want[:, 2], want[:, 1], want[:, 0]))] = \
        values[np.lexsort((have[:, 2], have[:, 1], have[:, 0]))]
    return out


def predict_nvf(models: Models, sdf, faces: int, quad_ratio: float, steps: int | None,
                generator: np.random.Generator, temperature: float | None = None,
                views: int | None = None) -> NVFGrid:
    """NVF grid for band ``sdf`` (at ``models.resolution``) under the conditions
    (:func:`sample_offsets` at the band's voxels)."""
    R = models.resolution
    if sdf.frame.resolution != R:
        raise TriflowError(f"the band is at {sdf.frame.resolution}³ but the model at {R}³")
    t = sample_offsets(models, sdf.coords, sdf.values, faces, quad_ratio, steps, generator, temperature, views)
    P = np.asarray(sdf.coords, np.float64) + 0.5
    return NVFGrid(np.asarray(sdf.coords, np.int32), P + t, sdf.frame, None)
