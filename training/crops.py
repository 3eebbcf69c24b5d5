"""Crops of prepared samples at the extraction's grid, for the networks at 256³ (issue 23).

Data form: a prepared sample (:mod:`.data`, ``coords (k,3) int16`` band voxels at ``R``³,
``sdf``, ``nvf``, …) in; a *crop* out — the same keys for the band voxels inside an
axis-aligned window ``[origin, origin + size)³``, their coordinates kept global (so
windows and down-sampling cut where they cut on the whole shape), and ``core (k,) bool``
for the voxels at least ``margin`` inside the window, where the networks see all they
would see on the whole band: losses are taken there only.

A window's origin is a multiple of :data:`ALIGN` voxels (the flow's coarsest cell: 4×
down to the latent, then its 8-voxel attention windows), so a crop's pyramid is the
whole band's pyramid restricted to the window. The autoencoders (2 stride-2 levels, one
residual block of two 3³ convolutions per level, encoder then decoder) see less than
±32 voxels: a 128³ window with a 64³ core (``margin`` 32) holds all the core needs, and
the windows of :func:`windows` give the whole band's output on their cores
(``tests/test_crops.py``).

:class:`CropSet` draws crops from a cache directory of prepared samples, lazily: a few
whole samples in memory at once (peak memory is set by :data:`KEEP` of them, not by the
data set), the file list read again every :data:`RESCAN` draws so that a preparation
still running adds to it.
"""

from __future__ import annotations

import glob
import os
from collections import OrderedDict

import numpy as np

from .data import keep, load_sample, sample_labels

#: window origins, sizes and margins are multiples of this many voxels: the autoencoders'
#: coarsest cell and the flow's attention windows at 256³
ALIGN = 32
#: whole samples held in memory by a :class:`CropSet` (a 256³ sample is 10–60 MB loaded)
KEEP = 8
#: draws between two readings of the cache directory
RESCAN = 200
#: a drawn window's core must hold at least this many band voxels, and the window at most
#: this many (else another is drawn: a step's time follows its voxels, ~20 s for 300k on
#: one thread, and dense clumps of foliage fill a 128³ window with that many)
MIN_CORE = 256
MAX_VOXELS = 80_000

_PER_VOXEL = ("coords", "sdf", "nvf", "vertex")


def crop(sample: dict, origin, size: int, margin: int) -> dict:
    """The voxels of ``sample`` inside ``[origin, origin + size)³`` (``origin (3,)``,
    voxels), with ``core`` marking those at least ``margin`` voxels inside; the other keys
    (labels, mesh) as they were, plus ``origin`` and ``size``.

    >>> s = {"coords": np.array([[0, 0, 0], [40, 40, 40], [70, 10, 10]], np.int16),
    ...      "sdf": np.zeros(3), "nvf": np.zeros((3, 3)), "vertex": np.zeros(3, np.int32), "faces": 12}
    >>> c = crop(s, (32, 0, 0), 64, 16)
    >>> c["coords"].tolist(), c["core"].tolist()
    ([[40, 40, 40], [70, 10, 10]], [True, False])
    """
    if size <= 2 * margin:
        raise ValueError(f"a window of {size} voxels has no core inside a margin of {margin}")
    o = np.asarray(origin, np.int64)
    c = sample["coords"].astype(np.int64)
    rel = c - o
    inside = ((rel >= 0) & (rel < size)).all(axis=1)
    out = {k: v for k, v in sample.items() if k not in _PER_VOXEL}
    for k in _PER_VOXEL:
        if k in sample:
            out[k] = sample[k][inside]
    r = rel[inside]
    out["core"] = ((r >= margin) & (r < size - margin)).all(axis=1)
    out["origin"], out["size"] = o, int(size)
    return out


def windows(coords, resolution: int, size: int, margin: int) -> np.ndarray:
    """Origins ``(w,3) int64`` of windows whose cores tile ``[0, resolution)³`` (a stride
    of ``size − 2·margin``, a multiple of :data:`ALIGN`), keeping those whose core holds a
    voxel of ``coords (k,3)``: the windows that assemble a whole band's output."""
    stride = size - 2 * margin
    if stride <= 0 or stride % ALIGN or margin % ALIGN:
        raise ValueError(f"core ({stride}) and margin ({margin}) must be positive multiples of {ALIGN}")
    cell = np.unique(np.asarray(coords, np.int64) // stride, axis=0)
    return cell * stride - margin


class CropSet:
    """Crops drawn from the prepared samples in ``cache_dir`` (``*.r{resolution}.npz``)
    whose names are ``names`` (``None``: every file), filtered as :func:`.data.keep`."""

    def __init__(self, cache_dir: str, resolution: int, size: int, margin: int, names=None):
        self.cache_dir, self.resolution = os.path.expanduser(cache_dir), int(resolution)
        self.size, self.margin = int(size), int(margin)
        self.names = None if names is None else set(names)
        self._labels: dict = {}              # path → None (kept) or the reason it is not
        self.faces: dict = {}                # path → the artist mesh's triangle count
        self._loaded: OrderedDict = OrderedDict()
        self._draws = 0
        self.files: list[str] = []
        self.rescan()

    def rescan(self) -> list[str]:
        """Read the directory again; returns the kept files."""
        pattern = os.path.join(self.cache_dir, f"*.r{self.resolution}.npz")
        for p in sorted(glob.glob(pattern)):
            name = os.path.basename(p)[: -len(f".r{self.resolution}.npz")]
            if p in self._labels or (self.names is not None and name not in self.names):
                continue
            try:
                labels = sample_labels(p)
            except (OSError, ValueError, KeyError):          # a file being written
                continue
            self._labels[p], self.faces[p] = keep(labels), int(labels["faces"])
        self.files = [p for p, why in self._labels.items() if why is None]
        return self.files

    def dropped(self) -> dict:
        """``{reason: count}`` of the files the filters left out."""
        out: dict = {}
        for why in self._labels.values():
            if why is not None:
                out[why] = out.get(why, 0) + 1
        return out

    def sample(self, path: str) -> dict:
        s = self._loaded.pop(path, None)
        if s is None:
            s = load_sample(path)
            s["name"] = os.path.basename(path)
        self._loaded[path] = s
        while len(self._loaded) > KEEP:
            self._loaded.popitem(last=False)
        return s

    def draw(self, rng: np.random.Generator) -> dict:
        """One crop: a kept sample at random, a window round one of its band voxels."""
        self._draws += 1
        if self._draws % RESCAN == 0:
            self.rescan()
        if not self.files:
            raise ValueError(f"no prepared samples at {self.resolution}³ in {self.cache_dir}")
        for _ in range(20):
            s = self.sample(self.files[int(rng.integers(len(self.files)))])
            centre = s["coords"][int(rng.integers(len(s["coords"])))].astype(np.int64)
            jitter = rng.integers(-(self.size // 4), self.size // 4 + 1, 3)
            origin = (centre + jitter - self.size // 2) // ALIGN * ALIGN
            c = crop(s, origin, self.size, self.margin)
            if c["core"].sum() >= MIN_CORE and len(c["coords"]) <= MAX_VOXELS:
                return c
        return c
