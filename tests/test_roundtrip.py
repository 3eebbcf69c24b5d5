"""Round trip on exact fields: the NVF of a guide mesh must give the guide back.

Bounds hold at the resolution in each test id (128³ and 256³); 'voxel' is the
edge of one voxel of that grid.
"""

import numpy as np
import pytest
from scipy.spatial import cKDTree

import meshes
from triflow.extraction import metrics
from triflow.extraction.meshin import Frame
from triflow.extraction.pipeline import transfer_topology
from triflow.options import TransferOptions

SHAPES = ["beveled_cube", "capped_cylinder", "torus", "l_bracket", "two_shells"]


def _check_common(r, gV, gF, voxel):
    est = metrics.edge_stats(r.F)
    assert est["nonmanifold_edge_ratio"] == 0.0
    assert est["boundary_edge_ratio"] == 0.0
    assert metrics.nonmanifold_vertices(r.F) == 0
    assert metrics.winding_consistency(r.F) == 1.0
    assert metrics.components(r.F) == metrics.components(gF)


@pytest.mark.parametrize("R", [128, 256])
@pytest.mark.parametrize("shape", SHAPES)
def test_round_trip_exact(shape, R):
    gV, gF = getattr(meshes, shape)()
    gV0, gF0 = gV.copy(), gF.copy()
    r = transfer_topology(gV, gF, gV, gF, TransferOptions(resolution=R))
    assert np.array_equal(gV, gV0) and np.array_equal(gF, gF0)  # inputs untouched
    voxel = Frame.fit(gV, R).voxel_size()
    extent = float(np.ptp(gV, axis=0).max())
    assert abs(len(r.V) - len(gV)) <= 0.02 * len(gV)
    assert abs(len(r.F) - len(gF)) <= 0.02 * len(gF)
    d, _ = cKDTree(r.V).query(gV)
    assert np.mean(d <= voxel) >= 0.98
    _check_common(r, gV, gF, voxel)
    chamfer, _ = metrics.chamfer_hausdorff(r.V, r.F, gV, gF, n_samples=10000, seed=1)
    assert chamfer <= 0.5 * voxel / extent
    # the guide's own faces and vertex order come back
    assert r.guide_faces_kept
    assert np.array_equal(r.F, gF)
    assert r.kept_vertices == len(gV) and r.kept_faces == len(gF)
    assert np.max(np.linalg.norm(r.V - gV, axis=1)) <= voxel


@pytest.mark.parametrize("R", [128, 256])
@pytest.mark.parametrize("shape", SHAPES)
def test_round_trip_displaced_guide(shape, R):
    gV, gF = getattr(meshes, shape)()
    voxel = Frame.fit(gV, R).voxel_size()
    rng = np.random.default_rng(7)
    dirs = rng.normal(size=gV.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    moved = gV + dirs * (0.5 * voxel) * rng.uniform(0, 1, size=(len(gV), 1))
    r = transfer_topology(moved, gF, gV, gF, TransferOptions(resolution=R))   # target keeps the original geometry
    extent = float(np.ptp(gV, axis=0).max())
    d, _ = cKDTree(r.V).query(gV)
    assert np.mean(d <= 1.5 * voxel) >= 0.95
    chamfer, _ = metrics.chamfer_hausdorff(r.V, r.F, gV, gF, n_samples=10000, seed=1)
    assert chamfer <= 1.0 * voxel / extent
    _check_common(r, gV, gF, voxel)


def test_transfer_onto_a_denser_sculpt_keeps_the_guide_at_256():
    # a 704-triangle guide (the beveled cage subdivided twice, gently deformed) onto
    # the same deformed shape at 45k triangles: sharp creases, chamfers and corners
    from triflow.examples import beveled_cube, midpoint_sculpt
    cV, cF = beveled_cube()
    gV, gF = midpoint_sculpt(cV, cF, 2)
    tV, tF = midpoint_sculpt(cV, cF, 5)
    r = transfer_topology(gV, gF, tV, tF, TransferOptions(resolution=256))
    assert r.guide_faces_kept and np.array_equal(r.F, gF)
    voxel = Frame.fit(np.concatenate([tV, gV]), 256).voxel_size()
    assert np.max(np.linalg.norm(r.V - gV, axis=1)) <= voxel
