"""Stage 3 — the dense proxy: marching cubes of the band SDF.

Data form: a :class:`~.sdf.SparseSDF` in; ``V (n,3) float64`` in the SDF's voxel units
and ``F (m,3) int64`` out: a closed, manifold, outward-wound triangle mesh whose
vertices lie on the grid edges between voxel centres.

Voxels outside the band get ``±(half-width + 1)``: the non-band voxels split into
6-connected components that the band separates, and each component takes the sign
most of its band neighbours have (inside pockets negative, the outside positive).
Marching cubes then runs on a complete scalar field, slab by slab, so the proxy is
closed by construction, even where the winding number makes the inside ambiguous
(open inputs with holes). Vertices on shared slab faces are welded by position.
"""

from __future__ import annotations

import mcubes
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import TriflowError
from .sdf import SparseSDF

SLAB = 64  # z-layers of cells per dense slab (memory: R² × (SLAB+1) × 8 bytes)
# plus the sign grid: R³ bytes, and its component labels: 4·R³ bytes


def proxy_mesh(sdf: SparseSDF) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``sdf`` at level 0 → ``V (n,3) float64`` voxel units, ``F (m,3) int64``."""
    c = sdf.coords.astype(np.int64)
    lo = c.min(axis=0)
    hi = c.max(axis=0)
    size = hi - lo + 1
    if (size < 2).any():
        raise TriflowError("the band is flat: the mesh has no thickness at this resolution")
    fill = float(sdf.half_width) + 1.0
    sign = _outside_signs(c - lo + 1, sdf.values, size + 2)   # padded by one voxel
    verts, faces, nv = [], [], 0
    for z0 in range(0, int(size[0]) + 1, SLAB):
        z1 = min(z0 + SLAB, int(size[0]) + 1)          # padded cells z0..z1-1
        vol = sign[z0:z1 + 1].astype(np.float64) * fill
        sel = (c[:, 0] - lo[0] + 1 >= z0) & (c[:, 0] - lo[0] + 1 <= z1)
        cs = c[sel] - lo + 1 - np.array([z0, 0, 0])
        vol[cs[:, 0], cs[:, 1], cs[:, 2]] = sdf.values[sel]
        v, f = mcubes.marching_cubes(vol, 0.0)
        if len(f) == 0:
            continue
        f = f.astype(np.int64)
        v = v + lo - 1 + np.array([z0, 0, 0]) + 0.5
        verts.append(v)
        faces.append(f + nv)
        nv += len(v)
    if not faces:
        raise TriflowError("marching cubes found no surface: the mesh has no inside at this resolution")
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    V, F = _weld(V, F, float(lo[0] - 1) + 0.5)
    # mcubes winds faces inward for an SDF that is negative inside
    return V, F[:, ::-1].copy()


def _outside_signs(cc, values, shape):
    """Dense ``int8`` grid of ``shape``: 0 on band voxels ``cc (k,3)``, and ±1 on every
    other voxel by the majority sign of the band voxels bordering its component."""
    inband = np.zeros(tuple(int(x) for x in shape), bool)
    inband[cc[:, 0], cc[:, 1], cc[:, 2]] = True
    lab, n = ndimage.label(~inband)
    votes = np.zeros(n + 1)
    s = np.where(values < 0, -1.0, 1.0)
    for ax in range(3):
        for step in (-1, 1):
            q = cc.copy()
            q[:, ax] += step
            ok = (q[:, ax] >= 0) & (q[:, ax] < inband.shape[ax])
            lq = lab[q[ok, 0], q[ok, 1], q[ok, 2]]
            np.add.at(votes, lq, s[ok])
    comp_sign = np.where(votes < 0, -1, 1).astype(np.int8)
    comp_sign[0] = 0
    comp_sign[lab[0, 0, 0]] = 1          # the padding around the band is outside
    return comp_sign[lab]


def _weld(V, F, origin):
    """Merge the two copies of each vertex on a shared slab face (they agree to
    rounding error; distinct vertices are ≥ 3e-4 voxel apart since band values are
    kept ≥ 1e-3 from zero); drop unreferenced vertices."""
    z = V[:, 0] - origin        # slab faces lie at origin + k·SLAB
    on_plane = np.flatnonzero(np.isclose(z, np.round(z), rtol=0, atol=1e-9)
                              & (np.round(z).astype(np.int64) % SLAB == 0))
    parent = np.arange(len(V))
    if len(on_plane):
        pairs = cKDTree(V[on_plane]).query_pairs(r=1e-6, output_type="ndarray")
        a, b = on_plane[pairs[:, 0]], on_plane[pairs[:, 1]]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        parent[hi] = lo
        parent = parent[parent]
    Fn = parent[F]
    ok = (Fn[:, 0] != Fn[:, 1]) & (Fn[:, 1] != Fn[:, 2]) & (Fn[:, 0] != Fn[:, 2])
    Fn = Fn[ok]
    ref = np.zeros(len(V), bool)
    ref[Fn.reshape(-1)] = True
    remap = np.cumsum(ref) - 1
    return V[ref], remap[Fn]
