"""UVs carried from a source mesh to a result, per face corner, never across a seam.

Data form: the source as triangles ``Vs (n,3) float64``, ``Fs (m,3) int64`` with the UV of
each triangle corner ``UVs (m,3,2) float64``; the result as polygon centres ``C (p,3)`` and
its face corners ``X (l,3)`` (positions) with the polygon each belongs to, ``poly (l,)
int64``; out, the UV of each corner ``(l,2) float64``.

A UV *island* is a set of source triangles joined across edges whose two sides carry the
same UVs; a seam is an edge where they differ. Interpolating the UVs of whatever triangle is
nearest each corner (Blender's Data Transfer) gives a polygon near a seam corners from two
islands, and it then spans the texture between them. Here each result polygon takes the
island of the source triangle nearest its centre, and each of its corners the UVs of the
nearest point of *that island* (barycentric), so a polygon's UVs are all from one island.

>>> Vs = np.array([[0., 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
>>> Fs = np.array([[0, 1, 2], [0, 2, 3]])
>>> UVs = np.array([[[0, 0], [1, 0], [1, 1]], [[5, 5], [6, 6], [5, 6]]], float)   # two islands
>>> uv_islands(Fs, UVs).tolist()
[0, 1]
>>> C = np.array([[0.75, 0.25, 0]]); X = np.array([[0., 0, 0], [1, 0, 0], [1, 1, 0]])
>>> transfer_uvs(Vs, Fs, UVs, C, X, np.zeros(3, np.int64)).tolist()
[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]
"""

from __future__ import annotations

import igl
import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

#: two UVs are the same (no seam between them) when within this, in UV units
SAME_UV = 1e-6


def uv_islands(Fs, UVs) -> np.ndarray:
    """The island ``(m,) int64`` of each source triangle, numbered from 0 (module doc)."""
    Fs, UVs = np.asarray(Fs, np.int64), np.asarray(UVs, np.float64)
    m = len(Fs)
    if m == 0:
        return np.zeros(0, np.int64)
    k = np.arange(3)
    a, b = Fs[:, k].ravel(), Fs[:, (k + 1) % 3].ravel()              # half-edges a → b
    ua, ub = UVs[:, k].reshape(-1, 2), UVs[:, (k + 1) % 3].reshape(-1, 2)
    tri = np.repeat(np.arange(m), 3)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    flip = a > b                                                    # UVs at (lo, hi) for both sides
    u_lo, u_hi = np.where(flip[:, None], ub, ua), np.where(flip[:, None], ua, ub)
    order = np.lexsort((hi, lo))
    lo, hi, u_lo, u_hi, tri = lo[order], hi[order], u_lo[order], u_hi[order], tri[order]
    same_edge = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])
    same_uv = (np.abs(u_lo[1:] - u_lo[:-1]).max(1) <= SAME_UV) & (np.abs(u_hi[1:] - u_hi[:-1]).max(1) <= SAME_UV)
    join = same_edge & same_uv                                      # consecutive sides of one edge, no seam
    i, j = tri[:-1][join], tri[1:][join]
    graph = sp.coo_matrix((np.ones(len(i)), (i, j)), shape=(m, m))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def transfer_uvs(Vs, Fs, UVs, C, X, poly) -> np.ndarray:
    """The UV ``(l,2)`` of each result corner: from the nearest point of the island of the
    source triangle nearest its polygon's centre (module doc)."""
    Vs, Fs, UVs = np.asarray(Vs, np.float64), np.asarray(Fs, np.int64), np.asarray(UVs, np.float64)
    C, X, poly = np.asarray(C, np.float64), np.asarray(X, np.float64), np.asarray(poly, np.int64)
    island = uv_islands(Fs, UVs)
    _, near, _ = igl.point_mesh_squared_distance(C, Vs, Fs)
    corner_island = island[near][poly]
    out = np.zeros((len(X), 2))
    for k in np.unique(corner_island):
        tris = np.flatnonzero(island == k)
        at = np.flatnonzero(corner_island == k)
        _, t, P = igl.point_mesh_squared_distance(X[at], Vs, Fs[tris])
        f = tris[t]
        A, B, D = (Vs[Fs[f, c]] for c in range(3))
        w = igl.barycentric_coordinates(P, A, B, D)
        out[at] = np.einsum("lc,lcd->ld", w, UVs[f])
    return out
