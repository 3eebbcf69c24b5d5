"""Vertex moves that must not turn a face over, and those that edge flips make possible: a
vertex taken to its target over an edge of its ring.

Data form: a manifold triangle mesh ``V (n,3) float64``, ``F (m,3) int64`` (consistently
wound), the vertices ``v (k,)`` to move and their destinations ``x (k,3)``. The settle
(:mod:`.qem`) and the hard-edge snap (:mod:`.creases`) move vertices this way.

The settle (:func:`.qem.settle_vertices`) moves a region's vertex to its target and undoes
the move where a face round it would turn over (:func:`move_unless_turned`). A face
``(u, a, b)`` turns when ``u`` crosses the line of its opposite edge ``ab``: the ring round
``u`` is not the artist's there, and the vertex across ``ab`` is the one ``u`` should be
joined to. Flipping ``ab``
into ``uc`` (the faces ``(u, a, b)``, ``(b, a, c)`` become ``(u, a, c)``, ``(u, c, b)``) joins
them, and the move is tried again (issue 22: most *placement* losses of the recovery
diagnosis were such undone moves).
"""

from __future__ import annotations

import numpy as np

#: flips tried round one vertex before its move is given up
MAX_FLIPS = 4
#: a settle move made part way turns no face round the vertex by more than this (a cosine:
#: 60°; nearer 90° the faces that stop it are left slivers)
PART_WAY_COSINE = 0.5
#: ... and shrinks none below this share of its area (a face about to turn is a sliver)
PART_WAY_AREA = 0.25
#: the longest move made with flips (voxels): the moves of 9–16 voxels on the tuning meshes
#: crossed a face or two of the ring; those of 20 and more dragged the ring across a cheek
MAX_MOVE = 16.0


def area_normals(V, F) -> np.ndarray:
    """``(m,3)`` each face's normal, its length twice the face's area."""
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def move_unless_turned(V, F, v, x) -> np.ndarray:
    """Move the vertices ``v`` (sorted, unique) of ``V`` to ``x (k,3)`` in place, then undo
    the moves round every face of ``F`` that turned by 90° or more (again until none does).
    Returns ``(n,) bool``, the vertices that stayed moved."""
    N0 = area_normals(V, F)
    moved = np.zeros(len(V), bool)
    moved[v] = True
    old = V[v].copy()
    V[v] = x
    for _ in range(len(v)):
        bad = np.einsum("ij,ij->i", area_normals(V, F), N0) <= 0
        back = np.unique(F[bad][moved[F[bad]]])
        if len(back) == 0:
            break
        V[back] = old[np.searchsorted(v, back)]
        moved[back] = False
    return moved


def move_with_flips(V, F, v, x, flat: float = -1.0):
    """Move each vertex of ``v`` (those :func:`move_unless_turned` left in place, ``V`` as
    that left it) to ``x``, flipping the opposite edges of the faces round it that would
    turn by 90° or more (at most :data:`MAX_FLIPS` a vertex; a face's reference orientation
    is its normal as given, a flipped pair's the sum of the two it replaced). A flip is
    made only where it keeps the mesh manifold (``uc`` not already an edge) and every face
    round ``u``, moved, keeps its orientation, and the two faces each flip made, with ``u``
    moved, meet at a cosine of at least ``flat`` (a flip across a ridge would cut it off); else the
    vertex stays. Only moves of at most :data:`MAX_MOVE` are tried: a vertex that
    crosses a near edge of a ring it should not have, not one dragged with its whole ring
    across the surface (a region whose target is far from the vertex it kept). ``V`` is
    moved in place. Returns the new ``F`` and ``(n,) bool``, the vertices moved here.

    >>> V = np.array([[0., 0, 0], [2, 0, 0], [1, 2, 0], [1, -2, 0], [1, 0.4, 0]])
    >>> F = np.array([[0, 1, 4], [1, 2, 4], [2, 0, 4], [0, 3, 1]])
    >>> F2, moved = move_with_flips(V, F, np.array([4]), np.array([[1., -1, 0]]))
    >>> bool(moved[4]), V[4].tolist(), sorted(map(sorted, F2.tolist()))
    (True, [1.0, -1.0, 0.0], [[0, 2, 4], [0, 3, 4], [1, 2, 4], [1, 3, 4]])
    """
    F = np.array(F, np.int64, copy=True)
    moved = np.zeros(len(V), bool)
    if len(v) == 0:
        return F, moved
    ref = area_normals(V, F)
    ring = _vertex_faces(F, len(V))
    for u, xu in zip(np.asarray(v).tolist(), np.asarray(x, np.float64)):
        moved[u] = _try(V, F, ref, ring, u, xu, flat)
    return F, moved


def move_part_way(V, F, v, x, turn: float = PART_WAY_COSINE):
    """Move each vertex of ``v`` (in order, ``V`` in place) as far along the way to ``x``
    as its faces allow: the largest of 0.9, 0.8, … 0.1 of it at which no face round it
    turns from its normal before the move by more than ``turn`` (a cosine) or shrinks
    below :data:`PART_WAY_AREA` of its area. A settle move
    that neither the move itself nor flips could make (the ring round the vertex is not
    the artist's and no few flips make it so) then leaves the vertex nearer its target.
    Moves longer than :data:`MAX_MOVE` are not tried. Returns ``(n,) bool``, the vertices
    moved.

    >>> V = np.array([[0., 0, 0], [2, 0, 0], [1, 2, 0], [1, 0.5, 0]])
    >>> F = np.array([[0, 1, 3], [1, 2, 3], [2, 0, 3]])
    >>> moved = move_part_way(V, F, np.array([3]), np.array([[1., -1, 0]]))
    >>> bool(moved[3]), V[3].round(2).tolist()
    (True, [1.0, 0.2, 0.0])
    """
    moved = np.zeros(len(V), bool)
    if len(v) == 0:
        return moved
    ring = _vertex_faces(F, len(V))
    for u, xu in zip(np.asarray(v).tolist(), np.asarray(x, np.float64)):
        faces = F[ring[u]]
        ref = area_normals(V, faces)
        size = np.linalg.norm(ref, axis=1)
        ref /= np.maximum(size, 1e-300)[:, None]
        old = V[u].copy()
        if np.linalg.norm(xu - old) > MAX_MOVE:
            continue
        for t in np.arange(9, 0, -1) / 10.0:
            V[u] = old + t * (xu - old)
            n = area_normals(V, faces)
            along = np.einsum("ij,ij->i", n, ref)            # the new area (×2) along the old normal
            if np.all(along >= turn * np.linalg.norm(n, axis=1)) and np.all(along >= PART_WAY_AREA * size):
                moved[u] = True
                break
        else:
            V[u] = old
    return moved


def _try(V, F, ref, ring, u, x, flat) -> bool:
    """Move ``u`` to ``x`` with up to :data:`MAX_FLIPS` flips; restore all on failure."""
    old, done = V[u].copy(), []
    if np.linalg.norm(x - old) > MAX_MOVE:
        return False
    V[u] = x
    for _ in range(MAX_FLIPS + 1):
        bad = [f for f in ring[u] if _turned(V, F, ref, f)]
        if not bad:
            if all(_cosine(V, F, step[0], step[1]) >= flat for step in done):
                return True
            break
        if len(done) == MAX_FLIPS or not _flip(F, ref, ring, u, bad[0], done):
            break
    for step in reversed(done):
        _unflip(F, ref, ring, step)
    V[u] = old
    return False


def _flip(F, ref, ring, u, f, done) -> bool:
    """Flip the edge of face ``f`` opposite ``u``; False when that would not be manifold."""
    k = int(np.flatnonzero(F[f] == u)[0])
    a, b = int(F[f, (k + 1) % 3]), int(F[f, (k + 2) % 3])
    across = [g for g in ring[a] if g != f and b in F[g]]
    if len(across) != 1:
        return False                                    # a boundary or non-manifold edge
    g = across[0]
    c = int(F[g][(F[g] != a) & (F[g] != b)][0])
    if any(c in F[h] for h in ring[u]):
        return False                                    # uc is an edge already
    done.append((f, g, F[f].copy(), F[g].copy(), ref[f].copy(), ref[g].copy()))
    both = ref[f] + ref[g]
    F[f], F[g] = (u, a, c), (u, c, b)
    ref[f] = ref[g] = both
    ring[a].remove(g)
    ring[b].remove(f)
    ring[u].append(g)
    ring[c].append(f)
    return True


def _unflip(F, ref, ring, step):
    f, g, Ff, Fg, rf, rg = step
    u, a, c = F[f]
    b = F[g][2]
    F[f], F[g], ref[f], ref[g] = Ff, Fg, rf, rg
    ring[u].remove(g)
    ring[c].remove(f)
    ring[a].append(g)
    ring[b].append(f)


def _turned(V, F, ref, f) -> bool:
    a, b, c = F[f]
    return float(np.dot(np.cross(V[b] - V[a], V[c] - V[a]), ref[f])) <= 0.0


def _cosine(V, F, f, g) -> float:
    n = area_normals(V, F[[f, g]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return float(np.dot(n[0], n[1]))


def _vertex_faces(F, n):
    ring = [[] for _ in range(n)]
    for f, (a, b, c) in enumerate(F.tolist()):
        ring[a].append(f)
        ring[b].append(f)
        ring[c].append(f)
    return ring
