"""Stage 5 — priority watershed of the proxy by predicted targets (paper Alg. 1).

Data form: proxy ``V (n,3) float64`` and ``F (m,3) int64`` in voxel units, per-vertex
target positions ``X (n,3) float64`` (``t_d = X − V``). Out: a :class:`Regions` with
``label (n,) int64`` (region of each vertex), ``target (r,3) float64`` (the region
root's predicted position, paper eq. 8), ``root (r,) int64`` (a root vertex of each
region), ``ids (r,) int64`` (guide vertex of each region, −1 if unknown) and the
number of regions created for vertices no root reached.

Roots are vertices with ``‖t_d‖∞ ≤ τ`` (eq. 6). Roots whose targets agree within
``τ`` and that are adjacent, or within 3 voxels of each other, seed one region (they
point at the same vertex). A vertex that is a
local minimum of ``‖t_d‖`` with ``‖t_d‖∞ ≤ max(3τ, reach)`` and whose target is farther than
``τ`` from every root's target also becomes a root (a vertex the proxy passes
just outside the ``τ`` box, e.g. at a corner rounded by marching cubes). Where the field
names its vertices (``ids``, an exact field), each vertex no root points at also gets
one: the proxy vertex pointing at it with the smallest ``‖t_d‖``, within the same reach
(the vertices pointing at a thin part's vertex may be no local minimum; ``named_roots``,
which the pipeline asks for only without a face cap). Where the field also knows each
vertex's position (``points``: those within the reach of the input), a vertex that no
proxy vertex within the reach points at is pointed at by one of the proxy vertices nearest
it (within :data:`~..options.UNNAMED_REACH`), which becomes its root: a foliage card's
corner beside another card, or a vertex on another part's face, whose voxels are all nearer
that face and go to its vertices; a card's corner the proxy's thin shell stops short of.
Where all of those are taken (a leaf cluster with more vertices than its proxy),
:func:`split_for_points` adds the proxy vertices first.
Growth pops the smallest ``‖X(v) − X(r)‖`` (eq. 7). Vertices that no root reaches (a
shell without roots) get a root of their own: the one with the smallest ``‖t_d‖``.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from ..options import REACH, TAU, UNNAMED_CANDIDATES, UNNAMED_REACH, UNNAMED_ROUNDS, root_reach
from . import heap


@dataclass
class Regions:
    label: np.ndarray      # (n,) int64
    target: np.ndarray     # (r,3) float64
    root: np.ndarray       # (r,) int64
    ids: np.ndarray        # (r,) int64
    unreached: int         # regions seeded for vertices no root reached
    is_root: np.ndarray    # (n,) bool, root vertices (incl. those seeded for unreached parts)
    quadrics: np.ndarray | None = None   # (n,10) added to the QEM's plane quadrics (crease lines)

    @property
    def count(self) -> int:
        return len(self.target)


def vertex_adjacency(F: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR vertex adjacency ``(indptr (n+1,), indices)`` of the undirected edges of ``F``."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.concatenate([e, e[:, ::-1]])
    key = np.unique(e[:, 0] * n + e[:, 1])
    a, b = key // n, key % n
    indptr = np.zeros(n + 1, np.int64)
    np.add.at(indptr, a + 1, 1)
    return np.cumsum(indptr), b.astype(np.int64)


def watershed(V: np.ndarray, F: np.ndarray, X: np.ndarray, tau: float = TAU,
              ids: np.ndarray | None = None, reach: float = REACH, named_roots: bool = True,
              points: np.ndarray | None = None) -> Regions:
    """Cluster proxy vertices into regions, one per predicted target vertex.

    ``V (n,3)``, ``F (m,3)``: the proxy; ``X (n,3)``: each vertex's target (proxy voxel
    units); ``tau``: the root threshold (voxels); ``ids (n,)``: the target's vertex id;
    ``reach``: the farthest extra root (:data:`~triflow.options.REACH`); ``named_roots``: a root
    for each vertex of ``ids`` no root points at (module doc); ``points (g,3)``: with
    ``named_roots``, each id's position (NaN: no vertex of the mesh), so a vertex that no
    proxy vertex near enough points at gets a root too.
    A box's proxy with the box's exact field splits into the box's 8 corners:

    >>> import trimesh
    >>> from triflow.extraction.field import NVFGrid, transfer_to_proxy
    >>> from triflow.extraction.nvf import mesh_nvf
    >>> from triflow.extraction.proxy import proxy_mesh
    >>> from triflow.extraction.sdf import voxel_sdf
    >>> box = trimesh.creation.box((2, 2, 2))
    >>> sdf = voxel_sdf(box.vertices, box.faces, 32)
    >>> t, vid = mesh_nvf(sdf.frame.to_voxel(box.vertices), box.faces, sdf.centres())
    >>> Vp, Fp = proxy_mesh(sdf)
    >>> X, ids = transfer_to_proxy(NVFGrid(sdf.coords, t, sdf.frame, vid), Vp, sdf.frame)
    >>> r = watershed(Vp, Fp, X, 0.5, ids)
    >>> r.count, r.unreached, sorted(set(r.ids.tolist()))
    (8, 0, [0, 1, 2, 3, 4, 5, 6, 7])
    """
    n = len(V)
    indptr, nbr = vertex_adjacency(F, n)
    seeds = np.zeros(0, np.int64)
    reach = root_reach(tau, reach)
    if ids is not None and named_roots and points is not None:
        X, ids, seeds, _ = _point_at_unnamed(V, X, ids, points, reach)
    t = X - V
    tinf = np.abs(t).max(axis=1)
    tlen = np.linalg.norm(t, axis=1)
    is_root = tinf <= tau
    # extra roots: local minima of |t| just outside the τ box, pointing somewhere new
    locmin = _local_minima(indptr, nbr, tlen) & (tinf <= reach) & ~is_root
    if locmin.any():
        cand = np.flatnonzero(locmin)
        if is_root.any():
            dist, _ = cKDTree(X[is_root]).query(X[cand], k=1)
            cand = cand[dist > tau]
        is_root[cand] = True
    if ids is not None and named_roots:
        is_root |= _id_roots(ids, tlen, tinf, is_root, reach)
        is_root[seeds] = True
    # roots that point at the same place (targets within τ) and lie within 3 voxels
    # of each other seed one region: adjacent roots, and also the two patches where
    # the τ box meets the proxy at a crease rounded by marching cubes
    r_idx = np.flatnonzero(is_root)
    pairs = np.zeros((0, 2), np.int64)
    if len(r_idx) > 1:
        pr = cKDTree(X[r_idx]).query_pairs(r=tau, output_type="ndarray")
        if len(pr):
            near = np.linalg.norm(V[r_idx[pr[:, 0]]] - V[r_idx[pr[:, 1]]], axis=1) <= 3.0
            pairs = r_idx[pr[near]].astype(np.int64)
    label, rep = _grow(indptr, nbr, X, tlen, is_root, float(tau), pairs)
    target = X[rep]
    vids = ids[rep] if ids is not None else np.full(len(rep), -1, np.int64)
    seeded = int(np.count_nonzero(~is_root[rep]))
    is_root[rep] = True
    return Regions(label=label, target=target, root=rep, ids=vids, unreached=seeded,
                   is_root=is_root)


def _id_roots(ids, tlen, tinf, is_root, reach) -> np.ndarray:
    """``(n,) bool``: where the field names its vertices (an exact field: ``ids`` ≥ 0), for
    each vertex that no root points at, the proxy vertex pointing at it with the smallest
    ``|t|``, if within ``reach``. A thin part or a sharp tip that marching cubes rounds
    leaves the proxy short of the vertex; the vertices pointing at it may then be no local
    minimum of ``|t|`` (a neighbour pointing at another vertex is nearer its own)."""
    out = np.zeros(len(ids), bool)
    known = np.flatnonzero(ids >= 0)
    if len(known) == 0:
        return out
    rooted = np.zeros(int(ids[known].max()) + 1, bool)
    rooted[ids[known][is_root[known]]] = True
    cand = known[~rooted[ids[known]] & (tinf[known] <= reach)]
    order = np.lexsort((tlen[cand], ids[cand]))
    _, first = np.unique(ids[cand][order], return_index=True)       # each vertex's smallest |t|
    out[cand[order[first]]] = True
    return out


def split_for_points(V: np.ndarray, F: np.ndarray, X: np.ndarray, ids: np.ndarray,
                     points: np.ndarray, tau: float = TAU, reach: float = REACH):
    """The proxy ``V (n,3)``, ``F (m,3)`` with its field ``X (n,3)``, ``ids (n,)`` and a vertex of
    its own for each vertex of ``points (g,3)`` (finite rows: where the exact field's vertices
    stand) that no proxy vertex near it can stand for in :func:`watershed` (all of its
    :data:`~..options.UNNAMED_CANDIDATES` nearest taken: a leaf cluster holds more vertices
    than its thin shell's proxy). Each such vertex splits the proxy face nearest it within
    :data:`~..options.UNNAMED_REACH` in three at its closest point (kept 5 % inside the face),
    and the new vertex points at it; one per face in each of :data:`~..options.UNNAMED_ROUNDS`
    rounds, the proxy vertices the watershed would re-point at the others re-pointed before
    each (so that new vertices, nearer, do not take their place among the nearest). The
    surface stays where it was. → ``(V, F, X, ids, vertices added)``, copies.

    Three cards' corners over one proxy triangle, no vertex of which is free:

    >>> V = np.array([[0., 0, 0], [4, 0, 0], [0, 4, 0]]); F = np.array([[0, 1, 2]])
    >>> P = np.array([[1., 1, 1], [1.2, 1, 1], [1, 1.2, 1], [0, 0, 0], [4, 0, 0], [0, 4, 0]])
    >>> V2, F2, X2, ids2, k = split_for_points(V, F, V.copy(), np.array([3, 4, 5]), P)
    >>> k, len(F2), sorted(ids2[3:].tolist())
    (3, 7, [0, 1, 2])
    """
    reach = root_reach(tau, reach)
    added = 0
    for _ in range(UNNAMED_ROUNDS):
        # the re-pointed vertices kept: new vertices must not crowd them out of the 8 nearest
        X, ids, _, left = _point_at_unnamed(V, X, ids, points, reach)
        V, F, X, ids, k = _split_nearest_faces(V, F, X, ids, points, left)
        added += k
        if k == 0:
            break
    return V, F, X, ids, added


def _split_nearest_faces(V, F, X, ids, points, todo):
    """One round of :func:`split_for_points`: each face nearest some of ``points[todo]``
    within :data:`~..options.UNNAMED_REACH` split at the closest point of the nearest."""
    if len(todo) == 0 or len(F) == 0:
        return V, F, X, ids, 0
    d2, face, C = igl.point_mesh_squared_distance(np.ascontiguousarray(points[todo]), V, F)
    order = np.flatnonzero(d2 <= UNNAMED_REACH ** 2)
    order = order[np.argsort(d2[order], kind="stable")]
    _, first = np.unique(face[order], return_index=True)
    sel = order[first]
    if len(sel) == 0:
        return V, F, X, ids, 0
    f = face[sel]
    a, b, c = F[f, 0], F[f, 1], F[f, 2]
    bc = igl.barycentric_coordinates(np.ascontiguousarray(C[sel]), V[a], V[b], V[c])
    # kept inside the face, so none of the three comes out degenerate (a zero-area face: its centre)
    bc = np.clip(np.where(np.isfinite(bc).all(axis=1)[:, None], bc, 1.0 / 3.0), 0.05, None)
    bc /= bc.sum(axis=1, keepdims=True)
    new = np.arange(len(V), len(V) + len(sel))
    F = F.copy()
    F[f, 2] = new
    F = np.vstack([F, np.stack([b, c, new], 1), np.stack([c, a, new], 1)])
    V = np.vstack([V, bc[:, :1] * V[a] + bc[:, 1:2] * V[b] + bc[:, 2:] * V[c]])
    X = np.vstack([X, points[todo[sel]]])
    ids = np.concatenate([ids, todo[sel]])
    return V, F, X, ids, len(sel)


def _point_at_unnamed(V, X, ids, points, reach):
    """``(X, ids, re-pointed proxy vertices, points left)``: for each vertex of ``points``
    (finite) that no proxy vertex of ``ids`` within ``reach`` (‖t‖∞) points at, nearest first,
    the first of the :data:`~..options.UNNAMED_CANDIDATES` proxy vertices of ``V`` nearest it
    within :data:`~..options.UNNAMED_REACH` that is neither the last pointing at another
    vertex nor re-pointed already is re-pointed at it; the points none was left for.
    ``X``, ``ids`` are copies."""
    known = ids >= 0
    nearest = np.full(len(points), np.inf)       # the nearest proxy vertex pointing at each
    np.minimum.at(nearest, ids[known], np.abs(X[known] - V[known]).max(axis=1))
    todo = np.flatnonzero(~(nearest <= reach) & np.isfinite(points).all(axis=1))
    if len(todo) == 0 or len(V) == 0:
        return X, ids, np.zeros(0, np.int64), todo
    k = min(UNNAMED_CANDIDATES, len(V))
    dist, near = cKDTree(V).query(points[todo], k=k, distance_upper_bound=max(reach, UNNAMED_REACH))
    wanted = todo
    todo = np.repeat(todo, k)
    dist, near = dist.reshape(-1), near.reshape(-1)
    ok = np.isfinite(dist)
    todo, dist, near = todo[ok], dist[ok], near[ok]
    X, ids = X.copy(), ids.copy()
    pointing = np.bincount(ids[known], minlength=len(points))
    taken = np.zeros(len(V), bool)
    done = np.zeros(len(points), bool)
    out = []
    for j in np.argsort(dist, kind="stable"):
        v, g = near[j], todo[j]
        if done[g] or taken[v] or (ids[v] >= 0 and ids[v] != g and pointing[ids[v]] <= 1):
            continue
        if ids[v] >= 0:
            pointing[ids[v]] -= 1
        ids[v], X[v], taken[v], done[g] = g, points[g], True, True
        out.append(v)
    return X, ids, np.asarray(out, np.int64), wanted[~done[wanted]]


@nb.njit(cache=True)
def _local_minima(indptr, nbr, f):  # pragma: no cover - numba
    n = indptr.shape[0] - 1
    out = np.zeros(n, np.bool_)
    for v in range(n):
        ok = indptr[v + 1] > indptr[v]
        for j in range(indptr[v], indptr[v + 1]):
            w = nbr[j]
            if f[w] < f[v] or (f[w] == f[v] and w < v):
                ok = False
                break
        out[v] = ok
    return out


@nb.njit(cache=True)
def _find(parent, a):  # pragma: no cover - numba
    while parent[a] != a:
        parent[a] = parent[parent[a]]
        a = parent[a]
    return a


@nb.njit(cache=True, nogil=True)   # threads run several extractions at once (retopo)
def _grow(indptr, nbr, X, tlen, is_root, tau, pairs):  # pragma: no cover - numba
    n = X.shape[0]
    # 1) root clusters: the given root pairs (targets within tau, positions within
    # 3 voxels, which includes every pair of adjacent roots: proxy edges are < √3)
    parent = np.arange(n)
    for p in range(pairs.shape[0]):
        a = _find(parent, pairs[p, 0])
        b = _find(parent, pairs[p, 1])
        if a != b:
            parent[b] = a
    # representative of a cluster: its root with the smallest |t|
    best = np.full(n, -1, np.int64)
    for v in range(n):
        if is_root[v]:
            a = _find(parent, v)
            if best[a] < 0 or tlen[v] < tlen[best[a]]:
                best[a] = v
    region_of = np.full(n, -1, np.int64)
    reps = np.empty(n, np.int64)
    nreg = 0
    for v in range(n):
        if is_root[v] and best[v] >= 0 and _find(parent, v) == v:
            region_of[v] = nreg
            reps[nreg] = best[v]
            nreg += 1
    label = np.full(n, -1, np.int64)
    hc = np.empty(1024, np.float64); hv = np.empty(1024, np.int64); hr = np.empty(1024, np.int64)
    size = 0
    for v in range(n):
        if is_root[v]:
            hc, hv, hr, size = heap.push(hc, hv, hr, size, 0.0, v, region_of[_find(parent, v)])
    order = np.argsort(tlen)
    oi = 0
    while True:
        while size > 0:
            c, u, r, size = heap.pop(hc, hv, hr, size)
            if label[u] >= 0:
                continue
            label[u] = r
            xr = X[reps[r]]
            for j in range(indptr[u], indptr[u + 1]):
                w = nbr[j]
                if label[w] < 0:
                    cost = np.sqrt(((X[w] - xr) ** 2).sum())
                    hc, hv, hr, size = heap.push(hc, hv, hr, size, cost, w, r)
        # seed a region for the best unreached vertex, if any
        while oi < n and label[order[oi]] >= 0:
            oi += 1
        if oi >= n:
            break
        v = order[oi]
        reps[nreg] = v
        hc, hv, hr, size = heap.push(hc, hv, hr, size, 0.0, v, nreg)
        nreg += 1
    return label, reps[:nreg].copy()
