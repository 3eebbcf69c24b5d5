"""The one bridge between Blender data and TriFlow's arrays (``foreach_get``/``foreach_set``).

Data form: world-space ``V (n,3) float64``, ``F (m,3) int64`` triangles (the evaluated
object's loop triangles, modifiers applied; curves, text and metaballs through their
evaluated mesh) and ``mat (m,) int64`` each triangle's material index. New objects get
their geometry back in the original's *local* frame, its parent, transform and
collections; nothing on the original is written.
"""

from __future__ import annotations

import bpy
import numpy as np
from mathutils import Matrix

from ..errors import TriflowError

GEOMETRY_TYPES = {"MESH", "CURVE", "SURFACE", "FONT", "META"}


def check_object(obj) -> None:
    if obj is None:
        raise TriflowError("nothing selected: select one or more objects with geometry")
    if obj.type not in GEOMETRY_TYPES:
        raise TriflowError(f"'{obj.name}' is a {obj.type.lower()} object, not geometry "
                           f"(mesh, curve, surface, text or metaball)")


def _matrix(m) -> np.ndarray:
    return np.array([list(r) for r in m], np.float64)


def mesh_arrays(obj, depsgraph):
    """``(V, F, mat)`` of the evaluated object in world space (module doc)."""
    check_object(obj)
    ev = obj.evaluated_get(depsgraph)
    me = ev.to_mesh()
    try:
        if me is None or len(me.vertices) == 0 or len(me.polygons) == 0:
            raise TriflowError(f"'{obj.name}' has no faces to retopologize")
        me.calc_loop_triangles()
        n, m = len(me.vertices), len(me.loop_triangles)
        co = np.empty(3 * n, np.float64)
        me.vertices.foreach_get("co", co)
        tri = np.empty(3 * m, np.int64)
        me.loop_triangles.foreach_get("vertices", tri)
        mat = np.empty(m, np.int64)
        me.loop_triangles.foreach_get("material_index", mat)
    finally:
        ev.to_mesh_clear()
    M = _matrix(obj.matrix_world)
    V = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    return V, tri.reshape(-1, 3), mat


def _to_local(obj, V) -> np.ndarray:
    M = np.linalg.inv(_matrix(obj.matrix_world))
    return V @ M[:3, :3].T + M[:3, 3]


def write_mesh(me, V_local, F) -> None:
    """Replace the (empty) mesh datablock ``me``'s geometry by ``V_local``, ``F``."""
    n, m = len(V_local), len(F)
    me.vertices.add(n)
    me.vertices.foreach_set("co", np.ascontiguousarray(V_local, np.float32).ravel())
    me.loops.add(3 * m)
    me.loops.foreach_set("vertex_index", np.ascontiguousarray(F, np.int32).ravel())
    me.polygons.add(m)
    me.polygons.foreach_set("loop_start", np.arange(0, 3 * m, 3, dtype=np.int32))
    me.update()
    if me.validate():
        raise TriflowError("the result was not a valid mesh (Blender had to repair it)")


def new_object(src, name: str, V, F, collection=None):
    """A new mesh object ``name`` with world-space ``V``, ``F``, placed like ``src``
    (same parent, transform and collections, or ``collection`` when given)."""
    me = bpy.data.meshes.new(name)
    write_mesh(me, _to_local(src, V), F)
    return _place(bpy.data.objects.new(name, me), src, collection)


def _place(obj, src, collection=None):
    """Link ``obj`` into ``collection`` (default: ``src``'s collections) with ``src``'s
    parent and transform."""
    colls = [collection] if collection is not None else (list(src.users_collection) or
                                                         [bpy.context.scene.collection])
    for c in colls:
        c.objects.link(obj)
    obj.parent = src.parent
    obj.parent_type = src.parent_type
    obj.matrix_parent_inverse = src.matrix_parent_inverse.copy()
    obj.matrix_basis = src.matrix_basis.copy()
    return obj


def copy_with_positions(guide, name: str, V):
    """A copy of mesh object ``guide`` (UVs, vertex groups, shape keys and all) whose
    vertices move to world-space ``V (n,3)`` in the guide's own vertex order."""
    me = guide.data.copy()
    me.name = name
    if me.shape_keys is not None:             # the new positions become the basis
        basis = me.shape_keys.reference_key
        old = np.empty(3 * len(me.vertices), np.float64)
        basis.data.foreach_get("co", old)
        new = _to_local(guide, V).ravel()
        for kb in me.shape_keys.key_blocks:   # keep each key's offset from the basis
            cur = np.empty_like(old)
            kb.data.foreach_get("co", cur)
            kb.data.foreach_set("co", (new + (cur - old)).astype(np.float32))
    me.vertices.foreach_set("co", np.ascontiguousarray(_to_local(guide, V), np.float32).ravel())
    me.update()
    obj = _place(bpy.data.objects.new(name, me), guide)
    for vg in guide.vertex_groups:
        obj.vertex_groups.new(name=vg.name)
    return obj


def assign_materials(obj, src, V, F, src_V, src_F, src_mat) -> None:
    """Give ``obj`` the material slots of ``src`` and each face the material of the
    nearest source triangle (by centroid)."""
    from scipy.spatial import cKDTree
    for slot in src.material_slots:
        obj.data.materials.append(slot.material)
    if len(src.material_slots) < 2:
        return
    _, near = cKDTree(src_V[src_F].mean(axis=1)).query(V[F].mean(axis=1))
    obj.data.polygons.foreach_set("material_index", src_mat[near].astype(np.int32))


def finish(obj, src, *, quads: bool, sharp_angle: float | None, transfer: bool) -> None:
    """Blender's own tools on the result: join triangles into quads, sharp edges /
    smooth by angle, and UVs + custom normals from ``src`` by Data Transfer."""
    import bmesh
    me = obj.data
    if quads:
        bm = bmesh.new()
        bm.from_mesh(me)
        bmesh.ops.join_triangles(bm, faces=bm.faces[:], angle_face_threshold=np.radians(40.0),
                                 angle_shape_threshold=np.radians(40.0))
        bm.to_mesh(me)
        bm.free()
    if sharp_angle is not None:
        me.shade_smooth()
        me.set_sharp_from_angle(angle=sharp_angle)
    if transfer and src.type == "MESH" and (src.data.uv_layers or src.data.has_custom_normals):
        mod = obj.modifiers.new("TriFlow transfer", "DATA_TRANSFER")
        mod.object = src
        mod.use_loop_data = True
        types = set()
        for uv in src.data.uv_layers:
            me.uv_layers.new(name=uv.name)
            types.add("UV")
        if src.data.has_custom_normals:
            types.add("CUSTOM_NORMAL")
        mod.data_types_loops = types
        mod.loop_mapping = "POLYINTERP_NEAREST"
        with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj]):
            bpy.ops.object.modifier_apply(modifier=mod.name)
    me.update()
