"""Open sheets come back as one sheet (extraction/sheets.py; issue 25 item 3).

A curved leaf (an open sheet of 2×2 units bent on a cylinder) and a closed sphere, at
128³ (the leaf then spans ~100 voxels; its shell's two layers stand ~2 voxels apart, so
they are told apart): the bounds below hold at that resolution."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from triflow.extraction import fit, metrics, sheets
from triflow.extraction.meshfile import read_mesh, write_mesh
from triflow.extraction.pipeline import transfer_topology
from triflow.extraction.sdf import voxel_sdf
from triflow.options import RetopoOptions, TransferOptions


def leaf(n=8, bend=0.6):
    """An open sheet of (n+1)² vertices, 2×2 units, bent on a cylinder of radius 1/bend;
    wound so that its normals point up (+z at the middle)."""
    u, v = np.meshgrid(np.linspace(-1, 1, n + 1), np.linspace(-1, 1, n + 1), indexing="ij")
    r = 1.0 / bend
    V = np.stack([r * np.sin(u / r), v, r * np.cos(u / r) - r], axis=-1).reshape(-1, 3)
    k = np.arange(n)[:, None] * (n + 1) + np.arange(n)[None, :]
    a, b, c, d = k, k + n + 1, k + n + 2, k + 1
    F = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    return V, F


def _normals_agree(V, F, Vi, Fi):
    """Share of the result's area whose normal points the way the input's closest face does."""
    s = fit.Surface(Vi, Fi)
    C, face = s.project(V[F].mean(axis=1))
    n, area = metrics._face_normals(V, F)
    ni = metrics._face_normals(Vi, Fi[face])[0]
    return float(area[np.einsum("ij,ij->i", n, ni) > 0].sum() / area.sum())


def test_leaf_is_wound_up_and_found_open():
    V, F = leaf()
    assert metrics._face_normals(V, F)[0][:, 2].min() > 0.5
    # half its band's winding numbers say inside: without open_sheets it would be a solid
    assert voxel_sdf(V, F, 128).thickened == 0 and voxel_sdf(V, F, 128, open_sheets=True).thickened == 1
    closed = trimesh.creation.box((2, 2, 1))
    holed = closed.faces[closed.face_normals[:, 2] > -0.5]       # a box without its bottom: still solid
    assert voxel_sdf(closed.vertices, holed, 128, open_sheets=True).thickened == 0


def test_the_leafs_exact_field_gives_the_leaf_back_as_one_sheet():
    V, F = leaf()
    shell = transfer_topology(V, F, V, F, TransferOptions(resolution=128, one_sheet=False))
    one = transfer_topology(V, F, V, F, TransferOptions(resolution=128))
    assert one.extraction.thickened == 1 and one.extraction.back_faces > 0
    assert metrics.edge_stats(shell.F)["boundary_edge_ratio"] == 0.0           # a closed shell
    st = metrics.edge_stats(one.F)
    assert st["boundary_edge_ratio"] > 0 and st["nonmanifold_edge_ratio"] == 0.0
    # the artist's own faces, each vertex once, facing as the input
    assert len(one.F) == len(F) and one.kept_faces == len(F) and one.kept_vertices == len(V)
    assert _normals_agree(one.V, one.F, V, F) == 1.0
    ch_one = metrics.chamfer_hausdorff(one.V, one.F, V, F)[0]
    ch_shell = metrics.chamfer_hausdorff(shell.V, shell.F, V, F)[0]
    assert ch_one < 0.2 * ch_shell and ch_one < 1e-3


def test_a_leaf_wound_both_ways_is_cut_to_the_side_most_of_it_faces():
    V, F = leaf()
    G = F.copy()
    G[::7] = G[::7, ::-1]                         # a seventh of the faces turned over
    oriented, part = fit.orient_sheets(V, G)
    assert (part == 0).all()
    assert metrics._face_normals(V, oriented)[0][:, 2].min() > 0.5
    one = transfer_topology(V, G, V, G, TransferOptions(resolution=128))
    assert len(one.F) == len(F) and _normals_agree(one.V, one.F, V, F) == 1.0


def test_closed_input_is_unchanged():
    s = trimesh.creation.icosphere(subdivisions=2)
    V, F = s.vertices, s.faces
    a = transfer_topology(V, F, V, F, TransferOptions(resolution=64))
    b = transfer_topology(V, F, V, F, TransferOptions(resolution=64, one_sheet=False))
    assert a.extraction.thickened == 0 and a.extraction.back_faces == 0
    assert np.array_equal(a.F, b.F) and np.array_equal(a.V, b.V)


def test_a_double_sided_card_keeps_both_sides():
    V, F = leaf(n=4)
    F2 = np.concatenate([F, F[:, ::-1]])          # the same vertices wound both ways: closed round nothing
    sdf = voxel_sdf(V, F2, 64, open_sheets=True)
    assert sdf.thickened == 1
    s = fit.input_surface(sdf.frame.to_voxel(V), F2, *_proxy(sdf), sdf.sheet_faces, frame=sdf.frame)
    assert s.sheet is None                         # nothing to cut: the result keeps its two sides


def _proxy(sdf):
    from triflow.extraction.pipeline import proxy_parts
    Vp, Fp, _ = proxy_parts(sdf)
    return Vp, Fp


def test_a_strand_thinner_than_a_voxel_is_not_cut_away():
    # an open tube of radius 0.3 voxel: its shell has one layer, all of it in front of the
    # tube's faces (or behind, had they been wound inwards); either way it stays whole
    t = trimesh.creation.cylinder(radius=0.003, height=1.0, sections=6)
    keep = np.abs(t.face_normals[:, 2]) < 0.5      # the side, no caps: open at both ends
    V, F = t.vertices, t.faces[keep]
    for G in (F, F[:, ::-1]):
        one = transfer_topology(V, G, V, G, TransferOptions(resolution=128))
        ch = metrics.chamfer_hausdorff(one.V, one.F, V, G)[1]
        assert one.extraction.back_faces == 0 and ch < 0.02


def test_budget_mode_counts_the_faces_of_the_one_sheet():
    from triflow.retopo import retopo
    V, F = leaf(n=16)
    r = retopo(V, F, RetopoOptions.budget(200, resolution=128, steps=3, weights="draft"))
    st = metrics.edge_stats(r.F)
    assert 0.9 * 200 <= len(r.F) <= 200
    assert st["boundary_edge_ratio"] > 0 and st["nonmanifold_edge_ratio"] == 0.0
    assert _normals_agree(r.V, r.F, V, F) > 0.95      # a few folds of the sampled field's shell remain
    shell = retopo(V, F, RetopoOptions.budget(200, resolution=128, steps=3, one_sheet=False, weights="draft"))
    assert metrics.edge_stats(shell.F)["boundary_edge_ratio"] == 0.0
    assert metrics.chamfer_hausdorff(r.V, r.F, V, F)[0] < metrics.chamfer_hausdorff(shell.V, shell.F, V, F)[0]


def test_cli_sheets_option(tmp_path):
    V, F = leaf()
    src = str(tmp_path / "leaf.ply")
    write_mesh(src, V, F)
    for how, closed in (("one", False), ("shell", True)):
        out = str(tmp_path / f"{how}.ply")
        p = subprocess.run([sys.executable, "-m", "triflow", "transfer", "--guide", src, src, out,
                            "--resolution", "128", "--sheets", how], capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        assert ("cut back to one sheet" in p.stderr) == (not closed)
        Vo, Fo = read_mesh(out)
        assert (metrics.edge_stats(Fo)["boundary_edge_ratio"] == 0.0) == closed


def test_option_is_checked():
    from triflow.errors import TriflowError
    with pytest.raises(TriflowError, match="one_sheet must be true or false, got 'yes'"):
        RetopoOptions(one_sheet="yes")
    with pytest.raises(TriflowError, match="one_sheet must be true or false"):
        TransferOptions(one_sheet=1)
    assert sheets.one_sheet(np.zeros((0, 3)), np.zeros((0, 3), np.int64), fit.Surface(*leaf()))[1].shape == (0, 3)


def test_budget_mode_never_leaves_a_sheet_out_for_the_cut():
    # eight small shields: cut to one sheet where that meets the cap, else kept as shells;
    # never a whole part left out (what dropped 2 of 8 shields of a validation mesh)
    from triflow.retopo import retopo
    parts = [leaf(n=3, bend=0.3) for _ in range(8)]
    V = np.concatenate([p[0] * 0.4 + [3.0 * (k % 4), 3.0 * (k // 4), 0.0] for k, p in enumerate(parts)])
    F = np.concatenate([p[1] + 16 * k for k, p in enumerate(parts)])
    r = retopo(V, F, RetopoOptions.budget(len(F), resolution=128, steps=3, weights="draft"))
    assert len(r.F) <= len(F) and not any("left out" in w for w in r.warnings)
    assert metrics.components(r.F) == 8
