"""Extraction fidelity (issue 22): the fit to the input's own triangles, the diagnosis of lost
vertices, and topology transfer from a guide off the surface."""

import doctest
import os

import igl
import numpy as np
import pytest
import trimesh

from triflow.evaluation import recovery
from triflow.extraction import fit
from triflow.extraction.meshfile import read_mesh
from triflow.extraction.meshin import Frame, check_mesh
from triflow.extraction.metrics import chamfer_hausdorff
from triflow.extraction.pipeline import densify, proxy_parts, transfer_topology
from triflow.extraction.proxy import proxy_mesh
from triflow.extraction.sdf import voxel_sdf
from triflow.options import TransferOptions

RHINO = os.path.join(os.path.dirname(__file__), "..", "eval_meshes", "0ad__skeletal_rhino.ply")


def _voxel_box(resolution=32):
    box = trimesh.creation.box((2, 2, 2))
    sdf = voxel_sdf(box.vertices, box.faces, resolution)
    return sdf.frame.to_voxel(box.vertices), np.asarray(box.faces), sdf


def test_surface_projects_exactly_onto_coarse_triangles():
    V, F, _ = _voxel_box()
    s = fit.Surface(V, F)
    P = V.mean(axis=0) + np.array([[30.0, 0.3, -0.2], [0.1, -40.0, 0.4]])
    C, face = s.project(P)
    lo, hi = V.min(axis=0), V.max(axis=0)
    assert np.allclose(C[0], [hi[0], P[0, 1], P[0, 2]]) and np.allclose(C[1], [P[1, 0], lo[1], P[1, 2]])
    assert (face >= 0).all()
    pts = s.samples(500, np.random.default_rng(0))
    assert np.abs(igl.signed_distance(pts, V, F)[0]).max() < 1e-9


def test_input_surface_keeps_the_skin_and_drops_hidden_faces():
    outer = trimesh.creation.box((2, 2, 2))
    inner = trimesh.creation.box((1, 1, 1))         # hidden inside: not the shape's surface
    V = np.concatenate([outer.vertices, inner.vertices])
    F = np.concatenate([outer.faces, inner.faces + len(outer.vertices)])
    sdf = voxel_sdf(V, F, 32)
    Vp, Fp = proxy_mesh(sdf)
    s = fit.input_surface(sdf.frame.to_voxel(V), F, Vp, Fp)
    assert len(s.F) == len(outer.faces) and s.F.max() < len(outer.vertices)
    every = np.ones(len(F), bool)                   # as if all of it were a thickened sheet, kept a shell
    assert len(fit.input_surface(sdf.frame.to_voxel(V), F, Vp, Fp, every, one_sheet=False).F) == len(Fp)


def test_flat_under_tells_a_plane_from_a_bend():
    V, F, _ = _voxel_box()
    s = fit.Surface(V, F)
    lo, hi = V.min(axis=0), V.max(axis=0)
    z = hi[2]
    c = (lo + hi) / 2
    flat = np.array([[c[0] - 3, c[1] - 3, z], [c[0] + 3, c[1] + 3, z], [c[0] + 3, c[1] - 3, z],
                     [c[0] - 3, c[1] + 3, z]])
    x, y = hi[0], c[1]                                  # bent over the box's edge at x = hi
    edge = np.array([[x - 3, y - 3, z], [x + 0.01, y + 3, z - 3], [x + 0.01, y - 3, z - 3], [x - 3, y + 3, z]])
    Q = np.array([[0, 1, 2, 3]])
    assert fit.Surface.flat_under(s, flat, Q, 0.05)[0]
    assert not fit.Surface.flat_under(s, edge, Q, 0.25)[0]


def test_flatness_residual_is_the_sine_of_the_fold():
    rng = np.random.default_rng(0)
    for _ in range(5):
        V = rng.normal(size=(4, 3))
        a, b, c, d = V
        n1, n2 = np.cross(b - a, c - a), np.cross(d - a, b - a)
        fold = np.arccos(n1 @ n2 / np.linalg.norm(n1) / np.linalg.norm(n2))
        Q = np.array([[0, 1, 2, 3]])
        r, _ = fit.flatness(V, Q, fit.quad_scale(V, Q))
        assert abs(abs(r[0]) - np.sin(fold)) < 1e-9


def _wedge():
    """A prism whose apex edge is 11° sharp (2 × 0.4 × 1), 6 vertices."""
    sec = np.array([[0, 0], [2, 0], [2, 0.4]])
    V = np.array([[x, y, z] for z in (0, 1) for x, y in sec], float)
    F = np.array([[0, 2, 1], [3, 4, 5], [0, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4], [2, 0, 3], [2, 3, 5]])
    return V, F


def test_fit_to_the_input_keeps_the_edge_the_proxy_rounds():
    """At 32³ marching cubes cuts a sharp wedge's apex ~1.5 voxels short; a mesh fitted to
    the wedge's own triangles keeps it, one fitted to the proxy does not."""
    V, F = _wedge()
    sdf = voxel_sdf(V, F, 32)
    Vv = sdf.frame.to_voxel(V)
    Vp, Fp = proxy_mesh(sdf)
    start = Vv + np.random.default_rng(1).normal(scale=0.3, size=V.shape)
    to_input = fit.fit_surface(start, F, fit.input_surface(Vv, F, Vp, Fp)).V
    to_proxy = fit.fit_surface(start, F, fit.Surface(Vp, Fp)).V
    assert np.linalg.norm(to_input - Vv, axis=1).max() < 0.5
    assert np.linalg.norm(to_proxy - Vv, axis=1).max() > 1.0
    assert chamfer_hausdorff(to_input, F, Vv, F)[0] < 0.5 * chamfer_hausdorff(to_proxy, F, Vv, F)[0]


@pytest.fixture(scope="module")
def rhino():
    return check_mesh(*read_mesh(RHINO))


def test_recovery_diagnosis_on_an_artist_mesh(rhino):
    """The rhino (one closed part, 792 triangles) through its own exact field at 128³:
    nearly every resolvable vertex comes back, and each lost one is named a stage."""
    V, F = rhino
    r = recovery.diagnose(V, F, resolution=128, densify_res=128)
    assert r.counts["resolvable"] > 200
    assert r.share >= 0.9, r.counts
    lost = r.resolvable & ~r.recovered
    assert set(r.lost_at[lost]) <= set(recovery.STAGES) and (r.lost_at[~lost] == "").all()
    assert sum(r.counts[s] for s in recovery.STAGES) == lost.sum()
    # one closed part: the regions of two recovered ends of an artist edge touch, and the
    # output joins them (measured at 128³: 710 of 724 kept)
    e = r.edge_counts
    assert e["edges"] > 500 and e["kept"] >= 0.95 * e["edges"], e
    assert e["kept"] + sum(e[s] for s in recovery.EDGE_STAGES) == e["edges"]


def test_recovery_diagnosis_names_the_cap(rhino):
    """Capped far below the artist's count, the vertices go in the cap's collapses."""
    V, F = rhino
    r = recovery.diagnose(V, F, resolution=128, densify_res=128, max_faces=len(F) // 4)
    assert r.share < 0.5
    assert r.counts["cap"] == max(r.counts[s] for s in recovery.STAGES)
    e = r.edge_counts
    assert e["kept"] + sum(e[s] for s in recovery.EDGE_STAGES) == e["edges"] < 100, e


def test_recovery_docstring_examples():
    assert doctest.testmod(recovery).failed == 0


@pytest.mark.parametrize("offset", [1.5, -1.5])
def test_transfer_from_a_guide_off_the_surface(rhino, offset):
    """A guide pushed 1.5 voxels (at 256³) along its normals, or pulled as far in, still
    gives its resolvable vertices back on the new surface: ≥ 95 % within 1 voxel, the
    result's vertices within 0.5 voxel RMS of the surface (measured: 95.9 % / 96.5 %,
    0.32 / 0.28 voxel). Its vertices are off the new surface, so their targets are not
    trusted as exact ones (settled as the planes allow, not held by the fit): trusted,
    88 % came back."""
    V, F = rhino
    Vd, Fd = densify(V, F, 256)
    frame = Frame.fit(Vd[np.unique(Fd)], 256)
    res = recovery.resolvable_vertices(frame.to_voxel(V), F, frame.to_voxel(Vd), Fd)
    guide = V + offset * frame.voxel_size() * igl.per_vertex_normals(V, F)
    r = transfer_topology(guide, F, Vd, Fd, TransferOptions(resolution=256))
    fr = Frame.fit(np.concatenate([Vd[np.unique(Fd)], guide[np.unique(F)]]), 256)
    from scipy.spatial import cKDTree
    near, _ = cKDTree(fr.to_voxel(r.V)).query(fr.to_voxel(V)[res])
    assert np.mean(near <= 1.0) >= 0.95
    d2, _, _ = igl.point_mesh_squared_distance(fr.to_voxel(r.V), fr.to_voxel(Vd), Fd)
    assert np.sqrt(d2.mean()) <= 0.5


# ---------------------------------------------------------------- causes of lost vertices
def test_settle_moves_a_vertex_along_the_free_directions_only():
    """Settling: a vertex whose planes are one plane (a flat patch) goes to its target
    along the plane and stays on it; one at a cube corner (three planes) stays near the
    corner; a move that would turn a face over is undone."""
    from triflow.extraction.qem import settle_vertices
    from triflow.options import SETTLE_SLACK
    V = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    plane = np.array([0, 0, 0, 0, 0, 0, 0, 1.0, 0, 0])              # z = 0, area 1
    corner = np.array([1.0, 0, 0, 0, 1.0, 0, 0, 1.0, 0, 0]) / 3      # x = y = z = 0, area 1
    Q = np.zeros((4, 10))
    A = np.ones(4)
    label, root = np.arange(4), np.array([True, False, False, False])
    target = V.copy()
    target[0] = [2.0, 3.0, 1.0]
    Q[0] = plane
    flat, _, moved = settle_vertices(V, F, Q, A, label, target, root, 1.0)
    assert moved.tolist() == [True, False, False, False]
    assert np.allclose(flat[0], [2.0, 3.0, 0.5])       # along the plane: the target; across: halfway at weight 1
    assert np.allclose(settle_vertices(V, F, Q, A, label, target, root, 100.0)[0][0], [2, 3, 1], atol=0.01)
    # the cap merged another region's area into it: it stands for more than its target
    merged, _, moved = settle_vertices(V, F, Q, A * [2, 1, 1, 1], label, target, root, 100.0, own=np.ones(4))
    assert np.array_equal(merged, V) and not moved.any()
    # a fifth of its area more (a neighbour's sliver): settled only with the slack of no cap
    assert not settle_vertices(V, F, Q, A * [1.2, 1, 1, 1], label, target, root, 100.0, own=np.ones(4))[2].any()
    assert settle_vertices(V, F, Q, A * [1.2, 1, 1, 1], label, target, root, 100.0, own=np.ones(4),
                           slack=SETTLE_SLACK)[2][0]
    Q[0] = corner
    held = settle_vertices(V, F, Q, A, label, target, root, 0.1)[0]
    assert np.linalg.norm(held[0]) < 0.25 * np.linalg.norm(target[0])
    target[0] = [20.0, 20.0, 20.0]                       # past the opposite face: it would turn over
    Q[0] = plane
    back, _, moved = settle_vertices(V, F, Q, A, label, target, root, 1.0)
    assert np.array_equal(back, V) and not moved.any()


def test_the_fit_holds_the_anchored_vertices():
    """A coarse irregular sphere on a fine one: the free fit slides its vertices up to ~1.5
    voxels along the surface (towards an even sampling); anchored (weight 3), a third of
    them stay within 0.2 voxel of where they were and the rest still move."""
    import trimesh
    from triflow.extraction.fit import Surface, fit_surface
    fine = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    coarse = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    V = coarse.vertices + np.random.default_rng(0).normal(0, 2.0, coarse.vertices.shape)
    V = 20 * V / np.linalg.norm(V, axis=1)[:, None]
    held = np.arange(0, len(V), 3)
    surface = Surface(fine.vertices, fine.faces)
    free = np.linalg.norm(fit_surface(V, coarse.faces, surface).V - V, axis=1)
    moved = np.linalg.norm(fit_surface(V, coarse.faces, surface, anchor=held, w_anchor=3.0).V - V, axis=1)
    assert free[held].max() > 1.0
    assert moved[held].max() < 0.2
    assert np.delete(moved, held).max() > 1.0


def test_a_tip_the_proxy_rounds_off_still_gets_its_root():
    """A vertex whose proxy stops 2 voxels short of it (a sharp tip rounded by marching
    cubes, twice) gets a root from the local minimum of |t| there, with an exact field's
    reach; with the sampled field's its region is swallowed by the neighbouring one."""
    from triflow.extraction.watershed import watershed
    s = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    north, south = np.array([0, 0, 12.0]), np.array([0, 0, -10.0])
    X = np.where(V[:, 2:] > 0, north, south)
    ids = (V[:, 2] > 0).astype(np.int64)
    from triflow.options import EXACT_REACH, REACH
    assert sorted(watershed(V, F, X, 0.5, ids, EXACT_REACH).ids.tolist()) == [0, 1]
    assert watershed(V, F, X, 0.5, ids, REACH).ids.tolist() == [0]      # the sampled field's reach: 3τ


def test_a_vertex_whose_proxy_is_no_local_minimum_still_gets_its_root():
    """The one proxy vertex pointing at a vertex 1.2 voxels off (a thin part marching cubes
    rounds) whose neighbours all point at vertices of their own, nearer: no local minimum
    of |t|, so only an exact field's ids give it its root; a sampled field's (no ids)
    leaves it to a neighbour's region, as an exact one does under a face cap (the pipeline
    asks for no named roots there: they only raise the floor the cap stops at)."""
    from triflow.extraction.watershed import watershed
    from triflow.options import EXACT_REACH
    s = trimesh.creation.icosphere(subdivisions=2, radius=10.0)
    V, F = np.asarray(s.vertices), np.asarray(s.faces)
    pole = int(np.argmax(V[:, 2]))
    X = V.copy()
    X[pole] = [0, 0, 11.2]
    ids = np.arange(len(V))
    exact = watershed(V, F, X, 0.5, ids, EXACT_REACH)
    assert pole in exact.ids.tolist() and exact.count == len(V)
    sampled = watershed(V, F, X, 0.5, None, EXACT_REACH)
    assert sampled.count == len(V) - 1 and not np.isclose(sampled.target, X[pole]).all(1).any()
    assert watershed(V, F, X, 0.5, ids, EXACT_REACH, named_roots=False).count == len(V) - 1   # under a cap


def test_a_vertex_no_voxel_points_at_still_gets_its_region():
    """A vertex on another part's face (a hidden part touching the skin, a foliage card's
    corner beside another card): every voxel round it is nearer that face, so the exact
    field names only the face's own vertices. Knowing the vertex's position, the watershed
    roots it at the proxy vertex nearest it and the extraction keeps it: the box comes back
    with it on its top (32³; its region is one proxy vertex inside a corner's, which keeps
    a second vertex round it)."""
    from triflow.extraction.field import NVFGrid, transfer_to_proxy
    from triflow.extraction.nvf import mesh_nvf
    from triflow.extraction.pipeline import extract
    from triflow.extraction.watershed import watershed
    from triflow.options import EXACT_ANCHOR, EXACT_REACH, EXACT_SETTLE, TRANSFER_LAMBDA_T, ExtractOptions
    box = trimesh.creation.box((2, 2, 2))
    sdf = voxel_sdf(box.vertices, box.faces, 32)
    Vb = sdf.frame.to_voxel(box.vertices)
    t, vid = mesh_nvf(Vb, box.faces, sdf.centres())
    apex = sdf.frame.to_voxel(np.array([[0.3, -0.2, 1.0]]))
    points = np.concatenate([Vb, apex])                  # vertex 8: on the top face
    Vp, Fp = proxy_mesh(sdf)
    X, ids = transfer_to_proxy(NVFGrid(sdf.coords, t, sdf.frame, vid), Vp, sdf.frame)
    assert 8 not in ids                                  # no voxel points at it
    r = watershed(Vp, Fp, X, 0.5, ids, EXACT_REACH, True, points)
    assert sorted(r.ids.tolist()) == list(range(9))
    assert np.allclose(r.target[r.ids.tolist().index(8)], apex[0])
    assert watershed(Vp, Fp, X, 0.5, ids, EXACT_REACH, True).count == 8              # no points
    assert watershed(Vp, Fp, X, 0.5, ids, EXACT_REACH, False, points).count == 8     # under a cap
    o = ExtractOptions(tau=0.5, lambda_t=TRANSFER_LAMBDA_T, settle=EXACT_SETTLE, anchor=EXACT_ANCHOR,
                       reach=EXACT_REACH)
    ex = extract(sdf, NVFGrid(sdf.coords, t, sdf.frame, vid, points=points), o)
    assert 9 <= len(ex.V) <= 10 and 8 in ex.region_ids
    assert np.linalg.norm(sdf.frame.to_voxel(ex.V) - apex, axis=1).min() < 0.5
    assert np.abs(np.abs(ex.V) - 1).min(axis=1).max() < 0.01     # every vertex on the box
    without = extract(sdf, NVFGrid(sdf.coords, t, sdf.frame, vid), o)
    assert len(without.V) == 8 and np.linalg.norm(sdf.frame.to_voxel(without.V) - apex, axis=1).min() > 5


def test_vertices_sharing_a_nearest_proxy_vertex_or_beyond_the_reach_still_get_roots():
    """A leaf cluster: several vertices no voxel points at share the proxy vertex nearest
    them, and each takes one of its nearest free ones; a card's corner the proxy's thin
    shell stops short of, farther than the reach (2.5 voxels) but within
    :data:`~triflow.options.UNNAMED_REACH` (4), still gets one; one beyond it gets none (a
    flat 10×10-voxel proxy whose every vertex points at one corner)."""
    from triflow.extraction.watershed import watershed
    from triflow.options import EXACT_REACH, UNNAMED_REACH
    g = np.arange(10.0)
    Vp = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    q = (np.arange(9)[:, None] * 10 + np.arange(9)).reshape(-1)
    Fp = np.concatenate([np.stack([q, q + 10, q + 11], 1), np.stack([q, q + 11, q + 1], 1)])
    ids = np.zeros(len(Vp), np.int64)
    X = np.zeros_like(Vp)
    cluster = [[5, 5, 0.2], [5.1, 5, 1.4], [5, 5.1, 2.4]]      # stacked cards: all nearest (5, 5, 0)
    points = np.array([[0, 0, 0]] + cluster + [[9, 9, 3.5], [9, 0, UNNAMED_REACH + 0.5]], float)
    r = watershed(Vp, Fp, X, 0.5, ids, EXACT_REACH, True, points)
    assert sorted(set(r.ids.tolist())) == [0, 1, 2, 3, 4]       # not 5: beyond the farthest reach
    for k in (1, 2, 3, 4):
        assert np.allclose(r.target[r.ids.tolist().index(k)], points[k])
        assert np.linalg.norm(Vp[r.root[r.ids.tolist().index(k)]] - points[k]) <= UNNAMED_REACH


def test_a_leaf_cluster_with_more_vertices_than_its_proxy_still_gets_a_root_each():
    """Twelve cards' corners stacked over a 3×3-vertex proxy patch (9 vertices, fewer than the
    corners, all pointing at one vertex far off): the watershed alone roots at most 9 of them;
    with :func:`~triflow.extraction.watershed.split_for_points` first, each gets a root on a
    proxy vertex of its own, the proxy's surface stays where it was (the new vertices on its
    faces), no face comes out degenerate and every edge still joins at most two faces."""
    import igl
    from triflow.extraction.watershed import split_for_points, watershed
    from triflow.options import EXACT_REACH
    g = np.arange(3.0)
    Vp = np.stack(np.meshgrid(g, g, [0.0], indexing="ij"), -1).reshape(-1, 3)
    q = np.array([0, 1, 3, 4])
    Fp = np.concatenate([np.stack([q, q + 3, q + 4], 1), np.stack([q, q + 4, q + 1], 1)])
    xy = np.stack(np.meshgrid([0.2, 0.75, 1.3, 1.85], [0.3, 0.85, 1.4], indexing="ij"), -1).reshape(-1, 2)
    cluster = np.column_stack([xy, 0.2 + 0.4 * (np.arange(12) % 3)])   # 0.55 apart: more than τ
    points = np.vstack([[[40.0, 40.0, 0.0]], cluster])
    ids, X = np.zeros(len(Vp), np.int64), np.tile(points[0], (len(Vp), 1))
    alone = watershed(Vp, Fp, X, 0.5, ids, EXACT_REACH, True, points)
    assert len(set(alone.ids.tolist()) - {0}) <= len(Vp) < 12
    V2, F2, X2, ids2, added = split_for_points(Vp, Fp, X, ids, points, 0.5, EXACT_REACH)
    assert added > 0 and np.array_equal(V2[:len(Vp)], Vp) and len(V2) == len(Vp) + added
    r = watershed(V2, F2, X2, 0.5, ids2, EXACT_REACH, True, points)
    assert set(range(1, 13)) <= set(r.ids.tolist())
    d2 = igl.point_mesh_squared_distance(V2, Vp, Fp)[0]
    assert d2.max() < 1e-12                                       # on the proxy's own faces
    area = np.linalg.norm(np.cross(V2[F2[:, 1]] - V2[F2[:, 0]], V2[F2[:, 2]] - V2[F2[:, 0]]), axis=1)
    assert len(F2) == len(Fp) + 2 * added and area.min() > 1e-6 and np.isclose(area.sum(), 8.0)
    e = np.sort(np.concatenate([F2[:, [0, 1]], F2[:, [1, 2]], F2[:, [2, 0]]]), axis=1)
    assert np.unique(e, axis=0, return_counts=True)[1].max() <= 2


def _tetrahedron_on_plane():
    """A settle's inputs: a tetrahedron ``V, F`` whose four vertices' quadrics ``Q`` are the
    plane z = 0 with area ``A`` 1 each."""
    V = np.array([[0.0, 0, 0], [10, 0, 0], [0, 10, 0], [0, 0, 10]])
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    Q = np.zeros((4, 10))
    Q[:, 7] = 1.0
    return V, F, Q, np.ones(4)


def test_settle_places_a_crowded_regions_nearest_vertex():
    """A region that kept two vertices (a thin tube's, which one vertex would pinch): the
    one nearer the target settles on it, the other stays; without ``crowded`` neither."""
    from triflow.extraction.qem import settle_vertices
    V, F, Q, A = _tetrahedron_on_plane()
    label, root = np.array([0, 0, 2, 3]), np.array([True, True, False, False])
    target = np.array([[2.0, 3.0, 0.0], [0, 0, 0], [0, 10, 0], [0, 0, 10]])
    plain, _, moved = settle_vertices(V, F, Q, A, label, target, root, 100.0)
    assert not moved.any()
    out, _, moved = settle_vertices(V, F, Q, A, label, target, root, 100.0, own=np.full(4, 2.0), crowded=True)
    assert moved.tolist() == [True, False, False, False] and np.allclose(out[0], target[0], atol=0.01)
    assert np.array_equal(out[1:], V[1:])
    # the cap merged another region's area into it: it stands for more than its target
    assert not settle_vertices(V, F, Q, A * 2, label, target, root, 100.0, own=np.full(4, 2.0), crowded=True)[2].any()


def test_settle_places_a_region_whose_roots_a_relaxed_collapse_took():
    """A relaxed collapse can merge a region's only root into its neighbour; the vertex the
    region kept still stands for its target and settles on it with ``rootless`` (as the
    pipeline asks without a cap), not without."""
    from triflow.extraction.pipeline import uncapped_settle
    from triflow.extraction.qem import settle_vertices
    assert uncapped_settle(None)["settle_rootless"] and "settle_rootless" not in uncapped_settle(100)
    V, F, Q, A = _tetrahedron_on_plane()
    label = np.array([0, 1, 1, 2])       # regions 0 (one vertex) and 1 (two) lost their roots
    root = np.array([False, False, False, True])
    target = np.array([[2.0, 3.0, 0.0], [0, 9, 0], [0, 0, 10]])
    moved = settle_vertices(V, F, Q, A, label, target, root, 100.0, own=np.array([1.0, 2, 1]), crowded=True)[2]
    assert moved.tolist() == [False, False, False, True]
    out, _, moved = settle_vertices(V, F, Q, A, label, target, root, 100.0, own=np.array([1.0, 2, 1]),
                                    crowded=True, rootless=True)
    assert moved.tolist() == [True, False, True, True]
    assert np.allclose(out[0], target[0], atol=0.01) and np.allclose(out[2], target[1], atol=0.1)
    assert np.array_equal(out[1], V[1])


def test_a_settle_move_over_an_edge_of_its_ring_is_made_with_a_flip():
    """A fan whose vertex 4 must go past the edge 0–1 of its ring (the proxy's ring is not the
    artist's): the move alone turns a face over and is undone; with flips, the edge 0–1 is
    flipped into 4–3 and the vertex reaches its target, every face still facing up. Folded
    along 0–1 (a ridge, its two faces at 90°), the flip would cut the ridge off and is refused
    at a cosine of 0.9: the vertex goes part way instead."""
    from triflow.extraction.qem import settle_vertices
    V = np.array([[0.0, 0, 0], [2, 0, 0], [1, 2, 0], [1, -2, 0], [1, 0.4, 0]])
    F = np.array([[0, 1, 4], [1, 2, 4], [2, 0, 4], [0, 3, 1]])
    Q = np.zeros((5, 10))
    Q[:, 7] = 1.0                                        # the plane z = 0
    A = np.ones(5)
    label, root = np.arange(5), np.array([False, False, False, False, True])
    target = V.copy()
    target[4] = [1.0, -1.0, 0.0]
    held, F1, moved = settle_vertices(V, F, Q, A, label, target, root, 100.0)
    assert not moved.any() and np.array_equal(held, V) and np.array_equal(F1, F)
    out, F2, moved = settle_vertices(V, F, Q, A, label, target, root, 100.0, flips=0.9)
    assert moved.tolist() == [False] * 4 + [True] and np.allclose(out[4], target[4], atol=0.02)
    assert sorted(map(sorted, F2.tolist())) == [[0, 2, 4], [0, 3, 4], [1, 2, 4], [1, 3, 4]]
    n = np.cross(out[F2[:, 1]] - out[F2[:, 0]], out[F2[:, 2]] - out[F2[:, 0]])
    assert (n[:, 2] > 0).all()
    ridge = V.copy()
    ridge[3] = [1.0, 0.0, -2.0]                          # the face 0-3-1 folded down by 90°
    target[4] = [1.0, -0.5, 0.0]
    part, F3, moved = settle_vertices(ridge, F, Q, A, label, target, root, 100.0, flips=0.9)
    assert not moved.any() and np.array_equal(F3, F)
    # ... so the vertex goes part way, short of the ridge, not settled (the fit may move it on)
    assert 0.05 <= part[4, 1] < 0.4 and np.allclose(part[[0, 1, 2, 3]], ridge[[0, 1, 2, 3]])
    n = np.cross(part[F[:3, 1]] - part[F[:3, 0]], part[F[:3, 2]] - part[F[:3, 0]])
    assert (n[:, 2] > 0).all()
    assert settle_vertices(ridge, F, Q, A, label, target, root, 100.0, flips=-1.0)[2][4]
    # 15 times as large, the move is 21 voxels: a vertex dragged with its ring, not moved
    big, far = 15 * V, 15 * target
    far[4] = [15.0, -15.0, 0.0]
    out, _, moved = settle_vertices(big, F, Q, A, label, far, root, 100.0, flips=0.9)
    assert not moved.any() and np.array_equal(out, big)


def _shuffled_sphere(seed=0):
    """A 320-face icosphere (radius 20 voxels) with a third of its edges swapped off the
    sphere's own triangulation (the swap that keeps both triangles facing out)."""
    from triflow.extraction.swaps import _pairs
    m = trimesh.creation.icosphere(subdivisions=2, radius=20.0)
    V, F = np.asarray(m.vertices), np.array(m.faces, np.int64)
    rng = np.random.default_rng(seed)
    used = np.zeros(len(F), bool)
    pairs, fresh, _ = _pairs(F, len(V))
    for f, g, a, b, c, d in rng.permutation(pairs[fresh]):
        if not (used[f] or used[g]) and rng.random() < 0.7:
            F[f], F[g] = (c, a, d), (d, b, c)
            used[f] = used[g] = True
    return V, F


def test_swaps_give_a_sphere_its_triangulation_back():
    """The sphere's own faces from a shuffled triangulation of its vertices: every swap the
    shuffle made is undone (the fine sphere is the surface), the mesh stays closed, wound
    one way and of genus 0, and nearer the surface."""
    from triflow.extraction.swaps import swap_edges
    V, F = _shuffled_sphere()
    fine = trimesh.creation.icosphere(subdivisions=5, radius=20.0)
    surface = fit.Surface(fine.vertices, fine.faces)
    own = np.sort(trimesh.creation.icosphere(subdivisions=2, radius=20.0).faces, axis=1)
    key = lambda F: set(map(tuple, np.sort(F, axis=1).tolist()))    # noqa: E731
    assert len(key(F) - key(own)) > 40
    G = swap_edges(V, F, surface)
    assert key(G) == key(own)
    t = trimesh.Trimesh(V, G, process=False)
    assert t.is_watertight and t.is_winding_consistent and t.euler_number == 2
    assert chamfer_hausdorff(V, G, fine.vertices, fine.faces)[0] < chamfer_hausdorff(V, F, fine.vertices, fine.faces)[0]


def test_swaps_keep_the_edges_they_are_told_to():
    from triflow.extraction.swaps import swap_edges
    V, F = _shuffled_sphere()
    fine = trimesh.creation.icosphere(subdivisions=5, radius=20.0)
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    free = swap_edges(V, F, fit.Surface(fine.vertices, fine.faces))
    gone = {tuple(e) for e in E.tolist()} - {tuple(e) for e in np.sort(np.concatenate(
        [free[:, [0, 1]], free[:, [1, 2]], free[:, [2, 0]]]), axis=1).tolist()}
    keep = np.array(sorted(gone)[:10])
    held = swap_edges(V, F, fit.Surface(fine.vertices, fine.faces), keep=keep)
    H = {tuple(e) for e in np.sort(np.concatenate([held[:, [0, 1]], held[:, [1, 2]], held[:, [2, 0]]]), axis=1).tolist()}
    assert all(tuple(e) in H for e in keep.tolist())
    assert (held != F).any()


def test_a_flat_pair_is_not_swapped():
    """On a plane both splits are the same surface: no swap, however thin a triangle."""
    from triflow.extraction.swaps import swap_edges
    V = np.array([[0, 0, 0], [10, 0, 0], [10, 1, 0], [0, 1, 0.]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    plane = fit.Surface(np.array([[-5, -5, 0], [15, -5, 0], [15, 5, 0], [-5, 5, 0.]]), np.array([[0, 1, 2], [0, 2, 3]]))
    assert (swap_edges(V, F, plane) == F).all()


def test_the_refit_after_the_swaps_leaves_the_settled_vertices_where_they_are():
    """A shuffled sphere fitted to an ellipsoid, a third of its vertices held (an exact
    field's settled ones, anchor 3): the swaps' refit moves them under 0.01 voxel from where
    the first fit held them; held only as hard as in the first fit, up to 0.16 (the judged
    recovery's *lost at fit*, issue 22)."""
    from triflow.extraction.pipeline import fit_and_swap
    V, F = _shuffled_sphere()
    fine = trimesh.creation.icosphere(subdivisions=5, radius=20.0)
    surface = fit.Surface(fine.vertices * [1.0, 1.0, 1.15], fine.faces)
    held = np.arange(0, len(V), 3)
    first = fit.fit_surface(V, F, surface, anchor=held, w_anchor=3.0).V[held]
    moved = {}
    for hold in (None, 1.0):
        kw = {} if hold is None else {"refit_hold": hold}
        W, G = fit_and_swap(V, F, surface, anchor=held, w_anchor=3.0, **kw)
        assert (G != F).any()
        moved[hold] = np.linalg.norm(W[held] - first, axis=1).max()
    assert moved[None] < 0.01 < 0.1 < moved[1.0]


def test_retopo_swaps_bring_a_torus_nearer():
    """The draft set at 64³, 300 faces of a fine torus: the fit's swaps (the default) give a
    result nearer the input than the same extraction without them (measured 0.00288
    against 0.00330 two-sided mean, box units), and change faces."""
    import meshes
    from triflow.model.generate import load_models
    from triflow.options import RetopoOptions
    from triflow.retopo import retopo
    V, F = (np.asarray(a) for a in meshes.torus(major_sections=96, minor_sections=48))
    models, reuse = load_models("draft", "cpu"), {}
    o = RetopoOptions.budget(300, resolution=64, weights="draft")
    off = retopo(V, F, o.replace(swaps=False), models=models, reuse=reuse)
    on = retopo(V, F, o, models=models, reuse=reuse)
    assert len(on.F) == len(off.F) == 300
    assert chamfer_hausdorff(on.V, on.F, V, F)[0] < 0.95 * chamfer_hausdorff(off.V, off.F, V, F)[0]
    t = trimesh.Trimesh(on.V, on.F, process=False)
    assert t.is_watertight and t.is_winding_consistent


def _quad_cylinder(around=16, rows=6, radius=20.0, height=60.0):
    """An open cylinder of planar quads (voxel units), each split along one diagonal."""
    t = np.linspace(0, 2 * np.pi, around, endpoint=False)
    z = np.linspace(0, height, rows + 1)
    V = np.array([[radius * np.cos(a), radius * np.sin(a), h] for h in z for a in t])
    F = []
    for r in range(rows):
        for i in range(around):
            a, b = r * around + i, r * around + (i + 1) % around
            c, d = b + around, a + around
            F += [(a, b, c), (a, c, d)]
    return V, np.array(F, np.int64)


def test_pair_swaps_give_a_quad_cylinder_its_quads_back():
    """The quads' sides swapped away (as a nearest-vertex field loses an edge across an obtuse
    corner): the swaps for quads restore every quad, and leave a mesh whose triangles all
    pair as it is."""
    from triflow.extraction.metrics import quad_ratio
    from triflow.extraction.swaps import _pairs, pair_swaps
    V, F = _quad_cylinder()
    surface = fit.Surface(V, F)
    assert np.array_equal(pair_swaps(V, F, surface), F)
    rng = np.random.default_rng(0)
    G, used = F.copy(), np.zeros(len(F), bool)
    pairs, fresh, _ = _pairs(F, len(V))
    for f, g, a, b, c, d in rng.permutation(pairs[fresh]):
        if f // 2 != g // 2 and not (used[f] or used[g]) and rng.random() < 0.5:   # a side, not a diagonal
            G[f], G[g] = (c, a, d), (d, b, c)
            used[f] = used[g] = True
    assert quad_ratio(V, G) < 0.6 * quad_ratio(V, F)
    H = pair_swaps(V, G, surface)
    assert quad_ratio(V, H) == pytest.approx(quad_ratio(V, F))
    t = trimesh.Trimesh(V, H, process=False)
    assert t.is_winding_consistent and len(t.faces) == len(F)


def test_an_exact_field_under_its_own_count_gives_the_mesh_back(monkeypatch):
    """The exact field of a 12-sided cylinder at 64³, budget mode at its own 48 faces: the
    cylinder comes back, its quads whole (measured Chamfer 0.00001, quad ratio 1.00), under
    the exact options' tolerance (1 voxel of the field's grid) and the networks' 0.5 alike.
    Under 0.5 the tolerance refuses collapses into the field's own vertices and the cap
    takes them back elsewhere (0.00011, 0.85): there it is the candidate extracted without
    the tolerance (``retopo._untolerant``) that is kept."""
    import triflow.retopo as retopo_module
    from triflow.evaluation.evaluate import exact_field, mesh_metrics
    from triflow.model.generate import load_models
    from triflow.options import EXACT_TOLERANCE, TOLERANCE, RetopoOptions
    m = trimesh.creation.cylinder(1.0, 2.0, sections=12)
    V, F = np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)
    Vd, Fd = densify(V, F, 64)
    nvf, models = exact_field(V, F, 64, (Vd, Fd)), load_models("draft", "cpu")
    o = RetopoOptions(faces=48, resolution=64, seed=0).as_budget().exact()
    assert o.tolerance == EXACT_TOLERANCE and EXACT_TOLERANCE > TOLERANCE

    def extracted(tolerance):
        r = retopo_module.retopo(Vd, Fd, o.replace(tolerance=tolerance), models=models, nvf=nvf)
        return mesh_metrics(r.V, r.F, V, F, 48)
    for tolerance in (EXACT_TOLERANCE, TOLERANCE):
        got = extracted(tolerance)
        assert got["faces"] == 48 and got["manifold"] and got["quad_ratio"] == 1.0
        assert got["chamfer"] < 3e-5
    monkeypatch.setattr(retopo_module, "_untolerant", lambda *args: None)
    alone, tight = extracted(EXACT_TOLERANCE), extracted(TOLERANCE)
    assert alone["quad_ratio"] == 1.0 and alone["chamfer"] < 3e-5
    assert tight["quad_ratio"] < 0.95 and tight["chamfer"] > 2 * alone["chamfer"]


def test_a_surfaces_distance_is_the_chamfer_of_the_metrics_in_its_own_units():
    """``Surface.distance`` (the budget's choice among candidates) measures what
    ``chamfer_hausdorff`` does, unnormalised: a sphere of radius 10 against an icosphere
    of it, and a copy moved 0.5 along x, agree within sampling (5 %), and the mesh itself
    is at 0."""
    ref = trimesh.creation.icosphere(4, 10.0)
    s = fit.Surface(ref.vertices, ref.faces)
    assert s.distance(ref.vertices, ref.faces) < 1e-9
    for mesh in (trimesh.creation.icosphere(1, 10.0), trimesh.creation.icosphere(4, 10.0)):
        mesh.vertices[:, 0] += 0.5
        got = s.distance(mesh.vertices, mesh.faces)
        want = 20.0 * chamfer_hausdorff(mesh.vertices, mesh.faces, ref.vertices, ref.faces)[0]
        assert abs(got - want) < 0.05 * want and got > 0.1
