"""Tiny meshes built in code for the tests: V (n,3) float64, F (m,3) int64 (the bevelled
cube is the one of `examples.py`, which the demo and the benchmarks use)."""

import numpy as np
import trimesh

from triflow.examples import beveled_cube  # noqa: F401  (the demo's cage, shared)


def capped_cylinder(radius=0.5, height=1.2, sections=16):
    m = trimesh.creation.cylinder(radius=radius, height=height, sections=sections)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def box_cage(half=(0.5, 0.5, 0.6)):
    """The 12-triangle box ``±half`` (around :func:`capped_cylinder`), the convex hull of
    its 8 corners: a field that knows only those corners."""
    hx, hy, hz = half
    m = trimesh.convex.convex_hull([[x, y, z] for x in (-hx, hx) for y in (-hy, hy) for z in (-hz, hz)])
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def torus(major=1.0, minor=0.4, major_sections=24, minor_sections=12):
    m = trimesh.creation.torus(major, minor, major_sections=major_sections,
                               minor_sections=minor_sections)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def l_bracket(arm=3.0, width=1.0, depth=1.0):
    """An L-shaped prism: the polygon (0,0) (arm,0) (arm,w) (w,w) (w,arm) (0,arm) extruded."""
    poly = np.array([(0, 0), (arm, 0), (arm, width), (width, width), (width, arm), (0, arm)], float)
    tris2d = [(0, 1, 2), (0, 2, 3), (0, 3, 5), (3, 4, 5)]
    n = len(poly)
    V = np.vstack([np.c_[poly, np.zeros(n)], np.c_[poly, np.full(n, depth)]])
    F = [(c, b, a) for a, b, c in tris2d] + [(a + n, b + n, c + n) for a, b, c in tris2d]
    for i in range(n):
        j = (i + 1) % n
        F += [(i, j, j + n), (i, j + n, i + n)]
    return _outward(V, np.array(F, np.int64))


def two_shells(gap=1.0):
    V1, F1 = beveled_cube()
    V2, F2 = beveled_cube()
    V2 = V2 + np.array([1.0 + gap, 0, 0])
    return np.vstack([V1, V2]), np.vstack([F1, F2 + len(V1)])


def tetrahedron():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float)
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], np.int64)
    return V, F


def _outward(V, F):
    m = trimesh.Trimesh(V, F, process=False)
    trimesh.repair.fix_normals(m, multibody=True)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)


def lattice(n=12, bar=0.03, length=1.0):
    """A flat grid of ``n`` × ``n`` crossing square bars (overlapping boxes, one solid by
    winding number): genus (n − 1)², holes ``length / (n − 1) − bar`` wide."""
    parts = []
    for k in range(n):
        c = -length / 2 + length * k / (n - 1)
        parts.append(trimesh.creation.box((length + bar, bar, bar),
                                          trimesh.transformations.translation_matrix((0, c, 0))))
        parts.append(trimesh.creation.box((bar, length + bar, bar),
                                          trimesh.transformations.translation_matrix((c, 0, 0))))
    m = trimesh.util.concatenate(parts)
    return np.asarray(m.vertices, float), np.asarray(m.faces, np.int64)
