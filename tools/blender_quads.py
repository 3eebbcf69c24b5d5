"""What Blender's statistics show for TriFlow's budget results once joined into quads.

``python tools/blender_quads.py [MESH ...]`` (default: ``eval_meshes/``): per artist mesh, its
dense input (marching cubes at 256³) is retopologised in budget mode at the artist's triangle
count, and the result joined by Blender's own operator (bmesh ``join_triangles`` at 40°/40°) and
by the panel's join (:func:`triflow.extraction.quads.join_quads`, the same thresholds); printed:
triangles, faces after each join (what Blender's statistics count), the share of triangles in
quads and the paper's quad ratio (pairs flat within 5°). Then the same count as the panel means
it (``count="polygons"``): the faces shown against the budget. It runs whichever ``triflow``
this Python imports.
"""

import os
import sys

import numpy as np

import triflow
from triflow.extraction.meshfile import read_mesh
from triflow.extraction.meshin import check_mesh
from triflow.extraction.metrics import quad_ratio
from triflow.extraction.pipeline import densify
from triflow.extraction.quads import join_quads
from triflow.model.generate import load_models
from triflow.options import RetopoOptions
from triflow.retopo import retopo


def joined(V, F):
    """``(faces, quads)`` after the panel's join of ``V``, ``F``."""
    import bpy  # noqa: F401  (the bpy module brings bmesh)
    import bmesh
    bm = bmesh.new()
    verts = [bm.verts.new(v) for v in V]
    for f in F:
        bm.faces.new([verts[i] for i in f])
    bm.normal_update()                  # as from_mesh leaves them: the join compares face normals
    bmesh.ops.join_triangles(bm, faces=bm.faces[:], angle_face_threshold=np.radians(40.0),
                             angle_shape_threshold=np.radians(40.0))
    n, quads = len(bm.faces), sum(len(f.verts) == 4 for f in bm.faces)
    bm.free()
    return n, quads


def main(paths):
    root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "eval_meshes")
    paths = paths or sorted(os.path.join(root, f) for f in os.listdir(root) if f.endswith(".ply"))
    models = load_models(None, "cpu")
    tot = np.zeros(5)
    for p in paths:
        V, F = check_mesh(*read_mesh(p))
        Vd, Fd = densify(V, F, 256)
        r = retopo(Vd, Fd, RetopoOptions.budget(len(F)), models=models)
        faces, quads = joined(r.V, r.F)
        ours = len(r.F) - len(join_quads(r.V, r.F))
        rp = retopo(Vd, Fd, RetopoOptions.budget(len(F), count="polygons"), models=models)
        shown = len(rp.F) - len(rp.pairs)
        tot += (len(r.F), faces, 2 * quads, ours, shown / len(F))
        print(f"{os.path.basename(p)[:40]:40} {len(r.F):5d} tris → {faces:5d} faces by Blender's join "
              f"({2 * quads / len(r.F):.0%} of the triangles in quads), {ours:5d} by the panel's; quad ratio "
              f"(5°) {quad_ratio(r.V, r.F):.3f}; counting polygons: {shown} of {len(F)} "
              f"({shown / len(F):.3f}, {len(rp.F)} triangles)", flush=True)
    print(f"{triflow.__file__}: {int(tot[0])} triangles → {int(tot[1])} faces by Blender's join, {int(tot[3])} "
          f"by the panel's; {tot[2] / tot[0]:.0%} in quads; counting polygons, mean {tot[4] / len(paths):.3f} "
          f"of the budget")


if __name__ == "__main__":
    main(sys.argv[1:])
