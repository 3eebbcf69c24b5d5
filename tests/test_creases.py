"""Hard edges (extraction/creases.py, RetopoOptions.hard_edges): the input's creases found,
the marching-cubes steps of a voxel remesh not taken for them, and the result's edges laid
along them. Bounds at 256³ unless a test says otherwise."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh

from test_data import DATA
from triflow.errors import TriflowError
from triflow.extraction import metrics
from triflow.extraction.creases import find_creases, follow_creases
from triflow.extraction.fit import Surface
from triflow.extraction.meshfile import read_mesh, write_mesh
from triflow.extraction.meshin import Frame
from triflow.extraction.pipeline import densify
from triflow.options import RetopoOptions
from triflow.retopo import retopo

HELMET = DATA / "meshes/0ad__props_helmet_hele_thracian_romanized_b.ply"


def _turned_box():
    b = trimesh.creation.box((2.0, 1.2, 0.8))
    b.apply_transform(trimesh.transformations.rotation_matrix(0.5, [1, 1, 0]))
    return b


def test_a_voxel_remesh_has_no_creases_but_the_flat_box_has_its_edges():
    """Marching cubes of a turned box at 64³: edges sharper than 30° run ~700 voxels (its
    steps and the rounded edges), creases under 2 % of that; the box itself, subdivided
    flat, gives its 12 edges whole."""
    b = _turned_box()
    V, F = densify(b.vertices, b.faces, 64)
    Vv = Frame.fit(V, 64).to_voxel(V)
    S = metrics.sharp_edges(Vv, F, 30.0)
    steps = np.linalg.norm(Vv[S[:, 0]] - Vv[S[:, 1]], axis=1).sum()
    assert steps > 500 and find_creases(Vv, F).length < 0.02 * steps
    m = b.subdivide().subdivide()
    frame = Frame.fit(m.vertices, 64)
    box = trimesh.Trimesh(frame.to_voxel(b.vertices), b.faces)
    E = box.face_adjacency_edges[box.face_adjacency_angles > 0.1]                      # its 12 edges
    edges = np.linalg.norm(box.vertices[E[:, 0]] - box.vertices[E[:, 1]], axis=1)
    c = find_creases(frame.to_voxel(m.vertices), m.faces)
    assert len(edges) == 12 and len(c) == 12 and c.length == pytest.approx(edges.sum(), rel=1e-9)


def test_a_flip_lays_the_edge_along_the_ridge():
    """A roof (two planes meeting at a ridge along x, 20 voxels a side): two faces whose far
    corners lie on the ridge, across an edge that crosses it, are flipped onto it."""
    g = trimesh.creation.box((20.0, 20.0, 1.0)).subdivide().subdivide().subdivide()
    top = g.vertices[:, 2] > 0
    roof = trimesh.Trimesh(g.vertices * [1, 1, 0] + np.c_[0 * g.vertices[:, :2], -0.5 * np.abs(g.vertices[:, 1])],
                           g.faces, process=False)
    roof = roof.submesh([np.flatnonzero(top[g.faces].all(axis=1))], append=True)
    c = find_creases(roof.vertices, roof.faces)
    assert len(c) == 1 and c.length == pytest.approx(20.0)
    V = np.array([[-6.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 6.0, -3.0], [0.0, -6.0, -3.0]])
    F = np.array([[0, 3, 2], [2, 3, 1]])                    # the edge 2–3 crosses the ridge
    V2, F2, on = follow_creases(V, F, c, Surface(roof.vertices, roof.faces))
    assert on[[0, 1]].all() and not on[[2, 3]].any()
    edges = {tuple(sorted(e)) for f in F2.tolist() for e in zip(f, f[1:] + f[:1])}
    assert (0, 1) in edges and (2, 3) not in edges
    N = np.cross(V2[F2[:, 1]] - V2[F2[:, 0]], V2[F2[:, 2]] - V2[F2[:, 0]])
    assert (N[:, 2] > 0).all()                                 # both still face up


def test_crease_regions_put_the_boxs_edges_into_a_field_that_cuts_across_them():
    """At 32³, a box's proxy with the exact field of an octahedron whose vertices are the
    box's face centres: the extraction is that octahedron (6 vertices, 8 faces), none of
    its edges on the box's; with the box's creases cut into regions of their own, the 8
    corners join the 6, and every edge of the box is an edge of the result."""
    from triflow.extraction.field import NVFGrid
    from triflow.extraction.nvf import mesh_nvf
    from triflow.extraction.pipeline import extract
    from triflow.extraction.sdf import voxel_sdf
    box = trimesh.creation.box((2.0, 2.0, 2.0))
    octa = trimesh.Trimesh(
        np.vstack([np.eye(3), -np.eye(3)]), [[0, 1, 2], [1, 3, 2], [3, 4, 2], [4, 0, 2],
                                            [1, 0, 5], [3, 1, 5], [4, 3, 5], [0, 4, 5]])
    sdf = voxel_sdf(box.vertices, box.faces, 32)
    fr = sdf.frame
    t, vid = mesh_nvf(fr.to_voxel(octa.vertices), octa.faces, sdf.centres())
    grid = NVFGrid(sdf.coords, t, fr, vid)
    m = box.subdivide().subdivide()
    creases = find_creases(fr.to_voxel(m.vertices), m.faces)
    assert len(creases) == 12
    vox = 1.0 / fr.scale
    plain = extract(sdf, grid)
    assert (len(plain.V), len(plain.F)) == (6, 8)
    assert metrics.sharp_edge_share(box.vertices, box.faces, plain.V, plain.F, vox) < 0.05
    ex = extract(sdf, grid, creases=creases)
    assert len(ex.V) == 14 and metrics.edge_stats(ex.F)["nonmanifold_edge_ratio"] == 0.0
    assert metrics.sharp_edge_share(box.vertices, box.faces, ex.V, ex.F, vox) > 0.99
    from triflow.extraction.qem import constrained_qem
    with pytest.raises(ValueError, match=r"quadrics must be \(8, 10\), got \(3, 10\)"):
        constrained_qem(box.vertices, box.faces, np.arange(8), box.vertices, quadrics=np.zeros((3, 10)))


def test_creases_move_between_grids():
    m = trimesh.creation.box((2.0, 2.0, 2.0)).subdivide()
    a, b = Frame.fit(m.vertices, 64), Frame.fit(m.vertices, 256)
    c = find_creases(a.to_voxel(m.vertices), m.faces)
    d = c.moved(a, b)
    r = b.scale / a.scale
    assert d.length == pytest.approx(r * c.length) and np.allclose(d.t0, r * c.t0)
    assert np.allclose(d.moved(b, a).A, c.A) and np.allclose(b.to_world(d.end_points), a.to_world(c.end_points))


def test_the_helmets_rim_is_followed():
    """An artist's helmet (306 triangles) subdivided flat to 20k, at its own count: the
    bundled networks' result follows < 25 % of its hard edges' length within 1 voxel; with
    hard edges at 30°, > 45 % (measured 0.12 and 0.54–0.64: the last bits of the threaded
    sums move it that much, e.g. 0.62 with OMP_NUM_THREADS=1 and 0.54 with 2 on one
    machine), at about the same distance to it (within 10 %)."""
    Va, Fa = read_mesh(str(HELMET))
    m = trimesh.Trimesh(Va, Fa, process=False)
    while len(m.faces) < 20000:
        m = m.subdivide()
    vox = np.ptp(Va, axis=0).max() / 256
    reuse, out = {}, []
    for angle in (0.0, 30.0):
        r = retopo(m.vertices, m.faces, RetopoOptions.budget(len(Fa), hard_edges=angle, weights="draft"), reuse=reuse)
        assert len(r.F) <= len(Fa) and metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0.0
        out.append((metrics.sharp_edge_share(Va, Fa, r.V, r.F, vox), metrics.chamfer_hausdorff(r.V, r.F, Va, Fa)[0]))
    (share0, d0), (share1, d1) = out
    assert share0 < 0.25 and share1 > 0.45 and d1 < 1.1 * d0


def test_hard_edges_is_checked_and_on_the_command_line(tmp_path):
    with pytest.raises(TriflowError, match=r"hard_edges must be an angle in \[0, 180\) degrees"):
        RetopoOptions(hard_edges=200.0)
    with pytest.raises(TriflowError, match="the crease angle must be between 0 and 180 degrees"):
        find_creases(np.eye(3), np.array([[0, 1, 2]]), 0.0)
    m = trimesh.creation.box((2.0, 1.0, 1.0)).subdivide().subdivide()
    write_mesh(str(tmp_path / "in.ply"), m.vertices, m.faces)
    out = subprocess.run([sys.executable, "-m", "triflow", "retopo", str(tmp_path / "in.ply"), str(tmp_path / "out.obj"),
                          "--faces", "100", "--max-faces", "100", "--match-faces", "--resolution", "128",
                          "--hard-edges", "30", "--weights", "draft"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    Vo, Fo = read_mesh(str(tmp_path / "out.obj"))
    assert len(Fo) <= 100 and metrics.sharp_edge_share(m.vertices, m.faces, Vo, Fo, 2.0 / 128) > 0.95


def _sphere_and_equator():
    m = trimesh.creation.uv_sphere(radius=1.0, count=[64, 64])
    V, F, E = np.asarray(m.vertices), np.asarray(m.faces), m.edges_unique
    zs = np.unique(np.round(V[:, 2], 9))
    z0 = zs[np.argmin(np.abs(zs))]                              # the ring nearest the equator
    return V, F, E[(np.abs(V[E, 2] - z0) < 1e-9).all(axis=1)]


def _followed(V, F, A, B, within):
    """The share of the segments ``A–B``'s length within ``within`` of an edge of ``V, F``."""
    from scipy.spatial import cKDTree
    P, _ = metrics.segment_points(A, B, within / 4)
    E = np.unique(np.sort(metrics.face_edges(F), axis=1), axis=0)
    Q, _ = metrics.segment_points(V[E[:, 0]], V[E[:, 1]], within / 4)
    return float((cKDTree(Q).query(P)[0] <= within).mean())


def test_marked_edges_are_followed_on_a_smooth_sphere():
    """A sphere's ring near its equator marked (no angle there at all), 600 faces: the result
    follows < 30 % of it within one 256³ voxel without the marks, > 90 % with them (measured
    0.19 and 1.00), at most 25 % farther from the sphere."""
    V, F, ring = _sphere_and_equator()
    vox = np.ptp(V, axis=0).max() / 256
    out = []
    for marked in (None, ring):
        r = retopo(V, F, RetopoOptions.budget(600, hard_edges=30.0, weights="draft"), marked=marked)
        out.append((_followed(r.V, r.F, V[ring[:, 0]], V[ring[:, 1]], vox), metrics.chamfer_hausdorff(r.V, r.F, V, F)[0]))
    (s0, d0), (s1, d1) = out
    assert s0 < 0.3 and s1 > 0.9 and d1 < 1.25 * d0
    with pytest.raises(TriflowError, match=r"marked edges must be \(k,2\) integer vertex pairs in \[0, 4\)"):
        retopo(V[:4], [[0, 1, 2], [0, 2, 3]], RetopoOptions(), marked=[[0, 9]])
