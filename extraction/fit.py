"""Surface fit: move an extracted mesh's vertices onto the input surface.

Data form: voxel-unit ``V (n,3) float64``, ``F (m,3) int64`` (the extraction's triangle
mesh; its faces never change) and the reference :class:`Surface` (the input's own
triangles, :func:`input_surface`, or the marching-cubes proxy; same units); out, the
moved ``V`` and the pairs ``(k,2) int64`` of face ids kept flat as quads.

The QEM places each vertex for the planes of *its own region* of the proxy; the faces
between vertices then cut corners on curved parts, and the proxy itself is the input
re-sampled by marching cubes (rounded edges, tips cut short). :func:`fit_surface` is a
few rounds of the mesh-fitting energy of Hoppe et al. (1993) against the input's own
triangles, each one Gauss–Newton step:

* distance, both ways: area-uniform samples of the reference to their closest points on
  the mesh, and mesh samples (fixed barycentric points) to their exact closest points on
  the reference (libigl's AABB tree; mean squared voxels, correspondences found again
  every round),
* detail: each vertex's offset from its neighbours' mean stays what it was (the
  Laplacian coordinates of the extraction, so the strips and feature lines the field
  laid out survive; weight ``w_detail``),
* flatness (off by default, ``w_flat``): the triangle pairs that form convex quads within
  ``max_dihedral`` degrees are made planar (the residual is the sine of the fold between
  the two triangles), only those under which the reference itself lies within
  ``flat_tolerance`` voxels of a plane. Flattening every near-flat pair (the fit before
  issue 22: weight 100, 20°) made smooth shapes faceted, raising the quad ratio past the
  artist's own and the distance to the artist mesh several times (docs/experiments.md).

Parameters were chosen on a tuning subset of the validation split that shares no mesh
with the judged one (``tools/tune_fit.py``): 10 rounds of 10 samples per face,
``w_detail`` 0.3, no flatness. Each round's linear system is solved by
Jacobi-preconditioned conjugate gradients (≤ 300 iterations: a Gauss–Newton step need
not be exact; as good as a direct solve there, and 2× faster).

A step that would fold a triangle (turn its normal by more than 90°) is halved until it
does not; after six halvings the fit stops.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import TriflowError
from .metrics import (_face_normals, _max_matching, _quad_candidates, _sample_surface, area_samples,
                      lone_edges, row_keys)


@dataclass
class Fitted:
    """Result of :func:`fit_surface`: ``V (n,3)`` moved, ``pairs (k,2)`` the flat quads' face ids."""

    V: np.ndarray
    pairs: np.ndarray
    rounds: int


def match_quads(V, F, max_dihedral: float = 10.0, max_corner: float | None = None) -> np.ndarray:
    """Pairs ``(k,2) int64`` of adjacent faces of ``V (n,3)``, ``F (m,3)`` that form convex
    quads whose triangles meet within ``max_dihedral`` degrees (and, given ``max_corner``,
    whose corners are all within 90° ± it): as many as possible, then the squarest (the
    matching :func:`.metrics.quad_ratio` counts at 5°)."""
    convex = 185.0 if max_corner is None else 90.0 + float(max_corner)
    pairs, quality = _quad_candidates(np.asarray(V, np.float64), np.asarray(F, np.int64),
                                      float(max_dihedral), convex)
    if max_corner is not None:          # quality is 1 − (the worst corner's distance from 90°) / 180°
        keep = quality >= 1.0 - float(max_corner) / 180.0 - 1e-12
        pairs, quality = pairs[keep], quality[keep]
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
    """``4·area(abc)·area(abd) / |b−a|`` per quad ``Q (k,4)``: the triple product over it is
    the sine of the fold between the quad's two triangles (6·volume = |ab|·h_c·h_d·sin θ)."""
    a, b, c, d = (V[Q[:, i]] for i in range(4))
    u = b - a
    A1 = 0.5 * np.linalg.norm(np.cross(u, c - a), axis=1)
    A2 = 0.5 * np.linalg.norm(np.cross(u, d - a), axis=1)
    return np.maximum(4.0 * A1 * A2 / np.maximum(np.linalg.norm(u, axis=1), 1e-12), 1e-12)


def _laplacian(F, n):
    """Uniform graph Laplacian ``I − D⁻¹A`` ``(n,n)`` csr of the mesh's edges."""
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(2 * len(e)), (np.r_[e[:, 0], e[:, 1]], np.r_[e[:, 1], e[:, 0]])),
                      shape=(n, n)).tocsr()
    A.data[:] = 1.0                                       # each edge once, from both faces
    deg = np.asarray(A.sum(axis=1)).ravel()
    return (sp.eye(n) - sp.diags(1.0 / np.maximum(deg, 1)) @ A).tocsr()


class Surface:
    """A reference surface ``Vs (p,3)``, ``Fs (q,3)`` (voxel units) for :func:`fit_surface`:
    exact closest points on its triangles (libigl's AABB tree, built once), so any
    mesh can be the reference — the input's own triangles however coarse, or the proxy.

    ``sheet (q,)`` (or ``None``) marks faces of the input's open sheets (bool, or the
    part of each, −1 for none), each part wound one way (:func:`input_surface`):
    :func:`~.sheets.one_sheet` keeps the layer of a shell they point to (``sheet`` a bool
    array, ``sheet_part`` the parts); ``frame``, the :class:`~.meshin.Frame` whose
    voxels these are.
    """

    def __init__(self, Vs, Fs, sheet=None, frame=None):
        self.V = np.ascontiguousarray(Vs, np.float64)
        self.F = np.ascontiguousarray(Fs, np.int64)
        part = None if sheet is None else np.asarray(sheet)
        if part is not None and part.dtype == bool:
            part = np.where(part, 0, -1)
        self.sheet_part = None if part is None or not (part >= 0).any() else part.astype(np.int64)
        self.sheet = None if self.sheet_part is None else self.sheet_part >= 0
        self.frame = frame
        self.creases = {}             # angle → its Creases (:func:`~.creases.surface_creases`)
        self.own = False              # the input's own vertices (:func:`input_surface`), not the proxy
        self.marked = None            # (k,2) of them marked as hard edges (sharp, seams), or None
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)
        self._samples = {}            # (n, seed) → its area samples (:meth:`distance`)

    def project(self, P):
        """``P (k,3)`` → ``(closest points (k,3), face ids (k,))`` on the surface."""
        _, face, C = self.tree.squared_distance(self.V, self.F, np.ascontiguousarray(P, np.float64))
        return C, face

    def samples(self, k, rng):
        """``k`` area-uniform points on the surface."""
        fid, b = area_samples(self.V, self.F, k, rng)
        return np.einsum("ki,kij->kj", b, self.V[self.F[fid]])

    def distance(self, V, F, n: int = 10000, seed: int = 0) -> float:
        """The two-sided mean distance (voxels) between the mesh ``V, F`` (voxel units) and
        this surface: ``n`` area samples of each, exact closest points on the other — the
        definition of :func:`~.metrics.chamfer_hausdorff`'s Chamfer, unnormalised, with this
        surface's samples drawn once for each ``(n, seed)`` and its tree reused, so comparing
        candidates costs a tree of each candidate only."""
        V = np.ascontiguousarray(V, np.float64)
        F = np.ascontiguousarray(F, np.int64)
        if (n, seed) not in self._samples:
            self._samples[(n, seed)] = np.ascontiguousarray(self.samples(n, np.random.default_rng(seed)))
        P, _ = _sample_surface(V, F, n, np.random.default_rng(seed + 1))
        to_surface = self.tree.squared_distance(self.V, self.F, P)[0]
        tree = igl.AABB()
        tree.init(V, F)
        to_mesh = tree.squared_distance(V, F, self._samples[(n, seed)])[0]
        return float(0.5 * (np.sqrt(np.maximum(to_surface, 0)).mean() + np.sqrt(np.maximum(to_mesh, 0)).mean()))

    def flat_under(self, V, Q, tolerance):
        """``(k,) bool``: the quads ``Q (k,4)`` of ``V`` under which this surface lies
        within ``tolerance`` (voxels) of one plane: the closest surface points of the
        corners, the edge midpoints and the two triangle centres, fitted by least squares."""
        if len(Q) == 0:
            return np.zeros(0, bool)
        a, b, c, d = (V[Q[:, i]] for i in range(4))
        pts = np.stack([a, b, c, d, (a + b) / 2, (b + c) / 2, (c + a) / 2, (a + d) / 2, (d + b) / 2,
                        (a + b + c) / 3, (a + b + d) / 3], axis=1)
        C = self.project(pts.reshape(-1, 3))[0].reshape(len(Q), -1, 3)
        C = C - C.mean(axis=1, keepdims=True)
        smallest = np.linalg.svd(C, compute_uv=False)[:, -1]      # √(Σ squared plane distances)
        return smallest / np.sqrt(C.shape[1]) <= tolerance


#: input faces farther than this (voxels) from the proxy are not fitted to (inner faces, hidden parts)
NEAR_PROXY = 1.0


def input_surface(Vv, F, Vp, Fp, sheet_faces=None, *, one_sheet: bool = True, frame=None) -> Surface:
    """The surface an extraction is fitted to: the input's own triangles ``Vv (n,3)``,
    ``F (m,3)`` (voxel units of ``frame``), those whose centre lies within
    :data:`NEAR_PROXY` of the proxy ``Vp``, ``Fp`` (faces inside the shape or hidden under
    its skin are not its surface), and every face of an open sheet (``sheet_faces (m,)
    bool``, :attr:`~.sdf.SparseSDF.sheet_faces`: the proxy stands a voxel off them),
    marked in :attr:`Surface.sheet` and wound one way per part (:func:`orient_sheets`).
    The proxy itself where fewer than half of the input's area lies on it, or where open
    parts were thickened into shells and the result stays a shell (not ``one_sheet``)."""
    proxy = Surface(Vp, Fp, frame=frame)
    Vv, F = np.ascontiguousarray(Vv, np.float64), np.asarray(F, np.int64)
    sheet = np.zeros(len(F), bool) if sheet_faces is None else np.asarray(sheet_faces, bool)
    if len(F) == 0 or (sheet.any() and not one_sheet):
        return proxy
    centre = Vv[F].mean(axis=1)
    C, _ = proxy.project(centre)
    near = (np.linalg.norm(C - centre, axis=1) <= NEAR_PROXY) | sheet
    area = _face_normals(Vv, F)[1]
    if not area[near].sum() >= 0.5 * area.sum():
        return proxy
    F, idx = F.copy(), np.flatnonzero(sheet)
    F[idx], part = orient_sheets(Vv, F[idx])
    # a sheet part without a boundary is closed round no volume (a double-sided card
    # sharing its vertices): its shell is its two sides, which the result keeps
    parts = np.full(len(F), -1, np.int64)
    parts[idx] = np.where(_open_part(F[idx], part), part, -1)
    near &= ~((parts >= 0) & _repeated(Vv, F))
    out = Surface(Vv, F[near], parts[near], frame=frame)
    out.own = True
    return out


def _repeated(V, F) -> np.ndarray:
    """``(m,) bool``: faces whose corners' positions (to 1e-4 voxel) are an earlier face's:
    the back of a double-sided card, whose two opposite windings would claim both sides."""
    _, weld = np.unique(np.round(V / 1e-4), axis=0, return_inverse=True)
    _, first = np.unique(row_keys(np.sort(weld.reshape(-1)[F], axis=1)), return_index=True)
    out = np.ones(len(F), bool)
    out[first] = False
    return out


def orient_sheets(V, F):
    """``(F', part)``: ``F (m,3)`` wound consistently within each edge-connected part
    (libigl's ``bfs_orient``; ``part (m,) int64``), each part the way most of its area
    already was."""
    if len(F) == 0:
        return np.asarray(F, np.int64), np.zeros(0, np.int64)
    G, part = igl.bfs_orient(np.ascontiguousarray(F, np.int64))
    area = _face_normals(V, F)[1]
    flipped = (np.asarray(G) != F).any(axis=1)
    vote = np.bincount(part, weights=np.where(flipped, area, -area))
    back = vote[part] > 0                   # more of the part's area turned over than kept
    G = np.asarray(G, np.int64).copy()
    G[back] = G[back][:, ::-1]
    return G, np.asarray(part, np.int64)


def _open_part(F, part) -> np.ndarray:
    """``(m,) bool``: the faces whose ``part`` has an edge used by one face only."""
    if len(F) == 0:
        return np.zeros(0, bool)
    lone = lone_edges(F).any(axis=0)
    return np.bincount(part, weights=lone, minlength=part.max() + 1)[part] > 0


def fit_surface(V, F, surface: Surface, *, rounds: int = 10, samples_per_face: int = 10,
                w_detail: float = 0.3, w_flat: float = 0.0, max_dihedral: float = 20.0,
                flat_tolerance: float | None = 0.1, seed: int = 0, anchor=None,
                w_anchor=0.0) -> Fitted:
    """Fit ``V (n,3)`` (faces ``F (m,3)``) to the :class:`Surface` ``surface``.

    ``rounds`` Gauss–Newton steps with ``samples_per_face · m`` samples each way;
    ``w_detail`` keeps the Laplacian coordinates (per vertex, against a mean squared
    distance in voxels²), ``w_flat`` keeps the pairs within ``max_dihedral`` degrees
    flat (per radian of fold) — with ``flat_tolerance`` (voxels) only those under which
    the surface itself is that flat (:meth:`Surface.flat_under`; ``None``: all of them);
    ``seed`` fixes the samples; ``anchor`` (vertex indices) are held near where they
    start with ``w_anchor`` (one weight or one per anchor; per vertex, as ``w_detail``).
    Unused vertices stay put.

    A coarse sphere inside a fine one (radius 20 voxels) moves out onto it, its faces'
    centres from 18.8 to 19.7 voxels from the middle:

    >>> import numpy as np, trimesh
    >>> fine = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    >>> coarse = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    >>> r = fit_surface(coarse.vertices, coarse.faces, Surface(fine.vertices, fine.faces))
    >>> mid = lambda V: np.linalg.norm(V[coarse.faces].mean(axis=1), axis=1).mean()
    >>> print(f"{mid(coarse.vertices):.1f} {mid(r.V):.1f}")
    18.8 19.7
    """
    V = np.array(V, dtype=np.float64, copy=True)
    F = np.asarray(F, np.int64)
    if isinstance(rounds, bool) or not isinstance(rounds, (int, np.integer)) or rounds < 0:
        raise TriflowError(f"rounds must be an integer >= 0, got {rounds!r}")
    if not (samples_per_face >= 1 and w_detail >= 0 and w_flat >= 0):
        raise TriflowError("samples_per_face must be >= 1 and the weights >= 0")
    if not 0.0 < max_dihedral < 90.0:
        raise TriflowError(f"max_dihedral must lie in (0, 90) degrees, got {max_dihedral}")
    if flat_tolerance is not None and not flat_tolerance >= 0:
        raise TriflowError(f"flat_tolerance must be >= 0 voxels or None, got {flat_tolerance}")
    if len(F) < 2 or len(surface.F) == 0 or rounds == 0:
        return Fitted(V, np.zeros((0, 2), np.int64), 0)
    n = len(V)
    rng = np.random.default_rng(seed)
    k = int(samples_per_face * len(F))
    P = surface.samples(k, rng)
    s_face, s_bary = area_samples(V, F, k, rng)
    L = _laplacian(F, n)
    detail = L @ V
    pairs = match_quads(V, F, max_dihedral) if w_flat > 0 else np.zeros((0, 2), np.int64)
    Q = quad_corners(F, pairs)
    if flat_tolerance is not None and len(Q):
        flat = surface.flat_under(V, Q, flat_tolerance)
        pairs, Q = pairs[flat], Q[flat]
    scale = quad_scale(V, Q)
    rows_q = np.repeat(np.arange(len(Q)), 12)
    cols_q = (3 * Q[:, :, None] + np.arange(3)[None, None, :]).reshape(-1)
    wf = w_flat / np.sqrt(max(len(Q), 1))
    wd2 = w_detail ** 2 / n
    held = np.zeros(n)
    if anchor is not None:
        anchor = np.asarray(anchor, np.int64)
        held[anchor] = np.broadcast_to(np.asarray(w_anchor, np.float64), anchor.shape) ** 2 / n
    V0, Hold = V.copy(), sp.diags(held)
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
        S_to = surface.project(S)[0]
        rows = np.repeat(np.arange(2 * k), 3)
        B = sp.csr_matrix((np.r_[p_bary.ravel(), s_bary.ravel()],
                           (rows, np.r_[F[p_face].ravel(), F[s_face].ravel()])), shape=(2 * k, n))
        B = B / np.sqrt(2 * k)
        target = np.r_[P, S_to] / np.sqrt(2 * k)
        H1 = (B.T @ B + wd2 * (L.T @ L) + Hold + 1e-9 * sp.eye(n)).tocsr()
        g1 = B.T @ (B @ V - target) + wd2 * (L.T @ (L @ V - detail)) + held[:, None] * (V - V0)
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
