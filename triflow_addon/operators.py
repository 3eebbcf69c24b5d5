"""The three operators: Retopologize, Generate LODs, Transfer Topology.

Data form: the selection in, new objects out. Each operator first gathers every
input (arrays through :mod:`.bridge`) and checks it, then runs the jobs, and only then
creates objects — so an error leaves the scene exactly as it was. ``execute`` runs
synchronously (background mode and batch, where timers never fire); ``invoke`` in the
UI runs each job in a worker process (:mod:`.jobs`) under a modal timer with progress
in the status bar, and ESC kills the worker and leaves the scene as it was.
"""


import math
import os

import bpy
from bpy.props import BoolProperty, FloatProperty, IntProperty

from ..errors import TriflowError
from ..options import DEFAULTS, PANEL_FACES
from . import bridge, prefs, props
from .jobs import field_path


class _Request:
    """One job: ``kind``, ``params``, ``arrays``, its ``sources`` (objects) and what to
    build from its result; ``field`` (retopo): the file its sampled field is kept in for
    the redo panel (:func:`.jobs.field_path`)."""

    def __init__(self, kind, params, arrays, build, sources, field=None):
        self.kind, self.params, self.arrays, self.build = kind, params, arrays, build
        self.sources, self.field = sources, field


#: the operators running in a worker now (at most one: while it runs, the operators are greyed out)
_ACTIVE: list = []


def _in_process(r: _Request) -> bool:
    """Whether ``r`` runs in Blender's own process: only in background mode (batch, scripts),
    and not where a field is kept for it (a redo re-extracts it in a worker). In the UI
    every job runs in a worker, so the networks never run in Blender's process."""
    return bpy.app.background and not (r.field and os.path.exists(r.field))


def _sources_alive(reqs) -> None:
    """A :class:`TriflowError` when a source object was deleted (or undone) during the run."""
    for r in reqs:
        for src in r.sources:
            try:
                src.name
            except ReferenceError:
                raise TriflowError("an object being retopologized was deleted during the run; "
                                   "nothing was made") from None


def _common(context):
    """The panel's options with the preferences' weights folder and default device."""
    o = props.options(context.scene.triflow, getattr(context.window_manager, "triflow", None))
    pr = prefs.get(context)
    if pr is not None and pr.weights:
        o = o.replace(weights=os.path.abspath(bpy.path.abspath(pr.weights)))   # a folder, never a set's name
    if pr is not None and o.device == "auto":
        o = o.replace(device=pr.device.lower())
    return o


def _geometry_selection(context) -> list:
    objs = list(context.selected_objects)
    if not objs:
        raise TriflowError("nothing selected: select one or more objects with geometry")
    for o in objs:
        bridge.check_object(o)
    return objs


def _source(src, dg) -> tuple[dict, dict]:
    """``(arrays, uvs)`` of ``src``: the job's arrays (world-space ``V``, ``F``, each
    triangle's material ``mat`` and the edges marked sharp or as seams ``E``) and its UVs at
    their corners (kept here, not sent)."""
    V, F, mat, uvs = bridge.mesh_arrays(src, dg, uvs=True)
    return {"V": V, "F": F, "mat": mat, "E": bridge.marked_edges(src, dg)}, uvs


def _local(o, src):
    """``o`` with ``src``'s local frame, where it asks for symmetry (in the object's local space)."""
    return o.replace(local_frame=tuple(v for row in src.matrix_world for v in row)) if o.symmetry else o


def _make(context, src, name, V, F, pairs, source, op=None, collection=None):
    """The result object ``name`` of ``src`` with the panel's output options (the
    operator's where set): quads joined (``pairs``), and from ``source`` (:func:`_source`)
    materials, UVs, normals, vertex groups and colours; smoothing."""
    arrays, uvs = source
    s = context.scene.triflow
    get = (lambda name: op.setting(context, name)) if op else (lambda name: getattr(s, name))  # noqa: E731
    obj = bridge.new_object(src, name, V, F, collection, pairs if get("join_quads") else None)
    if get("transfer_data"):
        bridge.assign_materials(obj, src, arrays["V"], arrays["F"], arrays["mat"])
        bridge.write_uvs(obj, src, arrays["V"], arrays["F"], uvs)
    bridge.finish(obj, src, sharp_angle=get("sharp_angle") if get("mark_sharp") else None,
                  transfer=get("transfer_data"))
    if s.hide_original:
        src.hide_set(True)
    return obj


#: ``context.mode`` values the operators run from: the objects' own data is current in
#: each once back in Object mode (Edit mode's edits are flushed by the switch)
MODES = {"OBJECT": "Object", "EDIT_MESH": "Edit", "SCULPT": "Sculpt", "PAINT_WEIGHT": "Weight Paint",
         "PAINT_VERTEX": "Vertex Paint", "PAINT_TEXTURE": "Texture Paint", "EDIT_CURVE": "Edit",
         "EDIT_SURFACE": "Edit", "EDIT_TEXT": "Edit", "EDIT_METABALL": "Edit"}


def _why_not(context, transfer: bool = False) -> str | None:
    """Why the operators cannot run in ``context`` (their ``poll`` message), or ``None``."""
    if _ACTIVE:
        return "TriFlow is running: wait for it to finish or press ESC"
    if context.mode not in MODES:
        return (f"not available in {context.mode.replace('_', ' ').title()} mode: switch to Object, "
                "Edit or Sculpt mode")
    geometry = [o for o in context.selected_objects if o.type in bridge.GEOMETRY_TYPES]
    if transfer:
        guide = context.view_layer.objects.active
        if guide is None or guide.type != "MESH" or not guide.select_get():
            return "select the new geometry, then the guide mesh last (active)"
        if not [o for o in geometry if o is not guide]:
            return "select the new geometry too: the guide mesh is the active object"
    elif not geometry:
        return "select one or more objects with geometry (mesh, curve, surface, text or metaball)"
    return None


class _Mode:
    """Object mode for the run, and back afterwards: the active object's mode, its objects
    in it (Edit mode edits several), selected and active again as they were."""

    def __init__(self, context):
        ob = context.view_layer.objects.active
        self.mode = ob.mode if ob is not None and context.mode != "OBJECT" else None
        self.active = ob
        self.selected = list(context.selected_objects)
        if self.mode:
            bpy.ops.object.mode_set(mode="OBJECT")

    def restore(self, context):
        try:
            if not self.mode or self.active is None or self.active.name not in context.view_layer.objects:
                return
        except ReferenceError:                   # deleted during the run
            return
        for o in context.selected_objects:
            o.select_set(False)
        for o in self.selected:
            try:
                if o.name in context.view_layer.objects:
                    o.select_set(True)
            except ReferenceError:
                pass
        context.view_layer.objects.active = self.active
        bpy.ops.object.mode_set(mode=self.mode)


def _remove_new(before: dict) -> None:
    """Remove the objects, then meshes, then collections not in ``before`` (``{kind: set}``)."""
    for kind in ("objects", "meshes", "collections"):
        coll = getattr(bpy.data, kind)
        for item in [x for x in coll if x not in before[kind]]:
            coll.remove(item)


class _TriflowOperator:
    bl_options = {"REGISTER", "UNDO"}
    _transfer = False

    @classmethod
    def poll(cls, context):
        why = _why_not(context, cls._transfer)
        if why:
            cls.poll_message_set(why)
        return why is None

    def requests(self, context) -> list[_Request]:
        raise NotImplementedError

    # -- synchronous path ---------------------------------------------------------
    def execute(self, context):
        mode = _Mode(context)
        try:
            return self._execute(context)
        finally:
            mode.restore(context)

    def _execute(self, context):
        try:
            reqs = self.requests(context)
            self._threads(context)
            results = []
            wm = context.window_manager
            wm.progress_begin(0, len(reqs))
            try:
                for k, r in enumerate(reqs):
                    results.append(self._run_in_process(r) if _in_process(r) else self._run_in_worker(context, r))
                    wm.progress_update(k + 1)
            finally:
                wm.progress_end()
        except TriflowError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return self._build(context, reqs, results)

    def _run_in_process(self, r: _Request) -> dict:
        from ..retopo import load_reuse, save_reuse
        from ..tasks import run_task
        reuse = load_reuse(r.field) if r.field else None
        out = run_task(r.kind, r.params, r.arrays, self._print_progress,
                       **({"reuse": reuse} if reuse is not None else {}))
        if reuse:
            save_reuse(reuse, r.field)
        return out

    def _run_in_worker(self, context, r: _Request) -> dict:
        """``r`` in a worker, waited for (the redo panel's path: the field is kept)."""
        from .jobs import Job
        python, env = self._worker(context)
        job = Job(r.kind, r.params, r.arrays, python=python, env=env, field=r.field).start()
        try:
            job.wait()
            return job.result()
        finally:
            job.cleanup()

    def _build(self, context, reqs, results):
        before = {k: set(getattr(bpy.data, k)) for k in ("objects", "meshes", "collections")}
        made = []
        try:
            _sources_alive(reqs)
            for r, res in zip(reqs, results):
                made += r.build(context, res)
        except Exception as exc:            # anything made so far goes: the file stays as it was
            _remove_new(before)
            self.report({"ERROR"}, f"TriFlow: {exc}")
            return {"CANCELLED"}
        for w in {str(w) for res in results for w in res.get("warnings", [])}:
            self.report({"WARNING"}, w)
        bpy.ops.object.select_all(action="DESELECT")
        for o in made:
            o.select_set(True)
        if made:
            context.view_layer.objects.active = made[0]
        self.report({"INFO"}, f"TriFlow: made {', '.join(o.name for o in made)}")
        return {"FINISHED"}

    @staticmethod
    def _print_progress(stage, fraction):
        if bpy.app.background and fraction <= 0.0:
            print(f"  triflow: {stage} ...", flush=True)

    @staticmethod
    def _threads(context):
        pr = prefs.get(context)
        if pr is not None and pr.threads:
            from ..model.generate import set_threads
            set_threads(int(pr.threads))

    @staticmethod
    def _worker(context):
        """The worker's Python (the preferences' External Python, else Blender's) and its
        environment's thread count."""
        pr = prefs.get(context)
        python = bpy.path.abspath(pr.external_python) if pr and pr.external_python else None
        n = str(pr.threads) if pr and pr.threads else None
        return python, ({"TRIFLOW_THREADS": n, "OMP_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n} if n else None)

    # -- modal path -----------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background:
            return self.execute(context)
        self._mode = _Mode(context)
        try:
            self._reqs = self.requests(context)
        except TriflowError as exc:
            self._mode.restore(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        self._python, self._env = self._worker(context)
        self._results, self._job, self._aborted = [], None, None
        self._start_next()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        _ACTIVE.append(self)
        return {"RUNNING_MODAL"}

    def _start_next(self):
        from .jobs import Job
        r = self._reqs[len(self._results)]
        self._job = Job(r.kind, r.params, r.arrays, python=self._python, env=self._env, field=r.field).start()

    def abort(self, why: str) -> None:
        """End the run from outside (a file load, an undo): the worker is killed now, the
        next event ends the operator with ``why`` as a warning."""
        self._aborted = why
        self._end_job()

    def _end_job(self):
        if self._job is not None:
            self._job.cancel()
            self._job.cleanup()
            self._job = None

    def _stop(self, context):
        if self in _ACTIVE:
            _ACTIVE.remove(self)
        self._end_job()
        wm = context.window_manager
        if self._timer is not None:
            wm.event_timer_remove(self._timer)
            self._timer = None
        wm.progress_end()
        if context.workspace is not None:
            context.workspace.status_text_set(None)
        self._mode.restore(context)

    def cancel(self, context):
        """Blender ends the run (a file load, Blender quitting, the window closed): the worker
        is killed and its files removed; nothing is made."""
        self._stop(context)

    def modal(self, context, event):
        if event.type == "ESC" or self._aborted:
            self._stop(context)
            self.report({"WARNING"}, f"TriFlow: {self._aborted or 'cancelled'}; nothing was changed")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        st = self._job.poll()
        n = len(self._reqs)
        done = (len(self._results) + st.fraction) / n
        context.window_manager.progress_update(int(100 * done))
        context.workspace.status_text_set(f"TriFlow: {st.stage} ({100 * done:.0f} %) — ESC to cancel")
        if st.state == "running":
            return {"RUNNING_MODAL"}
        try:
            self._results.append(self._job.result())
        except TriflowError as exc:
            self._stop(context)
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        finally:
            if self._job is not None:
                self._job.cleanup()
        if len(self._results) < n:
            self._start_next()
            return {"RUNNING_MODAL"}
        self._job = None
        out = self._build(context, self._reqs, self._results)
        self._stop(context)
        return out


def abort_all(why: str) -> None:
    """:meth:`_TriflowOperator.abort` every running operator."""
    for op in list(_ACTIVE):
        op.abort(why)


def _count(join: bool) -> str:
    """What the panel's face counts count: the polygons Blender's statistics show, which are
    quads and triangles with Join Triangles into Quads on, triangles with it off."""
    return "polygons" if join else "triangles"


#: the redo panel's values start from the panel's at each click (not remembered between clicks)
_REDO = {"options": {"SKIP_SAVE"}}


class TRIFLOW_OT_retopologize(_TriflowOperator, bpy.types.Operator):
    """Retopologize each selected object with the learned model into <name>_retopo
    (at most the target face count)"""
    bl_idname = "triflow.retopologize"
    bl_label = "Retopologize"

    # the redo panel offers what re-uses the sampled field (kept in a file per object:
    # a re-extraction in a worker, no networks); a new seed or resolution goes through the panel
    faces: IntProperty(name="Target Faces", default=PANEL_FACES, min=4, soft_max=50000, **_REDO,
                       description="Faces of the result as Blender's statistics show them (quads and "
                                   "triangles with Join Triangles into Quads on), matched to 95–100 % and capped")
    lambda_t: FloatProperty(name="λt (topology weight)", default=DEFAULTS["lambda_t"], min=0.0, max=10.0, **_REDO,
                             description="Pull of the vertices towards the predicted ones (0: the surface fit places them)")
    join_quads: BoolProperty(name="Join Triangles into Quads", default=True, **_REDO,
                             description="Join the result's triangle pairs into quads (normals within 40°, "
                                         "corners within 90° ± 40°)")
    mark_sharp: BoolProperty(name="Smooth by Angle", default=True, **_REDO,
                             description="Smooth shading with sharp edges above the angle")
    sharp_angle: FloatProperty(name="Angle", default=math.radians(30.0), min=0.0, max=math.pi, subtype="ANGLE",
                               **_REDO, description="Edges whose faces meet above this angle are sharp")
    transfer_data: BoolProperty(name="Transfer UVs, Materials, Normals", default=True, **_REDO,
                                description="Carry the original's UVs, materials and custom normals over "
                                            "to the result (nearest face)")
    # the triangle count the field was sampled for: kept by a redo, so a new face count
    # re-extracts the same field (0: from the face count)
    condition: IntProperty(name="Conditioned On", default=0, min=0, options={"HIDDEN", "SKIP_SAVE"},
                           description="Triangles the model's field was sampled for (0: from Target Faces)")

    def setting(self, context, name):
        """The operator's value once set (redo panel, invoke), else the scene's."""
        return getattr(self, name) if self.properties.is_property_set(name) else getattr(context.scene.triflow, name)

    def invoke(self, context, event):
        for name in ("faces", "lambda_t", "join_quads", "mark_sharp", "sharp_angle", "transfer_data"):
            if not self.properties.is_property_set(name):
                setattr(self, name, getattr(context.scene.triflow, name))
        return super().invoke(context, event)

    def requests(self, context):
        o = _common(context).replace(faces=int(self.setting(context, "faces")),
                                     lambda_t=float(self.setting(context, "lambda_t")),
                                     count=_count(self.setting(context, "join_quads")))
        if self.condition:
            o = o.replace(condition=self.condition)
        else:                                  # kept for the redo panel
            self.condition = o.conditioned_on
        o = o.as_budget()                      # the slider is a budget
        dg = context.evaluated_depsgraph_get()
        reqs = []
        for src in _geometry_selection(context):
            arrays, uvs = _source(src, dg)

            def build(context, res, src=src, source=(arrays, uvs)):
                return [_make(context, src, f"{src.name}_retopo", res["V"], res["F"], res["pairs"], source, self)]
            reqs.append(_Request("retopo", _local(o, src).params(), arrays, build, [src], field_path(src.name)))
        return reqs


def _lod_collection(context, src):
    """``<src>_LODs``, emptied for a rerun (its objects removed, and their meshes where
    nothing else uses them), or made under ``src``'s first collection; so a rerun
    replaces the LODs instead of adding ``<src>_LODs.001``."""
    coll = bpy.data.collections.get(f"{src.name}_LODs")
    if coll is None:
        coll = bpy.data.collections.new(f"{src.name}_LODs")
    for obj in list(coll.objects):
        me = obj.data
        bpy.data.objects.remove(obj)
        if isinstance(me, bpy.types.Mesh) and me.users == 0:
            bpy.data.meshes.remove(me)
    if coll.users == 0:                          # new, or unlinked by the user: under the source again
        parent = src.users_collection[0] if src.users_collection else context.scene.collection
        parent.children.link(coll)
    return coll


class TRIFLOW_OT_generate_lods(_TriflowOperator, bpy.types.Operator):
    """Generate <name>_LOD0..n, each sampled for its own budget and capped at it"""
    bl_idname = "triflow.generate_lods"
    bl_label = "Generate LODs"

    def requests(self, context):
        budgets = props.budgets(context.scene.triflow.lod_budgets)
        dg = context.evaluated_depsgraph_get()
        reqs = []
        for src in _geometry_selection(context):
            arrays, uvs = _source(src, dg)
            p = {**_local(_common(context).replace(count=_count(context.scene.triflow.join_quads)), src).params(),
                 "budgets": budgets}

            def build(context, res, src=src, source=(arrays, uvs)):
                coll = _lod_collection(context, src)
                out = []
                for k in range(len(budgets)):
                    out.append(_make(context, src, f"{src.name}_LOD{k}", res[f"V{k}"], res[f"F{k}"],
                                     res[f"pairs{k}"], source, collection=coll))
                return out
            reqs.append(_Request("lods", p, arrays, build, [src]))
        return reqs


class TRIFLOW_OT_transfer_topology(_TriflowOperator, bpy.types.Operator):
    """Re-fit the active object's topology (the guide) onto each other selected object"""
    bl_idname = "triflow.transfer_topology"
    bl_label = "Transfer Topology"
    _transfer = True

    def requests(self, context):
        guide = context.view_layer.objects.active
        if guide is None or guide.type != "MESH":
            raise TriflowError("the active object must be the guide mesh (an existing low-poly)")
        targets = [o for o in context.selected_objects if o is not guide]
        if not targets:
            raise TriflowError("select the new geometry, then the guide mesh last (active)")
        for o in targets:
            bridge.check_object(o)
        dg = context.evaluated_depsgraph_get()
        gV, gF, _ = bridge.mesh_arrays(guide, dg)
        # where every triangle of the guide's polygons comes back, so do its polygons (quads and
        # n-gons alike): the result is the guide's own mesh, moved, when nothing between it and
        # its arrays renumbers the vertices
        keep_ok = not guide.modifiers and len(gV) == len(guide.data.vertices)
        # the guide's exact field is worth following: TransferOptions' own λt, as on the CLI
        from ..options import TransferOptions
        o = _common(context)
        params = TransferOptions(resolution=o.resolution, tau=o.tau, one_sheet=o.one_sheet).params()
        reqs = []
        for src in targets:
            arrays, uvs = _source(src, dg)
            arrays.update(guide_V=gV, guide_F=gF)

            def build(context, res, src=src, source=(arrays, uvs)):
                name = f"{src.name}_retopo"
                if keep_ok and bool(res["guide_faces_kept"][0]):
                    return [bridge.copy_with_positions(guide, name, res["V"])]
                return [_make(context, src, name, res["V"], res["F"], res["pairs"], source)]
            reqs.append(_Request("transfer", params, arrays, build, [src, guide]))
        return reqs


CLASSES = (TRIFLOW_OT_retopologize, TRIFLOW_OT_generate_lods, TRIFLOW_OT_transfer_topology)
