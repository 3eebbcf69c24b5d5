"""Stage 2 — the nearest-vertex vector field (NVF) of a mesh (paper §3.1).

Data form: query points ``P (k,3) float64`` (voxel centres, voxel units) and a mesh
``V (n,3) float64`` (same units), ``F (m,3) int64``. The field is returned as
``targets (k,3) float64`` — the position of the nearest vertex — and its
``vertex (k,) int64`` index; the vector itself is ``targets − P``.

"Nearest" is by barycentric weight: for the closest surface point on triangle
``(v1, v2, v3)`` with weights ``λ``, the vertex of the largest ``λ_i``; ties (within
1e-9) go to the lowest vertex index.
"""

from __future__ import annotations

import igl
import numpy as np


def mesh_nvf(V: np.ndarray, F: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact NVF of mesh ``(V, F)`` at points ``P (k,3)``.

    Returns ``targets (k,3) float64`` and ``vertex (k,) int64``.

    >>> V = np.array([[0., 0, 0], [4, 0, 0], [0, 4, 0]]); F = np.array([[0, 1, 2]])
    >>> t, i = mesh_nvf(V, F, np.array([[3., 0.5, 1.0], [0.5, 0.5, -1.0]]))
    >>> i.tolist(), t[0].tolist()
    ([1, 0], [4.0, 0.0, 0.0])
    """
    V = np.ascontiguousarray(V, np.float64)
    F = np.ascontiguousarray(F, np.int64)
    P = np.ascontiguousarray(P, np.float64)
    if len(P) == 0:
        return np.zeros((0, 3)), np.zeros(0, np.int64)
    _, tri, C = igl.point_mesh_squared_distance(P, V, F)
    tri = tri.astype(np.int64)
    lam = barycentric(C, V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]])
    idx = F[tri]                                          # (k,3)
    top = lam.max(axis=1, keepdims=True)
    tied = lam >= top - 1e-9
    cand = np.where(tied, idx, np.iinfo(np.int64).max)
    vertex = cand.min(axis=1)
    return V[vertex], vertex


def barycentric(P, A, B, C):
    """Barycentric weights ``(k,3)`` of points ``P`` in triangles ``(A,B,C)`` (all (k,3)),
    clipped to the triangle and renormalised (``P`` are closest points, so on it)."""
    v0, v1, v2 = B - A, C - A, P - A
    d00 = (v0 * v0).sum(1); d01 = (v0 * v1).sum(1); d11 = (v1 * v1).sum(1)
    d20 = (v2 * v0).sum(1); d21 = (v2 * v1).sum(1)
    den = d00 * d11 - d01 * d01
    den = np.where(den == 0, 1.0, den)
    b = (d11 * d20 - d01 * d21) / den
    c = (d00 * d21 - d01 * d20) / den
    lam = np.stack([1.0 - b - c, b, c], axis=1)
    lam = np.clip(lam, 0.0, 1.0)
    return lam / lam.sum(axis=1, keepdims=True)


def offset_to_shell(targets, P, V, F, faces, mask, thickness: float = 1.0):
    """Targets on a thickened sheet: each masked voxel's target moves ``thickness``
    voxels along its closest face's normal, to the side the voxel lies on, so the
    two sides of the shell point at two distinct vertices.

    ``targets, P (k,3)``, ``V (n,3)``, ``F (m,3)``, ``faces (k,) int64`` closest input
    face per point, ``mask (k,) bool``. Returns a new ``(k,3)`` array.
    """
    out = np.array(targets, np.float64, copy=True)
    idx = np.flatnonzero(mask)
    if len(idx) == 0:
        return out
    f = F[faces[idx]]
    n = np.cross(V[f[:, 1]] - V[f[:, 0]], V[f[:, 2]] - V[f[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    side = np.where(((P[idx] - V[f[:, 0]]) * n).sum(axis=1) < 0, -1.0, 1.0)
    out[idx] += n * (side * thickness)[:, None]
    return out
