"""Each extraction stage on its own, on tiny meshes built here (resolutions as stated)."""

import doctest

import igl
import numpy as np
import pytest
import trimesh

import meshes
from triflow import options
from triflow.options import ExtractOptions, TransferOptions
from triflow.extraction import (cleanup, creases, field, fit, heap, meshin, metrics, nvf, pipeline, proxy, qem, quads,
                                sdf, swaps, symmetry, uvs, watershed)
from triflow.extraction.field import NVFGrid, smooth_targets, transfer_to_proxy
from triflow.errors import TriflowError
from triflow.extraction.meshin import Frame
from triflow.extraction.nvf import mesh_nvf
from triflow.extraction.proxy import proxy_mesh
from triflow.extraction.qem import constrained_qem
from triflow.extraction.sdf import voxel_sdf
from triflow.extraction.watershed import watershed as run_watershed


@pytest.mark.parametrize("mod", [meshin, nvf, sdf, proxy, field, watershed, qem, cleanup,
                                 fit, pipeline, metrics, heap, options, quads, symmetry, uvs, creases, swaps])
def test_docstring_examples(mod):
    """Each stage's docstring example runs as written; a module without one fails."""
    res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
    assert res.attempted > 0, f"{mod.__name__} has no docstring example"
    assert res.failed == 0


def test_sdf_matches_libigl_and_is_exact_on_a_sphere():
    m = trimesh.creation.icosphere(subdivisions=5)
    s = voxel_sdf(m.vertices, m.faces, 64)
    P = s.centres()
    Vv = s.frame.to_voxel(m.vertices)
    d_igl = igl.signed_distance(P, Vv, m.faces.astype(np.int64),
                                sign_type=igl.SIGNED_DISTANCE_TYPE_WINDING_NUMBER)[0]
    assert np.all(np.sign(d_igl) == np.sign(s.values))
    assert np.max(np.abs(np.abs(d_igl) - np.abs(s.values))) < 1e-3
    assert np.all(np.abs(s.values) <= s.half_width + 1e-6)
    # complete band: every voxel centre within the half-width is present
    R = 64
    g = np.stack(np.meshgrid(*[np.arange(R)] * 3, indexing="ij"), -1).reshape(-1, 3)
    dd = np.sqrt(igl.point_mesh_squared_distance(g + 0.5, Vv, m.faces.astype(np.int64))[0])
    assert np.count_nonzero(dd <= s.half_width) == len(s.coords)


def test_sdf_band_half_width_follows_the_paper():
    assert meshin.band_half_width(256) == 2.0
    assert meshin.band_half_width(512) == 4.0
    assert meshin.band_half_width(128) > np.sqrt(3)  # floor: MC needs full cells


def test_sdf_sign_from_winding_numbers_on_non_manifold_self_intersecting_input():
    # two overlapping cubes merged as one soup plus a cube sharing an edge: non-manifold
    a = trimesh.creation.box()
    b = trimesh.creation.box().apply_translation([0.5, 0.5, 0.0])
    c = trimesh.creation.box().apply_translation([-1.0, -1.0, 0.0])
    d = trimesh.creation.box().apply_translation([2.0, 0.0, 0.0])
    d = trimesh.Trimesh(d.vertices, d.faces[:, ::-1], process=False)  # wound inside-out
    m = trimesh.util.concatenate([a, b, c, d])
    s = voxel_sdf(m.vertices, m.faces, 64)
    Vv = s.frame.to_voxel(m.vertices)
    w = igl.winding_number(Vv, m.faces.astype(np.int64), s.centres())
    assert np.array_equal(s.values < 0, np.abs(w) > 0.5)
    assert (w < -0.5).any()          # the inside-out cube is solid too
    assert s.thickened == 0


def test_open_sheet_is_thickened_and_reported():
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    s = voxel_sdf(V, F, 64)
    assert s.thickened == 1
    Vp, Fp = proxy_mesh(s)
    assert metrics.edge_stats(Fp)["boundary_edge_ratio"] == 0
    tm = trimesh.Trimesh(Vp, Fp, process=False)
    assert tm.is_watertight and tm.volume > 0
    # a shell about 2 voxels thick around the sheet
    assert 1.5 < np.ptp(Vp[:, 2]) < 3.5


def test_nvf_ties_go_to_the_lowest_vertex_index():
    V = np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0.0]])
    # the edge midpoint (1,0): weights 0.5/0.5 between vertices 0 and 1
    t, i = mesh_nvf(V, np.array([[2, 1, 0]]), np.array([[1.0, 0.0, 1.0]]))
    assert i.tolist() == [0]


def test_nvf_is_exact_against_brute_force():
    V, F = meshes.torus()
    rng = np.random.default_rng(3)
    P = rng.uniform(V.min(0), V.max(0), size=(300, 3))
    t, idx = mesh_nvf(V, F, P)
    # brute force: closest point over all triangles, then barycentric argmax
    for p, ti in zip(P[:60], idx[:60]):
        d, tri, C = igl.point_mesh_squared_distance(p[None], V, F)
        lam = nvf.barycentric(C, V[F[tri, 0]], V[F[tri, 1]], V[F[tri, 2]])[0]
        assert ti == F[tri[0]][np.argmax(lam)] or np.isclose(np.sort(lam)[-1], np.sort(lam)[-2])


@pytest.mark.parametrize("shape", ["torus", "two_shells", "l_bracket"])
def test_proxy_is_closed_manifold_and_outward(shape):
    V, F = getattr(meshes, shape)()
    s = voxel_sdf(V, F, 96)
    Vp, Fp = proxy_mesh(s)
    e = metrics.edge_stats(Fp)
    assert e["nonmanifold_edge_ratio"] == 0 and e["boundary_edge_ratio"] == 0
    assert metrics.nonmanifold_vertices(Fp) == 0
    assert metrics.winding_consistency(Fp) == 1.0
    assert metrics.components(Fp) == metrics.components(F)
    assert trimesh.Trimesh(Vp, Fp, process=False).volume > 0
    # vertices sit on the surface to within a fraction of a voxel
    Vv = s.frame.to_voxel(V)
    d = np.sqrt(igl.point_mesh_squared_distance(Vp, Vv, F)[0])
    assert np.percentile(d, 99) < 0.35


def test_bilateral_filter_denoises_and_never_blends_distinct_targets():
    V, F = meshes.beveled_cube()
    fr = Frame.fit(V, 96)
    s = voxel_sdf(V, F, frame=fr)
    tg, vid = mesh_nvf(fr.to_voxel(V), F, s.centres())
    rng = np.random.default_rng(0)
    noisy = tg + rng.normal(scale=0.15, size=tg.shape)
    grid = NVFGrid(s.coords, noisy, fr, vid)
    sm = smooth_targets(grid)
    err0 = np.linalg.norm(noisy - tg, axis=1).mean()
    err1 = np.linalg.norm(sm.targets - tg, axis=1).mean()
    assert err1 < 0.6 * err0
    assert np.array_equal(grid.targets, noisy)  # input grid untouched
    exact = smooth_targets(NVFGrid(s.coords, tg, fr, vid))
    assert np.max(np.abs(exact.targets - tg)) < 1e-9


def test_transfer_across_resolutions():
    # the field on a 64³ grid, the proxy at 128³: targets are positions, so it works
    V, F = meshes.beveled_cube()
    coarse = Frame.fit(V, 64)
    s64 = voxel_sdf(V, F, frame=coarse)
    tg, vid = mesh_nvf(coarse.to_voxel(V), F, s64.centres())
    s128 = voxel_sdf(V, F, 128)
    ex = pipeline.extract(s128, NVFGrid(s64.coords, tg, coarse, vid))
    assert len(ex.V) == len(V) and len(ex.F) == len(F)
    assert sorted(ex.region_ids.tolist()) == list(range(len(V)))


def test_watershed_gives_rootless_shells_a_root_of_their_own():
    V, F = meshes.two_shells()
    fr = Frame.fit(V, 64)
    s = voxel_sdf(V, F, frame=fr)
    Vp, Fp = proxy_mesh(s)
    # field of the first shell only: every proxy vertex points at the first cube
    first = len(meshes.beveled_cube()[0])
    tg, vid = mesh_nvf(fr.to_voxel(V[:first]), F[F.max(1) < first], fr.to_voxel(fr.to_world(Vp)))
    reg = run_watershed(Vp, Fp, tg, 0.5, vid)
    assert (reg.label >= 0).all()
    assert reg.unreached == 1
    second = Vp[:, 0] > np.median(Vp[:, 0])
    seeded = np.flatnonzero(reg.ids == reg.ids[reg.label[second]][0])
    assert len(np.unique(reg.label[second])) == 1 and len(seeded) >= 1


def test_qem_cap_does_not_stall_and_reports_what_it_reached():
    import fast_simplification
    V, F = meshes.torus()
    s = voxel_sdf(V, F, 128)
    Vp, Fp = proxy_mesh(s)
    # every proxy vertex its own region: the constrained phase can do (almost)
    # nothing, so the cap phase has to make the whole reduction
    lab = np.arange(len(Vp), dtype=np.int64)
    tgt = Vp.copy()
    cap = max(200, len(Fp) // 200)
    Vq, Fq, _, rep = constrained_qem(Vp, Fp, lab, tgt, np.zeros(len(Vp), bool), max_faces=cap)
    assert rep.faces_after_regions > cap
    assert rep.reached == "cap" and rep.faces <= cap and len(Fq) == rep.faces
    assert metrics.edge_stats(Fq)["nonmanifold_edge_ratio"] == 0
    assert metrics.winding_consistency(Fq) == 1.0
    # a genus-1 surface cannot go below its topological floor: asked for 4 faces it stops
    Vq, Fq, _, rep = constrained_qem(Vp, Fp, lab, tgt, np.zeros(len(Vp), bool), max_faces=4)
    assert rep.reached == "floor" and rep.faces > 4
    assert len(Vq) - (len(Fq) * 3 // 2) + len(Fq) == 0  # Euler characteristic of a torus
    # one region for everything: the field alone gets below the cap
    one = np.zeros(len(Vp), np.int64)
    _, _, _, rep = constrained_qem(Vp, Fp, one, Vp[:1], np.zeros(len(Vp), bool), max_faces=cap)
    assert rep.reached == "field" and rep.faces_after_regions <= cap
    # the peer on the same proxy for comparison (not a bound on it)
    Vf, Ff = fast_simplification.simplify(Vp.astype(np.float32), Fp, 1 - cap / len(Fp))
    assert len(Ff) > 0


def _cylinder_box_regions():
    """A cylinder at 96³, its proxy, and regions from the exact field of its box cage."""
    V, F = meshes.capped_cylinder()
    s = voxel_sdf(V, F, 96)
    Vp, Fp = proxy_mesh(s)
    cV, cF = meshes.box_cage()
    tgt = s.frame.to_voxel(cV)
    _, lab = mesh_nvf(tgt, cF, Vp)
    return V, F, s, Vp, Fp, tgt, lab, np.zeros(len(Vp), bool)


def test_qem_min_faces_spends_a_budget_the_field_does_not_fill():
    # a cylinder's exact field from its 8-vertex box cage: ~12 faces by the regions alone;
    # asked for at least 120 the region phase stops there, keeping several vertices per
    # region where merging them costs most (at 96³)
    V, F, s, Vp, Fp, tgt, lab, root = _cylinder_box_regions()
    V0, F0, _, rep0 = constrained_qem(Vp, Fp, lab, tgt, root)
    Vq, Fq, lq, rep = constrained_qem(Vp, Fp, lab, tgt, root, min_faces=120)
    assert rep0.reached == "field" and len(F0) <= 16
    assert rep.reached == "min_faces" and 118 <= len(Fq) <= 120 and rep.faces == len(Fq)
    assert metrics.edge_stats(Fq)["nonmanifold_edge_ratio"] == 0
    assert metrics.winding_consistency(Fq) == 1.0
    assert set(lq) == set(lab)                              # no region merged away
    Vv = s.frame.to_voxel(V)
    c0 = metrics.chamfer_hausdorff(V0, F0, Vv, F)[0]
    c120 = metrics.chamfer_hausdorff(Vq, Fq, Vv, F)[0]
    assert c120 < 0.05 * c0                                 # measured: 0.0006 vs 0.037
    with pytest.raises(TriflowError, match=r"min_faces must be an integer >= 0, got -1"):
        pipeline.extract(s, NVFGrid(s.coords, s.centres(), s.frame), ExtractOptions(min_faces=-1))
    with pytest.raises(TriflowError, match=r"max_error must be a number > 0 \(voxels²\), got nan"):
        pipeline.extract(s, NVFGrid(s.coords, s.centres(), s.frame), ExtractOptions(max_error=float("nan")))
    with pytest.raises(TriflowError, match="without a field the extraction needs max_faces"):
        pipeline.extract(s, None)


def test_qem_max_error_keeps_vertices_where_one_cannot_stand_for_its_region():
    # the same cylinder and box-cage field: every region's one vertex stands 4.4 voxels
    # (RMS) from the proxy; with max_error the regions keep vertices until each merge
    # stays within it (at 96³; measured RMS 0.62 and 0.10 voxels)
    V, F, s, Vp, Fp, tgt, lab, root = _cylinder_box_regions()
    faces = []
    for e in (np.inf, 4.0, 0.25):
        Vq, Fq, lq, _ = constrained_qem(Vp, Fp, lab, tgt, root, max_error=e)
        rms = np.sqrt(igl.point_mesh_squared_distance(Vp, Vq, Fq)[0].mean())
        assert rms < (0.5 * np.sqrt(e) if np.isfinite(e) else np.inf) and rms > 0.05
        assert metrics.edge_stats(Fq)["nonmanifold_edge_ratio"] == 0
        assert metrics.winding_consistency(Fq) == 1.0 and set(lq) == set(lab)
        faces.append(len(Fq))
    assert faces[0] <= 16 < faces[1] < faces[2]


def test_the_caps_finishing_passes_go_below_the_facing_tests_floor():
    # at 128³ the lattice's cap phase stops at 1,540 faces, every collapse left refused by
    # the facing test (3,012 refusals), far above its genus-121 floor; finishing passes that
    # refuse only faces turned more than 120° go on to 1,350 (measured), still a manifold,
    # consistently wound genus-121 surface; at the strict test's own cosine they add nothing
    V, F = meshes.lattice()
    Vp, Fp = proxy_mesh(voxel_sdf(V, F, 128))
    lab, root = np.arange(len(Vp), dtype=np.int64), np.zeros(len(Vp), bool)
    reps = {}
    for cf in (None, 0.0, -0.5):
        Vq, Fq, _, reps[cf] = constrained_qem(Vp, Fp, lab, Vp.copy(), root, max_faces=100, cap_finish=cf)
        assert reps[cf].reached == "floor" and len(Fq) == reps[cf].faces
        assert metrics.edge_stats(Fq)["nonmanifold_edge_ratio"] == 0
        assert metrics.winding_consistency(Fq) == 1.0
        assert len(Vq) - len(Fq) * 3 // 2 + len(Fq) == 2 - 2 * 121     # Euler characteristic
    assert reps[None].rejected["fold"] > 0 and reps[0.0].faces == reps[None].faces
    assert reps[-0.5].faces < 0.9 * reps[None].faces


def test_qem_never_merges_regions_without_a_cap():
    V, F = meshes.l_bracket()
    r = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=96))
    assert len(r.F) == len(F)
    capped = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=96, max_faces=12))
    assert capped.extraction.qem.reached in ("cap", "floor")
    assert len(capped.F) <= max(12, capped.extraction.qem.faces)
    assert metrics.edge_stats(capped.F)["nonmanifold_edge_ratio"] == 0


def test_cleanup_removes_duplicates_and_orients_outward():
    V, F = meshes.tetrahedron()
    V2 = np.vstack([V, [[9, 9, 9]]])                 # an unreferenced vertex
    F2 = np.vstack([F[:, ::-1], [[0, 1, 1]], F[:1, ::-1]])  # inward + degenerate + duplicate
    Vc, Fc, src = cleanup.clean_mesh(V2, F2)
    assert len(Vc) == 4 and len(Fc) == 4
    assert trimesh.Trimesh(Vc, Fc, process=False).volume > 0


def test_proxy_stays_manifold_where_values_sit_next_to_grid_points():
    # found by the property test: band values a hair from zero put marching-cubes
    # vertices next to grid points; welding them by rounding tore the proxy
    V = np.array([[0, 0, 0], [0, 0.33156788, -0.9140625], [0.625, 0.24687885, -0.84665191],
                  [0, -1, 0], [0, 0, 0], [0, 0, 0], [-1, 0, 0]])
    F = np.array([[0, 1, 3], [0, 1, 6], [2, 1, 0]])
    Vp, Fp = proxy_mesh(voxel_sdf(V, F, 64))
    e = metrics.edge_stats(Fp)
    assert e["nonmanifold_edge_ratio"] == 0 and e["boundary_edge_ratio"] == 0
    assert metrics.nonmanifold_vertices(Fp) == 0


def test_qem_report_counts_what_it_did():
    V, F = meshes.beveled_cube()
    r = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=64))
    rep = r.extraction.qem
    assert rep.reached == "field" and rep.cap is None
    assert rep.faces == len(r.F) == rep.faces_after_regions
    assert rep.collapses > 0 and rep.passes[0] >= 1 and rep.passes[1] == 0
    assert set(rep.rejected) == {"link", "tetrahedron", "fold", "stale"}


def test_thin_parts_are_counted_at_64():
    import trimesh
    from triflow.extraction.sdf import thin_voxels
    thin = trimesh.creation.box(extents=(1.0, 1.0, 0.02))       # ~1 voxel at 64³
    thick = trimesh.creation.box(extents=(1.0, 1.0, 0.3))       # ~17 voxels
    a = voxel_sdf(np.asarray(thin.vertices, float), np.asarray(thin.faces, np.int64), 64)
    b = voxel_sdf(np.asarray(thick.vertices, float), np.asarray(thick.faces, np.int64), 64)
    assert thin_voxels(a) == int(np.count_nonzero(a.values < 0)) > 0
    assert thin_voxels(b) == 0


def _torus_and_cubes(size, count, seed=0):
    """A torus plus ``count`` small beveled cubes of edge ``size`` around it, apart."""
    V, F = meshes.torus()
    rng = np.random.default_rng(seed)
    parts = [(V, F)]
    for k in range(count):
        Vc, Fc = meshes.beveled_cube(size, size / 4)
        a = 2 * np.pi * k / count
        parts.append((Vc + [1.7 * np.cos(a), 1.7 * np.sin(a), rng.uniform(-0.3, 0.3)], Fc))
    off = np.cumsum([0] + [len(v) for v, _ in parts[:-1]])
    return np.vstack([v for v, _ in parts]), np.vstack([f + o for (_, f), o in zip(parts, off)])


def test_specks_below_two_voxels_leave_the_proxy_unless_a_vertex_stands_on_them_at_64():
    V, F = _torus_and_cubes(0.1, 12)             # ≈ 1.7 voxels at 64³: specks
    s = voxel_sdf(V, F, 64)
    Vp, Fp = proxy_mesh(s)
    Vs, Fs, specks = pipeline.proxy_parts(s)
    fp, area = cleanup.parts(Vp, Fp)
    assert specks >= 1 and specks == np.count_nonzero(area < 24.0)
    assert len(cleanup.parts(Vs, Fs)[1]) == len(area) - specks
    assert np.isclose(cleanup.parts(Vs, Fs)[1].max(), area.max())     # the torus stays whole
    assert pipeline.proxy_parts(s, 0)[2] == 0 and len(pipeline.proxy_parts(s, 0)[1]) == len(Fp)
    with pytest.raises(TriflowError, match="min_part must be >= 0 voxels, got -1"):
        pipeline.proxy_parts(s, -1)
    # a speck an exact field's vertex stands on is kept: one cube's vertices keep its speck alone
    one = np.full((len(V), 3), np.nan)
    cube = np.arange(len(meshes.torus()[0]), len(V))[:8]
    one[cube] = s.frame.to_voxel(V[cube])
    kept = pipeline.proxy_parts(s, keep=one)
    assert kept[2] == specks - 1 and len(cleanup.parts(kept[0], kept[1])[1]) == len(area) - specks + 1
    # so topology transfer keeps the guide's small parts
    r = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=64))
    assert r.extraction.specks == 0 and len(cleanup.parts(r.V, r.F)[1]) == 13
    assert metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0
    # ... but not under a face cap, where each would take a closed part's faces from the rest
    capped = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=64, max_faces=len(r.F)))
    assert capped.extraction.specks == specks and len(cleanup.parts(capped.V, capped.F)[1]) == 13 - specks


def test_a_cap_below_the_parts_floor_leaves_out_the_smallest_parts():
    V, F = _torus_and_cubes(0.3, 8)              # ≈ 6 voxels: resolved parts, 4+ faces each
    free = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=64))
    assert free.extraction.dropped_parts == 0 and len(cleanup.parts(free.V, free.F)[1]) == 9
    r = pipeline.transfer_topology(V, F, V, F, TransferOptions(resolution=64, max_faces=40))
    ex = r.extraction
    assert ex.qem.reached == "floor" and ex.qem.faces > 40
    assert len(r.F) <= 40 and ex.dropped_parts >= 1
    fp, area = cleanup.parts(r.V, r.F)
    assert len(area) == 9 - ex.dropped_parts
    assert np.ptp(r.V[:, 0]) > 2.0                                    # the torus is one of them
    assert metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0
    assert len(ex.region_ids) == len(r.V)


def test_qem_never_places_a_vertex_far_from_its_edge():
    # three planes meeting 100 voxels away (two of them 0.06° apart): the exact
    # minimiser is there; the placement falls back to the edge (an endpoint or its midpoint)
    eps = 1e-3
    planes = [((0.0, 0.0, 1.0), 0.0), ((eps, 0.0, 1.0), -100 * eps), ((0.0, 1.0, 0.0), 0.0)]
    q = np.zeros(10)
    for n, d in planes:
        n = np.asarray(n) / np.linalg.norm(n)
        d = d / np.linalg.norm(planes[1][0]) if n[0] else d
        Q, b = np.outer(n, n), d * n
        q += [Q[0, 0], Q[0, 1], Q[0, 2], b[0], Q[1, 1], Q[1, 2], b[1], Q[2, 2], b[2], d * d]
    out = np.zeros(3)
    qem._optimum(q, np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), out)
    assert np.linalg.norm(out - [0.5, 0, 0]) <= 0.5 + 1e-12
    qem._optimum(q, np.array([99.0, 0, 0]), np.array([100.5, 0, 0]), out)    # near it: the exact one
    np.testing.assert_allclose(out, [100.0, 0, 0], atol=1e-6)


def test_fit_moves_an_inscribed_polyhedron_onto_the_sphere():
    # at "64³": a sphere of radius 20 voxels; the coarse mesh's faces cut inside it
    rng = np.random.default_rng(0)
    s = trimesh.creation.icosphere(subdivisions=4, radius=20.0)
    c = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    Vs, Fs = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    V0, F0 = np.asarray(c.vertices) + rng.normal(0, 0.05, (len(c.vertices), 3)), np.asarray(c.faces, np.int64)
    before = metrics.chamfer_hausdorff(V0, F0, Vs, Fs)[0]
    r = fit.fit_surface(V0, F0, fit.Surface(Vs, Fs))
    after = metrics.chamfer_hausdorff(r.V, F0, Vs, Fs)[0]
    assert after < 0.3 * before                      # measured: 0.21×
    # pairs within 20° made flat cost distance on a sphere (measured: 0.42×); asked to keep
    # only the pairs the sphere itself is flat under (within 0.1 voxel), there are none
    flat = fit.fit_surface(V0, F0, fit.Surface(Vs, Fs), w_flat=100.0, flat_tolerance=None)
    assert metrics.chamfer_hausdorff(flat.V, F0, Vs, Fs)[0] > 1.5 * after and len(flat.pairs) > 10
    where_flat = fit.fit_surface(V0, F0, fit.Surface(Vs, Fs), w_flat=100.0, flat_tolerance=0.1)
    assert len(where_flat.pairs) == 0 and np.allclose(where_flat.V, r.V)
    assert r.rounds == 10
    n0, n1 = metrics._face_normals(V0, F0)[0], metrics._face_normals(r.V, F0)[0]
    assert np.einsum("ij,ij->i", n0, n1).min() > 0.9    # nothing folds or turns much


def test_fit_flattens_near_planar_quads_on_a_plane():
    # a 6 × 6 quad grid (72 triangles) 60 voxels wide with ±0.8-voxel bumps, fitted to the
    # plane z = 0: its pairs within 20° become flat, so quad_ratio reaches its maximum
    g = np.linspace(0.0, 60.0, 7)
    X, Y = np.meshgrid(g, g, indexing="ij")
    rng = np.random.default_rng(1)
    V = np.stack([X.ravel(), Y.ravel(), rng.uniform(-0.8, 0.8, X.size)], axis=1)
    idx = np.arange(49).reshape(7, 7)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    F = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    fine = np.linspace(-5.0, 65.0, 71)
    FX, FY = np.meshgrid(fine, fine, indexing="ij")
    Vs = np.stack([FX.ravel(), FY.ravel(), np.zeros(FX.size)], axis=1)
    j = np.arange(71 * 71).reshape(71, 71)
    a, b, c, d = j[:-1, :-1].ravel(), j[1:, :-1].ravel(), j[1:, 1:].ravel(), j[:-1, 1:].ravel()
    Fs = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    q0 = metrics.quad_ratio(V, F)
    r = fit.fit_surface(V, F, fit.Surface(Vs, Fs), w_flat=100.0)    # the plane is flat under every pair
    assert q0 < 0.8         # measured: 0.71
    assert len(r.pairs) >= 30
    assert metrics.quad_ratio(r.V, F) == pytest.approx(1.0)
    assert np.abs(r.V[:, 2]).max() < 0.25 < 0.7 < np.abs(V[:, 2]).max()


def test_fit_checks_its_arguments():
    V, F = meshes.tetrahedron()
    with pytest.raises(TriflowError, match="rounds must be an integer >= 0, got -1"):
        fit.fit_surface(V, F, fit.Surface(V, F), rounds=-1)
    with pytest.raises(TriflowError, match=r"max_dihedral must lie in \(0, 90\) degrees, got 90"):
        fit.fit_surface(V, F, fit.Surface(V, F), max_dihedral=90)
    with pytest.raises(TriflowError, match="samples_per_face must be >= 1 and the weights >= 0"):
        fit.fit_surface(V, F, fit.Surface(V, F), w_flat=-1)
    r = fit.fit_surface(V, F, fit.Surface(V, F), rounds=0)
    assert r.rounds == 0 and np.array_equal(r.V, V)


def test_fit_stops_where_a_solve_or_a_closest_face_query_breaks(monkeypatch):
    # a solve that returns NaN, or an AABB query that finds no face (garbage indices, as a
    # mesh with non-finite coordinates gives), ends the fit with the last good positions
    s = trimesh.creation.icosphere(subdivisions=3, radius=20.0)
    c = trimesh.creation.icosphere(subdivisions=1, radius=19.0)
    Vs, Fs = np.asarray(s.vertices), np.asarray(s.faces, np.int64)
    V0, F0 = np.asarray(c.vertices), np.asarray(c.faces, np.int64)
    cg = fit.spla.cg
    calls = []

    def broken_second(H, b, **kw):
        calls.append(1)
        x, info = cg(H, b, **kw)
        return (x * np.nan if len(calls) == 2 else x), info

    monkeypatch.setattr(fit.spla, "cg", broken_second)
    r = fit.fit_surface(V0, F0, fit.Surface(Vs, Fs), rounds=5)
    assert r.rounds == 1 and np.isfinite(r.V).all() and not np.allclose(r.V, V0)
    monkeypatch.setattr(fit.spla, "cg", cg)

    class NoFace(igl.AABB):
        def squared_distance(self, V, F, P):
            d, i, q = super().squared_distance(V, F, P)
            return d, np.full_like(i, -1529046108), q

    monkeypatch.setattr(fit.igl, "AABB", NoFace)
    r = fit.fit_surface(V0, F0, fit.Surface(Vs, Fs), rounds=5)
    assert r.rounds == 0 and np.array_equal(r.V, V0)
