"""Mirror symmetry (extraction/symmetry.py, RetopoOptions.symmetry): the half above the
plane kept and mirrored, symmetric to the last bit in the frame it is made in."""

import subprocess
import sys

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from triflow.errors import TriflowError
from triflow.extraction import metrics
from triflow.extraction.meshfile import read_mesh, write_mesh
from triflow.extraction.symmetry import mirror_half
from triflow.options import RetopoOptions


def _asymmetric_blob(subdivisions=4):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    V = m.vertices * (1.0, 0.7, 0.5)
    V[:, 0] += 0.2 * V[:, 1] ** 2 + 0.1                        # bent, and off the plane x = 0
    return V, m.faces


def _mirror_gap(V, axis):
    M = V.copy()
    M[:, axis] = -M[:, axis]
    return cKDTree(V).query(M)[0].max()


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_the_half_and_its_mirror_are_one_closed_mesh(axis):
    V, F = _asymmetric_blob()
    Vs, Fs, half = mirror_half(V, F, axis)
    assert _mirror_gap(Vs, axis) == 0.0 and (Vs[Fs[:half], axis] >= 0).all()
    st = metrics.edge_stats(Fs)
    assert st["nonmanifold_edge_ratio"] == 0.0 and st["boundary_edge_ratio"] == 0.0
    assert metrics.winding_consistency(Fs) == 1.0
    assert trimesh.Trimesh(Vs, Fs, process=False).volume > 0                  # wound outward, as the input
    mirrored = Vs[Fs[half:]][:, ::-1]                          # each mirror face is its half face, mirrored
    mirrored[..., axis] *= -1
    assert np.array_equal(mirrored, Vs[Fs[:half]])
    assert metrics.sliver_share(Vs, Fs) <= metrics.sliver_share(V, F) + 0.01   # the cut makes no slivers


def test_symmetry_is_checked():
    with pytest.raises(TriflowError, match="symmetry must be 'x', 'y', 'z' or none, got 'w'"):
        RetopoOptions(symmetry="w")
    with pytest.raises(TriflowError, match="local_frame must be 16 finite numbers"):
        RetopoOptions(symmetry="x", local_frame=(1.0, 2.0))
    assert RetopoOptions(local_frame=list(np.eye(4).ravel())).local_frame == tuple(np.eye(4).ravel())


@pytest.mark.parametrize("count", ["triangles", "polygons"])
def test_retopo_in_a_local_frame_is_symmetric_there_and_meets_the_budget(count):
    """At 128³: the plane of a rotated, moved frame; the quads mirror too."""
    from triflow.retopo import retopo
    V, F = _asymmetric_blob()
    R = trimesh.transformations.rotation_matrix(0.7, [0.3, 1.0, 0.2])
    R[:3, 3] = (2.0, -1.0, 0.5)
    W = V @ R[:3, :3].T + R[:3, 3]                             # the blob placed in the world by R
    o = RetopoOptions.budget(300, resolution=128, count=count, symmetry="x", local_frame=tuple(R.ravel()), up="z",
                             weights="draft")
    r = retopo(W, F, o)
    Rinv = np.linalg.inv(R)
    L = r.V @ Rinv[:3, :3].T + Rinv[:3, 3]
    assert _mirror_gap(L, 0) < 1e-6 * np.ptp(L, axis=0).max()
    n = len(r.F) - (len(r.pairs) if count == "polygons" else 0)
    assert 0.95 * 300 <= n <= 300
    st = metrics.edge_stats(r.F)
    assert st["nonmanifold_edge_ratio"] == 0.0 and st["boundary_edge_ratio"] == 0.0
    C = L[r.F[r.pairs]].mean(axis=(1, 2))                      # the quads' centres, mirrored onto each other
    assert len(r.pairs) > 0 and _mirror_gap(C, 0) < 1e-6 * np.ptp(L, axis=0).max()


def test_the_command_line_makes_it_symmetric(tmp_path):
    V, F = _asymmetric_blob(3)
    write_mesh(str(tmp_path / "in.ply"), V, F)
    out = subprocess.run([sys.executable, "-m", "triflow", "retopo", str(tmp_path / "in.ply"), str(tmp_path / "out.obj"),
                          "--faces", "200", "--max-faces", "200", "--match-faces", "--resolution", "128",
                          "--symmetry", "z", "--weights", "draft"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    Vo, Fo = read_mesh(str(tmp_path / "out.obj"))
    assert len(Fo) <= 200 and _mirror_gap(Vo, 2) < 1e-6 * np.ptp(Vo, axis=0).max()
