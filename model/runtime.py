"""The bundled inference runtime: the three networks' forward passes in numpy, no torch.

Data form: a band as ``coords (n,3) int64`` voxels on a grid of ``R`` (one shape, no
batch) with ``float32`` features ``(n, C)``; weights as ``{name: ndarray float32}`` read
straight from ``name.safetensors`` (its header and raw little-endian buffers: nothing
is unpickled) after the sha256 check of :func:`.weights.checked_files`. The modules
mirror :mod:`.sparse`, :mod:`.nets` and :mod:`.flownet` name for name (``enc.blocks.0.c1``
…), so a checkpoint written by the trainer runs here unchanged; the index maps
(neighbours, parents, attention windows) are computed once per band in numpy (the
neighbours in numba).

This is what Blender runs: its Python (3.11 in 4.2–5.0, 3.13 in 5.1+) has numpy and
scipy from the extension's wheels on every platform, where torch has no CPU build for
Linux on 3.13 and no Intel-mac wheel. torch stays the trainer, the reference
(``tests/test_runtime.py`` holds the two to the same field) and the GPU path.
"""

from __future__ import annotations

import json
import math
import struct

import numba as nb
import numpy as np
from scipy import sparse as _sp
from scipy.special import erf

from ..errors import TriflowError

#: SDF features are ``sdf / SDF_SCALE`` (the band half-width at 64–256³), for every network.
SDF_SCALE = 1.75
_LN_EPS = 1e-5        # torch.nn.LayerNorm's default, which the networks were trained with
_DTYPES = {"F32": np.float32, "F16": np.float16, "F64": np.float64, "I64": np.int64}
_OFFSETS = np.array([(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1)],
                    np.int64)


def read_safetensors(path: str) -> dict[str, np.ndarray]:
    """``{name: array}`` of a safetensors file (8-byte header length, JSON header, raw
    buffers), as float32 where stored as a float; a :class:`TriflowError` if unreadable."""
    try:
        with open(path, "rb") as fh:
            blob = fh.read()
        (n,) = struct.unpack("<Q", blob[:8])
        header = json.loads(blob[8:8 + n])
        base, out = 8 + n, {}
        for name, spec in header.items():
            if name == "__metadata__":
                continue
            a, b = spec["data_offsets"]
            arr = np.frombuffer(blob[base + a:base + b], dtype=np.dtype(_DTYPES[spec["dtype"]]).newbyteorder("<"))
            arr = arr.reshape(spec["shape"])
            out[name] = arr.astype(np.float32) if arr.dtype.kind == "f" else arr.copy()
        return out
    except (OSError, ValueError, KeyError, TypeError, struct.error) as exc:
        raise TriflowError(f"cannot read {path} ({type(exc).__name__}: {exc})") from None


# ---------------------------------------------------------------------------------------
# the band's index maps


def _keys(c: np.ndarray, R: int) -> np.ndarray:
    return (c[:, 0] * R + c[:, 1]) * R + c[:, 2]


class Level:
    """One level of a band's pyramid: sorted ``coords (n,3)`` on grid ``R``, the 3×3×3
    neighbour map ``nmap (n,27)`` (−1: none, which indexes the zero row appended to the
    features; a voxel's 27 in a row, so a chunk's gather reads them in one run) and, below the finest, ``parent`` — the row here of each finer voxel — and
    ``pool``, the sparse matrix that averages the finer features into this level."""

    def __init__(self, coords: np.ndarray, R: int, parent=None, pool=None):
        self.coords, self.R, self.parent, self.pool = coords, R, parent, pool
        self.nmap = _neighbour_map(np.ascontiguousarray(coords, np.int64), _keys(coords, R), R, _OFFSETS)


@nb.njit(parallel=True, cache=True)
def _neighbour_map(coords, keys, R, offsets):  # pragma: no cover - numba
    """``nmap (n,27)``: the row of each sorted voxel's neighbour at each offset, −1 where
    none. One merge per offset: the keys of the in-grid neighbours, ``key + delta``, rise
    with the keys, so one forward scan finds them all (a binary search each took ~40 % of a
    256³ band's pyramid)."""
    n, m = len(keys), len(offsets)
    out = np.full((n, m), -1, np.int64)
    for o in nb.prange(m):
        dx, dy, dz = offsets[o, 0], offsets[o, 1], offsets[o, 2]
        delta = (dx * R + dy) * R + dz
        j = 0
        for i in range(n):
            x, y, z = coords[i, 0] + dx, coords[i, 1] + dy, coords[i, 2] + dz
            if x < 0 or y < 0 or z < 0 or x >= R or y >= R or z >= R:
                continue
            q = keys[i] + delta
            while j < n and keys[j] < q:
                j += 1
            if j < n and keys[j] == q:
                out[i, o] = j
    return out


def sort_band(coords: np.ndarray, R: int) -> np.ndarray:
    """The order that sorts band voxels ``coords (n,3)`` by their linear key."""
    return np.argsort(_keys(np.asarray(coords, np.int64), R), kind="stable")


def pyramid(coords: np.ndarray, R: int, levels: int) -> list[Level]:
    """``levels + 1`` :class:`Level` s: the sorted band and its stride-2 parents."""
    out = [Level(coords, R)]
    for _ in range(levels):
        fine = out[-1]
        coords2, R2, parent = _parents(fine.coords, fine.R)
        count = np.bincount(parent, minlength=len(coords2)).astype(np.float32)
        pool = _sp.csr_matrix((1.0 / count[parent], (parent, np.arange(len(parent)))),
                              shape=(len(coords2), len(parent)), dtype=np.float32)
        out.append(Level(coords2, R2, parent, pool))
    return out


def _parents(coords: np.ndarray, R: int):
    """``(coords2, R2, parent)``: the sorted stride-2 parents of ``coords`` on grid ``R2``
    and the row there of each voxel."""
    R2 = (R + 1) // 2
    uk, parent = np.unique(_keys(coords // 2, R2), return_inverse=True)
    return np.stack([uk // R2 ** 2, (uk // R2) % R2, uk % R2], 1), R2, parent.reshape(-1)


# ---------------------------------------------------------------------------------------
# layers (weights ``w`` as stored by torch: Linear weight (out, in), conv (27, in, out))


def linear(w: dict, name: str, x: np.ndarray) -> np.ndarray:
    y = x @ w[name + ".weight"].T
    b = w.get(name + ".bias")
    return y if b is None else y + b


def layer_norm(x: np.ndarray, w: dict | None = None, name: str = "") -> np.ndarray:
    mu = x.mean(axis=-1, keepdims=True)
    var = ((x - mu) ** 2).mean(axis=-1, keepdims=True)
    y = (x - mu) / np.sqrt(var + _LN_EPS)
    return y if w is None else y * w[name + ".weight"] + w[name + ".bias"]


def silu(x):
    return x / (1.0 + np.exp(-x))


def norm_silu(x: np.ndarray, w: dict, name: str) -> np.ndarray:
    """``silu(layer_norm(x, w, name))`` for float32 rows in one pass (a 256³ band's
    residual blocks spent a tenth of the networks' time in these two)."""
    if x.dtype != np.float32 or x.ndim != 2:
        return silu(layer_norm(x, w, name))
    return _norm_silu(x, w[name + ".weight"].astype(np.float32), w[name + ".bias"].astype(np.float32))


@nb.njit(parallel=True, fastmath=False, cache=True)
def _norm_silu(x, g, b):  # pragma: no cover - numba
    n, c = x.shape
    y = np.empty_like(x)
    for i in nb.prange(n):
        mu = 0.0
        for k in range(c):
            mu += x[i, k]
        mu /= c
        var = 0.0
        for k in range(c):
            var += (x[i, k] - mu) ** 2
        inv = 1.0 / np.sqrt(var / c + _LN_EPS)
        for k in range(c):
            v = np.float32((x[i, k] - mu) * inv) * g[k] + b[k]
            y[i, k] = v / (np.float32(1.0) + np.exp(-v))
    return y


def gelu(x):
    return (0.5 * x * (1.0 + erf(x / math.sqrt(2.0)))).astype(x.dtype)


#: a convolution gathers its 27 neighbours for this many floats' worth of rows at a time, so
#: a 256³ band's million rows never need their whole (n, 27·C) gather at once, and the GEMM
#: reads each chunk from the cache (2 MiB: a 256³ band's fine convolutions took half the time
#: of 64 MiB chunks)
_GATHER_FLOATS = 1 << 19
#: ... and its attention's padded score matrices are computed this many floats at a time
_SCORE_FLOATS = 1 << 25


def conv(w: dict, name: str, x: np.ndarray, nmap: np.ndarray) -> np.ndarray:
    """Submanifold 3×3×3 convolution: per chunk of rows one gather of the 27 neighbours,
    one GEMM."""
    W = w[name + ".weight"]
    n, c = x.shape
    Wf = W.reshape(27 * c, W.shape[2])
    dtype = np.result_type(x.dtype, W.dtype)
    pad = np.concatenate([x, np.zeros((1, c), x.dtype)]).astype(dtype, copy=False)
    Wf = Wf.astype(dtype, copy=False)
    y = np.empty((n, W.shape[2]), dtype)
    step = max(1, _GATHER_FLOATS // (27 * c))
    buf = np.empty((min(step, n) * 27, c), dtype)
    for a in range(0, n, step):
        b = min(n, a + step)
        rows = buf[:(b - a) * 27]
        np.take(pad, nmap[a:b].reshape(-1), axis=0, out=rows, mode="wrap")   # −1: the zero row; no bounds copy
        np.matmul(rows.reshape(b - a, 27 * c), Wf, out=y[a:b])
    bias = w.get(name + ".bias")
    return y if bias is None else y + bias


def res_block(w, name, x, nmap):
    h = conv(w, name + ".c1", norm_silu(x, w, name + ".n1"), nmap)
    h = conv(w, name + ".c2", norm_silu(h, w, name + ".n2"), nmap)
    return x + h


def _count(w, prefix, leaf="n1.weight"):
    """How many numbered modules ``prefix.0``, ``prefix.1``, … hold a ``leaf`` tensor."""
    n = 0
    while f"{prefix}.{n}.{leaf}" in w:
        n += 1
    return n


def encoder(w, name, x, pyr: list[Level], skips: bool = False):
    """:class:`.nets._Encoder` (``skips=False``: the latent) or :class:`.nets._Skips`
    (``skips=True``: the features of every level)."""
    h, out = linear(w, name + ".inp", x), []
    levels = _count(w, name + ".blocks")
    for lvl in range(levels):
        h = res_block(w, f"{name}.blocks.{lvl}", h, pyr[lvl].nmap)
        out.append(h)
        if lvl < levels - 1:
            h = linear(w, f"{name}.down.{lvl}", pyr[lvl + 1].pool @ h)
    return out if skips else linear(w, name + ".out", h)


def decoder(w, name, z, pyr: list[Level], skips=None):
    """:class:`.nets._Decoder`: latent rows ``pyr[-1]`` → features on ``pyr[0]``."""
    h = linear(w, name + ".inp", z)
    levels = len(pyr) - 1
    for j in range(levels + 1):
        lvl = levels - j
        if skips is not None:
            h = h + skips[lvl]
        h = res_block(w, f"{name}.blocks.{j}", h, pyr[lvl].nmap)
        if j < levels:
            h = linear(w, f"{name}.up.{j}", h[pyr[lvl].parent])
    return linear(w, name + ".out", h)


def fourier(x: np.ndarray, dim: int, max_period: float = 1e4) -> np.ndarray:
    half = dim // 2
    freqs = np.exp(-math.log(max_period) * np.arange(half, dtype=np.float32) / half).astype(np.float32)
    a = np.asarray(x, np.float32)[:, None] * freqs[None]
    return np.concatenate([np.cos(a), np.sin(a)], 1)


class Windows:
    """The attention windows of a band for one window size and shift, as
    :func:`group_windows` groups its rows."""

    def __init__(self, coords: np.ndarray, R: int, window: int, shift: int, max_elems: int | None = None):
        c = (coords + shift) // window
        Rw = (R + shift) // window + 1
        wid = np.unique(_keys(c, Rw), return_inverse=True)[1].reshape(-1)
        self.order, self.ws, self.slot, self.start, self.chunks = group_windows(wid, max_elems)


def group_windows(wid: np.ndarray, max_elems: int | None = None):
    """Rows grouped by their window ``wid (n,) int`` (ids 0…w−1), the windows numbered from the
    fullest down: ``(order, ws, slot, start, chunks)`` — the rows in window order, each
    ordered row's window and slot in it, each window's first ordered row (``start (w+1,)``,
    ending with ``n``) and ``chunks``, ``[(first window, end, L), …]``: runs of windows
    holding at least ¾ of their first's ``L`` rows whose score matrices, padded to ``L``,
    stay under ``max_elems`` floats (default :data:`_SCORE_FLOATS`; a run has one window at
    least). A 256³ band's latent windows hold 1 to 512 rows: padding them all to the fullest
    spent most of the flow's time on empty slots. The numpy runtime's attention and the torch
    trainer's (:class:`.sparse.WindowAttention`) both attend these runs."""
    n = len(wid)
    counts = np.bincount(wid) if n else np.zeros(0, np.int64)
    rank = np.argsort(-counts, kind="stable")
    renumber = np.empty_like(rank)
    renumber[rank] = np.arange(len(rank))
    wid, counts = renumber[wid], counts[rank]
    order = np.argsort(wid, kind="stable")
    ws = wid[order]
    start = np.concatenate([np.cumsum(counts) - counts, [n]])
    slot = np.arange(n) - start[ws]
    max_elems = max_elems or _SCORE_FLOATS
    chunks, a = [], 0
    while a < len(counts):
        L = int(counts[a])
        b = min(len(counts), a + max(1, max_elems // (L * L)))
        b = a + max(1, int(np.count_nonzero(counts[a:b] * 4 >= L * 3)))
        chunks.append((a, b, L))
        a = b
    return order, ws, slot, start, chunks


def attention(w, name, x, win: Windows, heads: int) -> np.ndarray:
    """:class:`.sparse.WindowAttention`: softmax(q·kᵀ/√d) v within each window."""
    N, C = x.shape
    d = C // heads
    qkv = linear(w, name + ".qkv", x[win.order]).reshape(N, 3, heads, d)
    out = np.empty((N, heads, d), np.float32)
    scale = np.float32(1.0 / math.sqrt(d))
    for a, b, L in win.chunks:
        r0, r1 = win.start[a], win.start[b]
        ws, slot = win.ws[r0:r1] - a, win.slot[r0:r1]
        padded = np.zeros((b - a, L, 3, heads, d), np.float32)
        padded[ws, slot] = qkv[r0:r1]
        empty = np.full((b - a, L), -np.inf, np.float32)       # −inf at the slots no row fills
        empty[ws, slot] = 0.0
        q, k, v = (padded[:, :, i].transpose(0, 2, 1, 3) for i in range(3))   # (w, h, L, d)
        s = q @ k.transpose(0, 1, 3, 2)
        s *= scale
        s += empty[:, None, None, :]
        s -= s.max(axis=-1, keepdims=True)
        np.exp(s, out=s)
        s /= s.sum(axis=-1, keepdims=True)
        out[r0:r1] = (s @ v).transpose(0, 2, 1, 3)[ws, slot]
    res = np.empty((N, C), np.float32)
    res[win.order] = out.reshape(N, C)
    return linear(w, name + ".proj", res)


# ---------------------------------------------------------------------------------------
# the three networks


class Band:
    """A band's pyramid (:func:`pyramid`) and its latent level's attention windows."""

    def __init__(self, pyr: list[Level], window: int):
        self.pyr = pyr
        lat = pyr[-1]
        self.windows = (Windows(lat.coords, lat.R, window, 0), Windows(lat.coords, lat.R, window, window // 2))


class Networks:
    """The three checkpoints' weights and configs (:func:`load_networks`), run on bands:
    :meth:`encode_sdf`, :meth:`velocity` and :meth:`decode_offsets` (the torch modules'
    ``encode``, ``forward`` and ``decode``)."""

    def __init__(self, weights: dict[str, dict], configs: dict[str, dict]):
        self.w, self.configs = weights, configs
        fa = configs["flow"]["args"]
        self.heads, self.window = int(fa.get("heads", 4)), int(fa.get("window", 8))
        self.depth = _count(weights["flow"], "blocks", "ada.weight")
        self.levels = _count(weights["sdf_ae"], "enc.blocks") - 1
        self.geometry = "geo.inp.weight" in weights["nvf_vae"]
        self.latent_channels = int(weights["flow"]["latent_mean"].shape[0])

    @staticmethod
    def array(a):
        return a

    def encode_sdf(self, coords: np.ndarray, R: int, sdf: np.ndarray):
        """``(band, latent)``: the :class:`Band` of the sorted voxels ``coords`` and the SDF
        latent ``(m, C)`` on its coarsest level. Networks trained on crops run on the whole
        band too: their crops' windows give the whole band's output on their cores
        (``tests/test_crops.py``), and the chunked convolutions keep its memory to its
        features."""
        x = (np.asarray(sdf, np.float32) / np.float32(SDF_SCALE))[:, None]
        band = Band(pyramid(coords, R, self.levels), self.window)
        return band, encoder(self.w["sdf_ae"], "enc", x, band.pyr)

    def velocity(self, z, latent, band: Band, i: float, faces: float, quad: float):
        """The flow's velocity ``(m, C)`` at time ``i`` for the (normalised) NVF latent ``z``."""
        w, level = self.w["flow"], band.pyr[-1]
        xyz = level.coords.astype(np.float32) / np.float32(max(level.R, 1))
        pos = np.concatenate([fourier(xyz[:, k] * np.float32(100.0), 16) for k in range(3)], 1)
        h = linear(w, "inp", np.concatenate([z, latent], 1)) + linear(w, "pos", pos)
        cond = (_embed(w, "t_emb", np.float32(i) * np.float32(1000.0))
                + _embed(w, "f_emb", np.log(np.float32(faces)) * np.float32(100.0))
                + _embed(w, "q_emb", np.float32(quad) * np.float32(1000.0)))
        for k in range(self.depth):
            nm = f"blocks.{k}"
            s1, b1, g1, s2, b2, g2 = np.split(linear(w, nm + ".ada", cond), 6, axis=1)
            a = layer_norm(h) * (1 + s1) + b1
            h = h + g1 * attention(w, nm + ".att", a, band.windows[k % 2], self.heads)
            m = layer_norm(h) * (1 + s2) + b2
            h = h + g2 * linear(w, nm + ".mlp.2", gelu(linear(w, nm + ".mlp.0", m)))
        return linear(w, "out", layer_norm(h, w, "norm"))

    def decode_offsets(self, z, band: Band, sdf: np.ndarray) -> np.ndarray:
        """NVF offsets ``t = d̂·ŝ² (n,3) float64`` on the band's fine rows from the
        normalised NVF latent ``z`` (denormalised with the flow's latent statistics)."""
        f = self.w["flow"]
        z = z * f["latent_std"] + f["latent_mean"]
        x = (np.asarray(sdf, np.float32) / np.float32(SDF_SCALE))[:, None]
        return self._offsets(z, band.pyr, x)

    def _offsets(self, z, pyr, x) -> np.ndarray:
        w = self.w["nvf_vae"]
        skips = encoder(w, "geo", x, pyr, skips=True) if self.geometry else None
        y = decoder(w, "dec", z, pyr, skips)
        d = y[:, :3] / np.maximum(np.linalg.norm(y[:, :3], axis=1, keepdims=True), np.float32(1e-6))
        s = np.logaddexp(np.float32(0.0), y[:, 3])
        return (d * (s ** 2)[:, None]).astype(np.float64)


def _embed(w, name, value):
    """A condition's embedding ``(1, width)``: Linear · SiLU · Linear of its Fourier features."""
    return linear(w, name + ".2", silu(linear(w, name + ".0", fourier(np.array([value], np.float32), 64))))


def load_networks(files: dict[str, str], configs: dict[str, dict]) -> Networks:
    """:class:`Networks` from safetensors ``files`` already checked against their recorded
    sha256 (:func:`.weights.checked_files`), refusing weights that miss a tensor it reads."""
    weights = {n: read_safetensors(p) for n, p in files.items()}
    try:
        nets = Networks(weights, configs)
        for n, need in (("sdf_ae", "enc.inp.weight"), ("nvf_vae", "dec.out.weight"), ("flow", "out.weight")):
            weights[n][need]
    except KeyError as exc:
        raise TriflowError(f"the weights {sorted(files.values())} lack tensor {exc}, which the "
                           f"runtime reads") from None
    return nets
