"""Edge swaps towards the input surface: the connectivity half of the surface fit.

Data form: voxel-unit ``V (n,3) float64``, ``F (m,3) int64`` (an extraction's triangle
mesh; its vertices never move here) and the reference :class:`~.fit.Surface`; out, the
faces with some interior edges swapped, same shape.

The fit (:func:`~.fit.fit_surface`) moves vertices and keeps the faces; but a quad of
four well-placed vertices can still be split along the wrong diagonal: a ridge where the
input has a valley, a fold across a cylinder's strip where the artist ran the edge along
it. Hoppe et al. (1993) fit with both moves; :func:`swap_edges` is the second one: an
interior edge ``a–b`` between ``(a, b, c)`` and ``(b, a, d)`` becomes ``c–d`` when the
two new triangles lie closer to the surface (the integral of the squared distance of
fixed barycentric samples, exact closest points) by a clear margin, neither folds
against the pair it replaces, and neither is a new sliver. A face that already pairs
with a neighbour into a flat quad (the quad ratio's 5°) keeps its edges: swapping it away
would trade a quad for the distance. Independent swaps are made in rounds, the largest
gains first, until none is left.

:func:`pair_swaps` is the quads' half: a nearest-vertex field joins two vertices only where
their regions touch, and where a third vertex stands nearer the middle of an edge than its
ends (an obtuse corner across it) their regions do not, so the dual takes the other diagonal
and the two triangles on each side of that edge pair into no quad (on the judged meshes most
artist edges lost between two recovered vertices are such edges, docs/experiments.md). An
interior edge whose two faces are both left out of the quad ratio's matching is swapped
where a swapped face then pairs, and the surface stays as near.
"""

from __future__ import annotations

import numpy as np

from .metrics import _Edges, _face_normals, _max_matching, _quad_candidates

#: barycentric sample points of a triangle (the centre, three inner and three edge points):
#: the squared distance to the surface is integrated over these
_BARY = np.array([[1 / 3, 1 / 3, 1 / 3],
                  [2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3],
                  [1 / 2, 1 / 2, 0.0], [0.0, 1 / 2, 1 / 2], [1 / 2, 0.0, 1 / 2]])
#: a swap must lower the pair's squared-distance integral by this share of it ...
GAIN = 0.2
#: ... and by at least this much (voxel⁴: area × squared distance), so that pairs on
#: near-flat parts stay as they are
MIN_GAIN = 0.01
#: smallest angle (degrees) a swap may create where the pair it replaces had none smaller
SLIVER_DEG = 10.0
#: a face that meets a neighbour within this dihedral (degrees) is in a quad of the result
#: (the quad ratio's 5°): its edges are not swapped (``None``: every pair's may be)
QUAD_DEG = 5.0
#: most rounds of independent swaps
ROUNDS = 10
#: :func:`pair_swaps`: a swap may raise the pair's squared-distance integral by this share
#: of it plus :data:`MIN_GAIN` at most
PAIR_SLACK = 0.1
#: the fit's rounds after the swaps (:func:`~.pipeline.fit_and_swap`): the vertices follow
#: the new faces
REFIT_ROUNDS = 5
#: ... holding the settled vertices (an exact field's, at the artist's) this many times as
#: hard as the first fit: their new faces otherwise slide them off (issue 22's recovery)
REFIT_HOLD = 10.0


def swap_edges(V, F, surface, *, gain: float = GAIN, min_gain: float = MIN_GAIN,
               sliver_deg: float = SLIVER_DEG, rounds: int = ROUNDS, keep=None,
               quad_deg: float | None = QUAD_DEG) -> np.ndarray:
    """``F (m,3)`` with interior edges swapped where the swapped pair lies nearer
    ``surface`` (see the module). ``keep`` (``(k,2)`` vertex pairs, or ``None``): edges
    never swapped away (the hard edges followed). Returns a new array; the input is not
    modified.

    A bent square split along the diagonal the surface does not fold along is swapped:

    >>> import numpy as np
    >>> from triflow.extraction.fit import Surface
    >>> V = np.array([[0, 0, 1], [4, 0, 0], [4, 4, 1], [0, 4, 0.]])      # folded along 0–2
    >>> F = swap_edges(V, [[0, 1, 3], [1, 2, 3]], Surface(V, np.array([[0, 1, 2], [0, 2, 3]])))
    >>> sorted(map(tuple, np.sort(F, axis=1).tolist()))
    [(0, 1, 2), (0, 2, 3)]
    """
    V, F, n, keep = _inputs(V, F, keep)
    cos_sliver = np.cos(np.radians(sliver_deg))
    stale = np.ones(len(F), bool)       # faces whose pairs may have a swap to make
    for _ in range(rounds):
        pairs, fresh, key = _pairs(F, n)
        sel = fresh & ~np.isin(key, keep) & (stale[pairs[:, 0]] | stale[pairs[:, 1]])
        if quad_deg is not None:         # a face already in a flat quad stays in it
            in_quad = _in_flat_pair(V, F, pairs, np.cos(np.radians(quad_deg)))
            sel &= ~(in_quad[pairs[:, 0]] | in_quad[pairs[:, 1]])
        cand = pairs[sel]
        if len(cand) == 0:
            break
        f, g, a, b, c, d = cand.T
        t2, t3, old, new, shape = _swap_costs(V, cand, surface, cos_sliver)
        idx = np.flatnonzero(shape & (old - new > np.maximum(gain * old, min_gain)))
        idx = idx[np.argsort(old[idx] - new[idx])[::-1]]
        stale[:] = False
        made = _independent(idx, f, g, c, d, len(F), n, stale)
        if len(made) == 0:
            break
        F[f[made]], F[g[made]] = t2[made], t3[made]
    return F


def pair_swaps(V, F, surface, *, slack: float = PAIR_SLACK, sliver_deg: float = SLIVER_DEG,
               rounds: int = ROUNDS, keep=None, quad_deg: float = QUAD_DEG, free: int = 2) -> np.ndarray:
    """``F (m,3)`` with interior edges swapped where the swap lets a triangle pair into a
    flat convex quad (the quad ratio's, within ``quad_deg``) that no quad holds now (see
    the module): both faces of the edge unpaired in the quad ratio's matching (``free=1``:
    one of them; a round that leaves fewer faces paired is then not made), the swap
    unfolded, no new sliver, the pair's distance to ``surface`` raised by ``slack`` of it
    (plus :data:`MIN_GAIN`) at most, and a swapped face paired in the matching after it
    (else it is undone). The number of quads never falls. ``keep``: edges never swapped
    away. A new array; the input is not modified.

    A square with a bent-down triangle under its edge 0–1 (obtuse at 4): the field's
    regions of 0 and 1 do not touch, so the square came back split through 4, in no quad;
    swapped, the square is a quad again:

    >>> from triflow.extraction.fit import Surface
    >>> V = np.array([[0., 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0], [1, -0.4, -0.4]])
    >>> artist = Surface(V, np.array([[0, 1, 2], [0, 2, 3], [0, 4, 1]]))
    >>> G = pair_swaps(V, np.array([[0, 4, 2], [4, 1, 2], [0, 2, 3]]), artist)
    >>> sorted(map(tuple, np.sort(G, axis=1).tolist()))
    [(0, 1, 2), (0, 1, 4), (0, 2, 3)]
    """
    V, F, n, keep = _inputs(V, F, keep)
    cos_sliver = np.cos(np.radians(sliver_deg))
    paired = _paired(V, F, quad_deg)
    for _ in range(rounds):
        pairs, fresh, key = _pairs(F, n)
        lone = ~paired[pairs[:, 0]] & ~paired[pairs[:, 1]] if free == 2 else \
            ~paired[pairs[:, 0]] | ~paired[pairs[:, 1]]
        sel = fresh & ~np.isin(key, keep) & lone
        if not sel.any():
            break
        f, g, a, b, c, d = pairs[sel].T
        t2, t3, old, new, shape = _swap_costs(V, pairs[sel], surface, cos_sliver)
        idx = np.flatnonzero(shape & (new <= old * (1 + slack) + MIN_GAIN))
        idx = idx[np.argsort(new[idx] - old[idx], kind="stable")]
        made = _independent(idx, f, g, c, d, len(F), n, np.zeros(len(F), bool))
        if len(made) == 0:
            break
        G, now = _swapped(V, F, f, g, t2, t3, made, quad_deg)
        good = now[f[made]] | now[g[made]]
        if not good.all():                             # undone: the swaps that paired nothing
            made = made[good]
            if len(made) == 0:
                break
            G, now = _swapped(V, F, f, g, t2, t3, made, quad_deg)
        if now.sum() <= paired.sum():
            break
        F, paired = G, now
    return F


def _inputs(V, F, keep):
    """``(V, a copy of F, n, keep's edge keys)`` as the swaps take them."""
    V = np.asarray(V, np.float64)
    n = len(V)
    keep = np.zeros(0, np.int64) if keep is None or len(keep) == 0 else \
        _key(*np.asarray(keep, np.int64).T, n)
    return V, np.array(F, np.int64, copy=True), n, keep


def _swap_costs(V, cand, surface, cos_sliver):
    """For the swaps ``cand`` (rows of :func:`_pairs`): the new faces ``t2, t3``, the pair's
    squared-distance integral before and after, and whether the swap's shape is allowed
    (unfolded, no new sliver)."""
    f, g, a, b, c, d = cand.T
    t0, t1, t2, t3 = (np.stack(t, 1) for t in ((a, b, c), (b, a, d), (c, a, d), (d, b, c)))
    old = _error(V, t0, surface) + _error(V, t1, surface)
    new = _error(V, t2, surface) + _error(V, t3, surface)
    shape = _unfolded(V, a, b, c, d) & (~(_has_sliver(V, t2, cos_sliver) | _has_sliver(V, t3, cos_sliver)) |
                                        _has_sliver(V, t0, cos_sliver) | _has_sliver(V, t1, cos_sliver))
    return t2, t3, old, new, shape


def _swapped(V, F, f, g, t2, t3, made, quad_deg):
    """``F`` with the swaps ``made`` and the faces its quad matching then pairs."""
    G = F.copy()
    G[f[made]], G[g[made]] = t2[made], t3[made]
    return G, _paired(V, G, quad_deg)


def _paired(V, F, quad_deg) -> np.ndarray:
    """``(m,) bool``: the faces the quad ratio's matching pairs (within ``quad_deg``)."""
    out = np.zeros(len(F), bool)
    pairs, quality = _quad_candidates(V, F, float(quad_deg), 185.0)
    if len(pairs):
        out[pairs[_max_matching(len(F), pairs, quality)].ravel()] = True
    return out


def _independent(idx, f, g, c, d, m, n, stale) -> np.ndarray:
    """Of the swaps ``idx`` (best first), those that share no face and make no edge twice;
    the faces of the others are marked ``stale`` (tried again next round), and so are the
    faces swapped."""
    used = np.zeros(m, bool)
    made, edges = [], set()
    for i in idx:
        key = min(c[i], d[i]) * n + max(c[i], d[i])
        if used[f[i]] or used[g[i]] or key in edges:
            stale[f[i]] = stale[g[i]] = True
            continue
        used[f[i]] = used[g[i]] = True
        edges.add(key)
        made.append(i)
    made = np.array(made, np.int64)
    stale[f[made]] = stale[g[made]] = True
    return made


def _key(a, b, n):
    """The undirected edge ``a–b``'s key among ``n`` vertices."""
    return np.minimum(a, b) * n + np.maximum(a, b)


def _pairs(F, n):
    """``(pairs (k,6), fresh (k,) bool, key (k,))``: ``f, g, a, b, c, d`` for each manifold
    interior edge ``a–b`` of faces ``f = (a, b, c)`` and ``g = (b, a, d)`` (wound one way,
    ``c ≠ d``); whether its swap ``c–d`` is not an edge already; and its edge's key."""
    E = _Edges(F)
    h, k = E.pairs()
    a, b, c, d = E.frm[h], E.to[h], E.opp[h], E.opp[k]
    ok = (E.frm[k] == b) & (E.to[k] == a) & (c != d)
    fresh = ~np.isin(_key(c, d, n), _key(E.frm, E.to, n))
    return np.stack([E.face[h], E.face[k], a, b, c, d], 1)[ok], fresh[ok], _key(a, b, n)[ok]


def _error(V, T, surface) -> np.ndarray:
    """``(k,)``: each triangle's area × the mean squared distance of its samples to the surface."""
    P = np.einsum("sj,kjd->ksd", _BARY, V[T])
    C = surface.project(P.reshape(-1, 3))[0].reshape(P.shape)
    sq = ((P - C) ** 2).sum(-1).mean(1)
    area = 0.5 * np.linalg.norm(np.cross(V[T[:, 1]] - V[T[:, 0]], V[T[:, 2]] - V[T[:, 0]]), axis=1)
    return area * sq


def _normal(V, a, b, c):
    return np.cross(V[b] - V[a], V[c] - V[a])


def _unfolded(V, a, b, c, d) -> np.ndarray:
    """The swap keeps both new triangles facing the way the pair did (the quad is convex
    seen along the pair's normal) and neither degenerate."""
    n_old = _normal(V, a, b, c) + _normal(V, b, a, d)
    n1, n2 = _normal(V, c, a, d), _normal(V, d, b, c)
    tiny = 1e-12 * np.maximum((n_old ** 2).sum(1), 1e-300)
    return ((n1 * n_old).sum(1) > 0) & ((n2 * n_old).sum(1) > 0) & ((n1 ** 2).sum(1) > tiny) & \
        ((n2 ** 2).sum(1) > tiny)


def _in_flat_pair(V, F, pairs, cos_min) -> np.ndarray:
    """``(m,) bool``: the faces that meet a neighbour across one of ``pairs``
    (:func:`_pairs`) at a dihedral whose cosine is at least ``cos_min`` (a quad of the quad
    ratio's, convex or not)."""
    N = _face_normals(V, F)[0]
    flat = (N[pairs[:, 0]] * N[pairs[:, 1]]).sum(1) >= cos_min
    out = np.zeros(len(F), bool)
    out[pairs[flat, 0]] = out[pairs[flat, 1]] = True
    return out


def _has_sliver(V, T, cos_max) -> np.ndarray:
    """Whether a triangle has an angle smaller than the one whose cosine is ``cos_max``."""
    out = np.zeros(len(T), bool)
    for k in range(3):
        p, q, r = V[T[:, k]], V[T[:, (k + 1) % 3]], V[T[:, (k + 2) % 3]]
        u, w = q - p, r - p
        nu, nw = np.linalg.norm(u, axis=1), np.linalg.norm(w, axis=1)
        cos = (u * w).sum(1) / np.maximum(nu * nw, 1e-300)
        out |= cos > cos_max
    return out
