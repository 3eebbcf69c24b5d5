"""Stage 7 — clean-up of the extracted mesh, and removal of whole parts.

Data form: ``V (n,3) float64``, ``F (m,3) int64`` in; the same out, with no
unreferenced vertices, no faces that repeat a vertex, no duplicated faces, and
outward winding (positive signed volume per closed component).

Parts (connected components) are removed whole, never cut: :func:`drop_small_parts`
drops the specks smaller than the grid resolves (used on the proxy), and
:func:`keep_largest_parts` keeps the largest parts that fit a face budget (used when
a hard cap cannot be met by collapses alone: every closed part needs ≥ 4 faces).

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
    fl = _face_parts(len(V), F)
    c = V[np.unique(F)].mean(axis=0)
    a, b, cc = V[F[:, 0]] - c, V[F[:, 1]] - c, V[F[:, 2]] - c
    vol = np.einsum("ij,ij->i", a, np.cross(b, cc)) / 6.0
    comp_vol = np.bincount(fl, weights=vol)
    flip = comp_vol[fl] < 0
    F = F.copy()
    F[flip] = F[flip][:, ::-1]
    return F


def _face_parts(n: int, F) -> np.ndarray:
    """The connected component of each face of ``F (m,3)`` over ``n`` vertices, ``(m,) int64``
    numbered 0…k−1."""
    g = coo_matrix((np.ones(3 * len(F)), (F.reshape(-1), np.roll(F, 1, axis=1).reshape(-1))), shape=(n, n))
    _, lab = connected_components(g, directed=False)
    _, fp = np.unique(lab[F[:, 0]], return_inverse=True)
    return fp.reshape(-1)


def parts(V, F):
    """``(face_part (m,) int64, area (k,) float64)``: the connected component of each
    face (numbered 0…k−1) and each component's surface area."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    fp = _face_parts(len(V), F)
    a = 0.5 * np.linalg.norm(np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]]), axis=1)
    return fp, np.bincount(fp, weights=a)


def _subset(V, F, keep_face):
    F = F[keep_face]
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    return V[used], remap[F], np.flatnonzero(used)


def drop_small_parts(V, F, min_area: float, held=None):
    """Remove the parts of area below ``min_area`` (the mesh's units²), always keeping
    the largest and any part with a vertex of ``held (n,) bool``. Returns ``(V', F',
    vertex_map (n',), dropped)``.

    >>> V = np.array([[0., 0, 0], [4, 0, 0], [0, 4, 0], [0, 0, 4],
    ...               [9, 9, 9], [9.1, 9, 9], [9, 9.1, 9], [9, 9, 9.1]])
    >>> F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3],
    ...               [4, 6, 5], [4, 5, 7], [4, 7, 6], [5, 6, 7]])
    >>> Vd, Fd, src, dropped = drop_small_parts(V, F, 1.0)
    >>> len(Fd), src.tolist(), dropped
    (4, [0, 1, 2, 3], 1)
    """
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    if len(F) == 0:
        return V, F, np.arange(len(V)), 0
    fp, area = parts(V, F)
    small = area < min_area
    small[np.argmax(area)] = False
    if held is not None:
        f = np.flatnonzero(np.asarray(held, bool)[F].any(axis=1))
        small[fp[f]] = False
    Vo, Fo, src = _subset(V, F, ~small[fp])
    return Vo, Fo, src, int(np.count_nonzero(small))


def keep_largest_parts(V, F, max_faces: int):
    """The largest parts (by area) whose faces fit ``max_faces`` together: parts are
    taken largest first, each kept when it still fits (the largest always). Returns ``(V', F',
    vertex_map (n',), dropped)``; the mesh is returned whole when it already fits."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    if len(F) <= max_faces:
        return V, F, np.arange(len(V)), 0
    fp, area = parts(V, F)
    count = np.bincount(fp, minlength=len(area))
    keep, total = np.zeros(len(area), bool), 0
    for k, p in enumerate(np.argsort(-area, kind="stable")):
        if k == 0 or total + count[p] <= max_faces:
            keep[p], total = True, total + count[p]
    Vo, Fo, src = _subset(V, F, keep[fp])
    return Vo, Fo, src, int(np.count_nonzero(~keep))
