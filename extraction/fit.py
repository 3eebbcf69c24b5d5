"""Surface fit: move an extracted mesh's vertices onto the input surface, keeping quads flat.

Data form: voxel-unit ``V (n,3) float64``, ``F (m,3) int64`` (the extraction's triangle
mesh; its faces never change) and the reference surface ``Vs (p,3)``, ``Fs (q,3)`` (the
marching-cubes proxy of the input, same units); out, the moved ``V`` and the pairs
``(k,2) int64`` of face ids kept flat as quads.

The QEM places each vertex for the planes of *its own region* of the proxy; the faces
between vertices then cut corners on curved parts. :func:`fit_surface` is a few rounds
of the mesh-fitting energy of Hoppe et al. (1993), each one Gauss–Newton step:

* distance, both ways: proxy samples to their closest points on the mesh, and mesh
  samples (fixed barycentric points) to their closest proxy points (mean squared
  voxels, correspondences found again every round),
* detail: each vertex's offset from its neighbours' mean stays what it was (the
  Laplacian coordinates of the extraction, so the strips and feature lines the field
  laid out survive; weight ``w_detail``),
* flatness: the triangle pairs that already form convex quads within ``max_dihedral``
  degrees (20 by default; the matching of :func:`.metrics.quad_ratio`) are made planar: the distance
  between a quad's diagonals over its size, about the fold angle between its two
  triangles in radians (weight ``w_flat``). Artist meshes are quads that are nearly flat
  (0.64 of their triangles pair within 5° on our validation split); a fit for distance
  alone bends them (measured in docs/experiments.md).

Parameters were chosen on the 40 validation meshes of ``make evaluate`` (budget mode):
10 rounds of 10 samples per face, pairs within 20°, ``w_detail`` 0.3, ``w_flat`` 100.
Each round's linear system is solved by Jacobi-preconditioned conjugate gradients
(≤ 300 iterations: a Gauss–Newton step need not be exact; as good as a direct solve
there, and 2× faster).

A step that would fold a triangle (turn its normal by more than 90°) is halved until it
does not; after six halvings the fit stops.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from scipy.spatial import cKDTree

from ..errors import TriflowError
from .metrics import _face_normals, _max_matching, _quad_candidates, area_samples


@dataclass
class Fitted:
    """Result of :func:`fit_surface`: ``V (n,3)`` moved, ``pairs (k,2)`` the flat quads' face ids."""

    V: np.ndarray
    pairs: np.ndarray
    rounds: int


def match_quads(V, F, max_dihedral: float = 10.0) -> np.ndarray:
    """Pairs ``(k,2) int64`` of adjacent faces of ``V (n,3)``, ``F (m,3)`` that form convex
    quads whose triangles meet within ``max_dihedral`` degrees: as many as possible,
    then the squarest (the matching :func:`.metrics.quad_ratio` counts at 5°)."""
    pairs, quality = _quad_candidates(np.asarray(V, np.float64), np.asarray(F, np.int64),
                                      float(max_dihedral), 185.0)
    return pairs[_max_matching(len(F), pairs, quality)] if len(pairs) else pairs


def quad_corners(F, pairs) -> np.ndarray:
    """``(k,4)`` corners ``a, b, c, d`` of each pair: its first face is ``(a, b, c)`` up to
    rotation, its second shares the edge ``a b`` and has ``d`` as third corner."""
    F, pairs = np.asarray(F, np.int64), np.asarray(pairs, np.int64).reshape(-1, 2)
    f, g = F[pairs[:, 0]], F[pairs[:, 1]]
    k = np.arange(len(f))
    c_at = np.argmin((f[:, :, None] == g[:, None, :]).any(axis=2), axis=1)   # f's corner not in g
    d_at = np.argmin((g[:, :, None] == f[:, None, :]).any(axis=2), axis=1)   # g's corner not in f
    a, b = f[k, (c_at + 1) % 3], f[k, (c_at + 2) % 3]
    return np.stack([a, b, f[k, c_at], g[k, d_at]], axis=1)


def flatness(V, Q, scale):
    """Residuals ``((b−a)×(c−d))·(d−a) / scale`` of the quads ``Q (k,4)`` (zero iff the
    four corners are coplanar) and their gradients ``(k,4,3)`` wrt ``a, b, c, d``."""
    a, b, c, d = (V[Q[:, i]] for i in range(4))
    u, w, e = b - a, c - d, d - a
    r = np.einsum("ij,ij->i", np.cross(u, w), e) / scale
    du, dw, de = np.cross(w, e), np.cross(e, u), np.cross(u, w)
    G = np.stack([-du - de, du, dw, -dw + de], axis=1) / scale[:, None, None]
    return r, G


def quad_scale(V, Q) -> np.ndarray:
    """``|b−a|·|c−d|·√area`` per quad: the triple product over it is ≈ the fold angle."""
    a, b, c, d = (V[Q[:, i]] for i in range(4))
    area = 0.5 * (np.linalg.norm(np.cross(b - a, c - a), axis=1)
                  + np.linalg.norm(np.cross(d - b, a - b), axis=1))
    s = np.linalg.norm(b - a, axis=1) * np.linalg.norm(c - d, axis=1) * np.sqrt(area)
    return np.maximum(s, 1e-12)


def _laplacian(F, n):
    """Uniform graph Laplacian ``I − D⁻¹A`` ``(n,n)`` csr of the mesh's edges."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()
    A.data[:] = 1.0                                       # each edge once, from both faces
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.eye(n) - sp.diags(1.0 / np.maximum(deg, 1)) @ A).tocsr()


class _NearSurface:
    """Closest points on a fine surface ``Vs (p,3)``, ``Fs (q,3)`` (edges ≲ 1 voxel, as the
    proxy's): each point goes to the tangent plane of its nearest surface vertex (a k-d
    tree; ~10× faster than exact point–triangle queries on a 10⁵–10⁶-face proxy, and within
    a fraction of a voxel of them there)."""

    def __init__(self, Vs, Fs):
        self.V = Vs
        N, area = _face_normals(Vs, Fs)
        fn = N * area[:, None]                                  # area-weighted
        vn = np.zeros_like(Vs)
        for i in range(3):
            np.add.at(vn, Fs[:, i], fn)
        self.N = vn / np.maximum(np.linalg.norm(vn, axis=1), 1e-300)[:, None]
        self.tree = cKDTree(Vs)

    def project(self, P):
        """``P (k,3)`` → ``(k,3)`` points on the surface near each."""
        _, i = self.tree.query(P, workers=-1)
        d = np.einsum("ij,ij->i", P - self.V[i], self.N[i])
        return P - d[:, None] * self.N[i]


def fit_surface(V, F, Vs, Fs, *, rounds: int = 10, samples_per_face: int = 10,
                w_detail: float = 0.3, w_flat: float = 100.0, max_dihedral: float = 20.0,
                seed: int = 0) -> Fitted:
    """Fit ``V (n,3)`` (faces ``F (m,3)``) to the surface ``Vs (p,3)``, ``Fs (q,3)``.

    ``rounds`` Gauss–Newton steps with ``samples_per_face · m`` samples each way;
    ``w_detail`` keeps the Laplacian coordinates (per vertex, against a mean squared
    distance in voxels²), ``w_flat`` keeps the pairs within ``max_dihedral`` degrees
    flat (per radian of fold); ``seed`` fixes the samples. Unused vertices stay put.

    A coarse sphere inside a fine one (radius 20 voxels) moves out onto it, its faces'
    centres from 18.8 to 19.7 voxels from the middle:

    >>> import numpy as np, trimesh
    >>> fine = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    >>> coarse = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    >>> r = fit_surface(coarse.vertices, coarse.faces, fine.vertices, fine.faces)
    >>> mid = lambda V: np.linalg.norm(V[coarse.faces].mean(axis=1), axis=1).mean()
    >>> print(f"{mid(coarse.vertices):.1f} {mid(r.V):.1f}")
    18.8 19.7
    """
    V = np.array(V, dtype=np.float64, copy=True)
    F = np.asarray(F, np.int64)
    Vs, Fs = np.ascontiguousarray(Vs, np.float64), np.ascontiguousarray(Fs, np.int64)
    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 0:
        raise TriflowError(f"rounds must be an integer >= 0, got {rounds!r}")
    if not (samples_per_face >= 1 and w_detail >= 0 and w_flat >= 0):
        raise TriflowError("samples_per_face must be >= 1 and the weights >= 0")
    if not 0.0 < max_dihedral < 90.0:
        raise TriflowError(f"max_dihedral must lie in (0, 90) degrees, got {max_dihedral}")
    if len(F) < 2 or len(Fs) == 0 or rounds == 0:
        return Fitted(V, np.zeros((0, 2), np.int64), 0)
    n = len(V)
    rng = np.random.default_rng(seed)
    surface = _NearSurface(Vs, Fs)
    k = int(min(samples_per_face * len(F), max(len(Vs), len(F))))
    P = Vs[rng.choice(len(Vs), k, replace=len(Vs) < k)]      # proxy vertices: dense, uniform
    s_face, s_bary = area_samples(V, F, k, rng)
    L = _laplacian(F, n)
    detail = L @ V
    pairs = match_quads(V, F, max_dihedral)
    Q = quad_corners(F, pairs)
    scale = quad_scale(V, Q)
    rows_q = np.repeat(np.arange(len(Q)), 12)
    cols_q = (3 * Q[:, :, None] + np.arange(3)[None, None, :]).reshape(-1)
    wf = w_flat / np.sqrt(max(len(Q), 1))
    wd2 = w_detail ** 2 / n
    done = 0
    for done in range(1, rounds + 1):
        mesh = igl.AABB()
        mesh.init(V, F)
        _, p_face, _ = mesh.squared_distance(V, F, P)
        if not ((p_face >= 0) & (p_face < len(F))).all():    # no closest face found: stop here
            done -= 1
            break
        t = V[F[p_face]]
        p_bary = igl.barycentric_coordinates(P, *(np.ascontiguousarray(t[:, i]) for i in range(3)))
        S = np.einsum("ki,kij->kj", s_bary, V[F[s_face]])
        S_to = surface.project(S)
        rows = np.repeat(np.arange(2 * k), 3)
        B = sp.csr_matrix((np.r_[p_bary.ravel(), s_bary.ravel()],
                           (rows, np.r_[F[p_face].ravel(), F[s_face].ravel()])), shape=(2 * k, n))
        B = B / np.sqrt(2 * k)
        target = np.r_[P, S_to] / np.sqrt(2 * k)
        H1 = (B.T @ B + wd2 * (L.T @ L) + 1e-9 * sp.eye(n)).tocsr()
        g1 = B.T @ (B @ V - target) + wd2 * (L.T @ (L @ V - detail))
        H, g = sp.kron(H1, sp.eye(3), format="csr"), g1.ravel()
        if len(Q):
            r, G = flatness(V, Q, scale)
            J = sp.csr_matrix((G.reshape(-1) * wf, (rows_q, cols_q)), shape=(len(Q), 3 * n))
            H, g = H + J.T @ J, g + J.T @ (r * wf)
        pre = sp.diags(1.0 / np.maximum(H.diagonal(), 1e-12))
        step, _ = spla.cg(H, -g, rtol=1e-6, maxiter=300, M=pre)
        step = step.reshape(n, 3)
        if not np.isfinite(step).all():                     # a broken solve moves nothing
            done -= 1
            break
        N0 = _face_normals(V, F)[0]
        for _ in range(6):
            if (np.einsum("ij,ij->i", _face_normals(V + step, F)[0], N0) >= 0).all():
                break
            step *= 0.5
        else:
            done -= 1
            break
        V = V + step
    return Fitted(V, pairs, done)
