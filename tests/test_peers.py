"""The evaluation's peers on a sculpted sphere-like blob (~2,900 triangles, budget 400):
each returns a real, roughly budget-sized triangle mesh; QuadriFlow's refusal is an
exception the evaluation records; Blender's scene is left as it was."""

import numpy as np
import pytest

from triflow.evaluation import peers
from triflow.examples import beveled_cube, sculpted
from triflow.extraction import metrics


@pytest.fixture(scope="module")
def blob():
    return sculpted(*beveled_cube(), subdivisions=3, seed=0)


@pytest.mark.parametrize("name", ["fast-simplification", "meshoptimizer", "instant meshes", "acvd",
                                  "blender decimate", "blender quadriflow"])
def test_peer_reaches_about_the_budget(blob, name):
    V, F = blob
    fn, _ = peers.PEERS[name]
    Vs, Fs = fn(V, F, 400)
    assert Fs.ndim == 2 and Fs.shape[1] == 3 and Fs.dtype == np.int64 and Fs.max() < len(Vs)
    assert 0.6 * 400 <= len(Fs) <= 1.4 * 400, len(Fs)
    ch, _ = metrics.chamfer_hausdorff(Vs, Fs, V, F, n_samples=2000, seed=0)
    assert ch < 0.02                                   # the same shape, in units of its box


def test_quadriflow_refusal_raises_and_leaves_the_scene(blob):
    import bpy
    from triflow.triflow_addon.dev import peers as blender
    before = (len(bpy.data.objects), len(bpy.data.meshes))
    # two triangles sharing an edge with opposite windings: inconsistent normals
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    F = np.array([[0, 1, 2], [1, 2, 3]])
    with pytest.raises(RuntimeError, match="QuadriFlow refused the mesh"):
        blender.quadriflow(V, F, 10)
    blender.decimate(*blob, 300)
    assert (len(bpy.data.objects), len(bpy.data.meshes)) == before


def test_obj_polygons_are_fanned_and_two_vertex_faces_dropped(tmp_path):
    p = tmp_path / "im.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv -1 0.5 0\nvn 0 0 1\n"
                 "f 1//1 2//1 3//1 4//1 5//1 \nf 1//1 2//1 \n")
    V, F = peers._read_obj_polygons(str(p))
    assert V.shape == (5, 3) and F.tolist() == [[0, 1, 2], [0, 2, 3], [0, 3, 4]]
    p.write_text("v 0 0 0\nf 1 1\n")
    with pytest.raises(ValueError, match="no faces"):
        peers._read_obj_polygons(str(p))
