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
from bpy.props import BoolProperty, FloatProperty

from ..errors import TriflowError
from ..options import DEFAULTS
from . import bridge, prefs, props


class _Request:
    """One job: ``kind``, ``params``, ``arrays`` and what to build from its result;
    ``reuse`` keeps a retopo job's field, band and proxy for the redo panel."""

    def __init__(self, kind, params, arrays, build, reuse=None):
        self.kind, self.params, self.arrays, self.build = kind, params, arrays, build
        self.reuse = reuse


#: per source object, the last synchronous retopo's sampled field, band and proxy
_REUSE: dict = {}


def _common(context):
    """The panel's options with the preferences' weights folder and default device."""
    o = props.options(context.scene.triflow, getattr(context.window_manager, "triflow", None))
    pr = prefs.get(context)
    if pr is not None and pr.weights:
        o = o.replace(weights=bpy.path.abspath(pr.weights))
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


def _finish(context, obj, src, V, F, arrays, op=None):
    s = context.scene.triflow
    quads = op.setting(context, "join_quads") if op else s.join_quads
    sharp = op.setting(context, "mark_sharp") if op else s.mark_sharp
    if s.transfer_data:
        bridge.assign_materials(obj, src, V, F, arrays["V"], arrays["F"], arrays["mat"])
    bridge.finish(obj, src, quads=quads, sharp_angle=s.sharp_angle if sharp else None,
                  transfer=s.transfer_data)
    if s.hide_original:
        src.hide_set(True)


#: ``context.mode`` values the operators run from: the objects' own data is current in
#: each once back in Object mode (Edit mode's edits are flushed by the switch)
MODES = {"OBJECT": "Object", "EDIT_MESH": "Edit", "SCULPT": "Sculpt", "PAINT_WEIGHT": "Weight Paint",
         "PAINT_VERTEX": "Vertex Paint", "PAINT_TEXTURE": "Texture Paint", "EDIT_CURVE": "Edit",
         "EDIT_SURFACE": "Edit", "EDIT_TEXT": "Edit", "EDIT_METABALL": "Edit"}


def _why_not(context, transfer: bool = False) -> str | None:
    """Why the operators cannot run in ``context`` (their ``poll`` message), or ``None``."""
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
        if not self.mode or self.active is None or self.active.name not in context.view_layer.objects:
            return
        for o in context.selected_objects:
            o.select_set(False)
        for o in self.selected:
            if o.name in context.view_layer.objects:
                o.select_set(True)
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
        from ..tasks import run_task
        try:
            reqs = self.requests(context)
            self._threads(context)
            results = []
            wm = context.window_manager
            wm.progress_begin(0, len(reqs))
            try:
                for k, r in enumerate(reqs):
                    results.append(run_task(r.kind, r.params, r.arrays, self._print_progress,
                                            **({"reuse": r.reuse} if r.reuse is not None else {})))
                    wm.progress_update(k + 1)
            finally:
                wm.progress_end()
        except TriflowError as exc:
            self.report({"ERROR"}, str(exc))
            return {"CANCELLED"}
        return self._build(context, reqs, results)

    def _build(self, context, reqs, results):
        before = {k: set(getattr(bpy.data, k)) for k in ("objects", "meshes", "collections")}
        made = []
        try:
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
        pr = prefs.get(context)
        self._python = bpy.path.abspath(pr.external_python) if pr and pr.external_python else None
        n = str(pr.threads) if pr and pr.threads else None
        self._env = dict(os.environ, TRIFLOW_THREADS=n, OMP_NUM_THREADS=n, OPENBLAS_NUM_THREADS=n) if n else None
        self._results, self._job = [], None
        self._start_next()
        wm = context.window_manager
        self._timer = wm.event_timer_add(0.2, window=context.window)
        wm.progress_begin(0, 100)
        wm.modal_handler_add(self)
        return {"RUNNING_MODAL"}

    def _start_next(self):
        from .jobs import Job
        r = self._reqs[len(self._results)]
        self._job = Job(r.kind, r.params, r.arrays, python=self._python, env=self._env).start()

    def _stop(self, context):
        wm = context.window_manager
        wm.event_timer_remove(self._timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        self._mode.restore(context)

    def modal(self, context, event):
        if event.type == "ESC":
            self._job.cancel()
            self._job.cleanup()
            self._stop(context)
            self.report({"WARNING"}, "TriFlow: cancelled; nothing was changed")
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
            self._job.cleanup()
        if len(self._results) < n:
            self._start_next()
            return {"RUNNING_MODAL"}
        context.workspace.status_text_set(None)
        out = self._build(context, self._reqs, self._results)
        self._stop(context)
        return out


class TRIFLOW_OT_retopologize(_TriflowOperator, bpy.types.Operator):
    """Retopologize each selected object with the learned model into <name>_retopo
    (at most the target face count)"""
    bl_idname = "triflow.retopologize"
    bl_label = "Retopologize"

    # the redo panel offers only what re-uses the cached field (a re-extraction in a
    # second); a new face count, seed or resolution goes through the panel again
    lambda_t: FloatProperty(name="λt (topology weight)", default=DEFAULTS["lambda_t"], min=0.0, max=10.0,
                             description="Pull of the vertices towards the predicted ones (0: the surface fit places them)")
    join_quads: BoolProperty(name="Join Triangles into Quads", default=True,
                             description="Join the result's triangle pairs into quads (within 40°)")
    mark_sharp: BoolProperty(name="Smooth by Angle", default=True,
                             description="Smooth shading with sharp edges above the panel's angle")

    def setting(self, context, name):
        """The operator's value once set (redo panel, invoke), else the scene's."""
        return getattr(self, name) if self.properties.is_property_set(name) else getattr(context.scene.triflow, name)

    def invoke(self, context, event):
        for name in ("lambda_t", "join_quads", "mark_sharp"):
            if not self.properties.is_property_set(name):
                setattr(self, name, getattr(context.scene.triflow, name))
        return super().invoke(context, event)

    def requests(self, context):
        dg = context.evaluated_depsgraph_get()
        reqs = []
        for src in _geometry_selection(context):
            V, F, mat = bridge.mesh_arrays(src, dg)
            arrays = {"V": V, "F": F, "mat": mat}

            def build(context, res, src=src, arrays=arrays):
                obj = bridge.new_object(src, f"{src.name}_retopo", res["V"], res["F"])
                _finish(context, obj, src, res["V"], res["F"], arrays, self)
                return [obj]
            o = _common(context)
            o = o.replace(lambda_t=float(self.setting(context, "lambda_t"))).as_budget()   # the slider is a budget
            reqs.append(_Request("retopo", o.params(), arrays, build, _REUSE.setdefault(src.name, {})))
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
            V, F, mat = bridge.mesh_arrays(src, dg)
            arrays = {"V": V, "F": F, "mat": mat}
            p = {**_common(context).params(), "budgets": budgets}

            def build(context, res, src=src, arrays=arrays):
                coll = _lod_collection(context, src)
                out = []
                for k in range(len(budgets)):
                    obj = bridge.new_object(src, f"{src.name}_LOD{k}", res[f"V{k}"], res[f"F{k}"], coll)
                    _finish(context, obj, src, res[f"V{k}"], res[f"F{k}"], arrays)
                    out.append(obj)
                return out
            reqs.append(_Request("lods", p, arrays, build))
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
        if len(guide.data.polygons) != len(gF) or any(p.loop_total != 3 for p in guide.data.polygons):
            keep_ok = False                    # quads in the guide: its faces cannot come back as is
        else:
            keep_ok = not guide.modifiers
        # the guide's exact field is worth following: TransferOptions' own λt, as on the CLI
        from ..options import TransferOptions
        o = _common(context)
        params = TransferOptions(resolution=o.resolution, tau=o.tau, one_sheet=o.one_sheet).params()
        reqs = []
        for src in targets:
            V, F, mat = bridge.mesh_arrays(src, dg)
            arrays = {"guide_V": gV, "guide_F": gF, "V": V, "F": F, "mat": mat}

            def build(context, res, src=src, arrays=arrays):
                name = f"{src.name}_retopo"
                if keep_ok and bool(res["guide_faces_kept"][0]):
                    return [bridge.copy_with_positions(guide, name, res["V"])]
                obj = bridge.new_object(src, name, res["V"], res["F"])
                _finish(context, obj, src, res["V"], res["F"], arrays)
                return [obj]
            reqs.append(_Request("transfer", params, arrays, build))
        return reqs


CLASSES = (TRIFLOW_OT_retopologize, TRIFLOW_OT_generate_lods, TRIFLOW_OT_transfer_topology)
