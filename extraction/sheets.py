"""Open sheets as one sheet: an extraction's shell round a thickened sheet, cut to one side.

Data form: voxel-unit ``V (n,3) float64``, ``F (m,3) int64`` (an extracted mesh, closed
where it wraps a sheet) and the :class:`~.fit.Surface` it is fitted to, whose ``sheet
(q,) bool`` marks the input's open faces, each part wound one way
(:func:`~.fit.input_surface`); out, the faces kept and the vertices they use.

An open input (a leaf, a cloth, a card) has no inside, so the band thickens it into a
closed shell one voxel each side (:mod:`.sdf`) and every extraction of it is closed: two
layers a voxel or two apart, joined round the rim. :func:`one_sheet` keeps the layer on
the side the input's faces point to — a face is dropped when the input face closest to
its centre is an open one and the centre lies behind it — so the result is one sheet with
a boundary along the rim, wound as the input; the fit then moves it onto the sheet.
Closed parts of the input are left as they are.
"""

from __future__ import annotations

import numpy as np

from .metrics import _face_normals, face_edges, lone_edges, segment_points

#: a face belongs to a sheet's shell when its centre lies within this many voxels (of the
#: extraction's grid) of the sheet: the shell stands one voxel off it, large faces of a
#: coarse result sag or bulge by about as much again
SHELL_REACH = 3.0


#: ... and a face at the rim (its centre's closest sheet point within :data:`RIM` voxels
#: of the sheet's boundary) is on the back layer also when one of its corners stands
#: :data:`BACK_CORNER` voxels behind the sheet: the rim's faces join the two layers'
#: corners, and one kept would tie the front to a back vertex (the fit moves both onto
#: the boundary, one place). Away from the rim a face across the layers is kept: where the
#: field cannot tell the two sides apart (a sheet thinner than its grid's voxels), its
#: regions straddle them.
BACK_CORNER = 0.5
RIM = 0.5
#: A face whose centre lies beyond the sheet's edge (its closest sheet point on the
#: boundary, within 0.1 voxel, and this many voxels off the boundary face's plane, in it)
#: wraps round the rim and is dropped on both sides: kept, the fit folds it flat onto the
#: boundary, turned over half the time.
BEYOND = 0.25


def _behind(P, surface, voxel):
    """``(side, face, C, flat)``: the signed distance (voxels) of ``P (k,3)`` in front of
    the surface face closest to it, ``nan`` where that face is not a sheet's or lies
    farther than :data:`SHELL_REACH`; that face, the closest points and the offsets from
    them along that face's plane (surface units)."""
    C, face = surface.project(P)
    n = _face_normals(surface.V, surface.F[face])[0]
    off = P - C
    side = np.einsum("ij,ij->i", off, n) / voxel
    far = np.einsum("ij,ij->i", off, off) > (SHELL_REACH * voxel) ** 2
    return np.where(surface.sheet[face] & ~far, side, np.nan), face, C, off - side[:, None] * voxel * n


def _rim_distance(surface, P) -> np.ndarray:
    """Distance of ``P (k,3)`` to the boundary of ``surface``'s sheet faces (points every
    0.1 voxel along its edges used once; a KD-tree cached on ``surface``)."""
    from scipy.spatial import cKDTree

    tree = getattr(surface, "_rim_tree", None)
    if tree is None:
        Fs = surface.F[surface.sheet]
        rim = face_edges(Fs)[lone_edges(Fs).ravel()]
        a, b = surface.V[rim[:, 0]], surface.V[rim[:, 1]]
        pts = segment_points(a, b, 0.1)[0] if len(a) else np.full((1, 3), np.inf)
        tree = surface._rim_tree = cKDTree(pts)
    return tree.query(P)[0]


def back_faces(V, F, surface, voxel: float = 1.0, *, claims: bool = False):
    """``(m,) bool``: the faces of ``V``, ``F`` (in ``surface``'s units; ``voxel``: the
    extraction grid's voxel in them) on the back layer of a sheet's shell — the closest
    surface face to their centre is a sheet face (:attr:`~.fit.Surface.sheet`) within
    :data:`SHELL_REACH` voxels and the centre lies behind it, or a corner lies
    :data:`BACK_CORNER` behind one. All false where ``surface`` has no sheet faces.
    With ``claims``, also the surface face each centre is within reach of (−1: none)."""
    F = np.asarray(F, np.int64)
    if surface.sheet is None or len(F) == 0:
        out = np.zeros(len(F), bool)
        return (out, np.full(len(F), -1, np.int64)) if claims else out
    V = np.asarray(V, np.float64)
    side, face, C, flat = _behind(V[F].mean(axis=1), surface, voxel)
    corner_side = _behind(V, surface, voxel)[0]
    with np.errstate(invalid="ignore"):
        corner = (corner_side < -BACK_CORNER)[F].any(axis=1) & np.isfinite(side)
        back = side < 0
        beyond = np.isfinite(side) & (np.linalg.norm(flat, axis=1) > BEYOND * voxel)
    test = corner | beyond
    if test.any():
        rim = _rim_distance(surface, C[test])
        corner[test] &= rim <= RIM * voxel
        beyond[test] &= rim <= 0.1 * voxel
    back |= corner | beyond
    return (back, np.where(np.isfinite(side), face, -1)) if claims else back


def one_sheet(V, F, surface, voxel: float = 1.0):
    """``(V', F', src)``: ``V``, ``F`` without the back layer of each sheet's shell
    (:func:`back_faces`) nor the vertices only it used; ``src (n',) int64`` is the input
    vertex of each output vertex. Unchanged where ``surface`` has no sheet faces.

    A closed box round a square sheet in the plane z = 0, wound upwards, keeps its top:

    >>> import trimesh
    >>> from triflow.extraction.fit import Surface
    >>> box = trimesh.creation.box((10, 10, 2))
    >>> sheet = Surface([[-5, -5, 0], [5, -5, 0], [5, 5, 0], [-5, 5, 0]], [[0, 1, 2], [0, 2, 3]],
    ...                 sheet=[True, True])
    >>> V, F, src = one_sheet(box.vertices, box.faces, sheet)
    >>> len(F), bool((V[F].mean(axis=1)[:, 2] > 0).all())
    (2, True)
    """
    F = np.asarray(F, np.int64)
    Vc, Fc, src = compact(V, F[~cut_faces(V, F, surface, voxel)])
    Fs, owner = split_fans(Fc)
    return Vc[owner], Fs, src[owner]


def split_fans(F):
    """``(F', owner)``: ``F (m,3)`` with each vertex whose faces form several fans (two
    cut faces meeting at a corner only) given one copy per fan, so that every vertex is
    manifold; ``owner (n',) int64`` is the vertex each copy stands for (in order: a mesh
    with nothing to split comes back as it was).

    >>> F2, owner = split_fans(np.array([[0, 1, 2], [0, 3, 4]]))     # a bow tie at 0
    >>> F2.tolist(), owner.tolist()
    ([[0, 2, 3], [1, 4, 5]], [0, 0, 1, 2, 3, 4])
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = np.asarray(F, np.int64)
    m = len(F)
    if m == 0:
        return F, np.zeros(0, np.int64)
    corner = np.arange(3 * m).reshape(m, 3)            # corner (f, i) stands for F[f, i]
    v = np.repeat(F.reshape(-1), 2)
    w = np.stack([F[:, [1, 2, 0]], F[:, [2, 0, 1]]], axis=-1).reshape(-1)   # each corner's two edges
    c = np.repeat(corner.reshape(-1), 2)
    order = np.lexsort((w, v))
    v, w, c = v[order], w[order], c[order]
    same = (v[1:] == v[:-1]) & (w[1:] == w[:-1])       # two faces across one edge at one vertex
    g = coo_matrix((np.ones(int(same.sum()), np.int8), (c[:-1][same], c[1:][same])), shape=(3 * m, 3 * m))
    _, fan = connected_components(g, directed=False)
    # number the fans in the order of their vertex (one fan each: the old numbering)
    first = np.full(fan.max() + 1, -1, np.int64)
    vert = F.reshape(-1)
    key = np.lexsort((np.arange(3 * m), vert))
    _, start = np.unique(fan[key], return_index=True)
    fans = fan[key][np.sort(start)]
    first[fans] = np.arange(len(fans))
    owner = vert[key][np.sort(start)]
    return first[fan].reshape(m, 3), owner


#: a sheet's shell is cut only where the faces it claims lie on both sides of it, each
#: side at least this share of their area: a shell of two layers. Where nearly all lie on
#: one side (a tube or strand thinner than the grid, whose one layer wraps it; sheets that
#: lie on one another within a voxel, each claiming the other's front) it stays whole.
MIN_SIDE = 0.25


def cut_faces(V, F, surface, voxel: float = 1.0) -> np.ndarray:
    """``(m,) bool``: the faces :func:`one_sheet` drops: :func:`back_faces`, of the sheet
    parts (:attr:`~.fit.Surface.sheet_part`) whose claimed faces lie on both sides
    (:data:`MIN_SIDE`)."""
    F = np.asarray(F, np.int64)
    if surface.sheet is None or len(F) == 0:
        return np.zeros(len(F), bool)
    V = np.asarray(V, np.float64)
    back, face = back_faces(V, F, surface, voxel, claims=True)
    part = np.where(face >= 0, surface.sheet_part[np.maximum(face, 0)], -1)
    if not back.any():
        return back
    claimed = part >= 0
    n = int(part.max()) + 1
    area = _face_normals(V, F)[1]
    on_back = np.bincount(part[claimed], weights=np.where(back, area, 0.0)[claimed], minlength=n)
    total = np.bincount(part[claimed], weights=area[claimed], minlength=n)
    two_sided = np.minimum(on_back, total - on_back) >= MIN_SIDE * np.maximum(total, 1e-300)
    cut = back & claimed & two_sided[np.maximum(part, 0)]
    if cut.any():
        cut &= ~_holed(V, F, cut, surface, voxel)[np.maximum(part, 0)]
    return cut


#: :func:`_holed`: samples of the sheets per voxel² of their area (at most
#: :data:`HOLE_SAMPLES` in all), how much farther (voxels) than from the whole shell a
#: sample may lie from the cut one, and the share of a part's samples that may
HOLE_DENSITY = 1.0
HOLE_SAMPLES = 50_000
HOLE_STEP = 1.0
HOLE_SHARE = 0.05


def _holed(V, F, cut, surface, voxel) -> np.ndarray:
    """``(parts,) bool``: the sheet parts of ``surface`` that cutting ``cut (m,) bool``
    from ``V``, ``F`` leaves bare (more than :data:`HOLE_SHARE` of their samples
    :data:`HOLE_STEP` voxels farther from the cut mesh than from the shell): cards that lie
    on or across one another within a voxel, each claiming the other's front."""
    import igl

    from .metrics import area_samples

    Fs = surface.F[surface.sheet]
    parts = surface.sheet_part[surface.sheet]
    area = _face_normals(surface.V, Fs)[1].sum() / voxel ** 2
    k = int(min(HOLE_SAMPLES, max(100, HOLE_DENSITY * area)))
    fid, b = area_samples(surface.V, Fs, k, np.random.default_rng(0))
    P = np.einsum("ki,kij->kj", b, surface.V[Fs[fid]])
    d_all = np.sqrt(igl.point_mesh_squared_distance(P, V, F)[0])
    kept = F[~cut]
    d_cut = (np.sqrt(igl.point_mesh_squared_distance(P, V, kept)[0]) if len(kept)
             else np.full(len(P), np.inf))
    bare = d_cut > d_all + HOLE_STEP * voxel
    n = int(surface.sheet_part.max()) + 1
    share = np.bincount(parts[fid], weights=bare, minlength=n) / np.maximum(np.bincount(parts[fid], minlength=n), 1)
    return share > HOLE_SHARE


def compact(V, F):
    """``(V', F', src)``: the vertices of ``V`` that ``F`` uses, ``F`` renumbered, and
    ``src (n',) int64`` the old index of each."""
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    src = np.flatnonzero(used)
    remap = np.cumsum(used) - 1
    return V[used], remap[F], src


def back_share(V, F, surface, voxel: float = 1.0) -> float:
    """The share of ``V``, ``F``'s area that :func:`cut_faces` drops: what :func:`one_sheet`
    will take from a mesh whose faces follow the area (the proxy)."""
    back = cut_faces(V, F, surface, voxel)
    if not back.any():
        return 0.0
    area = _face_normals(np.asarray(V, np.float64), np.asarray(F, np.int64))[1]
    return float(area[back].sum() / max(area.sum(), 1e-300))
