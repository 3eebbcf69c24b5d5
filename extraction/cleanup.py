"""Stage 7 — clean-up of the extracted mesh.

Data form: ``V (n,3) float64``, ``F (m,3) int64`` in; the same out, with no
unreferenced vertices, no faces that repeat a vertex, no duplicated faces, and
outward winding (positive signed volume per closed component).

Positions are never welded here: the collapses already keep one vertex per place
on the surface, and welding two distinct vertices that happen to coincide (two
sides of a thin part) would tear the manifold. The constrained QEM never creates
faces below 1e-10 voxel² of area.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def clean_mesh(V: np.ndarray, F: np.ndarray):
    """Return ``(V', F', vertex_map)`` where ``vertex_map (n',) int64`` gives, for each
    output vertex, the input vertex it came from. Inputs are not modified.

    >>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [5, 5, 5]])
    >>> F = np.array([[0, 1, 2], [0, 3, 1], [0, 2, 3], [1, 3, 2], [0, 0, 1]])
    >>> Vc, Fc, src = clean_mesh(V, F)
    >>> len(Vc), len(Fc), src.tolist()
    (4, 4, [0, 1, 2, 3])
    """
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    F = F[ok]
    if len(F):
        _, keep = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
        F = F[np.sort(keep)]
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    src = np.flatnonzero(used)
    Vo, Fo = V[used], remap[F]
    return Vo, orient_outward(Vo, Fo), src


def orient_outward(V, F):
    """Flip every closed component whose signed volume is negative. ``F`` is assumed
    consistently wound within a component (the extraction preserves the proxy's)."""
    if len(F) == 0:
        return F
    n = len(V)
    g = coo_matrix((np.ones(3 * len(F)), (F.reshape(-1), np.roll(F, 1, axis=1).reshape(-1))), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    fl = lab[F[:, 0]]
    c = V[np.unique(F)].mean(axis=0)
    a, b, cc = V[F[:, 0]] - c, V[F[:, 1]] - c, V[F[:, 2]] - c
    vol = np.einsum("ij,ij->i", a, np.cross(b, cc)) / 6.0
    comp_vol = np.bincount(fl, weights=vol)
    flip = comp_vol[fl] < 0
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return F
