"""Stage 7 — clean-up of the extracted mesh.

Data form: ``V (n,3) float64``, ``F (m,3) int64`` in; the same out, with no
unreferenced or duplicate vertices, no degenerate or duplicate faces, and outward
winding (positive signed volume per closed component).
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components


def clean_mesh(V: np.ndarray, F: np.ndarray, eps: float = 1e-12):
    """Return ``(V', F', vertex_map)`` where ``vertex_map (n',) int64`` gives, for each
    output vertex, the input vertex it came from. Inputs are not modified."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    # weld exact duplicates
    uq, first, inv = np.unique(V, axis=0, return_index=True, return_inverse=True)
    F = inv.reshape(-1)[F]
    src = first
    Vw = V[first]
    ok = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    F = F[ok]
    a, b, c = Vw[F[:, 0]], Vw[F[:, 1]], Vw[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    F = F[area > eps]
    # duplicate faces (same vertex set): keep the first
    if len(F):
        _, keep = np.unique(np.sort(F, axis=1), axis=0, return_index=True)
        F = F[np.sort(keep)]
    used = np.zeros(len(Vw), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    Vo, Fo, src = Vw[used], remap[F], src[used]
    Fo = orient_outward(Vo, Fo)
    return Vo, Fo, src


def orient_outward(V, F):
    """Flip every closed component whose signed volume is negative. ``F`` is assumed
    consistently wound within a component (the extraction preserves the proxy's)."""
    if len(F) == 0:
        return F
    n = len(V)
    g = coo_matrix((np.ones(3 * len(F)), (F.reshape(-1), np.roll(F, 1, axis=1).reshape(-1))), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    fl = lab[F[:, 0]]
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    vol = np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0
    comp_vol = np.bincount(fl, weights=vol)
    flip = comp_vol[fl] < 0
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return F
