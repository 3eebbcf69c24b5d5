"""Stage 6 — constrained quadric edge collapse (paper §3.3 and appendix).

Data form: proxy ``V (n,3) float64`` (voxel units) and ``F (m,3) int64`` (closed,
manifold, consistently wound), per-vertex region ``label (n,) int64`` and region
targets ``target (r,3) float64``. Out: ``V (n',3)``, ``F (m',3)`` and a
:class:`QEMReport`.

Quadrics. Every proxy face contributes its plane quadric weighted by its area
(voxel²) to its three vertices (a third each), and each vertex accumulates that
area. A collapse of ``u, v`` places the vertex at the minimiser of

    Q = (Q_u + Q_v) / (A_u + A_v)  +  λ_t · Q_t(x_r),

i.e. the *area-weighted mean* of the geometric quadrics (a mean squared distance to
the merged faces' planes, voxel²) plus ``λ_t`` times the squared distance to the
region root's predicted target ``x_r`` (paper eq. for Q; default λ_t = 0.1). The
collapse cost is that minimum.

Rules. A collapse is rejected when it would break the link condition (no
non-manifold edge or vertex, no duplicate face, no tetrahedron flattened), when a
surviving face would vanish or face against the surface it stands for (its normal
against the area-weighted proxy normals its three vertices have gathered), or when
``u`` and ``v`` lie in different regions — except (appendix) for an edge shorter
than ``relax_length`` voxels whose collapse leaves the losing region non-empty and
connected around the removed vertex and changes no region adjacency. Collapses
run, cheapest first, in passes until a pass finds no valid one; then finishing
passes drop the facing test (keeping the area test) so that regions the
intermediate shapes blocked still become one vertex. The field, not a budget,
decides the face count, except for two options. ``min_faces`` stops the region phase
as soon as the mesh has that few faces: the collapses not yet run are the costliest,
so the vertices left over (several in a region) sit where merging them would move the
surface most — error-driven vertices for a budget the field alone does not fill.
``max_error`` (voxel²) refuses region-phase collapses that cost more (their merged
faces' mean squared distance to the new vertex): a region whose one vertex cannot stand
for its surface within it keeps several, which the cap phase then chooses among.
``quadrics`` (n,10), added to the vertices' own, hold some of them to more than their
faces' planes (the lines of the input's creases, :func:`~.creases.crease_regions`).
``max_faces`` continues after the region phase with least-cost collapses across
regions (cost by the summed quadrics, so large flat areas go first) down to the cap
or until no valid collapse is left (the topological floor); the report says which.
``cap_finish`` (a cosine): when those collapses stop above the cap,
finishing passes whose facing test refuses only faces whose normal's cosine to their
surface's is at most this (−0.5: turned more than 120°); the link, tetrahedron and area
tests still hold, so the genus and the winding do not change. ``settle`` (per voxel²):
afterwards, each vertex alone in a region with a target, where the cap merged no other
region into it, is placed at the minimiser of its merged quadric plus ``settle`` times
the squared distance to the target (:func:`settle_vertices`); with ``settle_crowded``,
also the vertex nearest the target of a region that kept several (a thin tube's region,
which one vertex would pinch); with ``settle_rootless`` (the pipeline's without a cap), also
a region whose roots a relaxed collapse took into a neighbour (its vertices stand for its
target all the same);
with ``settle_flips`` (a cosine), a settle move that would turn
a face is made with edge flips round the vertex whose two faces meet at least at that cosine
(:mod:`.flips`); ``settle_slack``: a region is settled where its merged area is at most that
times its own (:data:`OWN_SLACK`). The report's ``settled`` names them. (A merged vertex
stands for several targets: pulled to one, it would stand at a corner of what it now
covers.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

from . import heap
from .flips import area_normals, move_part_way, move_unless_turned, move_with_flips

#: by default the settle places a region's vertex only where the region's merged area is at
#: most this times its own: where the QEM merged no other region into it (it stands for one
#: target)
OWN_SLACK = 1.05


@dataclass
class QEMReport:
    faces_after_regions: int   # faces when the constrained phase ended
    faces: int                 # final faces
    cap: int | None            # max_faces asked for
    reached: str               # "field" (the regions alone met any cap), "cap", "floor", or
                               # "min_faces" (the region phase stopped there)
    collapses: int
    relaxed_collapses: int     # cross-region collapses of short edges
    rejected: dict             # popped collapses refused, by reason
    passes: tuple              # passes run in the region phase and the cap phase
    settled: np.ndarray        # (n',) bool: the output vertices the settle placed


def constrained_qem(V, F, label, target, is_root=None, *, lambda_t: float = 0.1, relax_length: float = 1.0,
                    max_faces: int | None = None, min_faces: int | None = None,
                    max_error: float = np.inf, max_passes: int = 200, flip_cos: float = 0.0,
                    cap_finish: float | None = None, settle=0.0, settle_crowded: bool = True,
                    settle_flips: float | None = None, settle_slack: float = OWN_SLACK,
                    settle_rootless: bool = False, quadrics=None):
    """Collapse the proxy region by region. Returns ``V (n',3) float64``,
    ``F (m',3) int64``, ``label (n',) int64`` and a :class:`QEMReport`. Inputs are not modified.

    A subdivided box whose vertices are labelled by their octant, each octant's target its
    corner, collapses to the box:

    >>> import trimesh
    >>> m = trimesh.creation.box((2, 2, 2)).subdivide().subdivide()
    >>> label = ((m.vertices > 0) * [4, 2, 1]).sum(axis=1)
    >>> corner = np.where(m.vertices > 0, 1.0, -1.0)
    >>> Vq, Fq, lab, rep = constrained_qem(m.vertices, m.faces, label, corner, (np.abs(m.vertices) == 1).all(1))
    >>> len(m.vertices), len(Vq), len(Fq), bool(np.allclose(np.abs(Vq), 1))
    (98, 8, 12, True)
    """
    V = np.array(V, np.float64, copy=True)
    F = np.array(F, np.int64, copy=True)
    label = np.array(label, np.int64, copy=True)
    target = np.ascontiguousarray(target, np.float64)
    root = (np.ones(len(V), bool) if is_root is None
            else np.array(is_root, dtype=np.bool_, copy=True))
    cap = -1 if max_faces is None else int(max_faces)
    least = 0 if min_faces is None else int(min_faces)
    stats = np.zeros(PASSES_CAP + 1, np.int64)
    # each region's own area, on the proxy as given (the collapses below rewrite V, F, label)
    own = _region_areas(V, F, label, len(target)) if np.any(np.asarray(settle) > 0) else None
    extra = np.zeros((0, 10)) if quadrics is None else np.ascontiguousarray(quadrics, np.float64)
    if len(extra) not in (0, len(V)):
        raise ValueError(f"quadrics must be ({len(V)}, 10), got {extra.shape}")
    falive, valive, Q, A = _run(V, F, label, target, root, float(lambda_t), float(relax_length), cap,
                                least, float(max_error), int(max_passes), float(flip_cos),
                                np.nan if cap_finish is None else float(cap_finish), stats, extra)
    Fo = F[falive]
    settled = np.zeros(len(V), bool)
    if own is not None:
        V, Fo, settled = settle_vertices(V, Fo, Q, A, label, target, root, settle, own, settle_crowded,
                                         settle_flips, settle_slack, settle_rootless)
    used = np.zeros(len(V), bool)
    used[Fo.reshape(-1)] = True
    remap = np.cumsum(used) - 1
    faces_regions, faces_final = int(stats[FACES_REGIONS]), int(stats[FACES])
    collapses, relaxed = int(stats[COLLAPSES]), int(stats[RELAXED])
    rejected = {"link": int(stats[REJ_LINK]), "tetrahedron": int(stats[REJ_TETRA]), "fold": int(stats[REJ_FOLD]),
                "stale": int(stats[REJ_STALE])}
    if least and faces_regions <= least:
        reached = "min_faces"
    elif max_faces is None:
        reached = "field"
    else:
        reached = ("field" if faces_regions <= max_faces
                   else "cap" if faces_final <= max_faces else "floor")
    rep = QEMReport(faces_regions, faces_final, max_faces, reached, collapses, relaxed,
                    rejected, (int(stats[PASSES_REGIONS]), int(stats[PASSES_CAP])), settled[used])
    return V[used], remap[Fo], label[used], rep


def _region_areas(V, F, label, n) -> np.ndarray:
    """``(n,)`` each region's own area on the proxy (a third of each face to each corner)."""
    a = 0.5 * np.linalg.norm(area_normals(V, F), axis=1) / 3.0
    return np.bincount(label[F].reshape(-1), np.repeat(a, 3), minlength=n)


def settle_vertices(V, F, Q, A, label, target, root, weight, own=None, crowded=False, flips=None,
                    slack: float = OWN_SLACK, rootless: bool = False):
    """Each vertex that alone stands for a region with a target moved to the minimiser of
    its merged quadric (mean squared distance to the planes it replaced) plus ``weight``
    times the squared distance to the target. The collapses place a vertex on an edge
    of the shape they pass through; where the planes leave a direction free (along a
    flat or gently curved patch, along a crease) that leaves it wherever the last
    collapse did — this puts it at the target there, and keeps it on the planes across.
    ``weight``: one number or one per region (0: not settled). A region whose roots all
    went to a neighbour in a relaxed collapse is settled through its vertices all the same
    (``rootless``; by default only vertices that are or took in a root). A move that would turn a
    face by more than 90° is undone. With ``own`` (each region's
    own area), only the regions whose merged area is at most ``slack`` times their own:
    those the QEM merged nothing (or, with a larger ``slack``, little) into. With
    ``crowded``, also the region's vertex nearest its target where the region kept several
    (a thin tube's region, which one vertex would pinch). With ``flips`` (a cosine), a move
    undone that way is tried again with the flips of :func:`.flips.move_with_flips`, each
    flip's two faces meeting at least at that cosine, and one still undone is moved part
    way (:func:`.flips.move_part_way`; not counted as settled: held there, it would pull
    the surface across a concave corner of a union of parts). Returns the new ``V`` and
    ``F`` (neither input is modified) and ``(n,) bool``, the vertices settled."""
    V = np.array(V, np.float64, copy=True)
    used = np.unique(F)
    lab = label[used]
    count = np.bincount(lab, minlength=len(target))
    stand = root[used]
    if rootless:     # a region whose roots a relaxed collapse took still stands for its target
        stand = stand | (np.bincount(lab, stand, minlength=len(target)) == 0)[lab]
    v = used[(count[lab] == 1) & stand]
    if crowded:
        many = used[(count[lab] > 1) & stand]
        order = np.lexsort((np.linalg.norm(V[many] - target[label[many]], axis=1), label[many]))
        _, first = np.unique(label[many][order], return_index=True)     # each region's nearest
        v = np.sort(np.concatenate([v, many[order[first]]]))
    if own is not None:
        merged = np.bincount(lab, A[used], minlength=len(target))
        v = v[merged[label[v]] <= slack * own[label[v]]]
    w = np.broadcast_to(np.asarray(weight, np.float64), (len(target),))
    v = v[w[label[v]] > 0]
    if len(v) == 0:
        return V, F, np.zeros(len(V), bool)
    w = w[label[v]]
    q = Q[v] / np.maximum(A[v], 1e-300)[:, None]
    M = np.stack([q[:, [0, 1, 2]], q[:, [1, 4, 5]], q[:, [2, 5, 7]]], axis=1) + w[:, None, None] * np.eye(3)
    rhs = w[:, None] * target[label[v]] - q[:, [3, 6, 8]]
    x = np.linalg.solve(M, rhs[:, :, None])[:, :, 0]
    moved = move_unless_turned(V, F, v, x)
    if flips is None:
        return V, F, moved
    back = ~moved[v]
    F, again = move_with_flips(V, F, v[back], x[back], float(flips))
    rest = back & ~again[v]
    move_part_way(V, F, v[rest], x[rest])      # not settled: the fit is free to move them on
    return V, F, moved | again


# Slots of the run's counters (``stats``), read back into QEMReport by name.
FACES_REGIONS, FACES, COLLAPSES, RELAXED, REJ_LINK, REJ_TETRA, REJ_FOLD, REJ_STALE, PASSES_REGIONS, \
    PASSES_CAP = range(10)
#: the edge heap's payloads: packed (u, v) and packed (version u, version v)
_SHIFT = np.int64(1) << np.int64(32)


@nb.njit(cache=True)
def _face_refs(F, n):  # pragma: no cover - numba
    """Vertex → faces references in a growable pool: ``vcount, vstart, refs, top`` and
    ``valive`` (vertices some face uses)."""
    m = F.shape[0]
    vcount = np.zeros(n, np.int64)
    for f in range(m):
        for k in range(3):
            vcount[F[f, k]] += 1
    vstart = np.zeros(n, np.int64)
    valive = np.zeros(n, np.bool_)
    acc = 0
    for v in range(n):
        vstart[v] = acc
        acc += vcount[v]
        if vcount[v] > 0:
            valive[v] = True
    refs = np.empty(max(4 * acc, 1024), np.int64)
    fill = np.zeros(n, np.int64)
    for f in range(m):
        for k in range(3):
            v = F[f, k]
            refs[vstart[v] + fill[v]] = f
            fill[v] += 1
    return vcount, vstart, refs, acc, valive


@nb.njit(cache=True)
def _push_edges(F, falive, V, Q, A, label, target, root, lam, relax, max_error, phase, version,
                xbuf, qbuf, hc, ha, hb):  # pragma: no cover - numba
    """A pass's heap: every allowed edge of the alive faces (each undirected edge once)."""
    size = 0
    for f in range(F.shape[0]):
        if not falive[f]:
            continue
        for k in range(3):
            u = F[f, k]
            v = F[f, (k + 1) % 3]
            if u > v:
                continue
            c, ok, _ = _evaluate_cost(u, v, V, Q, A, label, target, root, lam, relax, max_error, phase, xbuf, qbuf)
            if ok:
                hc, ha, hb, size = heap.push(hc, ha, hb, size, c, u * _SHIFT + v, version[u] * _SHIFT + version[v])
    return hc, ha, hb, size


@nb.njit(cache=True)
def _link_test(u, v, F, fu, nfu, fv, nfv, mark_u, mark_v, stamp):  # pragma: no cover - numba
    """0 when collapsing (u, v) keeps the mesh manifold; ``REJ_LINK`` when the link
    condition fails (the edge's two faces and its two opposite vertices must be the only
    shared ones), ``REJ_TETRA`` when it would flatten a tetrahedron into a doubled face."""
    for i in range(nfu):
        f = fu[i]
        for k in range(3):
            mark_u[F[f, k]] = stamp
    common = 0
    shared = 0
    opp0 = -1
    opp1 = -1
    for i in range(nfv):
        f = fv[i]
        if F[f, 0] == u or F[f, 1] == u or F[f, 2] == u:
            shared += 1
            for k in range(3):
                w = F[f, k]
                if w != u and w != v:
                    if opp0 < 0:
                        opp0 = w
                    else:
                        opp1 = w
    for i in range(nfv):
        f = fv[i]
        for k in range(3):
            w = F[f, k]
            if w != u and w != v and mark_u[w] == stamp and mark_v[w] != stamp:
                mark_v[w] = stamp
                common += 1
    if shared != 2 or common != 2 or opp1 < 0 or opp0 == opp1:
        return REJ_LINK
    # faces (u, opp0, opp1) and (v, opp0, opp1) both present: one doubled face after it
    if _has_face_with(F, fu, nfu, opp0, opp1) and _has_face_with(F, fv, nfv, opp0, opp1):
        return REJ_TETRA
    return 0


@nb.njit(cache=True)
def _has_face_with(F, fs, nfs, a, b):  # pragma: no cover - numba
    """Whether one of the faces ``fs[:nfs]`` holds both vertices ``a`` and ``b``."""
    found = False
    for i in range(nfs):
        f = fs[i]
        h0 = F[f, 0] == a or F[f, 1] == a or F[f, 2] == a
        h1 = F[f, 0] == b or F[f, 1] == b or F[f, 2] == b
        if h0 and h1:
            found = True
    return found


@nb.njit(cache=True)
def _regions_unchanged(u, v, keep_label, label, rcount, F, fu, nfu, fv, nfv, nxt, ring, lab_mark,
                       lstamp):  # pragma: no cover - numba
    """For a cross-region collapse: whether the losing region stays non-empty and
    connected around the removed vertex and no region adjacency changes. Returns
    ``(ok, ring)`` (the ring buffer, grown if needed)."""
    lose = v if keep_label == label[u] else u
    nfl = nfv if lose == v else nfu
    fl = fv if lose == v else fu
    if rcount[label[lose]] <= 1:
        return False, ring
    if nfl > ring.shape[0]:
        ring = np.empty(2 * nfl, np.int64)
    rl = _ring_order(lose, fl, nfl, F, nxt, ring)
    for i in range(nfl):
        for k in range(3):
            nxt[F[fl[i], k]] = -1
    if rl < 0:
        return False, ring
    runs = 0
    allin = True
    for i in range(rl):
        a_in = label[ring[i]] == label[lose]
        b_in = label[ring[(i + rl - 1) % rl]] == label[lose]
        if a_in and not b_in:
            runs += 1
        if not a_in:
            allin = False
    if runs > 1 and not allin:
        return False, ring
    # nor change which regions touch: every third region around the removed vertex must
    # already touch the kept vertex, and keep a ring edge to the losing region
    keepv = u if lose == v else v
    nfk = nfu if keepv == u else nfv
    fk = fu if keepv == u else fv
    for i in range(nfk):
        for k in range(3):
            lab_mark[label[F[fk[i], k]]] = lstamp
    lb = label[lose]
    for i in range(rl):
        lx = label[ring[i]]
        if lx == keep_label or lx == lb:
            continue
        if lab_mark[lx] != lstamp:
            return False, ring
        if label[ring[(i + 1) % rl]] != lb and label[ring[(i + rl - 1) % rl]] != lb:
            return False, ring
    return True, ring


@nb.njit(cache=True)
def _folds(u, v, F, V, N, fu, nfu, fv, nfv, xnew, fold_on, fold_cos):  # pragma: no cover - numba
    """Whether a face that survives the collapse (the new vertex at ``xnew``) vanishes or
    faces against the surface it stands for (the area-weighted proxy normals its
    vertices gathered); removing a degree-3 vertex leaves its ring's triangle, which
    needs only the area test."""
    deg3 = nfu == 3 or nfv == 3
    for side in range(2):
        ff = fu if side == 0 else fv
        nff = nfu if side == 0 else nfv
        me = u if side == 0 else v
        other = v if side == 0 else u
        for i in range(nff):
            f = ff[i]
            if F[f, 0] == other or F[f, 1] == other or F[f, 2] == other:
                continue
            a0 = F[f, 0]; a1 = F[f, 1]; a2 = F[f, 2]
            p0x = xnew[0] if a0 == me else V[a0, 0]
            p0y = xnew[1] if a0 == me else V[a0, 1]
            p0z = xnew[2] if a0 == me else V[a0, 2]
            p1x = xnew[0] if a1 == me else V[a1, 0]
            p1y = xnew[1] if a1 == me else V[a1, 1]
            p1z = xnew[2] if a1 == me else V[a1, 2]
            p2x = xnew[0] if a2 == me else V[a2, 0]
            p2y = xnew[1] if a2 == me else V[a2, 1]
            p2z = xnew[2] if a2 == me else V[a2, 2]
            ex1 = p1x - p0x; ey1 = p1y - p0y; ez1 = p1z - p0z
            ex2 = p2x - p0x; ey2 = p2y - p0y; ez2 = p2z - p0z
            nx = ey1 * ez2 - ez1 * ey2
            ny = ez1 * ex2 - ex1 * ez2
            nz = ex1 * ey2 - ey1 * ex2
            rx = N[u, 0] + N[v, 0]; ry = N[u, 1] + N[v, 1]; rz = N[u, 2] + N[v, 2]
            for kk in range(3):
                w = F[f, kk]
                if w != me:
                    rx += N[w, 0]; ry += N[w, 1]; rz += N[w, 2]
            ln = np.sqrt(nx * nx + ny * ny + nz * nz)
            lr = np.sqrt(rx * rx + ry * ry + rz * rz)
            dotr = nx * rx + ny * ry + nz * rz
            if ln <= 2e-10 or (not deg3 and fold_on and dotr <= fold_cos * ln * lr):
                return True
    return False


@nb.njit(cache=True)
def _apply(u, v, keep_label, xnew, phase, V, Q, A, N, F, label, root, rcount, falive, valive, version,
           vstart, vcount, refs, top, fu, nfu, fv, nfv, stats):  # pragma: no cover - numba
    """Merge ``v`` into ``u`` at ``xnew``: quadrics, labels and region counts, the faces
    (the edge's two die, ``v``'s others move to ``u``) and ``u``'s references (the pool
    compacted when full). Returns ``refs, top`` and the faces removed."""
    if label[u] != label[v]:
        if phase == 0:
            stats[RELAXED] += 1
        rcount[label[u]] -= 1
        rcount[label[v]] -= 1
        rcount[keep_label] += 1
    else:
        rcount[label[v]] -= 1
    label[u] = keep_label
    root[u] = root[u] or root[v]
    V[u] = xnew
    Q[u] += Q[v]
    A[u] += A[v]
    N[u] += N[v]
    valive[v] = False
    version[u] += 1
    need = nfu + nfv
    if top + need > refs.shape[0]:
        refs, top = _compact(refs, vstart, vcount, valive, falive, top + need)
        nfu = _faces_of(u, vstart, vcount, refs, falive, fu)
    removed = 0
    nnew = 0
    s_new = top
    for i in range(nfu):
        f = fu[i]
        if F[f, 0] == v or F[f, 1] == v or F[f, 2] == v:
            falive[f] = False
            removed += 1
        else:
            refs[top] = f
            top += 1
            nnew += 1
    for i in range(nfv):
        f = fv[i]
        if not falive[f]:
            continue
        for k in range(3):
            if F[f, k] == v:
                F[f, k] = u
        refs[top] = f
        top += 1
        nnew += 1
    vstart[u] = s_new
    vcount[u] = nnew
    return refs, top, removed


@nb.njit(cache=True)
def _compact(refs, vstart, vcount, valive, falive, need):  # pragma: no cover - numba
    """A new reference pool holding only alive vertices' alive faces, with room for ``need``."""
    newrefs = np.empty(max(2 * refs.shape[0], need + 1024), np.int64)
    t2 = 0
    for w in range(vstart.shape[0]):
        if not valive[w]:
            continue
        s0 = vstart[w]
        vstart[w] = t2
        c2 = 0
        for j in range(s0, s0 + vcount[w]):
            if falive[refs[j]]:
                newrefs[t2] = refs[j]
                t2 += 1
                c2 += 1
        vcount[w] = c2
    return newrefs, t2


@nb.njit(cache=True)
def _repush(u, F, refs, vstart, vcount, pushed, mark, V, Q, A, label, target, root, lam, relax, max_error,
            phase, version, xbuf, qbuf, hc, ha, hb, size):  # pragma: no cover - numba
    """Push the edges around ``u`` again with fresh costs (each neighbour once)."""
    for j in range(vstart[u], vstart[u] + vcount[u]):
        f = refs[j]
        for k in range(3):
            w = F[f, k]
            if w == u or pushed[w] == mark:
                continue
            pushed[w] = mark
            c, ok, _ = _evaluate_cost(u, w, V, Q, A, label, target, root, lam, relax, max_error, phase, xbuf, qbuf)
            if ok:
                hc, ha, hb, size = heap.push(hc, ha, hb, size, c, u * _SHIFT + w, version[u] * _SHIFT + version[w])
    return hc, ha, hb, size


@nb.njit(cache=True, nogil=True)   # threads run several extractions at once (retopo)
def _run(V, F, label, target, root, lam, relax, cap, least, max_error, max_passes, flip_cos, finish_cos,
         stats, extra):  # pragma: no cover - numba
    """The region phase, then (under a cap) the cap phase; each runs passes of cheapest-
    first collapses until one finds none (then its finishing passes, module doc). ``V``,
    ``F``, ``label`` and ``root`` are updated in place; ``extra`` (n,10) or (0,10):
    quadrics added to the vertices' own. Returns ``falive, valive``."""
    n = V.shape[0]
    Q, A, N = _plane_quadrics(V, F)
    if extra.shape[0] == n:
        Q += extra
    falive = np.ones(F.shape[0], np.bool_)
    vcount, vstart, refs, top, valive = _face_refs(F, n)
    rcount = np.zeros(target.shape[0], np.int64)
    for v in range(n):
        if valive[v]:
            rcount[label[v]] += 1
    version = np.zeros(n, np.int64)
    mark_u = np.full(n, -1, np.int64)
    mark_v = np.full(n, -1, np.int64)
    nxt = np.full(n, -1, np.int64)
    pushed = np.full(n, -1, np.int64)
    lab_mark = np.full(target.shape[0], -1, np.int64)
    fu = np.empty(64, np.int64)
    fv = np.empty(64, np.int64)
    ring = np.empty(64, np.int64)
    hc = np.empty(1024, np.float64)
    ha = np.empty(1024, np.int64)
    hb = np.empty(1024, np.int64)
    xbuf = np.zeros(3)
    qbuf = np.zeros(10)
    xnew = np.zeros(3)
    nfaces = F.shape[0]
    stamp = 0
    lstamp = 0
    fold_on = True
    fold_cos = flip_cos
    finishing = False
    for phase in range(2):
        if phase == 1:
            stats[FACES_REGIONS] = nfaces
            if cap < 0 or nfaces <= cap:
                break
        for it in range(max_passes):
            if phase == 0 and nfaces <= least:
                break
            stats[PASSES_REGIONS + phase] += 1
            done_in_pass = 0
            hc, ha, hb, hsize = _push_edges(F, falive, V, Q, A, label, target, root, lam, relax, max_error, phase,
                                            version, xbuf, qbuf, hc, ha, hb)
            while hsize > 0:
                if (phase == 1 and nfaces <= cap) or (phase == 0 and nfaces <= least):
                    break
                c, uv, ss, hsize = heap.pop(hc, ha, hb, hsize)
                u, v, su, sv = uv // _SHIFT, uv % _SHIFT, ss // _SHIFT, ss % _SHIFT
                if not (valive[u] and valive[v]) or version[u] != su or version[v] != sv:
                    stats[REJ_STALE] += 1
                    continue
                cost, ok, keep_label = _evaluate_cost(u, v, V, Q, A, label, target, root, lam, relax, max_error,
                                                      phase, xbuf, qbuf)
                if not ok:
                    continue
                xnew[0] = xbuf[0]; xnew[1] = xbuf[1]; xnew[2] = xbuf[2]
                if vcount[u] > fu.shape[0]:
                    fu = np.empty(2 * vcount[u], np.int64)
                if vcount[v] > fv.shape[0]:
                    fv = np.empty(2 * vcount[v], np.int64)
                nfu = _faces_of(u, vstart, vcount, refs, falive, fu)
                nfv = _faces_of(v, vstart, vcount, refs, falive, fv)
                if nfu == 0 or nfv == 0:
                    continue
                stamp += 1
                why = _link_test(u, v, F, fu, nfu, fv, nfv, mark_u, mark_v, stamp)
                if why:
                    stats[why] += 1
                    continue
                if label[u] != label[v] and phase == 0:
                    lstamp += 1
                    ok, ring = _regions_unchanged(u, v, keep_label, label, rcount, F, fu, nfu, fv, nfv, nxt, ring,
                                                  lab_mark, lstamp)
                    if not ok:
                        continue
                if _folds(u, v, F, V, N, fu, nfu, fv, nfv, xnew, fold_on, fold_cos):
                    stats[REJ_FOLD] += 1
                    continue
                refs, top, removed = _apply(u, v, keep_label, xnew, phase, V, Q, A, N, F, label, root, rcount,
                                            falive, valive, version, vstart, vcount, refs, top, fu, nfu, fv, nfv,
                                            stats)
                nfaces -= removed
                stats[COLLAPSES] += 1
                done_in_pass += 1
                hc, ha, hb, hsize = _repush(u, F, refs, vstart, vcount, pushed, stats[COLLAPSES], V, Q, A, label,
                                            target, root, lam, relax, max_error, phase, version, xbuf, qbuf,
                                            hc, ha, hb, hsize)
            if done_in_pass == 0:
                if phase == 0 and fold_on:
                    # finishing passes: the regions still holding several vertices
                    # are collapsed with the area test alone (the field, not the
                    # intermediate shape, decides where the faces go)
                    fold_on = False
                    continue
                if phase == 1 and not finishing and nfaces > cap and not np.isnan(finish_cos):
                    # the cap's finishing passes: a looser facing test
                    finishing = True
                    fold_cos = finish_cos
                    continue
                break
        fold_on = True
    if stats[FACES_REGIONS] == 0:
        stats[FACES_REGIONS] = nfaces
    stats[FACES] = nfaces
    return falive, valive, Q, A


@nb.njit(cache=True)
def _plane_quadrics(V, F):  # pragma: no cover - numba
    n = V.shape[0]
    Q = np.zeros((n, 10))
    A = np.zeros(n)
    N = np.zeros((n, 3))
    for f in range(F.shape[0]):
        a = V[F[f, 0]]; b = V[F[f, 1]]; c = V[F[f, 2]]
        nx = (b[1] - a[1]) * (c[2] - a[2]) - (b[2] - a[2]) * (c[1] - a[1])
        ny = (b[2] - a[2]) * (c[0] - a[0]) - (b[0] - a[0]) * (c[2] - a[2])
        nz = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
        l = np.sqrt(nx * nx + ny * ny + nz * nz)
        if l == 0.0:
            continue
        area = 0.5 * l
        nx /= l; ny /= l; nz /= l
        d = -(nx * a[0] + ny * a[1] + nz * a[2])
        q = np.array([nx * nx, nx * ny, nx * nz, nx * d, ny * ny, ny * nz, ny * d, nz * nz, nz * d, d * d])
        for k in range(3):
            Q[F[f, k]] += q * (area / 3.0)
            A[F[f, k]] += area / 3.0
            N[F[f, k], 0] += nx * area / 3.0
            N[F[f, k], 1] += ny * area / 3.0
            N[F[f, k], 2] += nz * area / 3.0
    return Q, A, N


@nb.njit(cache=True)
def _qeval3(q, x0, x1, x2):  # pragma: no cover - numba
    return (q[0] * x0 * x0 + 2 * q[1] * x0 * x1 + 2 * q[2] * x0 * x2 + 2 * q[3] * x0
            + q[4] * x1 * x1 + 2 * q[5] * x1 * x2 + 2 * q[6] * x1
            + q[7] * x2 * x2 + 2 * q[8] * x2 + q[9])


@nb.njit(cache=True)
def _optimum(q, pa, pb, out):  # pragma: no cover - numba
    """Minimiser of quadric ``q`` into ``out``; if singular, or so ill-conditioned that
    it lies more than twice the edge's length (at least 1 voxel) from the edge's
    midpoint, the best of pa, pb and the midpoint."""
    a, b, c, d, e, f = q[0], q[1], q[2], q[4], q[5], q[7]
    det = a * (d * f - e * e) - b * (b * f - c * e) + c * (b * e - c * d)
    scale = abs(a) + abs(d) + abs(f) + 1e-300
    m0 = 0.5 * (pa[0] + pb[0]); m1 = 0.5 * (pa[1] + pb[1]); m2 = 0.5 * (pa[2] + pb[2])
    if abs(det) > 1e-9 * scale * scale * scale:
        r0, r1, r2 = -q[3], -q[6], -q[8]
        x0 = (r0 * (d * f - e * e) - b * (r1 * f - e * r2) + c * (r1 * e - d * r2)) / det
        x1 = (a * (r1 * f - e * r2) - r0 * (b * f - c * e) + c * (b * r2 - r1 * c)) / det
        x2 = (a * (d * r2 - r1 * e) - b * (b * r2 - r1 * c) + r0 * (b * e - c * d)) / det
        el2 = (pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2 + (pa[2] - pb[2]) ** 2
        if (x0 - m0) ** 2 + (x1 - m1) ** 2 + (x2 - m2) ** 2 <= 4.0 * max(el2, 1.0):
            out[0] = x0; out[1] = x1; out[2] = x2
            return
    best = _qeval3(q, m0, m1, m2)
    out[0] = m0; out[1] = m1; out[2] = m2
    ca = _qeval3(q, pa[0], pa[1], pa[2])
    if ca < best:
        best = ca
        out[0] = pa[0]; out[1] = pa[1]; out[2] = pa[2]
    cb = _qeval3(q, pb[0], pb[1], pb[2])
    if cb < best:
        out[0] = pb[0]; out[1] = pb[1]; out[2] = pb[2]


@nb.njit(cache=True)
def _faces_of(u, vstart, vcount, refs, falive, out):  # pragma: no cover - numba
    m = 0
    for j in range(vstart[u], vstart[u] + vcount[u]):
        f = refs[j]
        if falive[f]:
            out[m] = f
            m += 1
    return m


@nb.njit(cache=True)
def _ring_order(v, fv, nf, F, nxt, ring):  # pragma: no cover - numba
    """Cyclic order of the 1-ring of manifold vertex v; returns its length or -1."""
    for i in range(nf):
        f = fv[i]
        k = 0
        while F[f, k] != v:
            k += 1
        a = F[f, (k + 1) % 3]
        b = F[f, (k + 2) % 3]
        nxt[a] = b
    f = fv[0]
    k = 0
    while F[f, k] != v:
        k += 1
    start = F[f, (k + 1) % 3]
    cur = start
    m = 0
    while True:
        if m >= nf:
            return -1
        ring[m] = cur
        m += 1
        cur = nxt[cur]
        if cur < 0:
            return -1
        if cur == start:
            break
    if m != nf:
        return -1
    return m


@nb.njit(cache=True)
def _evaluate_cost(u, v, V, Q, A, label, target, root, lam, relax, max_error, phase, xout, q):  # pragma: no cover
    """Cost and optimal position (into ``xout``) of collapsing edge (u, v); ``q`` is a
    (10,) scratch array. Returns (cost, allowed, label kept); a region-phase collapse
    costlier than ``max_error`` is not allowed."""
    lu = label[u]
    lv = label[v]
    keep = lu
    d0 = V[u, 0] - V[v, 0]; d1 = V[u, 1] - V[v, 1]; d2 = V[u, 2] - V[v, 2]
    l2 = d0 * d0 + d1 * d1 + d2 * d2
    if lu != lv:
        if phase == 0 and l2 >= relax * relax:
            return 0.0, False, lu
        # keep the label of the side with more area
        if A[v] > A[u]:
            keep = lv
    inv = 1.0 / (A[u] + A[v])
    for k in range(10):
        q[k] = (Q[u, k] + Q[v, k]) * inv
    if lam > 0.0 and (root[u] or root[v]):
        x0 = target[keep, 0]; x1 = target[keep, 1]; x2 = target[keep, 2]
        q[0] += lam; q[4] += lam; q[7] += lam
        q[3] -= lam * x0; q[6] -= lam * x1; q[8] -= lam * x2
        q[9] += lam * (x0 * x0 + x1 * x1 + x2 * x2)
    _optimum(q, V[u], V[v], xout)
    tie = 1e-3 * l2  # shorter edges first among equal errors (keeps degrees low)
    if phase == 0:
        c = _qeval3(q, xout[0], xout[1], xout[2]) + tie
        return c, not c > max_error, keep
    for k in range(10):
        q[k] = Q[u, k] + Q[v, k]
    return _qeval3(q, xout[0], xout[1], xout[2]) + tie, True, keep
