"""Bad input gets one clear TriflowError and leaves the caller's arrays untouched."""

import numpy as np
import pytest

import meshes
from triflow import TriflowError
from triflow.extraction.meshin import check_mesh
from triflow.extraction.pipeline import densify, transfer_topology
from triflow.options import TransferOptions
from triflow.extraction.sdf import voxel_sdf

V4, F4 = meshes.tetrahedron()


def _case(name):
    V, F = V4.copy(), F4.copy()
    if name == "empty":
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), "empty"
    if name == "nan":
        V[1, 2] = np.nan
        return V, F, "NaN"
    if name == "inf":
        V[0, 0] = np.inf
        return V, F, "infinite"
    if name == "index":
        F[2, 1] = 17
        return V, F, "indices"
    if name == "negative":
        F[0, 0] = -1
        return V, F, "indices"
    if name == "degenerate":
        return np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), np.array([[0, 1, 2], [0, 0, 1]]), "degenerate"
    if name == "single":
        return V, F[:1], "single triangle"
    if name == "no_faces":
        return V, np.zeros((0, 3), np.int64), "no faces"
    raise KeyError(name)


@pytest.mark.parametrize("name", ["empty", "nan", "inf", "index", "negative", "degenerate",
                                  "single", "no_faces"])
def test_bad_mesh_is_refused_cleanly(name):
    V, F, words = _case(name)
    V0, F0 = V.copy(), F.copy()
    for call in (lambda: check_mesh(V, F),
                 lambda: voxel_sdf(V, F, 64),
                 lambda: densify(V, F, 64),
                 lambda: transfer_topology(V, F, V4, F4, TransferOptions(resolution=64)),
                 lambda: transfer_topology(V4, F4, V, F, TransferOptions(resolution=64))):
        with pytest.raises(TriflowError, match=words):
            call()
    np.testing.assert_array_equal(V, V0)
    np.testing.assert_array_equal(F, F0)


def test_quads_and_ngons_are_triangulated_not_refused():
    V = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 1.5, 0]]
    Vc, Fc = check_mesh(V, [[0, 1, 2, 3], [3, 2, 4]])
    assert Fc.tolist() == [[0, 1, 2], [0, 2, 3], [3, 2, 4]]
    Vc, Fc = check_mesh(V, np.array([[0, 1, 2, 3]]))
    assert Fc.tolist() == [[0, 1, 2], [0, 2, 3]]
    # a quad-only cube goes through the whole pipeline
    q = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    Vq = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], float)
    Vd, Fd = densify(Vq, q, 64)
    assert len(Fd) > 100


def test_wrong_shapes_and_types():
    with pytest.raises(TriflowError, match=r"shape \(n, 3\)"):
        check_mesh(np.zeros((4, 2)), F4)
    with pytest.raises(TriflowError, match="integers"):
        check_mesh(V4, F4 + 0.5)
    with pytest.raises(TriflowError, match="at least 3"):
        check_mesh(V4, [[0, 1]])
    with pytest.raises(TriflowError, match="resolution"):
        voxel_sdf(V4, F4, 8)
    with pytest.raises(TriflowError, match="resolution"):
        voxel_sdf(V4, F4, 256.0)


def test_too_many_faces_refused_up_front():
    # a broadcast view: 12M rows that take no memory; refused before any copy
    F = np.broadcast_to(np.array([[0, 1, 2]], np.int64), (12_000_001, 3))
    with pytest.raises(TriflowError, match="limit"):
        check_mesh(V4, F)


def test_band_too_large_refused_up_front():
    # a fine sphere at 1024³ would need ~64M band voxels (> 25M ≈ 8 GiB): refused
    # from the area estimate, before the grid is allocated
    import trimesh
    m = trimesh.creation.icosphere(subdivisions=3)
    with pytest.raises(TriflowError, match="limit"):
        voxel_sdf(m.vertices, m.faces, 1024)


def test_bad_extraction_parameters():
    V, F = meshes.beveled_cube()
    with pytest.raises(TriflowError, match="tau"):
        transfer_topology(V, F, V, F, TransferOptions(resolution=64, tau=0))
    with pytest.raises(TriflowError, match="lambda_t"):
        transfer_topology(V, F, V, F, TransferOptions(resolution=64, lambda_t=-1))
    with pytest.raises(TriflowError, match="max_faces"):
        transfer_topology(V, F, V, F, TransferOptions(resolution=64, max_faces=2))
