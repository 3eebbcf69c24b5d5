"""Blender's own retopology tools as evaluation peers (the bpy module, background mode).

Data form: world ``V (n,3) float64``, ``F (m,3) int64`` and a triangle budget in;
``(V, F)`` of the tool's result, triangulated, out. Each call makes a throw-away object
in the current scene, applies the tool and removes the object and its mesh again.

- :func:`decimate`: the Decimate modifier, *collapse*, ratio ``faces / len(F)``.
- :func:`quadriflow`: *Remesh → QuadriFlow* asked for ``faces // 2`` quads (each quad
  is two triangles). QuadriFlow refuses meshes with zero-length edges or inconsistent
  normals, so the mesh is scaled to a fixed size and merged by distance first; a refusal
  (the operator returns ``CANCELLED``) is raised as ``RuntimeError``, which the
  evaluation records as a failure.
"""

from __future__ import annotations

import bmesh
import bpy
import numpy as np

from .. import bridge


def _object(V, F):
    me = bpy.data.meshes.new("triflow_peer")
    bridge.write_mesh(me, V, F)
    ob = bpy.data.objects.new("triflow_peer", me)
    bpy.context.scene.collection.objects.link(ob)
    bpy.ops.object.select_all(action="DESELECT")
    ob.select_set(True)
    bpy.context.view_layer.objects.active = ob
    return ob


def _remove(ob):
    me = ob.data
    bpy.data.objects.remove(ob)
    bpy.data.meshes.remove(me)


def _result(ob):
    try:
        V, F, _ = bridge.mesh_arrays(ob, bpy.context.evaluated_depsgraph_get())
        return V, F
    finally:
        _remove(ob)


def decimate(V, F, faces: int):
    """Decimate (collapse) to about ``faces`` triangles: ``(V, F)`` (module doc)."""
    ob = _object(V, F)
    m = ob.modifiers.new("decimate", "DECIMATE")
    m.decimate_type = "COLLAPSE"
    m.ratio = min(1.0, faces / len(F))
    bpy.ops.object.modifier_apply(modifier=m.name)
    return _result(ob)


def quadriflow(V, F, faces: int):
    """QuadriFlow remesh to about ``faces // 2`` quads after a merge by distance:
    ``(V, F)`` triangulated (module doc). Raises ``RuntimeError`` when Blender refuses.

    Blender calls an edge zero-length when its ends agree to 1e-4 in every coordinate
    (an absolute test), so the mesh is first scaled to a longest side of
    :data:`QF_SIZE` (and back afterwards), then vertices closer than 2e-4 are merged."""
    lo, size = V.min(0), float(np.ptp(V, axis=0).max())
    ob = _object((V - lo) * (QF_SIZE / size), F)
    try:
        bm = bmesh.new()
        bm.from_mesh(ob.data)
        bmesh.ops.remove_doubles(bm, verts=bm.verts[:], dist=2e-4)
        bm.to_mesh(ob.data)
        bm.free()
        done = bpy.ops.object.quadriflow_remesh(target_faces=max(1, faces // 2), seed=0)
        if "FINISHED" not in done:
            raise RuntimeError("QuadriFlow refused the mesh (it needs a manifold mesh with "
                               "consistently pointing normals and no zero-length edges)")
    except BaseException:
        _remove(ob)
        raise
    Vq, Fq = _result(ob)
    return Vq * (size / QF_SIZE) + lo, Fq


#: the longest side QuadriFlow's input is scaled to (module doc)
QF_SIZE = 100.0
