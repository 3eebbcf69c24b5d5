"""Training samples: a mesh → its band SDF, exact NVF and labels at the model's grid.

Data form: a sample is a dict of numpy arrays — ``coords (k,3) int16`` band voxels,
``sdf (k,) float16`` signed distances and ``nvf (k,3) float16`` vectors to the nearest
vertex (both in voxel units of the model grid), ``vertex (k,) int32`` the vertex each
voxel points at — plus scalar labels ``faces`` (triangles), ``quad_ratio`` (the
metrics module's definition), ``resolution``, ``thickened`` and ``short_edges`` (the
fraction of edges shorter than the voxel diagonal, the appendix's filter quantity).
Whole objects are samples (their parts are mostly tiny). Samples are cached as one
``.npz`` per mesh outside the repository; :func:`pack` concatenates a set of them into
one compact tensor pack (``.npz``, offsets per sample) for training anywhere.
"""

from __future__ import annotations

import os

import numpy as np

from ..extraction import metrics
from ..extraction.meshfile import read_mesh
from ..extraction.meshin import Frame, check_mesh
from ..extraction.nvf import mesh_nvf, offset_to_shell
from ..extraction.sdf import voxel_sdf

SAMPLE_KEYS = ("coords", "sdf", "nvf", "vertex")


def prepare_sample(V, F, resolution: int = 128) -> dict:
    """Sample of mesh ``V (n,3)``, ``F (m,3)`` at ``resolution``³ (see the module doc)."""
    V, F = check_mesh(V, F)
    frame = Frame.fit(V[np.unique(F)], resolution)
    sdf = voxel_sdf(V, F, frame=frame)
    Vv = frame.to_voxel(V)
    P = sdf.centres()
    targets, vertex = mesh_nvf(Vv, F, P)
    if sdf.thickened:
        targets = offset_to_shell(targets, P, Vv, F, sdf.closest_face, sdf.sheet)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    elen = np.linalg.norm(Vv[e[:, 0]] - Vv[e[:, 1]], axis=1)
    return {
        "coords": sdf.coords.astype(np.int16),
        "sdf": sdf.values.astype(np.float16),
        "nvf": (targets - P).astype(np.float16),
        "vertex": vertex.astype(np.int32),
        "faces": np.int64(len(F)),
        "quad_ratio": np.float32(metrics.quad_ratio(V, F)),
        "resolution": np.int64(resolution),
        "thickened": np.int64(sdf.thickened),
        "short_edges": np.float32(np.mean(elen < np.sqrt(3.0))),
    }


def prepare_file(path: str, cache_dir: str, resolution: int = 128) -> str:
    """Prepare ``path`` into ``cache_dir`` (skipped when already there); returns the cache path."""
    name = os.path.splitext(os.path.basename(path))[0]
    out = os.path.join(cache_dir, f"{name}.r{resolution}.npz")
    if not os.path.exists(out):
        V, F = read_mesh(path)
        s = prepare_sample(V, F, resolution)
        os.makedirs(cache_dir, exist_ok=True)
        tmp = out + ".tmp.npz"
        np.savez(tmp, **s)
        os.replace(tmp, out)
    return out


def load_sample(path: str) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def pack(paths, out: str) -> dict:
    """Concatenate cached samples into one ``.npz`` pack with ``offsets (s+1,)`` into
    the per-voxel arrays and one row per sample for the labels. Returns its summary."""
    samples = [load_sample(p) for p in paths]
    if not samples:
        raise ValueError("no samples to pack")
    arrays = {k: np.concatenate([s[k] for s in samples]) for k in SAMPLE_KEYS}
    sizes = np.array([len(s["coords"]) for s in samples], np.int64)
    offsets = np.concatenate([[0], np.cumsum(sizes)])
    labels = {k: np.array([s[k] for s in samples]) for k in
              ("faces", "quad_ratio", "resolution", "thickened", "short_edges")}
    names = np.array([os.path.basename(p).split(".r")[0] for p in paths])
    np.savez(out, offsets=offsets, names=names, **arrays, **labels)
    return {"samples": len(samples), "voxels": int(offsets[-1]), "bytes": os.path.getsize(out)}


def unpack(path: str, i: int) -> dict:
    """Sample ``i`` of a pack written by :func:`pack`."""
    with np.load(path) as z:
        a, b = int(z["offsets"][i]), int(z["offsets"][i + 1])
        s = {k: z[k][a:b] for k in SAMPLE_KEYS}
        for k in ("faces", "quad_ratio", "resolution", "thickened", "short_edges"):
            s[k] = z[k][i]
        return s
