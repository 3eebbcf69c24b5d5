"""Joining a result's triangle pairs into quads, and the polygons that makes.

Data form: ``V (n,3) float64``, ``F (m,3) int64`` triangles in; ``pairs (k,2) int64``
(the two face ids of each joined pair) out. :func:`polygons` turns ``F`` and ``pairs``
into polygons as Blender stores them: ``loops (l,) int64`` vertex ids and ``starts (p,)``,
each polygon's first loop (its size is the gap to the next: 3 or 4). The polygon count —
what Blender's statistics show — is ``m − k``.

>>> V = np.array([[0., 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
>>> F = np.array([[0, 1, 2], [0, 2, 3]])
>>> join_quads(V, F).tolist()
[[0, 1]]
>>> polygons(F, join_quads(V, F))[0].tolist()
[2, 3, 0, 1]
"""

from __future__ import annotations

import numpy as np

from .fit import match_quads, quad_corners

#: the two thresholds of Blender's *Triangles to Quads* at their defaults: a pair is
#: joined only where its triangles' normals are within FACE_ANGLE degrees and every
#: corner of the quad within 90° ± SHAPE_ANGLE
FACE_ANGLE = 40.0
SHAPE_ANGLE = 40.0


def join_quads(V, F, face_angle: float = FACE_ANGLE, shape_angle: float = SHAPE_ANGLE) -> np.ndarray:
    """The pairs ``(k,2) int64`` of adjacent triangles joined into quads: convex, within
    both thresholds (degrees), as many as possible and then the squarest (a maximum
    matching, where Blender's operator joins greedily)."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64).reshape(-1, 3)
    if not 0.0 <= face_angle <= 180.0 or not 0.0 <= shape_angle <= 90.0:
        raise ValueError(f"face_angle must lie in [0, 180] and shape_angle in [0, 90], "
                         f"got {face_angle!r}, {shape_angle!r}")
    return match_quads(V, F, max_dihedral=face_angle, max_corner=shape_angle)


def polygons(F, pairs):
    """``(loops, starts)`` of the mesh ``F`` with ``pairs`` joined (module
    doc): the unjoined triangles first, in their order, then the quads ``a d b c`` (wound
    as their first triangle ``a b c``)."""
    F, pairs = np.asarray(F, np.int64).reshape(-1, 3), np.asarray(pairs, np.int64).reshape(-1, 2)
    alone = np.ones(len(F), bool)
    alone[pairs.ravel()] = False
    tri = np.flatnonzero(alone)
    Q = quad_corners(F, pairs)[:, [0, 3, 1, 2]]
    loops = np.concatenate([F[tri].ravel(), Q.ravel()])
    sizes = np.concatenate([np.full(len(tri), 3), np.full(len(Q), 4)]).astype(np.int64)
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64) if len(sizes) else sizes
    return loops, starts
