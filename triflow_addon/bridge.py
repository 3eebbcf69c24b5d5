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


def mesh_arrays(obj, depsgraph, uvs: bool = False):
    """``(V, F, mat)`` of the evaluated object in world space (module doc); with ``uvs``
    also ``{name: (m,3,2) float64}``, each UV layer at the corners of those triangles."""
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
        layers = _corner_uvs(me) if uvs else None
    finally:
        ev.to_mesh_clear()
    M = _matrix(obj.matrix_world)
    V = co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3]
    return (V, tri.reshape(-1, 3), mat) + ((layers,) if uvs else ())


def marked_edges(obj, depsgraph) -> np.ndarray:
    """``(k,2) int64``: the vertex pairs of the evaluated object's edges marked sharp or as
    seams (the vertices of :func:`mesh_arrays`)."""
    ev = obj.evaluated_get(depsgraph)
    me = ev.to_mesh()
    try:
        if me is None or len(me.edges) == 0:
            return np.zeros((0, 2), np.int64)
        k = len(me.edges)
        sharp, seam = np.zeros(k, bool), np.zeros(k, bool)
        me.edges.foreach_get("use_edge_sharp", sharp)
        me.edges.foreach_get("use_seam", seam)
        E = np.empty(2 * k, np.int64)
        me.edges.foreach_get("vertices", E)
    finally:
        ev.to_mesh_clear()
    return E.reshape(-1, 2)[sharp | seam]


def _corner_uvs(me) -> dict:
    """Each UV layer of mesh ``me`` (its loop triangles computed) at the triangles' corners."""
    if not me.uv_layers:
        return {}
    loops = np.empty(3 * len(me.loop_triangles), np.int64)
    me.loop_triangles.foreach_get("loops", loops)
    out = {}
    for layer in me.uv_layers:
        uv = np.empty(2 * len(me.loops), np.float64)
        layer.data.foreach_get("uv", uv)
        out[layer.name] = uv.reshape(-1, 2)[loops].reshape(-1, 3, 2)
    return out


def _to_local(obj, V) -> np.ndarray:
    M = np.linalg.inv(_matrix(obj.matrix_world))
    return V @ M[:3, :3].T + M[:3, 3]


def write_mesh(me, V_local, F, pairs=None) -> None:
    """Replace the (empty) mesh datablock ``me``'s geometry by ``V_local`` and the triangles
    ``F``, the triangle pairs ``pairs (k,2)`` joined into quads
    (:func:`~triflow.extraction.quads.polygons`)."""
    from ..extraction.quads import polygons
    loops, starts = polygons(F, np.zeros((0, 2), np.int64) if pairs is None else pairs)
    me.vertices.add(len(V_local))
    me.vertices.foreach_set("co", np.ascontiguousarray(V_local, np.float32).ravel())
    me.loops.add(len(loops))
    me.loops.foreach_set("vertex_index", loops.astype(np.int32))
    me.polygons.add(len(starts))
    me.polygons.foreach_set("loop_start", starts.astype(np.int32))
    me.update()
    if me.validate():
        raise TriflowError("the result was not a valid mesh (Blender had to repair it)")


def new_object(src, name: str, V, F, collection=None, pairs=None):
    """A new mesh object ``name`` with world-space ``V``, ``F`` (``pairs`` joined into
    quads: :func:`write_mesh`), placed like ``src`` (same parent, transform and
    collections, or ``collection`` when given)."""
    me = bpy.data.meshes.new(name)
    write_mesh(me, _to_local(src, V), F, pairs)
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


def assign_materials(obj, src, src_V, src_F, src_mat) -> None:
    """Give ``obj`` (placed like ``src``) the material slots of ``src`` and each polygon the
    material of the source triangle nearest its centre."""
    from scipy.spatial import cKDTree
    for slot in src.material_slots:
        obj.data.materials.append(slot.material)
    if len(src.material_slots) < 2:
        return
    _, _, C = _world_polygons(obj, src)
    _, near = cKDTree(src_V[src_F].mean(axis=1)).query(C)
    obj.data.polygons.foreach_set("material_index", src_mat[near].astype(np.int32))


def write_uvs(obj, like, V, F, uvs: dict) -> None:
    """UV layers on ``obj`` (placed like the object ``like``; ``None``: in world space) from
    the source triangles ``V, F`` (world) and their corners' ``uvs`` (:func:`mesh_arrays`),
    per corner and never across a seam (:func:`~triflow.extraction.uvs.transfer_uvs`)."""
    from ..extraction.uvs import transfer_uvs
    me = obj.data
    if not uvs or not len(me.polygons):
        return
    X, poly, C = _world_polygons(obj, like)
    for name, uv in uvs.items():
        layer = me.uv_layers.new(name=name)
        layer.data.foreach_set("uv", transfer_uvs(V, F, uv, C, X, poly).astype(np.float32).ravel())


def _world_polygons(obj, like):
    """``(X (l,3), poly (l,), C (p,3))`` of mesh object ``obj`` placed like the object
    ``like`` (``None``: in world space): its face corners' world positions, the polygon
    each belongs to, and the polygons' centres (the mean of their corners, as Blender's)."""
    me = obj.data
    M = _matrix(like.matrix_world) if like is not None else np.eye(4)
    co = np.empty(3 * len(me.vertices), np.float64)
    me.vertices.foreach_get("co", co)
    lv = np.empty(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", lv)
    X = (co.reshape(-1, 3) @ M[:3, :3].T + M[:3, 3])[lv]
    total = np.empty(len(me.polygons), np.int64)
    me.polygons.foreach_get("loop_total", total)
    poly = np.repeat(np.arange(len(total)), total)
    C = np.zeros((len(total), 3))
    np.add.at(C, poly, X)
    return X, poly, C / np.maximum(total, 1)[:, None]


def _transfer_layers(mod, obj, src) -> bool:
    """Set Data Transfer ``mod`` to carry ``src``'s custom normals, vertex groups and colour
    attributes (made on ``obj`` by name first); whether there is any."""
    loops, verts = set(), set()
    if src.data.has_custom_normals:
        loops.add("CUSTOM_NORMAL")
    for vg in src.vertex_groups:
        obj.vertex_groups.new(name=vg.name)
        verts.add("VGROUP_WEIGHTS")
    for attr in src.data.color_attributes:
        obj.data.color_attributes.new(attr.name, attr.data_type, attr.domain)
        (verts if attr.domain == "POINT" else loops).add("COLOR_VERTEX" if attr.domain == "POINT" else "COLOR_CORNER")
    if verts:
        mod.use_vert_data = True
        mod.data_types_verts = verts
        mod.vert_mapping = "POLYINTERP_NEAREST"
        mod.layers_vgroup_select_dst = mod.layers_vcol_vert_select_dst = "NAME"
    if loops:
        mod.use_loop_data = True
        mod.data_types_loops = loops
        mod.loop_mapping = "POLYINTERP_NEAREST"
        mod.layers_vcol_loop_select_dst = "NAME"
    return bool(loops or verts)


def finish(obj, src, *, sharp_angle: float | None, transfer: bool) -> None:
    """Blender's own tools on the result: sharp edges / smooth by angle, and ``src``'s
    custom normals, vertex groups and colour attributes by Data Transfer (the quads are
    joined when it is made, :func:`write_mesh`; UVs by :func:`write_uvs`)."""
    me = obj.data
    if sharp_angle is not None:
        me.shade_smooth()
        me.set_sharp_from_angle(angle=sharp_angle)
    if transfer and src is not None and src.type == "MESH":
        mod = obj.modifiers.new("TriFlow transfer", "DATA_TRANSFER")
        mod.object = src
        if _transfer_layers(mod, obj, src):
            with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj]):
                bpy.ops.object.modifier_apply(modifier=mod.name)
        else:
            obj.modifiers.remove(mod)
    me.update()
