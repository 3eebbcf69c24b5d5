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

Marching cubes is libigl's, its output put in PyMCubes' order (:func:`marching_cubes`):
the same vertices, faces and order that PyMCubes 0.1.6 gives (tested), from a library
with wheels for every Python Blender embeds.
"""

from __future__ import annotations

import igl
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from ..errors import TriflowError
from .sdf import SparseSDF

SLAB = 64  # z-layers of cells per dense slab (memory: R² × (SLAB+1) × 8 bytes)
# plus the sign grid: R³ bytes, and its component labels: 4·R³ bytes


def proxy_mesh(sdf: SparseSDF) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of ``sdf`` at level 0 → ``V (n,3) float64`` voxel units, ``F (m,3) int64``.

    >>> import trimesh
    >>> from triflow.extraction.sdf import voxel_sdf
    >>> box = trimesh.creation.box((2, 2, 2))
    >>> Vp, Fp = proxy_mesh(voxel_sdf(box.vertices, box.faces, 32))
    >>> len(Fp), trimesh.Trimesh(Vp, Fp, process=False).is_watertight
    (5804, True)
    """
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
        v, f = marching_cubes(vol)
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
    # marching_cubes winds faces inward for an SDF that is negative inside
    return V, F[:, ::-1].copy()


# PyMCubes' cube corners 0–7 are (0,0,0) (1,0,0) (1,1,0) (0,1,0) and the same at z + 1; edge
# e joins _EDGES[e]. A vertex is made by the first cube (x, then y, then z order) that has
# its edge, and within a cube in the order of _EDGE_RANK (the 3 edges at the cube's far
# corner first, then the boundary edges only the first cube on a face owns).
_CORNERS = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)])
_EDGES = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
_EDGE_RANK = np.argsort([6, 5, 10, 0, 1, 2, 3, 4, 7, 8, 9, 11])
_EDGE_ID = np.full((3, 2, 2, 2), -1, np.int64)      # (axis, low corner in the cube) → edge
for _e, (_a, _b) in enumerate(_EDGES):
    _EDGE_ID[(int(np.flatnonzero(_CORNERS[_a] != _CORNERS[_b])[0]), *np.minimum(_CORNERS[_a], _CORNERS[_b]))] = _e


def marching_cubes(vol: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Level 0 of a dense ``vol (nx,ny,nz) float64`` (no value exactly 0): ``V (n,3)`` in
    index units and ``F (m,3) int64`` wound inward where ``vol`` is negative inside,
    vertex for vertex and face for face as ``mcubes.marching_cubes(vol, 0.0)``.

    >>> x, y, z = np.mgrid[:8, :8, :8]
    >>> V, F = marching_cubes(np.sqrt((x - 3.5) ** 2 + (y - 3.5) ** 2 + (z - 3.5) ** 2) - 2.2)
    >>> V.shape, F.shape
    ((96, 3), (188, 3))
    """
    shape = np.array(vol.shape)
    if (shape < 2).any():
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    # only the cubes the surface crosses go to igl (its sparse form: corner values, corner
    # positions and each cube's 8 corners in _CORNERS order)
    inside = vol < 0
    n = np.zeros(tuple(shape - 1), np.int8)
    for c in _CORNERS:
        n += inside[c[0]:shape[0] - 1 + c[0], c[1]:shape[1] - 1 + c[1], c[2]:shape[2] - 1 + c[2]]
    cubes = np.argwhere((n > 0) & (n < 8))
    if len(cubes) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64)
    corners = (cubes[:, None, :] + _CORNERS[None]).reshape(-1, 3)
    key, gi = np.unique(np.ravel_multi_index(corners.T, vol.shape), return_inverse=True)
    gv = np.stack(np.unravel_index(key, vol.shape), 1).astype(np.float64)
    V, F, _ = igl.marching_cubes(-vol.reshape(-1)[key], gv, gi.reshape(-1, 8).astype(np.int64), 0.0)
    rows = np.arange(len(V))
    low = np.floor(V).astype(np.int64)
    axis = np.argmax(V - low > 0, axis=1)                 # the edge's axis: the one coordinate off the grid
    cube = np.minimum(np.maximum(low - 1, 0), shape - 2)  # the first cube holding the edge ...
    cube[rows, axis] = low[rows, axis]
    at = low - cube                                       # ... and where in it the edge lies
    edge = _EDGE_ID[axis, at[:, 0], at[:, 1], at[:, 2]]
    order = np.lexsort((_EDGE_RANK[edge], cube[:, 2], cube[:, 1], cube[:, 0]))
    new = np.empty_like(order)
    new[order] = rows
    fc = np.floor(V[F].mean(axis=1)).astype(np.int64)     # faces: by cube, the table's order within
    return V[order], new[F][np.lexsort((fc[:, 2], fc[:, 1], fc[:, 0]))].astype(np.int64)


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
