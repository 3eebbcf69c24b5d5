"""Example meshes made by our own code (for ``make demo`` and the benchmarks).

Data form: ``V (n,3) float64``, ``F (m,3) int64``.
"""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import ConvexHull


def beveled_cube(size: float = 1.0, bevel: float = 0.25):
    """A low-poly cube with chamfered edges and corners: 24 vertices, 44 triangles."""
    h, b = size / 2, size / 2 - bevel
    pts = [(sx * b, sy * h, sz * h) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    pts += [(sx * h, sy * b, sz * h) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    pts += [(sx * h, sy * h, sz * b) for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
    P = np.array(pts, float)
    m = trimesh.Trimesh(P, ConvexHull(P).simplices, process=False)
    trimesh.repair.fix_normals(m)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def sculpted(V, F, *, subdivisions: int = 5, amplitude: float = 0.01, seed: int = 0):
    """A dense 'sculpt' of a low-poly cage: loop-subdivided ``subdivisions`` times and
    displaced along the normals by smooth noise of peak ``amplitude`` (fraction of the
    bounding box). Returns ``V (n,3)``, ``F (m,3)``."""
    rng = np.random.default_rng(seed)
    Vs, Fs = trimesh.remesh.subdivide_loop(V, F, iterations=subdivisions)
    m = trimesh.Trimesh(Vs, Fs, process=False)
    ext = float(np.ptp(Vs, axis=0).max())
    k = rng.normal(size=(4, 3)) * 3.0 / ext
    ph = rng.uniform(0, 2 * np.pi, size=4)
    bump = np.sin(Vs @ k.T + ph).mean(axis=1)
    Vd = Vs + m.vertex_normals * (amplitude * ext * bump)[:, None]
    return Vd, np.asarray(Fs, np.int64)


def midpoint_sculpt(V, F, subdivisions, amplitude=0.01, seed=0):
    """Midpoint-subdivide ``subdivisions`` times (44·4^k faces for the cage), then move
    every vertex radially from the box centre by the smooth noise of
    :func:`triflow.examples.sculpted` (peak ``amplitude`` × box size).

    The displacement is a small smooth deformation of space, so the result has no
    self-intersections and a vertex's new position depends on its old one only
    (displacing along vertex normals instead folds the sharp edges inwards)."""
    for _ in range(subdivisions):
        V, F = trimesh.remesh.subdivide(V, F)
    rng = np.random.default_rng(seed)
    lo, hi = V.min(axis=0), V.max(axis=0)
    ext = float((hi - lo).max())
    k = rng.normal(size=(4, 3)) * 3.0 / ext
    ph = rng.uniform(0, 2 * np.pi, size=4)
    bump = np.sin(V @ k.T + ph).mean(axis=1)
    r = V - (lo + hi) / 2.0
    r /= np.maximum(np.linalg.norm(r, axis=1, keepdims=True), 1e-12)
    Vd = V + r * (amplitude * ext * bump)[:, None]
    return np.ascontiguousarray(Vd, np.float64), np.ascontiguousarray(F, np.int64)


def dense_cube(faces: int):
    """The bevelled cube :func:`midpoint_sculpt`-ed to at least ``faces`` triangles (the
    fewest subdivisions that reach it): ``make bench-blender``'s input."""
    V, F = beveled_cube()
    k = int(np.ceil(np.log(faces / len(F)) / np.log(4.0)))
    return midpoint_sculpt(V, F, subdivisions=k, seed=0)
