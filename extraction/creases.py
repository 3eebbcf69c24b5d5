"""Hard edges: the input's creases, and the result's edges laid along them (issue 25).

Data form: voxel-unit meshes ``V (n,3) float64``, ``F (m,3) int64``; the creases as
:class:`Creases` (segments ``A, B (s,3)`` of polylines, each segment's chain and arc length).

The field's vertices are on the voxel grid's scale, so a crease of the input is followed
only where vertices happen to lie on it; rounded by the field and the fit, the faces
beside it cut across (docs/experiments.md, "Hard edges, measured"). :func:`find_creases`
finds the input's creases: edges whose faces meet at more than the angle, kept only where
the input is flat on both hands for :data:`~..options.CREASE_PROBE` voxels (so the
one-voxel steps that marching cubes leaves on a scan or a voxel remesh are no creases,
while a chamfer narrower than that, which the grid cannot resolve, is none either), joined
into chains cut at junctions and at turns. :func:`follow_creases` moves the result's
vertices that lie near a chain onto it (within :data:`~..options.CREASE_SNAP` of their
edges' mean length, the nearest one where two would land together, a chain's ends to
the vertex nearest them) and flips the edges between consecutive ones, so that edges run
along the crease. The face count does not change; the surface fit then holds the moved
vertices where they are (:func:`~.fit.fit_surface`'s anchor).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..errors import TriflowError
from ..options import (CREASE_INSIDE, CREASE_MARKED_INSIDE, CREASE_MARKED_SLACK, CREASE_MIN_LENGTH, CREASE_PROBE,
                       CREASE_LINE, CREASE_MERGE, CREASE_REGION_LENGTH, CREASE_SIDE, CREASE_SNAP, CREASE_STRIP,
                       CREASE_TOL, CREASE_TURN)
from .metrics import _Edges, _face_normals, face_edges
from .flips import move_unless_turned


@dataclass
class Creases:
    """Crease chains as segments ``A (s,3)`` → ``B (s,3)`` (voxel units); ``chain (s,)``
    each segment's chain, ``t0 (s,)`` the arc length at ``A`` along it, ``ends (c,2)`` each
    chain's end nodes (input vertex ids: chains meeting at a junction share one)."""

    A: np.ndarray
    B: np.ndarray
    chain: np.ndarray
    t0: np.ndarray
    ends: np.ndarray
    end_points: np.ndarray         # (c,2,3) the ends' positions
    marked: np.ndarray | None = None   # (s,) bool: segments the user marked (None: none)

    def __len__(self) -> int:
        return len(self.ends)

    @property
    def length(self) -> float:
        return float(np.linalg.norm(self.B - self.A, axis=1).sum())

    def moved(self, src, dst) -> "Creases":
        """The same chains in the voxel units of the :class:`~.meshin.Frame` ``dst``, from
        those of ``src`` (another grid of the same input: a uniform scale and a shift)."""
        def f(P):
            return dst.to_voxel(src.to_world(P.reshape(-1, 3))).reshape(P.shape)
        return Creases(f(self.A), f(self.B), self.chain, self.t0 * (dst.scale / src.scale), self.ends,
                       f(self.end_points), self.marked)


def find_creases(V, F, angle: float = 30.0, *, surface=None, probe: float = CREASE_PROBE,
                 min_length: float = CREASE_MIN_LENGTH, turn: float = CREASE_TURN, marked=None) -> Creases:
    """The creases of ``V (n,3)``, ``F (m,3)`` (voxel units): manifold edges whose faces'
    normals are more than ``angle`` degrees apart and whose two sides each stay within half
    that angle (at most 20°) of their face's plane ``probe`` voxels away (probed on
    ``surface``, a :class:`~.fit.Surface` of the same mesh, built when ``None``), joined into
    chains cut where three or more meet and where a chain turns by more than ``turn``
    degrees; chains shorter than ``min_length`` voxels are dropped. ``marked (k,2)``: vertex
    pairs that are creases whatever their angle (edges the user marked sharp or as seams).

    A box 20 voxels a side, subdivided flat, has its 12 edges as creases, 240 voxels in all:

    >>> import trimesh
    >>> box = trimesh.creation.box((20, 20, 20)).subdivide().subdivide()
    >>> c = find_creases(box.vertices, box.faces)
    >>> len(c), round(c.length, 6)
    (12, 240.0)
    """
    from .fit import Surface
    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    if not 0.0 < angle < 180.0:
        raise TriflowError(f"the crease angle must be between 0 and 180 degrees, got {angle}")
    N, _ = _face_normals(V, F)
    E = _Edges(F)
    h1, h2 = E.pairs()
    f, g = E.face[h1], E.face[h2]
    a, b = E.frm[h1], E.to[h1]
    cos = np.einsum("ij,ij->i", N[f], N[g])
    ok = (np.linalg.norm(N[f], axis=1) > 0) & (np.linalg.norm(N[g], axis=1) > 0) & (E.frm[h2] != a)
    sharp = ok & (cos < np.cos(np.radians(angle)))
    a, b, f, g, cos = a[sharp], b[sharp], f[sharp], g[sharp], cos[sharp]
    if len(a):
        surface = surface if surface is not None else Surface(V, F)
        tol = np.minimum(0.5 * np.degrees(np.arccos(np.clip(cos, -1, 1))), 20.0)
        flat = _flat_side(V, F, N, a, b, f, E.opp[h1][sharp], surface, probe, tol)
        flat &= _flat_side(V, F, N, a, b, g, E.opp[h2][sharp], surface, probe, tol)
        a, b = a[flat], b[flat]
    keys = set()
    if marked is not None and len(marked):
        M = np.sort(np.asarray(marked, np.int64), axis=1)
        keys = set(map(tuple, M.tolist()))
        both = np.unique(np.concatenate([np.sort(np.stack([a, b], 1), axis=1), M]), axis=0)
        both = both[both[:, 0] != both[:, 1]]
        a, b = both[:, 0], both[:, 1]
    return _chains(V, a, b, min_length, turn, keys)


def surface_creases(surface, angle: float) -> Creases:
    """:func:`find_creases` of a :class:`~.fit.Surface`'s mesh, found once per angle, with
    its ``marked`` edges where it is the input's own (:func:`~.fit.input_surface`)."""
    if angle not in surface.creases:
        surface.creases[angle] = find_creases(surface.V, surface.F, angle, surface=surface,
                                              marked=surface.marked if surface.own else None)
    return surface.creases[angle]


def _flat_side(V, F, N, a, b, face, opp, surface, probe, tol_deg):
    """Whether the input, ``probe`` voxels from edge ``a b`` across ``face`` (whose third
    corner is ``opp``), lies on ``face``'s plane within ``probe / 4`` and faces as it does
    within ``tol_deg``."""
    d = V[b] - V[a]
    d /= np.maximum(np.linalg.norm(d, axis=1), 1e-300)[:, None]
    u = V[opp] - V[a]
    u -= np.einsum("ij,ij->i", u, d)[:, None] * d
    u /= np.maximum(np.linalg.norm(u, axis=1), 1e-300)[:, None]
    P = 0.5 * (V[a] + V[b]) + probe * u
    C, hit = surface.project(P)
    near = np.linalg.norm(C - P, axis=1) <= 0.25 * probe
    return near & (np.einsum("ij,ij->i", N[hit], N[face]) >= np.cos(np.radians(tol_deg)))


def _chains(V, a, b, min_length, turn, marked=frozenset()) -> Creases:
    """The crease edges ``a–b`` joined into chains (cut at nodes of degree ≠ 2 and at
    turns sharper than ``turn`` degrees), those at least ``min_length`` long; ``marked``,
    the ``(lo, hi)`` vertex pairs the user marked."""
    n = len(V)
    deg = np.bincount(np.concatenate([a, b]), minlength=n) if len(a) else np.zeros(n, np.int64)
    nbr = {}
    for x, y in zip(a.tolist(), b.tolist()):
        nbr.setdefault(x, []).append(y)
        nbr.setdefault(y, []).append(x)
    cut = deg != 2
    cos_turn = np.cos(np.radians(turn))
    for v, (p, q) in ((v, ns) for v, ns in nbr.items() if len(ns) == 2):
        e1, e2 = V[v] - V[p], V[q] - V[v]
        if np.dot(e1, e2) < cos_turn * np.linalg.norm(e1) * np.linalg.norm(e2):
            cut[v] = True
    used, chains = set(), []
    starts = [v for v in nbr if cut[v]] + list(nbr)          # open chains first, then loops
    for s in starts:
        for nxt in nbr[s]:
            if (min(s, nxt), max(s, nxt)) in used:
                continue
            path, prev, cur = [s], s, nxt
            while True:
                used.add((min(prev, cur), max(prev, cur)))
                path.append(cur)
                if cut[cur] or cur == s:
                    break
                step = [w for w in nbr[cur] if (min(cur, w), max(cur, w)) not in used]
                if not step:
                    break
                prev, cur = cur, step[0]
            chains.append(path)
    A, B, ch, t0, ends, mk = [], [], [], [], [], []
    for path in chains:
        P = V[np.asarray(path)]
        L = np.linalg.norm(np.diff(P, axis=0), axis=1)
        if L.sum() < min_length:
            continue
        k = len(ends)
        A.append(P[:-1]), B.append(P[1:]), ch.append(np.full(len(L), k))
        t0.append(np.concatenate([[0.0], np.cumsum(L)[:-1]]))
        ends.append((path[0], path[-1]))
        mk.append([(min(x, y), max(x, y)) in marked for x, y in zip(path[:-1], path[1:])])
    if not ends:
        z3 = np.zeros((0, 3))
        return Creases(z3, z3, np.zeros(0, np.int64), np.zeros(0), np.zeros((0, 2), np.int64),
                       np.zeros((0, 2, 3)))
    ends = np.asarray(ends, np.int64)
    return Creases(np.concatenate(A), np.concatenate(B), np.concatenate(ch), np.concatenate(t0), ends,
                   V[ends], np.concatenate(mk).astype(bool))


def follow_creases(V, F, creases: Creases, surface=None, *, snap: float = CREASE_SNAP):
    """Lay edges of ``V (n,3)``, ``F (m,3)`` (voxel units) along ``creases``: the vertices
    within ``snap`` of their edges' mean length from a chain move onto it (where two would
    land within a third of that, the nearer; a chain's end takes the vertex nearest it),
    a move kept only where its faces come no farther from ``surface`` (a
    :class:`~.fit.Surface` of the input; ``None``: every move) and undone where it would
    turn a face over, then the edge between two faces
    whose far corners are consecutive on a chain is flipped onto them.
    Returns ``(V', F', on)``: the moved vertices, the faces (as many) and ``on (n,) bool``,
    the vertices on a crease. ``V``, ``F`` are not modified.

    A flat-shaded box's coarse mesh, its vertices pushed off the edges, comes back onto them:

    >>> import trimesh
    >>> box = trimesh.creation.box((20, 20, 20)).subdivide().subdivide()
    >>> c = find_creases(box.vertices, box.faces)
    >>> m = trimesh.creation.box((20, 20, 20)).subdivide()
    >>> P = m.vertices + np.where(np.abs(m.vertices) == 10, 0.0, 1.5)
    >>> V2, F2, on = follow_creases(P, m.faces, c)
    >>> int(on.sum()), bool(np.allclose(np.abs(V2[on]).max(axis=1), 10))
    (20, True)
    """
    V = np.array(V, np.float64, copy=True)
    F = np.array(F, np.int64, copy=True)
    on = np.zeros(len(V), bool)
    if len(creases) == 0 or len(F) == 0:
        return V, F, on
    h = _edge_length(V, F)
    v, q, ch, t, node, user = _snap_points(V, np.unique(F), creases, snap * h, h)
    if len(v) == 0:
        return V, F, on
    if surface is not None:
        better = _closer(V, F, v, q, surface, np.where(user, CREASE_MARKED_SLACK, 0.0))
        v, q, ch, t, node = v[better], q[better], ch[better], t[better], node[better]
    keep = move_unless_turned(V, F, v, q)[v]
    members = _chain_members(v[keep], ch[keep], t[keep], node[keep], creases)
    F = _flip_onto(V, F, members, h, surface)
    on[v[keep]] = True
    return V, F, on


#: barycentric points on each face where a move's distance to the surface is measured
_BARY = np.array([[1, 1, 1], [4, 1, 1], [1, 4, 1], [1, 1, 4]], np.float64) / np.array([[3], [6], [6], [6]])


def _closer(V, F, v, q, surface, slack) -> np.ndarray:
    """``(k,) bool``: moving vertex ``v[i]`` alone to ``q[i]`` leaves its faces' points
    (:data:`_BARY`) no farther from ``surface`` on average (within 5 %, or 0.05 voxel), or
    within ``slack[i]`` voxels of it."""
    order = np.argsort(F.reshape(-1), kind="stable")
    corner = F.reshape(-1)[order]
    lo, hi = np.searchsorted(corner, v), np.searchsorted(corner, v, side="right")
    owner = np.repeat(np.arange(len(v)), hi - lo)
    fc = order[np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)]) if len(v) else np.zeros(0, np.int64)]
    f, k = fc // 3, fc % 3
    T = V[F[f]]
    err = []
    for moved in (False, True):
        if moved:
            T = T.copy()
            T[np.arange(len(f)), k] = q[owner]
        P = np.einsum("pk,fkd->fpd", _BARY, T).reshape(-1, 3)
        C, _ = surface.project(P)
        d = np.linalg.norm(C - P, axis=1).reshape(len(f), -1).mean(axis=1)
        err.append(np.bincount(owner, d, minlength=len(v)) / np.maximum(np.bincount(owner, minlength=len(v)), 1))
    return err[1] <= np.maximum(1.05 * err[0] + 0.05, slack)


def _edge_length(V, F) -> np.ndarray:
    """``(n,)`` each vertex's mean edge length (0 for unused vertices)."""
    E = np.unique(np.sort(face_edges(F), axis=1), axis=0)
    L = np.linalg.norm(V[E[:, 0]] - V[E[:, 1]], axis=1)
    s = np.bincount(E.reshape(-1), np.repeat(L, 2), minlength=len(V))
    c = np.bincount(E.reshape(-1), minlength=len(V))
    return s / np.maximum(c, 1)


def _snap_points(V, used, creases: Creases, radius, h):
    """The vertices of ``used`` that move and where: ``(v, q (k,3), chain, t, node)`` sorted
    by vertex, ``node`` the end node a vertex takes (−1 for none). The chains' ends first,
    each to the nearest free vertex within ``radius``; then the chains' insides, each vertex
    to its nearest point there within :data:`~..options.CREASE_INSIDE` of ``radius``
    (:data:`~..options.CREASE_MARKED_INSIDE` on a marked segment; and not within a third of
    its edge length of a vertex already placed on that chain). Also ``user (k,) bool``: the
    moves onto marked segments."""
    length = _chain_lengths(creases)
    out = _snap_ends(V, used, creases, radius, length)
    spots: dict = {}
    for v, _, _, _, nd, _ in out:
        for c, t in _ends_at(creases, nd, length):
            spots.setdefault(c, []).append((t, h[v]))
    free = np.setdiff1d(used, [r[0] for r in out]).astype(np.int64)
    d, seg, q = _nearest_on_chains(V[free], creases)
    ch = creases.chain[seg]
    t = _arc_length(creases, seg, q)
    user = np.zeros(len(seg), bool) if creases.marked is None else creases.marked[seg]
    inside = np.where(user, CREASE_MARKED_INSIDE, CREASE_INSIDE)
    for i in np.argsort(d, kind="stable"):
        v = free[i]
        if d[i] > inside[i] * radius[v]:
            continue
        spot = spots.setdefault(int(ch[i]), [])
        if any(abs(t[i] - tj) < 1.0 / 3.0 * min(h[v], hj) for tj, hj in spot):
            continue
        spot.append((t[i], h[v]))
        out.append((v, q[i], int(ch[i]), float(t[i]), -1, bool(user[i])))
    out.sort(key=lambda r: r[0])
    if not out:
        return (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64),
                np.zeros(0, bool))
    v, q, c, t, nd, us = zip(*out)
    return (np.asarray(v, np.int64), np.asarray(q, np.float64), np.asarray(c, np.int64), np.asarray(t),
            np.asarray(nd, np.int64), np.asarray(us, bool))


def _snap_ends(V, used, creases: Creases, radius, length) -> list:
    """``[(vertex, point, chain, t, node, False), …]``: each end node of the chains with the
    nearest vertex of ``used`` within its ``radius`` (one node a vertex; ``length``, the
    chains' lengths)."""
    from scipy.spatial import cKDTree
    nodes, first = np.unique(creases.ends.reshape(-1), return_index=True)
    xyz = creases.end_points.reshape(-1, 3)[first]
    cand = []
    for k, near in enumerate(cKDTree(V[used]).query_ball_point(xyz, float(radius[used].max()))):
        for i in near:
            d = float(np.linalg.norm(V[used[i]] - xyz[k]))
            if d <= radius[used[i]]:
                cand.append((d, int(used[i]), k))
    taken_v, taken_n, out = set(), set(), []
    for d, v, k in sorted(cand):
        if v in taken_v or k in taken_n:
            continue
        taken_v.add(v), taken_n.add(k)
        c, t = _ends_at(creases, int(nodes[k]), length)[0]
        out.append((v, xyz[k], c, t, int(nodes[k]), False))
    return out


def _nearest_on_chains(P, creases: Creases):
    """``(distance (k,), segment (k,), point (k,3))``: each point's nearest point on the
    chains (among the segments of its 8 nearest samples, 0.5 voxel apart)."""
    from scipy.spatial import cKDTree
    from .metrics import segment_points
    S, owner = segment_points(creases.A, creases.B, 0.5)
    best_d, best_s, best_q = np.full(len(P), np.inf), np.zeros(len(P), np.int64), np.zeros((len(P), 3))
    if len(P) == 0:
        return best_d, best_s, best_q
    k = min(8, len(S))
    _, near = cKDTree(S).query(P, k=k)
    near = owner[near.reshape(len(P), k)]
    for j in range(k):
        sg = near[:, j]
        A, d = creases.A[sg], creases.B[sg] - creases.A[sg]
        u = np.clip(np.einsum("ij,ij->i", P - A, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300), 0, 1)
        q = A + u[:, None] * d
        dist = np.linalg.norm(P - q, axis=1)
        better = dist < best_d
        best_d[better], best_s[better], best_q[better] = dist[better], sg[better], q[better]
    return best_d, best_s, best_q


def _arc_length(creases: Creases, seg, q) -> np.ndarray:
    """``(k,)`` the arc length along its chain of each point ``q (k,3)`` on segment ``seg``."""
    return creases.t0[seg] + np.linalg.norm(q - creases.A[seg], axis=1)


def _chain_lengths(creases: Creases) -> np.ndarray:
    return np.bincount(creases.chain, np.linalg.norm(creases.B - creases.A, axis=1), minlength=len(creases))


def _ends_at(creases: Creases, node: int, length) -> list:
    """``[(chain, t), …]``: the chains that end at ``node`` and the arc length there."""
    return [(int(c), 0.0 if e == 0 else float(length[c])) for c, e in zip(*np.nonzero(creases.ends == node))]


def _chain_members(v, ch, t, node, creases: Creases) -> list:
    """``[vertices along chain c in arc-length order for each chain c]``: a vertex on an end
    node belongs to every chain that ends there."""
    length = _chain_lengths(creases)
    rows = [[] for _ in range(len(creases))]
    for vi, c, ti, nd in zip(v.tolist(), ch.tolist(), t.tolist(), node.tolist()):
        for c2, t2 in ([(c, ti)] if nd < 0 else _ends_at(creases, nd, length)):
            rows[c2].append((t2, vi))
    return [[vi for _, vi in sorted(set(r))] for r in rows]


def _flip_onto(V, F, members, h, surface):
    """``F`` with the edge between each two faces whose far corners ``i, j`` are consecutive
    in a chain's ``members`` (and less than three edge lengths apart) flipped onto ``i j``,
    where the two new faces keep facing the way the old ones did; edges already on a chain
    are not flipped away. Two rounds: a flip can open the way for another."""
    F = F.copy()
    faces_of: dict = {}
    edge_faces: dict = {}
    for f, tri in enumerate(F.tolist()):
        for k in range(3):
            faces_of.setdefault(tri[k], set()).add(f)
            a, b = tri[k], tri[(k + 1) % 3]
            edge_faces.setdefault((min(a, b), max(a, b)), []).append(f)
    pairs = [(i, j) for row in members for i, j in zip(row[:-1], row[1:])
             if i != j and np.linalg.norm(V[i] - V[j]) < 3.0 * max(h[i], h[j])]
    locked = {(min(i, j), max(i, j)) for i, j in pairs if (min(i, j), max(i, j)) in edge_faces}
    for _ in range(2):
        for i, j in pairs:
            key = (min(i, j), max(i, j))
            if key not in edge_faces and _flip(V, F, i, j, faces_of, edge_faces, locked, surface):
                locked.add(key)
    return F


def _flip(V, F, i, j, faces_of, edge_faces, locked, surface) -> bool:
    """Flip the edge ``a b`` of faces ``(i, a, b)`` and ``(b, a, j)`` onto ``i j`` when the new
    faces ``(i, a, j)``, ``(i, j, b)`` face the way the surface does under them
    (:func:`_faces_out`); updates the maps."""
    for f in list(faces_of.get(i, ())):
        tri = F[f].tolist()
        k = tri.index(i)
        a, b = tri[(k + 1) % 3], tri[(k + 2) % 3]
        key = (min(a, b), max(a, b))
        fs = edge_faces.get(key, [])
        if key in locked or len(fs) != 2:
            continue
        g = fs[0] if fs[1] == f else fs[1]
        if j not in F[g].tolist() or len(set(F[g].tolist()) | {i}) != 4:
            continue
        if not (_faces_out(V, (i, a, j), a, surface) and _faces_out(V, (i, j, b), b, surface)):
            continue
        F[f], F[g] = (i, a, j), (i, j, b)
        del edge_faces[key]
        edge_faces[(min(i, j), max(i, j))] = [f, g]
        for x, y, old, new in ((a, j, g, f), (b, i, f, g)):       # the edges that change faces
            lst = edge_faces[(min(x, y), max(x, y))]
            lst[lst.index(old)] = new
        faces_of[b].discard(f)
        faces_of[a].discard(g)
        faces_of[i].add(g)
        faces_of[j].add(f)
        return True
    return False


def _faces_out(V, tri, far, surface) -> bool:
    """Whether face ``tri`` (two corners on a crease, ``far`` the third) faces within 75° of
    the surface two thirds of the way from the crease to ``far`` (with no surface: is not
    degenerate). The two faces a flip makes across a crease meet at its angle, so each is
    tested on its own side, not against the other."""
    n = np.cross(V[tri[1]] - V[tri[0]], V[tri[2]] - V[tri[0]])
    if not np.linalg.norm(n) > 0:
        return False
    if surface is None:
        return True
    crease = [x for x in tri if x != far]
    _, f = surface.project(((V[crease[0]] + V[crease[1]]) / 6.0 + V[far] * 2.0 / 3.0)[None])
    S = surface.V[surface.F[f[0]]]
    m = np.cross(S[1] - S[0], S[2] - S[0])
    return float(np.dot(n, m)) > np.cos(np.radians(75.0)) * np.linalg.norm(n) * np.linalg.norm(m)


def crease_regions(Vp, Fp, reg, creases: Creases, *, strip: float = CREASE_STRIP, tol: float = CREASE_TOL,
                   line: float = CREASE_LINE, min_length: float = CREASE_REGION_LENGTH):
    """``reg`` (the watershed's :class:`~.watershed.Regions` of the proxy ``Vp (n,3)``,
    ``Fp (m,3)``, voxel units) with the proxy's strip along ``creases`` (its vertices
    within ``strip`` voxels of a chain) cut out into regions of its own: one for each point
    a polyline through the chain needs to stay within ``tol`` voxels of it (Douglas–Peucker,
    its ends and junctions kept), each strip vertex in the region of the point nearest it
    along the chain, each region's target that point. The constrained QEM then makes one
    vertex of each on the crease, and edges between consecutive ones (their regions touch
    along the strip): a field that puts no vertex on a crease still has its edges laid along
    it. A strip vertex's crease point stands at most :data:`~..options.CREASE_SIDE` voxels
    behind its face: the far face of a part thinner than the strip is left out. Each strip
    vertex also gets ``line`` × its area × the squared distance to its segment's line as a
    quadric (``Regions.quadrics``), so that the QEM keeps the merged vertices on the crease (at
    a corner, where the lines meet) and, under a cap, merges them along it before across it.
    What the strip leaves of a region stays where its root is (a region cut in two gives its
    far piece to the regions beside it, grown from them; one whose root the strip took keeps
    its largest piece); a region the strip covers is gone. Only chains at least
    ``min_length`` voxels long count.

    A box's proxy (subdivided, 2.5 voxels between vertices) as one region whose root is on
    a face: its 12 edges keep only their ends, so the box's 8 corners become regions, and
    the region keeps that face; the other faces' insides are grown into from the corners:

    >>> import trimesh
    >>> from .watershed import Regions
    >>> m = trimesh.creation.box((20.0, 20.0, 20.0)).subdivide().subdivide().subdivide()
    >>> V, F = m.vertices + 16.0, m.faces
    >>> c = find_creases(V, F)
    >>> root = int(np.argmin(np.linalg.norm(V - [16.0, 16.0, 26.0], axis=1)))   # the top's centre
    >>> one = Regions(np.zeros(len(V), np.int64), V[[root]], np.array([root]), np.array([-1]), 0,
    ...               np.eye(len(V), dtype=bool)[root])
    >>> r = crease_regions(V, F, one, c)
    >>> r.count, sorted(set(np.abs(r.target - 16.0).ravel().tolist()))
    (9, [0.0, 10.0])
    """
    creases = _long_chains(creases, min_length)
    if len(creases) == 0 or len(Vp) == 0:
        return reg
    R = reg.count
    xyz, chain_T, chain_N, owner = _crease_points(creases, tol, fixed=_field_points(reg, creases, strip))
    point_label = np.where(owner >= 0, owner, R + np.arange(len(xyz)))
    target = reg.target.copy()
    target[owner[owner >= 0]] = xyz[owner >= 0]
    normals, areas = _vertex_normals_areas(Vp, Fp)
    cand, seg, q, t = _strip(Vp, normals, creases, strip)
    ch = creases.chain[seg]
    node = np.empty(len(cand), np.int64)
    for c in np.unique(ch):                          # the chain's kept point nearest along it
        at = ch == c
        T = chain_T[c]
        node[at] = chain_N[c][np.searchsorted(0.5 * (T[:-1] + T[1:]), t[at])]
    lab = reg.label.copy()
    lab[cand] = point_label[node]
    E = face_edges(Fp)                           # each edge twice (either way): no matter here
    lab = _grow_into(_one_piece(lab, reg, E, R + len(xyz)), E)
    out = _relabelled(Vp, dataclasses.replace(reg, target=target), lab, xyz)
    if line > 0:
        d = creases.B[seg] - creases.A[seg]
        L = np.linalg.norm(d, axis=1, keepdims=True)
        w = np.where(L[:, 0] > 1e-9, line * areas[cand], 0.0)   # a zero-length segment: no line
        out.quadrics = _line_quadrics(len(Vp), cand, q, d / np.maximum(L, 1e-9), w)
    return out


def _field_points(reg, creases: Creases, strip: float) -> list:
    """``[[(t, region), …] per chain]``: the regions of ``reg`` whose target lies within
    ``strip`` of a chain, at the arc length of its nearest point there (the field's vertices
    on a crease stay its own)."""
    d, seg, q = _nearest_on_chains(reg.target, creases)
    near = np.flatnonzero(d <= strip)
    fixed = [[] for _ in range(len(creases))]
    for r, t in zip(near.tolist(), _arc_length(creases, seg[near], q[near]).tolist()):
        fixed[creases.chain[seg[r]]].append((t, r))
    return fixed


def _strip(Vp, normals, creases: Creases, strip: float):
    """``(v, seg, q, t)``: the proxy vertices within ``strip`` of a chain, on its side (their
    crease point at most :data:`~..options.CREASE_SIDE` behind their face, ``normals (n,3)``),
    each one's nearest segment, point on it and arc length there along its chain."""
    from scipy.spatial import cKDTree
    from .metrics import segment_points
    S, _ = segment_points(creases.A, creases.B, 0.5)
    near, _ = cKDTree(S).query(Vp, k=1, distance_upper_bound=strip + 0.5)
    v = np.flatnonzero(np.isfinite(near))
    d, seg, q = _nearest_on_chains(Vp[v], creases)
    # the crease stands on or outside the proxy near it (marching cubes rounds it inwards);
    # one behind a vertex's face is across a thin part
    ok = (d <= strip) & (np.einsum("kj,kj->k", q - Vp[v], normals[v]) >= -CREASE_SIDE)
    v, seg, q = v[ok], seg[ok], q[ok]
    return v, seg, q, _arc_length(creases, seg, q)


def _one_piece(lab, reg, E, n_labels) -> np.ndarray:
    """Labels ``lab (n,)`` with each label kept on one connected piece (along the edges
    ``E``), the rest −1: a watershed region of ``reg`` the piece holding its root (where the
    strip took that, its largest), a crease region its largest."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    same = E[lab[E[:, 0]] == lab[E[:, 1]]]
    g = coo_matrix((np.ones(len(same)), (same[:, 0], same[:, 1])), shape=(len(lab), len(lab)))
    _, comp = connected_components(g, directed=False)
    size = np.bincount(comp)
    keep = np.zeros(len(size), bool)
    kept_root = np.flatnonzero(lab[reg.root] == np.arange(reg.count))
    keep[comp[reg.root[kept_root]]] = True
    order = np.lexsort((-size[comp], lab))                # by label, largest piece first
    first = order[np.r_[True, lab[order][1:] != lab[order][:-1]]]
    lost = np.ones(n_labels, bool)
    lost[kept_root] = False
    keep[comp[first[lost[lab[first]]]]] = True
    return np.where(keep[comp], lab, -1)


def _vertex_normals_areas(V, F):
    """``(N (n,3), A (n,))``: unit area-weighted vertex normals and a third of the area of
    each vertex's faces."""
    Nf, area = _face_normals(V, F)
    N = np.zeros((len(V), 3))
    for k in range(3):
        np.add.at(N, F[:, k], Nf * area[:, None])
    A = np.bincount(F.reshape(-1), np.repeat(area / 3.0, 3), minlength=len(V))
    return N / np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-300), A


def _line_quadrics(n, v, p, d, w) -> np.ndarray:
    """``(n,10)`` quadrics (the QEM's layout) of ``w[i]`` × the squared distance to the line
    through ``p[i]`` along the unit ``d[i]``, at the vertices ``v``; zero elsewhere."""
    M = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    Mp = np.einsum("kij,kj->ki", M, p)
    q = np.stack([M[:, 0, 0], M[:, 0, 1], M[:, 0, 2], -Mp[:, 0], M[:, 1, 1], M[:, 1, 2], -Mp[:, 1],
                  M[:, 2, 2], -Mp[:, 2], np.einsum("ki,ki->k", p, Mp)], axis=1)
    out = np.zeros((n, 10))
    np.add.at(out, v, q * w[:, None])
    return out


def _long_chains(creases: Creases, min_length: float) -> Creases:
    """The chains of ``creases`` at least ``min_length`` long, renumbered."""
    length = _chain_lengths(creases)
    keep = np.flatnonzero(length >= min_length)
    if len(keep) == len(creases):
        return creases
    new = np.full(len(creases), -1, np.int64)
    new[keep] = np.arange(len(keep))
    s = np.flatnonzero(new[creases.chain] >= 0)
    return Creases(creases.A[s], creases.B[s], new[creases.chain[s]], creases.t0[s], creases.ends[keep],
                   creases.end_points[keep], None if creases.marked is None else creases.marked[s])


def _crease_points(creases: Creases, tol: float, merge: float = CREASE_MERGE, fixed=None):
    """``(xyz (p,3), T [c], N [c], owner (p,))``: the points the chains keep and, per chain,
    the arc lengths ``T`` of its kept points in order and their point indices ``N``.
    ``fixed[c]``, ``[(t, region), …]``: points that chain ``c`` keeps at arc length ``t``,
    owned by a region (``owner``; −1 for the others). The rest are what a polyline through
    them needs to stay within ``tol`` of the chain (Douglas–Peucker) and its ends (an end
    node once, shared by the chains meeting there). A loose end or an owned point, and the
    points within ``merge`` voxels of it, are one, where the lines of their segments meet
    (a chain stops short of a corner where the input is not flat on both hands)."""
    nodes, count = np.unique(creases.ends.reshape(-1), return_counts=True)
    loose = set(nodes[count == 1].tolist())          # ends no other chain shares
    keys, xyz, lines, free, own, chain_T, chain_N = {}, [], [], [], [], [], []
    fixed = fixed or [[] for _ in range(len(creases))]
    for c in range(len(creases)):
        P, T, forced, owners = _chain_polyline(creases, c, fixed[c])
        kept = _douglas_peucker(P, tol, forced)
        by_index = dict(zip(forced.tolist(), owners))
        ids = []
        for k, j in enumerate(kept):
            key = (("end", int(creases.ends[c, 0])) if j == 0 else ("end", int(creases.ends[c, 1]))
                   if j == len(P) - 1 else ("field", by_index[j]) if j in by_index else ("in", c, int(j)))
            if key not in keys:
                keys[key] = len(xyz)
                xyz.append(P[j])
                lines.append([])
                free.append(key[0] == "field" or (key[0] == "end" and key[1] in loose))
                own.append(by_index.get(j, -1))
            own[keys[key]] = max(own[keys[key]], by_index.get(j, -1))
            for other in (k - 1, k + 1):            # the kept segments on either hand
                if 0 <= other < len(kept):
                    lines[keys[key]].append(P[kept[other]] - P[j])
            ids.append(keys[key])
        chain_T.append(T[kept])
        chain_N.append(np.asarray(ids, np.int64))
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    own = np.asarray(own, np.int64)
    group = _merged(xyz, np.asarray(free, bool), merge)
    used, group = np.unique(group, return_inverse=True)
    out, owner = np.zeros((len(used), 3)), np.full(len(used), -1, np.int64)
    for g in range(len(used)):
        m = np.flatnonzero(group == g)
        out[g] = _meeting_point(xyz, lines, m)
        owner[g] = own[m].max()
    return out, chain_T, [group[n] for n in chain_N], owner


def _chain_polyline(creases: Creases, c: int, fixed):
    """``(P (k,3), T (k,), forced, owners)``: chain ``c``'s points in order with those of
    ``fixed`` (``[(t, region)]``) put in at their arc lengths, ``forced`` their indices."""
    s = np.flatnonzero(creases.chain == c)
    s = s[np.argsort(creases.t0[s])]
    P = np.vstack([creases.A[s], creases.B[s[-1:]]])
    L = np.linalg.norm(creases.B[s] - creases.A[s], axis=1)
    T = np.concatenate([creases.t0[s], [creases.t0[s[-1]] + L[-1]]])
    if not fixed:
        return P, T, np.zeros(0, np.int64), []
    ft = np.clip(np.array([f[0] for f in fixed]), T[0], T[-1])
    Pf = np.stack([np.interp(ft, T, P[:, k]) for k in range(3)], axis=1)
    allT = np.concatenate([T, ft])
    order = np.argsort(allT, kind="stable")
    where = np.empty(len(order), np.int64)
    where[order] = np.arange(len(order))
    forced = where[len(T):]
    return np.vstack([P, Pf])[order], allT[order], forced, [f[1] for f in fixed]


def _merged(xyz, dangling, merge: float) -> np.ndarray:
    """``(p,)`` a group for each point: a free point (``dangling (p,) bool``: a chain's
    loose end, which no other chain shares, or a field's vertex) and the points within
    ``merge`` of it one (single link), unless the group would be wider than twice that.
    Only those: the corners of a thin plate's two faces, a voxel or two apart, stay two."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree
    group = np.arange(len(xyz))
    if len(xyz) < 2 or merge <= 0:
        return group
    pr = cKDTree(xyz).query_pairs(merge, output_type="ndarray")
    pr = pr[dangling[pr[:, 0]] | dangling[pr[:, 1]]] if len(pr) else pr
    g = coo_matrix((np.ones(len(pr)), (pr[:, 0], pr[:, 1])), shape=(len(xyz), len(xyz)))
    _, comp = connected_components(g, directed=False)
    for c in np.unique(comp[pr[:, 0]]) if len(pr) else []:
        m = np.flatnonzero(comp == c)
        if np.ptp(xyz[m], axis=0).max() <= 2.0 * merge:
            group[m] = m[0]
    return group


def _meeting_point(xyz, lines, members) -> np.ndarray:
    """The point nearest (least squares) the lines through ``xyz[members]`` along their
    segments (``lines``), where they meet within the members' spread; else their mean."""
    mean = xyz[members].mean(axis=0)
    if len(members) == 1:
        return xyz[members[0]]
    M, r = np.zeros((3, 3)), np.zeros(3)
    for i in members:
        for d in lines[i]:
            d = d / max(np.linalg.norm(d), 1e-12)
            P = np.eye(3) - np.outer(d, d)
            M += P
            r += P @ xyz[i]
    w = np.linalg.eigvalsh(M)
    if w[0] < 1e-3 * max(w[-1], 1e-12):
        return mean
    x = np.linalg.solve(M, r)
    return x if np.linalg.norm(x - mean) <= np.ptp(xyz[members], axis=0).max() + 1.0 else mean


def _douglas_peucker(P, tol: float, forced=()) -> np.ndarray:
    """Sorted indices of the points of the polyline ``P (k,3)`` that keep it within ``tol``
    of itself (its two ends and ``forced`` always; a closed one's far point too)."""
    keep = np.zeros(len(P), bool)
    keep[[0, -1]] = True
    keep[np.asarray(forced, np.int64)] = True
    k = np.flatnonzero(keep)
    stack = list(zip(k[:-1].tolist(), k[1:].tolist()))
    while stack:
        a, b = stack.pop()
        if b - a < 2:
            continue
        X = P[a + 1:b]
        ab = P[b] - P[a]
        L2 = float(ab @ ab)
        if L2 > 1e-18:
            u = np.clip((X - P[a]) @ ab / L2, 0.0, 1.0)
            dist = np.linalg.norm(X - (P[a] + u[:, None] * ab), axis=1)
        else:                                   # a closed chain: from its one end
            dist = np.linalg.norm(X - P[a], axis=1)
        k = int(np.argmax(dist))
        if dist[k] > tol or L2 <= 1e-18:
            keep[a + 1 + k] = True
            stack += [(a, a + 1 + k), (a + 1 + k, b)]
    return np.flatnonzero(keep)


def _grow_into(lab, E) -> np.ndarray:
    """Labels ``lab (n,)`` (−1: none) grown along the edges ``E (e,2)`` into the unlabelled
    vertices, a ring at a time (the lowest label where two meet); a piece no label reaches
    keeps −1."""
    lab = lab.copy()
    E = E[(lab[E[:, 0]] < 0) | (lab[E[:, 1]] < 0)]      # only edges at what is still to reach
    a, b = np.concatenate([E[:, 0], E[:, 1]]), np.concatenate([E[:, 1], E[:, 0]])
    while True:
        step = (lab[a] >= 0) & (lab[b] < 0)
        if not step.any():
            return lab
        new = np.full(len(lab), np.iinfo(np.int64).max)
        np.minimum.at(new, b[step], lab[a[step]])
        got = new < np.iinfo(np.int64).max
        lab[got] = new[got]


def _relabelled(Vp, reg, lab, xyz):
    """The :class:`~.watershed.Regions` of labels ``lab`` (``< reg.count``: the watershed's
    regions, their targets and ids; above: the crease points ``xyz``; −1: a piece of the
    proxy left without one, each its own region at its first vertex), renumbered densely;
    each region's root its vertex nearest its target (a watershed region's own root where
    it kept it)."""
    from .watershed import Regions
    R = reg.count
    lab = lab.copy()
    none = np.flatnonzero(lab < 0)
    extra = np.zeros((0, 3))
    if len(none):                            # unreachable pieces: a region each
        lab[none] = R + len(xyz) + np.arange(len(none))
        extra = Vp[none]
    present = np.bincount(lab) > 0
    used = np.flatnonzero(present)
    lab = (np.cumsum(present) - 1)[lab]
    target = np.vstack([reg.target, xyz, extra])[used]
    ids = np.concatenate([reg.ids, np.full(len(xyz) + len(extra), -1, np.int64)])[used]
    dist = np.linalg.norm(Vp - target[lab], axis=1)
    order = np.lexsort((dist, lab))
    root = order[np.r_[True, lab[order][1:] != lab[order][:-1]]]
    own = used < R
    kept_root = reg.root[used[own]]
    mine = lab[kept_root] == np.flatnonzero(own)
    root[np.flatnonzero(own)[mine]] = kept_root[mine]
    is_root = reg.is_root & (used[lab] < R) & (used[lab] == reg.label)
    is_root[root] = True
    return Regions(label=lab.astype(np.int64), target=target, root=root.astype(np.int64), ids=ids,
                   unreached=reg.unreached, is_root=is_root)
