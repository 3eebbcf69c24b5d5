"""Mirror symmetry: a mesh cut at a plane, one half kept and mirrored onto the other.

Data form: ``V (n,3) float64``, ``F (m,3) int64`` in a frame whose coordinate ``axis``
(0, 1, 2) is zero on the plane; out ``(V, F)`` of the same form, its faces ``F[:h]`` the
kept half (on the side ``axis ≥ 0``) and ``F[h:]`` their mirror images in the same order
(``F[h + i]`` mirrors ``F[i]``, wound the other way), so that anything chosen per face of
the half (quads) can be mirrored too. The mirror negates one coordinate, so the result is
symmetric to the last bit; vertices on the plane are shared by both halves.

Faces that cross the plane are clipped at it (Blender's *Symmetrize* does the same). A
vertex within :data:`SNAP` of its shortest edge from the plane is first moved onto it, so
the cut leaves no slivers.

>>> V = np.array([[-1., 0, 0], [1, 0, 0], [1, 1, 0]])
>>> Vs, Fs, half = mirror_half(V, np.array([[0, 1, 2]]), axis=0)
>>> half, len(Fs), sorted(map(tuple, Vs.round(3)))
(2, 4, [(-1.0, 0.0, 0.0), (-1.0, 1.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.5, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0)])
"""

from __future__ import annotations

import numpy as np

from .metrics import face_edges

#: vertices nearer the plane than this share of their shortest edge are put on it
SNAP = 0.25


def _snapped(V, F, axis):
    """``V``'s coordinate ``axis`` with the vertices near the plane put on it (module doc)."""
    E = face_edges(F)
    L = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    shortest = np.full(len(V), np.inf)
    np.minimum.at(shortest, E[:, 0], L)
    np.minimum.at(shortest, E[:, 1], L)
    x = V[:, axis].copy()
    x[np.abs(x) <= SNAP * shortest] = 0.0
    return x


def _clip(V, F, x, axis):
    """The part of ``V, F`` where ``x ≥ 0``: ``(V', F')``, new vertices where edges cross."""
    s = np.sign(x)
    keep_f = [F[(s[F] >= 0).all(axis=1) & ~(s[F] == 0).all(axis=1)]]     # not the faces lying in the plane
    cross = F[(s[F] > 0).any(axis=1) & (s[F] < 0).any(axis=1)]
    Vn, cut = [V], {}

    def at(p, q):                                   # the vertex where edge p–q meets the plane
        key = (min(p, q), max(p, q))
        if key not in cut:
            t = x[p] / (x[p] - x[q])
            P = V[p] + t * (V[q] - V[p])
            P[axis] = 0.0                           # exactly: it is shared with its mirror image
            cut[key] = len(V) + len(cut)
            Vn.append(P[None])
        return cut[key]
    out = []
    for f in cross:
        poly = []
        for k in range(3):
            p, q = int(f[k]), int(f[(k + 1) % 3])
            if s[p] >= 0:
                poly.append(p)
            if s[p] * s[q] < 0:
                poly.append(at(p, q))
        out += [[poly[0], poly[k], poly[k + 1]] for k in range(1, len(poly) - 1)]
    Vc = np.concatenate(Vn)
    Fc = np.concatenate(keep_f + [np.array(out, np.int64).reshape(-1, 3)])
    return Vc, Fc


def mirror_half(V, F, axis: int):
    """``(V', F', h)``: the half of ``V, F`` on the side ``axis ≥ 0`` and its mirror image
    (module doc); ``h`` faces in each half."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64).reshape(-1, 3)
    if axis not in (0, 1, 2):
        raise ValueError(f"axis must be 0, 1 or 2, got {axis!r}")
    x = _snapped(V, F, axis)
    V = V.copy()
    V[:, axis] = x
    Vc, Fc = _clip(V, F, x, axis)
    used = np.unique(Fc)
    remap = np.full(len(Vc), -1, np.int64)
    remap[used] = np.arange(len(used))
    Vh, Fh = Vc[used], remap[Fc]
    Vh[:, axis][Vh[:, axis] == 0.0] = 0.0                   # no −0.0: the plane's vertices mirror onto themselves
    on = Vh[:, axis] == 0.0
    mirror = np.where(on, np.arange(len(Vh)), len(Vh) + np.cumsum(~on) - 1)
    Vm = Vh[~on].copy()
    Vm[:, axis] = -Vm[:, axis]
    return np.concatenate([Vh, Vm]), np.concatenate([Fh, mirror[Fh][:, ::-1]]), len(Fh)
