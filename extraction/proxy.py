"""Stage 3 — the dense proxy: marching cubes of the band SDF.

Data form: a :class:`~.sdf.SparseSDF` in; ``V (n,3) float64`` in the SDF's voxel units
and ``F (m,3) int64`` out: a closed, manifold, outward-wound triangle mesh whose
vertices lie on the grid edges between voxel centres.

The band is processed in slabs of a dense grid (values outside the band are filled
with a positive placeholder); only triangles of cells whose eight corners are all
band voxels are kept, so the placeholder never makes surface. Vertices on shared
grid edges are welded by their edge key.
"""

from __future__ import annotations

import mcubes
import numpy as np

from ..errors import TriflowError
from .sdf import SparseSDF

SLAB = 64  # z-layers of cells per dense slab (memory: R² × (SLAB+1) × 8 bytes)


def proxy_mesh(sdf: SparseSDF) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``sdf`` at level 0 → ``V (n,3) float64`` voxel units, ``F (m,3) int64``."""
    c = sdf.coords.astype(np.int64)
    lo = c.min(axis=0)
    hi = c.max(axis=0)
    size = hi - lo + 1
    if (size < 2).any():
        raise TriflowError("the band is flat: the mesh has no thickness at this resolution")
    fill = float(sdf.half_width) + 1.0
    verts, faces, nv = [], [], 0
    for z0 in range(0, int(size[0]) - 1, SLAB):
        z1 = min(z0 + SLAB, int(size[0]) - 1)          # cells z0..z1-1, corners z0..z1
        sel = (c[:, 0] >= lo[0] + z0) & (c[:, 0] <= lo[0] + z1)
        cs = c[sel] - lo - np.array([z0, 0, 0])
        vol = np.full((z1 - z0 + 1, size[1], size[2]), fill, np.float64)
        inband = np.zeros(vol.shape, bool)
        vol[cs[:, 0], cs[:, 1], cs[:, 2]] = sdf.values[sel]
        inband[cs[:, 0], cs[:, 1], cs[:, 2]] = True
        v, f = mcubes.marching_cubes(vol, 0.0)
        if len(f) == 0:
            continue
        f = f.astype(np.int64)
        cell = np.floor(v[f].mean(axis=1)).astype(np.int64)
        full = np.ones(len(f), bool)
        for dx in (0, 1):
            for dy in (0, 1):
                for dz in (0, 1):
                    full &= inband[cell[:, 0] + dx, cell[:, 1] + dy, cell[:, 2] + dz]
        f = f[full]
        v = v + lo + np.array([z0, 0, 0]) + 0.5
        verts.append(v)
        faces.append(f + nv)
        nv += len(v)
    if not faces:
        raise TriflowError("marching cubes found no surface: the mesh has no inside at this resolution")
    V = np.concatenate(verts)
    F = np.concatenate(faces)
    V, F = _weld(V, F)
    # mcubes winds faces inward for an SDF that is negative inside
    return V, F[:, ::-1].copy()


def _weld(V, F):
    """Merge vertices that sit on the same grid edge; drop unreferenced ones."""
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    q = np.round(V * 4096.0).astype(np.int64)
    uq, first, inv = np.unique(q, axis=0, return_index=True, return_inverse=True)
    inv = inv.reshape(-1)
    Vn = V[first]
    Fn = inv[F]
    ref = np.zeros(len(Vn), bool)
    ref[Fn.reshape(-1)] = True
    remap = np.cumsum(ref) - 1
    ok = (Fn[:, 0] != Fn[:, 1]) & (Fn[:, 1] != Fn[:, 2]) & (Fn[:, 0] != Fn[:, 2])
    return Vn[ref], remap[Fn[ok]]
