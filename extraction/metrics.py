"""Mesh-quality metrics for evaluating TriFlow retopology output.

Data form
---------
Every public function takes plain numpy arrays:

* ``V`` -- vertex positions, shape ``(n, 3)``, converted to float64, all finite;
* ``F`` -- triangle vertex indices, shape ``(m, 3)``, an integer dtype
  (converted to int64), every index in ``[0, n)`` (functions that take no
  ``V`` only require indices ``>= 0``).

and returns plain Python ``float`` / ``int`` values or ``dict`` of them.
Malformed input raises :class:`ValueError`.

Conventions shared by the functions below:

* An *undirected edge* is an unordered vertex pair ``{u, v}``, ``u != v``,
  that appears as a side of at least one face. Its *incident faces* are its
  occurrences as a face side (a face side ``u -> u`` of a degenerate face
  is ignored).
* A *manifold interior edge* is an undirected edge with exactly two
  incidences.
* Random sampling uses a local ``np.random.default_rng(seed)``; the global
  numpy random state is never touched, so results are reproducible for a
  given ``seed``.

The quad-pairing matcher (``quad_ratio``) is exact; see its docstring for the
algorithms used and their cost.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.sparse as sp
from scipy.sparse.csgraph import connected_components

import igl

try:  # numba is optional: without it the same kernels run as plain Python.
    from numba import njit as _numba_njit

    def _njit(fn):
        return _numba_njit(cache=True, nogil=True)(fn)

except ImportError:  # pragma: no cover - numba is installed in the project venv
    def _njit(fn):
        return fn


__all__ = [
    "chamfer_hausdorff",
    "normal_consistency",
    "edge_stats",
    "nonmanifold_vertices",
    "components",
    "winding_consistency",
    "quad_ratio",
    "summary",
]

# Cyclic components of the quad-candidate graph with at most _NX_MAX_NODES
# nodes are matched with networkx.max_weight_matching (exact lexicographic
# optimum; pure Python, O(n^3): ~0.012 s at 100 nodes, ~0.12 s at 300), until
# _NX_NODE_BUDGET nodes in total have been handled that way (bounds the cost
# at well under a second). All other cyclic components use the compiled
# Edmonds blossom matcher (exact cardinality).
_NX_MAX_NODES = 100
_NX_NODE_BUDGET = 5000


# ---------------------------------------------------------------------------
# input checking
# ---------------------------------------------------------------------------

def _check_vertices(V, name="V"):
    try:
        V = np.asarray(V, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric (n, 3) array: {exc}") from None
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {V.shape}")
    if not np.all(np.isfinite(V)):
        raise ValueError(f"{name} contains non-finite values (nan or inf)")
    return np.ascontiguousarray(V)


def _check_faces(F, n_vertices=None, name="F"):
    F = np.asarray(F)
    if F.ndim != 2 or F.shape[1] != 3:
        raise ValueError(f"{name} must have shape (m, 3), got {F.shape}")
    if F.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if F.dtype == np.bool_ or not np.issubdtype(F.dtype, np.integer):
        raise ValueError(f"{name} must have an integer dtype, got {F.dtype}")
    if F.min() < 0:
        raise ValueError(f"{name} contains negative vertex indices")
    if n_vertices is not None and F.max() >= n_vertices:
        raise ValueError(
            f"{name} references vertex {int(F.max())} but there are only "
            f"{n_vertices} vertices"
        )
    if np.issubdtype(F.dtype, np.unsignedinteger) and F.max() > np.iinfo(np.int64).max:
        raise ValueError(f"{name} contains indices that do not fit int64")
    return np.ascontiguousarray(F, dtype=np.int64)


def _check_mesh(V, F, vname="V", fname="F"):
    V = _check_vertices(V, vname)
    F = _check_faces(F, len(V), fname)
    return V, F


# ---------------------------------------------------------------------------
# shared helpers
# ---------------------------------------------------------------------------

def _face_normals(V, F):
    """Unit face normals (zero vector for zero-area faces) and face areas."""
    if len(F) == 0:
        return np.zeros((0, 3)), np.zeros(0)
    cr = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    norm = np.linalg.norm(cr, axis=1)
    N = np.zeros_like(cr)
    ok = norm > 0
    N[ok] = cr[ok] / norm[ok, None]
    return N, 0.5 * norm


def face_edges(F) -> np.ndarray:
    """``(3m,2) int64``: the edges of the faces ``F (m,3)`` as they run, ``F[:, k] → F[:, k+1]``
    for k = 0, 1, 2 in turn (edge k of face f at row ``k·m + f``)."""
    F = np.asarray(F, np.int64).reshape(-1, 3)
    return np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])


def row_keys(A) -> np.ndarray:
    """``(k,) int64``, equal where the rows of the non-negative integer ``A (k,c)`` are equal:
    the rows as digits of one number where they fit in 63 bits, else their ``np.unique``
    ranks. ``np.unique`` of the keys is ~10× faster than ``np.unique(A, axis=0)`` (a
    720k-triangle input's edges: 2.7 s).

    >>> row_keys(np.array([[1, 2], [2, 1], [1, 2]])).tolist()
    [5, 7, 5]
    """
    A = np.asarray(A, np.int64)
    if A.ndim != 2 or A.shape[1] == 0:
        raise ValueError(f"row_keys needs a (k,c) array, got shape {A.shape}")
    base = int(A.max()) + 1 if A.size else 1
    if A.size and A.min() < 0 or base ** A.shape[1] >= 2 ** 63:
        return np.unique(A, axis=0, return_inverse=True)[1].reshape(-1).astype(np.int64)
    key = np.zeros(len(A), np.int64)
    for c in range(A.shape[1]):
        key = key * base + A[:, c]
    return key


def lone_edges(F) -> np.ndarray:
    """``(3,m) bool``: which edges of each face (:func:`face_edges`' order) no other face has."""
    F = np.asarray(F, np.int64).reshape(-1, 3)
    if len(F) == 0:
        return np.zeros((3, 0), bool)
    _, inv, count = np.unique(row_keys(np.sort(face_edges(F), axis=1)), return_inverse=True, return_counts=True)
    return (count[inv.reshape(-1)] == 1).reshape(3, -1)


class _Edges:
    """Half-edge / undirected-edge incidence of a face array.

    Half-edge ``h = 3*f + k`` of face ``f`` runs ``F[f, k] -> F[f, (k+1)%3]``
    with opposite corner ``F[f, (k+2)%3]``. Half-edges with equal endpoints
    (degenerate faces) are dropped.
    """

    def __init__(self, F):
        m = len(F)
        frm = F.reshape(-1)
        to = F[:, [1, 2, 0]].reshape(-1)
        opp = F[:, [2, 0, 1]].reshape(-1)
        face = np.repeat(np.arange(m, dtype=np.int64), 3)
        keep = frm != to
        self.frm, self.to, self.opp, self.face = frm[keep], to[keep], opp[keep], face[keep]
        lo = np.minimum(self.frm, self.to)
        hi = np.maximum(self.frm, self.to)
        n = int(F.max()) + 1 if m else 1
        key = lo * n + hi
        self.order = np.argsort(key, kind="stable")
        skey = key[self.order]
        if len(skey):
            first = np.concatenate([[True], skey[1:] != skey[:-1]])
        else:
            first = np.zeros(0, dtype=bool)
        self.start = np.flatnonzero(first)  # into self.order
        self.counts = np.diff(np.append(self.start, len(skey)))
        self.n_edges = len(self.start)

    def pairs(self):
        """(h1, h2) half-edge index arrays of the manifold interior edges."""
        s = self.start[self.counts == 2]
        return self.order[s], self.order[s + 1]


# ---------------------------------------------------------------------------
# surface-to-surface metrics
# ---------------------------------------------------------------------------

def area_samples(V, F, n, rng):
    """``n`` area-uniform samples of the triangles as ``(face ids (n,) int64,
    barycentrics (n,3) float64)``; ``rng`` a ``numpy.random.Generator``."""
    _, area = _face_normals(V, F)
    total = area.sum()
    if not total > 0:
        raise ValueError("cannot sample a surface of zero total area")
    cdf = np.cumsum(area)
    fid = np.searchsorted(cdf, rng.random(n) * cdf[-1], side="right")
    fid = np.minimum(fid, len(F) - 1)
    r1 = rng.random(n)
    r2 = rng.random(n)
    s = np.sqrt(r1)
    return fid, np.stack([1.0 - s, s * (1.0 - r2), s * r2], axis=1)


def _sample_surface(V, F, n, rng):
    """``n`` area-uniform points on the triangles; returns (points, face ids)."""
    fid, b = area_samples(V, F, n, rng)
    T = V[F[fid]]
    P = b[:, 0, None] * T[:, 0] + b[:, 1, None] * T[:, 1] + b[:, 2, None] * T[:, 2]
    return np.ascontiguousarray(P), fid


def _surface_comparison(V, F, V_ref, F_ref, n_samples, seed):
    V, F = _check_mesh(V, F)
    V_ref, F_ref = _check_mesh(V_ref, F_ref, "V_ref", "F_ref")
    if len(F) == 0 or len(F_ref) == 0:
        raise ValueError("both meshes need at least one face")
    n_samples = int(n_samples)
    if n_samples < 1:
        raise ValueError("n_samples must be >= 1")

    used = V_ref[np.unique(F_ref)]
    lo, hi = used.min(axis=0), used.max(axis=0)
    scale = float(np.max(hi - lo))
    if not scale > 0:
        raise ValueError("reference bounding box is degenerate (all vertices coincide)")
    centre = 0.5 * (lo + hi)
    A = np.ascontiguousarray((V - centre) / scale)
    B = np.ascontiguousarray((V_ref - centre) / scale)

    rng = np.random.default_rng(seed)
    PA, fA = _sample_surface(A, F, n_samples, rng)
    PB, fB = _sample_surface(B, F_ref, n_samples, rng)
    dA, iA, _ = igl.point_mesh_squared_distance(PA, B, F_ref)
    dB, iB, _ = igl.point_mesh_squared_distance(PB, A, F)
    dA = np.sqrt(np.maximum(np.asarray(dA, dtype=np.float64).ravel(), 0.0))
    dB = np.sqrt(np.maximum(np.asarray(dB, dtype=np.float64).ravel(), 0.0))
    iA = np.asarray(iA, dtype=np.int64).ravel()
    iB = np.asarray(iB, dtype=np.int64).ravel()

    NA, _ = _face_normals(A, F)
    NB, _ = _face_normals(B, F_ref)
    cos_a = np.abs(np.einsum("ij,ij->i", NA[fA], NB[iA]))
    cos_b = np.abs(np.einsum("ij,ij->i", NB[fB], NA[iB]))
    return {
        "chamfer": float(0.5 * (dA.mean() + dB.mean())),
        "hausdorff": float(max(dA.max(), dB.max())),
        "normal_consistency": float(np.concatenate([cos_a, cos_b]).mean()),
        "mean_mesh_to_ref": float(dA.mean()),
        "mean_ref_to_mesh": float(dB.mean()),
    }


def chamfer_hausdorff(V, F, V_ref, F_ref, n_samples=10000, seed=0):
    """Sampled two-sided Chamfer and Hausdorff distances to a reference mesh.

    Definition:

    1. Normalise both meshes by the reference: with ``lo``/``hi`` the
       bounding-box corners of the vertices referenced by ``F_ref``,
       ``c = (lo + hi) / 2`` and ``s = max(hi - lo)``, every vertex ``x`` of
       both meshes becomes ``(x - c) / s`` (the reference then fits the unit
       cube centred at the origin).
    2. With ``rng = np.random.default_rng(seed)`` draw ``n_samples``
       area-uniform points ``a_i`` on the mesh ``(V, F)``, then ``n_samples``
       on the reference ``(V_ref, F_ref)`` (``b_j``).
    3. ``d(p, S)`` is the exact Euclidean distance from a point to the
       triangles of surface ``S`` (``igl.point_mesh_squared_distance``, then
       the square root) -- to the surface, not to the other sample set.
    4. ``chamfer = 0.5 * (mean_i d(a_i, ref) + mean_j d(b_j, mesh))``
       (unsquared distances);
       ``hausdorff = max(max_i d(a_i, ref), max_j d(b_j, mesh))``.

    The Hausdorff value is a sampled estimate, i.e. a lower bound of the true
    Hausdorff distance. Returns ``(chamfer, hausdorff)`` as floats in
    reference-normalised units. Raises ``ValueError`` for malformed input,
    a mesh without faces or of zero area, or a degenerate reference box.
    """
    r = _surface_comparison(V, F, V_ref, F_ref, n_samples, seed)
    return r["chamfer"], r["hausdorff"]


def normal_consistency(V, F, V_ref, F_ref, n_samples=10000, seed=0):
    """Orientation-agnostic normal agreement with a reference mesh.

    Uses exactly the samples of :func:`chamfer_hausdorff` (same ``seed``,
    same normalisation). For each sample on one surface, take the unit normal
    of the triangle it was drawn from and the unit normal of the closest
    triangle of the other surface (as returned by
    ``igl.point_mesh_squared_distance``); the result is the mean of
    ``|dot(n_sample, n_closest)|`` over all ``2 * n_samples`` samples (mesh to
    reference and reference to mesh). 1.0 means every sample's normal is
    parallel (or anti-parallel) to the nearest reference facet. Zero-area
    closest triangles contribute 0.
    """
    return _surface_comparison(V, F, V_ref, F_ref, n_samples, seed)["normal_consistency"]


# ---------------------------------------------------------------------------
# topology metrics
# ---------------------------------------------------------------------------

def edge_stats(F):
    """Edge counts of a face array.

    Returns a dict:

    * ``n_edges``: number of distinct undirected edges ``{u, v}``, ``u != v``;
    * ``nonmanifold_edge_ratio``: (edges with more than 2 incident face
      sides) / ``n_edges``;
    * ``boundary_edge_ratio``: (edges with exactly 1 incident face side) /
      ``n_edges``.

    Both ratios are 0.0 when there are no edges.

    >>> edge_stats([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])        # a tetrahedron
    {'n_edges': 6, 'nonmanifold_edge_ratio': 0.0, 'boundary_edge_ratio': 0.0}
    """
    F = _check_faces(F)
    if len(F) == 0:
        return {"n_edges": 0, "nonmanifold_edge_ratio": 0.0, "boundary_edge_ratio": 0.0}
    E = _Edges(F)
    ne = E.n_edges
    if ne == 0:
        return {"n_edges": 0, "nonmanifold_edge_ratio": 0.0, "boundary_edge_ratio": 0.0}
    return {
        "n_edges": int(ne),
        "nonmanifold_edge_ratio": float(np.count_nonzero(E.counts > 2) / ne),
        "boundary_edge_ratio": float(np.count_nonzero(E.counts == 1) / ne),
    }


def nonmanifold_vertices(F):
    """Number of vertices whose incident faces do not form a single fan.

    For a vertex ``v``, two faces containing ``v`` are fan-adjacent when they
    share an edge ``{v, u}`` (``u != v``). ``v`` is counted when the graph of
    its incident faces under this relation has more than one connected
    component (e.g. the apex where two cones touch, or a bow-tie vertex).
    Vertices used by no face are not counted. A vertex whose faces are all
    edge-connected is not counted even if one of its edges is non-manifold
    (that is reported by :func:`edge_stats`).
    """
    F = _check_faces(F)
    m = len(F)
    if m == 0:
        return 0
    n = int(F.max()) + 1
    # one "wedge" node per distinct (face, vertex) pair
    fv = np.repeat(np.arange(m, dtype=np.int64), 3) * n + F.reshape(-1)
    wkey, winv = np.unique(fv, return_inverse=True)
    winv = winv.reshape(-1)
    wvert = wkey % n
    nw = len(wkey)
    # edge-end records: (edge {p,q}, endpoint) -> wedge (face, endpoint)
    frm = F.reshape(-1)
    to = F[:, [1, 2, 0]].reshape(-1)
    h_w_from = winv  # wedge of (face, frm) has the same position as the corner
    h_w_to = winv.reshape(m, 3)[:, [1, 2, 0]].reshape(-1)
    keep = frm != to
    frm, to, h_w_from, h_w_to = frm[keep], to[keep], h_w_from[keep], h_w_to[keep]
    lo = np.minimum(frm, to)
    hi = np.maximum(frm, to)
    ekey = lo * n + hi
    # group = (edge, which endpoint); endpoint 0 = lo, 1 = hi
    g_from = ekey * 2 + (frm == hi)
    g_to = ekey * 2 + (to == hi)
    groups = np.concatenate([g_from, g_to])
    wedges = np.concatenate([h_w_from, h_w_to])
    order = np.lexsort((wedges, groups))
    gs, ws = groups[order], wedges[order]
    link = gs[1:] == gs[:-1]
    a, b = ws[:-1][link], ws[1:][link]
    G = sp.coo_matrix((np.ones(len(a), dtype=np.int8), (a, b)), shape=(nw, nw))
    ncomp, lab = connected_components(G, directed=False)
    comp_vertex = np.empty(ncomp, dtype=np.int64)
    comp_vertex[lab] = wvert
    fans = np.bincount(comp_vertex, minlength=n)
    return int(np.count_nonzero(fans > 1))


def components(F):
    """Number of vertex-connected components of the referenced vertices.

    Nodes are the vertices referenced by ``F``; two vertices are connected when
    they lie in a common face. Faces touching only at a single vertex therefore
    belong to the same component (this is vertex- not edge-connectivity).
    Unreferenced vertices are ignored; an empty ``F`` gives 0.
    """
    F = _check_faces(F)
    if len(F) == 0:
        return 0
    n = int(F.max()) + 1
    r = np.concatenate([F[:, 0], F[:, 1]])
    c = np.concatenate([F[:, 1], F[:, 2]])
    G = sp.coo_matrix((np.ones(len(r), dtype=np.int8), (r, c)), shape=(n, n))
    _, lab = connected_components(G, directed=False)
    return int(len(np.unique(lab[np.unique(F)])))


def sliver_share(V, F, min_angle_deg=10.0):
    """Fraction of faces whose smallest interior angle is below ``min_angle_deg``.

    Angles from the edge vectors at each corner (``arccos`` of the normalised dot
    product); a degenerate face (a zero-length edge) counts as a sliver. An empty
    ``F`` gives 0.0.
    """
    V, F = _check_mesh(V, F)
    if len(F) == 0:
        return 0.0
    P = V[F]
    ang = []
    for k in range(3):
        a = P[:, (k + 1) % 3] - P[:, k]
        b = P[:, (k + 2) % 3] - P[:, k]
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        c = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-300)
        ang.append(np.where((na > 0) & (nb > 0), np.degrees(np.arccos(np.clip(c, -1, 1))), 0.0))
    return float(np.mean(np.min(ang, axis=0) < min_angle_deg))


def valence_histogram(F, max_valence=12):
    """``(max_valence+1,) int64`` counts of referenced vertices by valence (number of
    distinct neighbours along edges); the last bin holds valence ≥ ``max_valence``."""
    F = _check_faces(F)
    out = np.zeros(max_valence + 1, np.int64)
    if len(F) == 0:
        return out
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = e[e[:, 0] != e[:, 1]]
    e = np.unique(np.sort(e, axis=1), axis=0)
    val = np.bincount(e.ravel(), minlength=int(F.max()) + 1)[np.unique(F)]
    np.add.at(out, np.minimum(val, max_valence), 1)
    return out


def winding_consistency(F):
    """Fraction of manifold interior edges with consistently oriented faces.

    Among undirected edges with exactly two incident face sides, the fraction
    whose two sides traverse the edge in opposite directions (``u -> v`` in
    one face and ``v -> u`` in the other). 1.0 means fully consistent; 1.0 is
    also returned when there are no such edges.
    """
    F = _check_faces(F)
    if len(F) == 0:
        return 1.0
    E = _Edges(F)
    h1, h2 = E.pairs()
    if len(h1) == 0:
        return 1.0
    return float(np.count_nonzero(E.frm[h1] == E.to[h2]) / len(h1))


# ---------------------------------------------------------------------------
# hard edges
# ---------------------------------------------------------------------------

def sharp_edges(V, F, angle_deg=30.0):
    """Vertex pairs ``(k,2) int64`` of the manifold interior edges of ``V``, ``F`` whose two
    faces' normals are more than ``angle_deg`` degrees apart (either winding)."""
    V, F = _check_mesh(V, F)
    N, _ = _face_normals(V, F)
    E = _Edges(F)
    h1, h2 = E.pairs()
    f, g = E.face[h1], E.face[h2]
    same = E.frm[h2] == E.frm[h1]                      # g runs the edge as f does: wound the other way
    ng = N[g] * np.where(same, -1.0, 1.0)[:, None]
    cos = np.einsum("ij,ij->i", N[f], ng)
    sharp = cos < np.cos(np.radians(angle_deg))
    return np.stack([E.frm[h1][sharp], E.to[h1][sharp]], axis=1).astype(np.int64)


def segment_points(A, B, step):
    """``(points (k,3), owner (k,))``: points at most ``step`` apart along each segment
    ``A (s,3)``–``B (s,3)``, both ends included, and the segment each belongs to."""
    n = np.maximum(1, np.ceil(np.linalg.norm(B - A, axis=1) / step)).astype(np.int64) + 1
    owner = np.repeat(np.arange(len(A)), n)
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)) / (n[owner] - 1)
    return A[owner] + t[:, None] * (B - A)[owner], owner


def _segment_distance(P, A, B):
    """Distance of each point ``P (k,3)`` to the segment ``A (k,3)``–``B (k,3)``."""
    d = B - A
    t = np.clip(np.einsum("ij,ij->i", P - A, d) / np.maximum(np.einsum("ij,ij->i", d, d), 1e-300), 0.0, 1.0)
    return np.linalg.norm(P - (A + t[:, None] * d), axis=1)


def sharp_edge_share(V_in, F_in, V, F, within, angle_deg=30.0):
    """The share of the length of ``V_in, F_in``'s sharp edges (:func:`sharp_edges`) that lies
    within ``within`` (same units) of an edge of ``V, F``: how well the result's edges follow
    the input's hard edges (1.0 where the input has none)."""
    from scipy.spatial import cKDTree
    V_in, F_in = _check_mesh(V_in, F_in)
    V, F = _check_mesh(V, F)
    S = sharp_edges(V_in, F_in, angle_deg)
    if len(S) == 0:
        return 1.0
    step = within / 4.0
    A, B = V_in[S[:, 0]], V_in[S[:, 1]]
    L = np.linalg.norm(B - A, axis=1)
    n = np.maximum(1, np.ceil(L / step)).astype(np.int64)
    e = np.repeat(np.arange(len(S)), n)                # samples at the midpoints of pieces ≤ step long
    t = (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n) + 0.5) / n[e]
    P, W = A[e] + t[:, None] * (B - A)[e], (L / n)[e]
    E = np.unique(np.sort(face_edges(F), axis=1), axis=0)
    A, B = V[E[:, 0]], V[E[:, 1]]
    Q, seg = segment_points(A, B, step)                # the result's edges, sampled as finely
    _, near = cKDTree(Q).query(P, k=min(8, len(Q)))
    near = near.reshape(len(P), -1)
    d = np.min([_segment_distance(P, A[seg[near[:, j]]], B[seg[near[:, j]]]) for j in range(near.shape[1])],
               axis=0)
    return float(W[d <= within].sum() / W.sum())


# ---------------------------------------------------------------------------
# quad pairing
# ---------------------------------------------------------------------------

def _quad_candidates(V, F, dihedral_deg, convex_deg):
    """Candidate triangle pairs: (pairs (k,2) int64 face ids, quality (k,))."""
    empty = (np.zeros((0, 2), dtype=np.int64), np.zeros(0))
    if len(F) < 2:
        return empty
    N, area = _face_normals(V, F)
    ext = np.ptp(V[np.unique(F)], axis=0)
    diag2 = float(np.dot(ext, ext))
    if not diag2 > 0:
        return empty
    good_face = area > 1e-14 * diag2
    E = _Edges(F)
    h1, h2 = E.pairs()
    f, g = E.face[h1], E.face[h2]
    keep = (f != g) & good_face[f] & good_face[g]
    h1, h2, f, g = h1[keep], h2[keep], f[keep], g[keep]
    if len(h1) == 0:
        return empty
    a, b, c, d = E.frm[h1], E.to[h1], E.opp[h1], E.opp[h2]
    # orient g consistently with f across the shared edge
    sgn = np.where(E.frm[h2] == b, 1.0, -1.0)
    nf = N[f]
    ng = N[g] * sgn[:, None]
    dih = np.arctan2(np.linalg.norm(np.cross(nf, ng), axis=1), np.einsum("ij,ij->i", nf, ng))
    ok = dih <= math.radians(dihedral_deg) + 1e-12
    nav = nf + ng
    nlen = np.linalg.norm(nav, axis=1)
    ok &= nlen > 1e-12
    nav = nav / np.where(nlen > 0, nlen, 1.0)[:, None]
    # quad boundary a -> d -> b -> c (same orientation as f = a -> b -> c)
    P = np.stack([V[a], V[d], V[b], V[c]], axis=1)
    P = P - np.einsum("kij,kj->ki", P, nav)[:, :, None] * nav[:, None, :]
    e_next = np.roll(P, -1, axis=1) - P  # P[i+1] - P[i]
    e_prev = P - np.roll(P, 1, axis=1)  # P[i] - P[i-1]
    elen2 = np.einsum("kij,kij->ki", e_next, e_next)
    ok &= np.all(elen2 > 1e-14 * diag2, axis=1)
    cr = np.cross(e_prev, e_next)
    sin_t = np.einsum("kij,kj->ki", cr, nav)
    cos_t = np.einsum("kij,kij->ki", e_prev, e_next)
    turn = np.arctan2(sin_t, cos_t)
    interior = np.pi - turn
    ok &= np.abs(turn.sum(axis=1) - 2.0 * np.pi) < 1e-6  # simple, positively oriented
    ok &= np.all(interior <= math.radians(convex_deg) + 1e-12, axis=1)
    quality = 1.0 - np.max(np.abs(interior - 0.5 * np.pi), axis=1) / np.pi
    pairs = np.stack([f, g], axis=1)[ok]
    return pairs, np.clip(quality[ok], 0.0, 1.0)


def _csr(n, edges):
    """Symmetric CSR adjacency: (indptr, neighbour, edge id)."""
    k = len(edges)
    src = np.concatenate([edges[:, 0], edges[:, 1]])
    dst = np.concatenate([edges[:, 1], edges[:, 0]])
    eid = np.concatenate([np.arange(k), np.arange(k)]).astype(np.int64)
    order = np.argsort(src, kind="stable")
    indptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(src, minlength=n), out=indptr[1:])
    return indptr, np.ascontiguousarray(dst[order]), np.ascontiguousarray(eid[order])


@_njit
def _forest_matching_kernel(n, indptr, nbr, nbr_edge, quality):
    """Exact lexicographic (count, sum quality) max matching on a forest."""
    ne = quality.shape[0]
    visited = np.zeros(n, dtype=np.bool_)
    parent = np.full(n, -1, dtype=np.int64)
    pedge = np.full(n, -1, dtype=np.int64)
    order = np.empty(n, dtype=np.int64)
    cnt = 0
    for r in range(n):
        if visited[r] or indptr[r] == indptr[r + 1]:
            continue
        visited[r] = True
        order[cnt] = r
        head = cnt
        cnt += 1
        while head < cnt:
            v = order[head]
            head += 1
            for j in range(indptr[v], indptr[v + 1]):
                u = nbr[j]
                if not visited[u]:
                    visited[u] = True
                    parent[u] = v
                    pedge[u] = nbr_edge[j]
                    order[cnt] = u
                    cnt += 1
    # free_*: best value of v's subtree with v unmatched
    # best_*: best value of v's subtree
    # gain_*: best improvement from matching v to one child
    free_c = np.zeros(n, dtype=np.int64)
    free_q = np.zeros(n)
    best_c = np.zeros(n, dtype=np.int64)
    best_q = np.zeros(n)
    gain_c = np.zeros(n, dtype=np.int64)
    gain_q = np.zeros(n)
    choice = np.full(n, -1, dtype=np.int64)
    for i in range(cnt - 1, -1, -1):
        v = order[i]
        if choice[v] >= 0:
            best_c[v] = free_c[v] + gain_c[v]
            best_q[v] = free_q[v] + gain_q[v]
        else:
            best_c[v] = free_c[v]
            best_q[v] = free_q[v]
        p = parent[v]
        if p >= 0:
            free_c[p] += best_c[v]
            free_q[p] += best_q[v]
            gc = free_c[v] + 1 - best_c[v]
            gq = free_q[v] + quality[pedge[v]] - best_q[v]
            better_than_none = gc > 0 or (gc == 0 and gq > 0.0)
            if better_than_none:
                if choice[p] < 0 or gc > gain_c[p] or (gc == gain_c[p] and gq > gain_q[p]):
                    choice[p] = v
                    gain_c[p] = gc
                    gain_q[p] = gq
    # top-down reconstruction; state 1 = "best", 0 = "free" (must stay unmatched)
    state = np.ones(n, dtype=np.int8)
    selected = np.zeros(ne, dtype=np.bool_)
    for i in range(cnt):
        u = order[i]
        p = parent[u]
        if p < 0:
            state[u] = 1
        elif state[p] == 1 and choice[p] == u:
            state[u] = 0
            selected[pedge[u]] = True
        else:
            state[u] = 1
    return selected


@_njit
def _uf_find(fa, x):
    r = x
    while fa[r] != r:
        r = fa[r]
    while fa[x] != r:
        nxt = fa[x]
        fa[x] = r
        x = nxt
    return r


@_njit
def _blossom_lca(x, y, fa, pre, match, dfn, tim):
    x = _uf_find(fa, x)
    y = _uf_find(fa, y)
    while dfn[x] != tim:
        dfn[x] = tim
        x = _uf_find(fa, pre[match[x]])
        if y != 0:
            t = x
            x = y
            y = t
    return x


@_njit
def _blossom_shrink(x, y, lca, fa, pre, match, vis, queue, qt):
    while _uf_find(fa, x) != lca:
        pre[x] = y
        y = match[x]
        if vis[y] == 2:
            vis[y] = 1
            queue[qt] = y
            qt += 1
        if _uf_find(fa, x) == x:
            fa[x] = lca
        if _uf_find(fa, y) == y:
            fa[y] = lca
        x = pre[y]
    return qt


@_njit
def _edmonds_kernel(n, indptr, nbr, edges, edge_order):
    """Exact maximum-cardinality matching in a general graph.

    Edmonds' blossom algorithm (BFS, union-find blossom bases), started from
    a greedy matching that takes the edges in ``edge_order``. Vertices are
    1-based internally, 0 means "none". Returns ``mate`` (0-based, -1 free).
    """
    match = np.zeros(n + 1, dtype=np.int64)
    for t in range(edge_order.shape[0]):
        e = edge_order[t]
        u = edges[e, 0] + 1
        v = edges[e, 1] + 1
        if match[u] == 0 and match[v] == 0:
            match[u] = v
            match[v] = u
    fa = np.arange(n + 1)
    pre = np.zeros(n + 1, dtype=np.int64)
    vis = np.zeros(n + 1, dtype=np.int8)  # 0 unvisited, 1 even (S), 2 odd (T)
    dfn = np.zeros(n + 1, dtype=np.int64)
    queue = np.empty(n + 1, dtype=np.int64)
    touched = np.empty(n + 1, dtype=np.int64)
    tim = 0
    for s in range(1, n + 1):
        if match[s] != 0 or indptr[s - 1] == indptr[s]:
            continue
        qh = 0
        qt = 0
        nt = 0
        queue[qt] = s
        qt += 1
        vis[s] = 1
        touched[nt] = s
        nt += 1
        found = False
        while qh < qt and not found:
            x = queue[qh]
            qh += 1
            for j in range(indptr[x - 1], indptr[x]):
                y = nbr[j] + 1
                if vis[y] == 2 or _uf_find(fa, x) == _uf_find(fa, y):
                    continue
                if vis[y] == 0:
                    vis[y] = 2
                    pre[y] = x
                    touched[nt] = y
                    nt += 1
                    if match[y] == 0:
                        u = y
                        while u != 0:
                            last = match[pre[u]]
                            match[u] = pre[u]
                            match[pre[u]] = u
                            u = last
                        found = True
                        break
                    w = match[y]
                    vis[w] = 1
                    touched[nt] = w
                    nt += 1
                    queue[qt] = w
                    qt += 1
                else:
                    tim += 1
                    lca = _blossom_lca(x, y, fa, pre, match, dfn, tim)
                    qt = _blossom_shrink(x, y, lca, fa, pre, match, vis, queue, qt)
                    qt = _blossom_shrink(y, x, lca, fa, pre, match, vis, queue, qt)
        for i in range(nt):
            t = touched[i]
            vis[t] = 0
            fa[t] = t
            pre[t] = 0
    mate = np.empty(n, dtype=np.int64)
    for i in range(n):
        mate[i] = match[i + 1] - 1
    return mate


def _forest_matching(n, edges, quality):
    """Selected-edge mask of the lexicographic optimum on a forest."""
    edges = np.ascontiguousarray(edges, dtype=np.int64)
    quality = np.ascontiguousarray(quality, dtype=np.float64)
    if len(edges) == 0:
        return np.zeros(0, dtype=bool)
    indptr, nbr, eid = _csr(n, edges)
    return np.asarray(_forest_matching_kernel(n, indptr, nbr, eid, quality), dtype=bool)


def _max_cardinality_matching(n, edges, quality):
    """Selected-edge mask of an exact maximum-cardinality matching.

    The greedy start takes edges by decreasing quality, so well-shaped pairs
    are preferred heuristically; only the cardinality is guaranteed optimal.
    """
    edges = np.ascontiguousarray(edges, dtype=np.int64)
    k = len(edges)
    if k == 0:
        return np.zeros(0, dtype=bool)
    indptr, nbr, _ = _csr(n, edges)
    edge_order = np.ascontiguousarray(np.argsort(-np.asarray(quality), kind="stable"), dtype=np.int64)
    mate = _edmonds_kernel(n, indptr, nbr, edges, edge_order)
    sel = mate[edges[:, 0]] == edges[:, 1]
    # parallel edges: keep only the first selected copy of a matched pair
    if np.count_nonzero(sel) * 2 != np.count_nonzero(mate >= 0):
        idx = np.flatnonzero(sel)
        key = np.minimum(edges[idx, 0], edges[idx, 1]) * n + np.maximum(edges[idx, 0], edges[idx, 1])
        _, first = np.unique(key, return_index=True)
        sel = np.zeros(k, dtype=bool)
        sel[idx[first]] = True
    return sel


def _have_networkx():
    try:
        import networkx  # noqa: F401
    except ImportError:  # pragma: no cover - networkx is in the project venv
        return False
    return True


def _networkx_matching(edges, quality):
    import networkx as nx

    G = nx.Graph()
    for e, ((u, v), q) in enumerate(zip(edges.tolist(), np.asarray(quality).tolist())):
        G.add_edge(u, v, weight=q, eid=e)
    M = nx.max_weight_matching(G, maxcardinality=True, weight="weight")
    sel = np.zeros(len(edges), dtype=bool)
    for u, v in M:
        sel[G[u][v]["eid"]] = True
    return sel


def _max_matching(n, edges, quality, nx_max_nodes=_NX_MAX_NODES, nx_node_budget=_NX_NODE_BUDGET):
    """Matching maximising (number of edges, sum of quality) lexicographically.

    ``edges`` (k, 2) int node ids in ``[0, n)`` (no self loops), ``quality``
    (k,) floats. Returns a boolean mask over ``edges``. Parallel edges are
    reduced to their best-quality copy. Per connected component: trees ->
    exact DP; cyclic with <= ``nx_max_nodes`` nodes -> networkx (exact), in
    component order while the total stays within ``nx_node_budget`` nodes;
    other cyclic ones -> Edmonds (exact cardinality, greedy quality
    tie-break).
    """
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    quality = np.asarray(quality, dtype=np.float64).reshape(-1)
    k = len(edges)
    sel = np.zeros(k, dtype=bool)
    if k == 0:
        return sel
    if np.any(edges[:, 0] == edges[:, 1]):
        raise ValueError("matching graph must not contain self loops")
    # deduplicate parallel edges, keeping the best quality
    lo = np.minimum(edges[:, 0], edges[:, 1])
    hi = np.maximum(edges[:, 0], edges[:, 1])
    order = np.lexsort((-quality, hi, lo))
    key = lo[order] * n + hi[order]
    firsts = np.concatenate([[True], key[1:] != key[:-1]])
    uid = order[firsts]  # original ids of the kept edges
    E = edges[uid]
    Q = quality[uid]

    A = sp.coo_matrix((np.ones(len(E), dtype=np.int8), (E[:, 0], E[:, 1])), shape=(n, n))
    ncomp, lab = connected_components(A, directed=False)
    ecomp = lab[E[:, 0]]
    used_nodes = np.unique(E)
    node_count = np.bincount(lab[used_nodes], minlength=ncomp)
    edge_count = np.bincount(ecomp, minlength=ncomp)
    is_tree = edge_count == node_count - 1
    small = (node_count <= nx_max_nodes) & ~is_tree
    small &= np.cumsum(np.where(small, node_count, 0)) <= nx_node_budget

    local_sel = np.zeros(len(E), dtype=bool)

    tree_e = np.flatnonzero(is_tree[ecomp])
    if len(tree_e):
        local_sel[tree_e] = _forest_matching(n, E[tree_e], Q[tree_e])

    if not _have_networkx():
        small[:] = False
    nx_e = np.flatnonzero(~is_tree[ecomp] & small[ecomp])
    if len(nx_e):
        comp_of = ecomp[nx_e]
        srt = np.argsort(comp_of, kind="stable")
        bounds = np.flatnonzero(np.diff(comp_of[srt])) + 1
        for grp in np.split(nx_e[srt], bounds):
            local_sel[grp] = _networkx_matching(E[grp], Q[grp])

    big_e = np.flatnonzero(~is_tree[ecomp] & ~small[ecomp])
    if len(big_e):
        nodes, inv = np.unique(E[big_e], return_inverse=True)
        local_sel[big_e] = _max_cardinality_matching(len(nodes), inv.reshape(-1, 2), Q[big_e])

    sel[uid[local_sel]] = True
    return sel


def quad_ratio(V, F, dihedral_deg=5.0, convex_deg=185.0):
    """Fraction of the surface that pairs into near-planar convex quads.

    Follows the TriFlow paper's measure:

    1. Candidates: two distinct, non-degenerate triangles ``f = (a, b, c)``
       and ``g`` sharing a manifold interior edge ``{a, b}`` (``d`` is g's
       third vertex) form a candidate quad when

       * the angle between their unit normals -- g's normal flipped if g
         traverses ``a -> b`` in the same direction as f, so inconsistent
         winding does not matter -- is ``<= dihedral_deg`` degrees, and
       * the polygon ``a -> d -> b -> c``, projected onto the plane of the
         averaged normal, is simple and positively oriented (turning angles
         sum to 360 degrees) with every interior angle ``<= convex_deg``
         degrees (185 tolerates slight non-convexity), and all its sides
         have non-zero length.

    2. Squareness of a candidate: ``q = 1 - max_i |theta_i - 90deg| / 180deg``
       in ``[0, 1]`` over its interior angles ``theta_i``.
    3. Pairing: a matching on the candidate graph (faces as nodes, candidates
       as edges) that maximises, lexicographically, first the number of quads
       and then the sum of ``q``. (Equivalent to a maximum-weight matching with
       weight ``1 + q / (K + 1)``, ``K`` the number of candidates.) Solved per
       connected component of the candidate graph: trees by an exact iterative
       tree DP (O(size)); components with cycles of at most 100 faces by
       ``networkx.max_weight_matching(maxcardinality=True)`` (exact,
       O(size^3), ~0.012 s at 100), up to 5000 such faces per call; all
       other cyclic components by a compiled Edmonds blossom algorithm
       (greedy start, then one augmenting-path search per still-free node:
       O(size * edges) worst case, ~0.3 s for 50k faces in practice), which
       finds an exact maximum number of quads but prefers well-shaped quads
       only greedily. The returned ratio depends only on the number of
       quads, so it is exact in every case.
    4. ``ratio = quads / (quads + unmatched triangles)`` with
       ``unmatched = m - 2 * quads``; 0.0 for a mesh with no faces.
    """
    V, F = _check_mesh(V, F)
    if not (dihedral_deg >= 0 and convex_deg > 0):
        raise ValueError("dihedral_deg must be >= 0 and convex_deg > 0")
    m = len(F)
    if m == 0:
        return 0.0
    pairs, quality = _quad_candidates(V, F, float(dihedral_deg), float(convex_deg))
    n_quads = int(np.count_nonzero(_max_matching(m, pairs, quality))) if len(pairs) else 0
    return float(n_quads / (m - n_quads))


# ---------------------------------------------------------------------------
# all-in-one
# ---------------------------------------------------------------------------

def summary(V, F, V_ref=None, F_ref=None, seed=0):
    """All metrics in one dict.

    Keys: ``n_vertices`` (rows of V), ``n_faces``, ``nonmanifold_edge_ratio``,
    ``boundary_edge_ratio``, ``nonmanifold_vertices``, ``components``,
    ``winding_consistency``, ``quad_ratio`` (default thresholds) and, only when
    both ``V_ref`` and ``F_ref`` are given, ``chamfer``, ``hausdorff`` and
    ``normal_consistency`` (10000 samples, the given ``seed``). Giving only
    one of ``V_ref`` / ``F_ref`` raises ``ValueError``.
    """
    V, F = _check_mesh(V, F)
    if (V_ref is None) != (F_ref is None):
        raise ValueError("give both V_ref and F_ref, or neither")
    es = edge_stats(F)
    out = {
        "n_vertices": int(len(V)),
        "n_faces": int(len(F)),
    }
    if V_ref is not None:
        r = _surface_comparison(V, F, V_ref, F_ref, 10000, seed)
        out["chamfer"] = r["chamfer"]
        out["hausdorff"] = r["hausdorff"]
        out["normal_consistency"] = r["normal_consistency"]
    out.update(
        nonmanifold_edge_ratio=es["nonmanifold_edge_ratio"],
        boundary_edge_ratio=es["boundary_edge_ratio"],
        nonmanifold_vertices=nonmanifold_vertices(F),
        components=components(F),
        winding_consistency=winding_consistency(F),
        quad_ratio=quad_ratio(V, F),
    )
    return out
