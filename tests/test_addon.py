"""The Blender operators with the real bpy module (background mode, so ``execute``
runs synchronously), registered from the source tree. Extraction at 64³ and 3 sampling
steps keep each run to seconds; the bounds below hold at that resolution."""

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import triflow  # noqa: E402


@pytest.fixture(scope="module", autouse=True)
def addon():
    triflow.register()
    yield
    triflow.unregister()


@pytest.fixture()
def scene():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    s = bpy.context.scene.triflow
    s.resolution, s.steps, s.faces = 64, 3, 300
    s.weights = "DRAFT"        # the operators' plumbing at the draft networks' speed (test_extension: fine)
    s.join_quads = False
    return bpy.context.scene


def _select(*objs, active=None):
    bpy.ops.object.select_all(action="DESELECT")
    for o in objs:
        o.select_set(True)
    bpy.context.view_layer.objects.active = active or objs[0]


def _data(obj):
    me = obj.data
    co = np.empty(3 * len(me.vertices))
    me.vertices.foreach_get("co", co)
    lv = np.empty(len(me.loops), np.int64)
    me.loops.foreach_get("vertex_index", lv)
    return co.tobytes() + lv.tobytes()


def _tris(obj):
    obj.data.calc_loop_triangles()
    return len(obj.data.loop_triangles)


def _valid(obj):
    from triflow.extraction import metrics
    me = obj.data
    me.calc_loop_triangles()
    F = np.empty(3 * len(me.loop_triangles), np.int64)
    me.loop_triangles.foreach_get("vertices", F)
    F = F.reshape(-1, 3)
    assert len(F) >= 4 and metrics.edge_stats(F)["nonmanifold_edge_ratio"] == 0.0
    assert not me.validate()


def _suzanne():
    bpy.ops.mesh.primitive_monkey_add(location=(1.0, 2.0, 0.5), rotation=(0.3, 0.0, 0.7))
    ob = bpy.context.active_object
    m = ob.modifiers.new("sub", "SUBSURF")
    m.levels = 2
    return ob


def test_retopologize_suzanne_places_a_new_object_like_the_original(scene):
    ob = _suzanne()
    empty = bpy.data.objects.new("rig", None)
    scene.collection.objects.link(empty)
    empty.location = (0.0, 0.0, 3.0)
    ob.parent = empty
    before = _data(ob)
    _select(ob)
    assert bpy.ops.triflow.retopologize("INVOKE_DEFAULT") == {"FINISHED"}
    new = bpy.data.objects["Suzanne_retopo"]
    assert new.parent is empty and set(new.users_collection) == set(ob.users_collection)
    assert np.allclose(np.array(new.matrix_world), np.array(ob.matrix_world))
    _valid(new)
    assert 0.9 * 300 <= _tris(new) <= 300                # the slider: 90–100 % (at 64³)
    assert _data(ob) == before and len(ob.modifiers) == 1
    # geometry is where the original is, in world space
    wn = np.array([new.matrix_world @ v.co for v in new.data.vertices])
    ev = ob.evaluated_get(bpy.context.evaluated_depsgraph_get()).to_mesh()
    wo = np.array([ob.matrix_world @ v.co for v in ev.vertices])
    ext = np.ptp(wo, axis=0).max()
    assert np.abs(wn.min(0) - wo.min(0)).max() < 0.05 * ext
    assert np.abs(wn.max(0) - wo.max(0)).max() < 0.05 * ext


def test_two_objects_curve_and_modifier_stack(scene):
    bpy.ops.mesh.primitive_cube_add(location=(4, 0, 0))
    cube = bpy.context.active_object
    cube.modifiers.new("bevel", "BEVEL").width = 0.2
    cube.modifiers.new("sub", "SUBSURF").levels = 1
    bpy.ops.curve.primitive_bezier_circle_add(location=(-4, 0, 0))
    curve = bpy.context.active_object
    curve.data.bevel_depth = 0.3
    _select(cube, curve)
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    for name in ("Cube_retopo", f"{curve.name}_retopo"):
        _valid(bpy.data.objects[name])
        assert 0.9 * 300 <= _tris(bpy.data.objects[name]) <= 300


def test_lods_are_capped_and_collected(scene, monkeypatch):
    ob = _suzanne()
    scene.triflow.lod_budgets = "400,120"
    from triflow.model import generate
    from triflow.triflow_addon import props
    assert props.options(scene.triflow).views is None           # 0: the weights' own
    assert props.options(scene.triflow).up == "z"               # Blender's world, turned for the model
    scene.triflow.views = 1                                       # the panel's views reach the sampler
    seen, real = [], generate.predict_nvf
    monkeypatch.setattr(generate, "predict_nvf", lambda *a, **k: (seen.append(a[7]), real(*a, **k))[1])
    _select(ob)
    assert bpy.ops.triflow.generate_lods() == {"FINISHED"}
    assert seen == [1, 1]
    coll = bpy.data.collections["Suzanne_LODs"]
    names = sorted(o.name for o in coll.objects)
    assert names == ["Suzanne_LOD0", "Suzanne_LOD1"]
    assert _tris(bpy.data.objects["Suzanne_LOD0"]) <= 400
    assert _tris(bpy.data.objects["Suzanne_LOD1"]) <= 120
    for n in names:
        _valid(bpy.data.objects[n])
    # a rerun replaces the LODs in their own collection: no Suzanne_LODs.001, no LOD0.001,
    # the old meshes gone with their objects
    old_mesh = bpy.data.objects["Suzanne_LOD0"].data.name
    scene.triflow.lod_budgets = "300"
    _select(ob)
    assert bpy.ops.triflow.generate_lods() == {"FINISHED"}
    assert [c.name for c in bpy.data.collections if c.name.startswith("Suzanne_LODs")] == ["Suzanne_LODs"]
    assert sorted(o.name for o in coll.objects) == ["Suzanne_LOD0"] and _tris(coll.objects[0]) <= 300
    assert "Suzanne_LOD1" not in bpy.data.objects
    assert not any(m.name.startswith("Suzanne_LOD") and m.users == 0 for m in bpy.data.meshes)
    assert old_mesh not in bpy.data.meshes or bpy.data.meshes[old_mesh].users > 0
    # joined into quads, a budget counts the faces Blender shows: more triangles than it
    scene.triflow.join_quads = True
    _select(ob)
    assert bpy.ops.triflow.generate_lods() == {"FINISHED"}
    lod = coll.objects[0]
    assert 0.9 * 300 <= len(lod.data.polygons) <= 300 < _tris(lod)


@pytest.mark.parametrize("quads", [False, True])
def test_transfer_keeps_the_guides_uvs(scene, monkeypatch, quads):
    """The guide's own mesh, moved: triangles, or quads (its polygons come back whole)."""
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    guide = bpy.context.active_object
    guide.name = "cage"
    if not quads:
        bpy.ops.object.mode_set(mode="EDIT")
        bpy.ops.mesh.quads_convert_to_tris()
        bpy.ops.object.mode_set(mode="OBJECT")
    uv = np.empty(2 * len(guide.data.loops))
    guide.data.uv_layers[0].data.foreach_get("uv", uv)
    target = guide.copy()
    target.data = guide.data.copy()
    target.name = "sculpt"
    scene.collection.objects.link(target)
    target.modifiers.new("sub", "SUBSURF").levels = 3
    target.modifiers["sub"].subdivision_type = "SIMPLE"
    _select(target, guide, active=guide)
    from triflow import tasks
    from triflow.options import TransferOptions
    seen, real = [], tasks.run_task
    monkeypatch.setattr(tasks, "run_task",
                        lambda kind, params, *a, **k: (seen.append(params), real(kind, params, *a, **k))[1])
    scene.triflow.lambda_t = 0.0                       # retopo's pull; the transfer keeps its own, as the CLI
    assert bpy.ops.triflow.transfer_topology() == {"FINISHED"}
    assert seen == [TransferOptions(resolution=scene.triflow.resolution).params()]
    out = bpy.data.objects["sculpt_retopo"]
    assert len(out.data.polygons) == (6 if quads else 12) and out.data.uv_layers
    got = np.empty_like(uv)
    out.data.uv_layers[0].data.foreach_get("uv", got)
    assert np.array_equal(got, uv)


@pytest.mark.parametrize("case", ["nothing", "camera", "empty mesh", "degenerate mesh", "bad budgets"])
def test_errors_leave_the_scene_unchanged(scene, case):
    if case == "camera":                     # with geometry beside it (alone, poll greys the button out)
        ob = _suzanne()
        bpy.ops.object.camera_add()
        _select(bpy.context.active_object, ob)
        match = "not geometry"
    elif case == "empty mesh":
        me = bpy.data.meshes.new("void")
        ob = bpy.data.objects.new("void", me)
        scene.collection.objects.link(ob)
        _select(ob)
        match = "no faces"
    elif case == "degenerate mesh":
        me = bpy.data.meshes.new("flat")
        me.from_pydata([(0, 0, 0), (1, 0, 0), (2, 0, 0), (3, 0, 0)], [], [(0, 1, 2), (1, 2, 3)])
        ob = bpy.data.objects.new("flat", me)
        scene.collection.objects.link(ob)
        _select(ob)
        match = "degenerate"
    elif case == "bad budgets":
        ob = _suzanne()
        _select(ob)
        scene.triflow.lod_budgets = "100,x"
        match = "LOD budgets must be"
    else:
        bpy.ops.object.select_all(action="DESELECT")
        match = "select one or more objects with geometry"       # the poll message
    names = sorted(o.name for o in bpy.data.objects)
    meshes = len(bpy.data.meshes)
    op = bpy.ops.triflow.generate_lods if case == "bad budgets" else bpy.ops.triflow.retopologize
    with pytest.raises(RuntimeError, match=match):
        op()
    assert sorted(o.name for o in bpy.data.objects) == names and len(bpy.data.meshes) == meshes


def test_undo_removes_the_result(scene):
    ob = _suzanne()
    _select(ob)
    bpy.ops.ed.undo_push(message="before TriFlow")
    # the UI runs operators with an undo push; from Python that is the second argument
    assert bpy.ops.triflow.retopologize("EXEC_DEFAULT", True) == {"FINISHED"}
    assert "Suzanne_retopo" in bpy.data.objects
    with bpy.context.temp_override(window=bpy.context.window_manager.windows[0]):
        bpy.ops.ed.undo()
    assert "Suzanne_retopo" not in bpy.data.objects and "Suzanne" in bpy.data.objects


def test_weights_that_fail_to_load_are_reported(scene, tmp_path, monkeypatch):
    import shutil
    from types import SimpleNamespace
    from triflow.model.generate import BUNDLED
    from triflow.triflow_addon import prefs
    bad = tmp_path / "w"
    shutil.copytree(BUNDLED, bad, ignore=shutil.ignore_patterns("*.ckpt.pt", "*.png"))
    raw = bytearray((bad / "flow.safetensors").read_bytes())
    raw[100] ^= 0xFF
    (bad / "flow.safetensors").write_bytes(bytes(raw))
    monkeypatch.setattr(prefs, "get", lambda context: SimpleNamespace(
        weights=str(bad), threads=0, external_python="", device="CPU"))
    ob = _suzanne()
    _select(ob)
    names = sorted(o.name for o in bpy.data.objects)
    with pytest.raises(RuntimeError, match="does not match its recorded sha256"):
        bpy.ops.triflow.retopologize()
    assert sorted(o.name for o in bpy.data.objects) == names


def test_redo_with_a_new_lambda_reuses_the_field(scene, monkeypatch):
    ob = _suzanne()
    _select(ob)
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    first = bpy.data.objects["Suzanne_retopo"]
    n1 = len(first.data.polygons)
    bpy.data.objects.remove(first)
    # the second run must not sample again: make sampling impossible
    from triflow.model import generate
    monkeypatch.setattr(generate, "predict_nvf", lambda *a, **k: (_ for _ in ()).throw(AssertionError))
    _select(bpy.data.objects["Suzanne"])
    assert bpy.ops.triflow.retopologize(lambda_t=2.0, join_quads=True, mark_sharp=False) == {"FINISHED"}
    again = bpy.data.objects["Suzanne_retopo"]
    _valid(again)
    assert any(len(p.vertices) == 4 for p in again.data.polygons) or len(again.data.polygons) != n1
    # the geometry tolerance off (0: one vertex a region) re-extracts the same field too
    from triflow.triflow_addon import props
    assert props.options(bpy.context.scene.triflow).tolerance == 0.5
    bpy.context.scene.triflow.tolerance = 0.0
    assert props.options(bpy.context.scene.triflow).tolerance is None
    bpy.data.objects.remove(again)
    _select(bpy.data.objects["Suzanne"])
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    strict = bpy.data.objects["Suzanne_retopo"]
    _valid(strict)
    assert _tris(strict) <= bpy.context.scene.triflow.faces


@pytest.mark.parametrize("one_sheet", [True, False])
def test_an_open_sheet_comes_back_one_sheet_or_as_its_shell(scene, one_sheet):
    from triflow.extraction import metrics
    bpy.ops.mesh.primitive_grid_add(x_subdivisions=12, y_subdivisions=12, size=2.0)
    ob = bpy.context.active_object
    m = ob.modifiers.new("bend", "SIMPLE_DEFORM")
    m.deform_method, m.deform_axis, m.angle = "BEND", "Y", 1.0
    scene.triflow.one_sheet = one_sheet
    scene.triflow.resolution = 128                     # the layers of its shell 2 voxels apart
    _select(ob)
    assert bpy.ops.triflow.retopologize("INVOKE_DEFAULT") == {"FINISHED"}
    new = bpy.data.objects["Grid_retopo"]
    new.data.calc_loop_triangles()
    F = np.empty(3 * len(new.data.loop_triangles), np.int64)
    new.data.loop_triangles.foreach_get("vertices", F)
    st = metrics.edge_stats(F.reshape(-1, 3))
    assert st["nonmanifold_edge_ratio"] == 0.0 and not new.data.validate()
    assert (st["boundary_edge_ratio"] > 0) == one_sheet
    assert 0.9 * 300 <= _tris(new) <= 300


@pytest.mark.parametrize("mode", ["EDIT", "SCULPT"])
def test_retopologize_from_edit_and_sculpt_mode(scene, mode):
    import bmesh
    ob = _suzanne()
    _select(ob)
    bpy.ops.object.mode_set(mode="EDIT")
    bm = bmesh.from_edit_mesh(ob.data)                 # an edit not yet flushed to the mesh
    for v in bm.verts:
        v.co.x += 2.0
    bmesh.update_edit_mesh(ob.data)
    if mode == "SCULPT":
        bpy.ops.object.mode_set(mode="SCULPT")
    assert bpy.ops.triflow.retopologize.poll()
    assert bpy.ops.triflow.retopologize("INVOKE_DEFAULT") == {"FINISHED"}
    assert ob.mode == mode and bpy.context.view_layer.objects.active is ob      # back where the user was
    made = [o for o in bpy.data.objects if o.name.startswith("Suzanne_retopo")]
    assert [o.name for o in made] == ["Suzanne_retopo"] and len(bpy.data.meshes) == 2
    bpy.ops.object.mode_set(mode="OBJECT")
    wn = np.array([made[0].matrix_world @ v.co for v in made[0].data.vertices])
    wo = np.array([ob.matrix_world @ v.co for v in ob.data.vertices])
    mid = lambda P: (P.min(0) + P.max(0)) / 2                           # noqa: E731
    assert np.abs(mid(wn) - mid(wo)).max() < 0.05 * np.ptp(wo, axis=0).max()   # the edited shape (2 units off the old)


def test_operators_are_greyed_out_with_the_reason(scene):
    ops = (bpy.ops.triflow.retopologize, bpy.ops.triflow.generate_lods, bpy.ops.triflow.transfer_topology)
    bpy.ops.object.select_all(action="DESELECT")
    assert not any(op.poll() for op in ops)                              # nothing selected
    with pytest.raises(RuntimeError, match="select one or more objects with geometry"):
        bpy.ops.triflow.retopologize()
    bpy.ops.object.armature_add()
    arm = bpy.context.active_object
    bpy.ops.object.mode_set(mode="POSE")
    assert not any(op.poll() for op in ops)
    with pytest.raises(RuntimeError, match="not available in Pose mode"):
        bpy.ops.triflow.generate_lods()
    bpy.ops.object.mode_set(mode="OBJECT")
    ob = _suzanne()
    _select(ob, arm, active=ob)                                         # geometry and a guide, but one object
    assert bpy.ops.triflow.retopologize.poll() and not bpy.ops.triflow.transfer_topology.poll()
    with pytest.raises(RuntimeError, match="select the new geometry too"):
        bpy.ops.triflow.transfer_topology()
    assert len(bpy.data.objects) == 2 and len(bpy.data.meshes) == 1


class _Layout:
    """Records what a panel draws (background Blender has no UI to draw into)."""

    def __init__(self, drawn):
        self.drawn, self.active = drawn, True

    def __getattr__(self, name):                     # column, row, box, label, separator, operator
        return lambda *a, **k: self

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, name
        self.drawn.append(name)

    def panel(self, idname, default_closed=False):
        assert "panel" in bpy.types.UILayout.bl_rna.functions     # Blender's collapsible sub-panel (4.1+)
        return self, self


def test_panel_settings_and_menu_follow_blenders_conventions(scene):
    from triflow.triflow_addon import operators, panel, props
    drawn = []
    panel.TRIFLOW_PT_main.draw(type("P", (), {"layout": _Layout(drawn)})(), bpy.context)
    settings = [p.identifier for p in props.TriflowSettings.bl_rna.properties if p.identifier not in ("rna_type", "name")]
    assert set(drawn) == set(settings) | {"device"}             # every setting is on the panel
    # the device is this machine's, not the scene's: on the window manager, which no .blend saves
    assert "device" not in props.TriflowSettings.bl_rna.properties
    assert bpy.context.window_manager.triflow.device == "AUTO"
    assert [item[3] for item in props.DEVICE_ITEMS] == list(range(len(props.DEVICE_ITEMS)))
    rnas = [props.TriflowSettings.bl_rna, props.TriflowSession.bl_rna] + [getattr(bpy.ops.triflow, c.bl_idname.split(".")[1]).get_rna_type()
                                            for c in operators.CLASSES]
    for rna in rnas:
        for p in rna.properties:
            if p.identifier not in ("rna_type", "name"):                # Blender's own
                assert p.description, f"{rna.identifier}.{p.identifier} has no description"
    assert panel.object_menu in bpy.types.VIEW3D_MT_object._dyn_ui_initialize()


def test_a_failure_while_building_leaves_nothing(scene, monkeypatch):
    from triflow.errors import TriflowError
    from triflow.triflow_addon import bridge
    ob = _suzanne()
    _select(ob)
    n = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "collections")}

    def fail(*a, **k):
        raise TriflowError("the result could not be finished")
    monkeypatch.setattr(bridge, "finish", fail)          # after the new object and its mesh exist
    with pytest.raises(RuntimeError, match="the result could not be finished"):
        bpy.ops.triflow.generate_lods("INVOKE_DEFAULT")
    assert {k: len(getattr(bpy.data, k)) for k in n} == n     # no LOD objects, meshes or collection


def _suzanne3():
    ob = _suzanne()
    ob.modifiers["sub"].levels = 3
    return ob


def _bevelled_cube():
    bpy.ops.mesh.primitive_cube_add(size=1.5, location=(0.5, 0.0, 0.0))
    ob = bpy.context.active_object
    m = ob.modifiers.new("bevel", "BEVEL")
    m.width, m.segments = 0.15, 4
    return ob


def _bezier_text():
    bpy.ops.object.text_add(location=(0.0, 1.0, 0.0))
    ob = bpy.context.active_object
    ob.data.body, ob.data.extrude, ob.data.bevel_depth = "Tri", 0.1, 0.02
    return ob


@pytest.mark.parametrize("make", [_suzanne3, _bevelled_cube, _bezier_text])
@pytest.mark.parametrize("join", [True, False])
def test_target_faces_are_the_faces_blenders_statistics_show(scene, make, join):
    """Joined into quads the result has fewer faces than triangles: the panel counts
    what Blender shows, and lands within 5 % of it (at 64³, 300 faces)."""
    scene.triflow.join_quads = join
    ob = make()
    _select(ob)
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    new = bpy.data.objects[f"{ob.name}_retopo"]
    _valid(new)
    quads = sum(p.loop_total == 4 for p in new.data.polygons)
    assert 0.95 * 300 <= len(new.data.polygons) <= 300
    assert (quads > 0) == join and all(p.loop_total in (3, 4) for p in new.data.polygons)


def test_redo_with_a_new_face_count_re_extracts_in_a_worker(scene, monkeypatch):
    """As in the UI (every job in a worker): the first run samples the field there and keeps
    it in a file; the redo panel's new face count re-extracts that field in a worker, the
    networks not loaded."""
    import json
    import os

    from triflow.options import RetopoOptions
    from triflow.triflow_addon import jobs, operators
    stages = []
    cleanup = jobs.Job.cleanup

    def record(job):
        if os.path.exists(job._path("progress.jsonl")):
            with open(job._path("progress.jsonl")) as f:
                stages.append({json.loads(line)["stage"] for line in f})
        cleanup(job)
    monkeypatch.setattr(jobs.Job, "cleanup", record)
    monkeypatch.setattr(operators, "_in_process", lambda r: False)
    ob = _suzanne()
    _select(ob)
    assert bpy.ops.triflow.retopologize(join_quads=True) == {"FINISHED"}
    assert {"load", "model"} <= stages[-1] and os.path.exists(jobs.field_path("Suzanne"))
    bpy.data.objects.remove(bpy.data.objects["Suzanne_retopo"])
    _select(ob)
    kept = RetopoOptions(faces=300, quad_ratio=scene.triflow.quad_ratio, count="polygons").conditioned_on
    assert bpy.ops.triflow.retopologize(faces=200, condition=kept, join_quads=True) == {"FINISHED"}
    assert not {"load", "model"} & stages[-1] and "qem" in stages[-1]
    new = bpy.data.objects["Suzanne_retopo"]
    _valid(new)
    assert 0.95 * 200 <= len(new.data.polygons) <= 200
    bpy.ops.wm.read_factory_settings(use_empty=True)            # a file load: the kept fields go
    assert not os.path.exists(jobs.FIELDS)


class _Run:
    """A modal run's state without Blender's event loop (background mode has none): a
    real worker job, as :meth:`invoke` leaves it."""

    def __init__(self, context):
        from triflow.triflow_addon import jobs, operators
        dg = context.evaluated_depsgraph_get()
        V, F, _ = operators.bridge.mesh_arrays(_suzanne3(), dg)
        params = {"faces": 300, "max_faces": 300, "resolution": 256, "weights": "draft"}
        self.op = type("Op", (operators._TriflowOperator,), {"report": lambda s, kind, text: self.reports.append(text)})()
        self.op._job = jobs.Job("retopo", params, {"V": V, "F": F}).start()
        self.op._timer, self.op._aborted, self.op._mode = None, None, operators._Mode(context)
        self.job, self.reports = self.op._job, []
        operators._ACTIVE.append(self.op)

    def ended(self):
        import os
        return self.job.proc.poll() is not None and not os.path.exists(self.job.workdir)


def test_a_run_is_cancelled_by_blender_a_file_load_or_a_second_click_waits(scene):
    from triflow.triflow_addon import operators
    run = _Run(bpy.context)
    _select(bpy.data.objects["Suzanne"])
    assert not bpy.ops.triflow.retopologize.poll()                # a second click waits, greyed out
    with pytest.raises(RuntimeError, match="TriFlow is running"):
        bpy.ops.triflow.retopologize()
    run.op.cancel(bpy.context)                                    # Blender ends the operator
    assert run.ended() and not operators._ACTIVE
    assert bpy.ops.triflow.retopologize.poll()
    run = _Run(bpy.context)
    bpy.ops.wm.read_factory_settings(use_empty=True)            # the load handler ends the worker now
    assert run.ended() and run.op._aborted
    assert run.op.modal(bpy.context, type("E", (), {"type": "TIMER"})()) == {"CANCELLED"}
    assert run.reports == ["TriFlow: a file was loaded during the run; nothing was changed"]
    assert not operators._ACTIVE and len(bpy.data.objects) == 0
    from triflow import triflow_addon
    assert triflow_addon._on_undo in bpy.app.handlers.undo_pre and triflow_addon._on_undo in bpy.app.handlers.redo_pre
    run = _Run(bpy.context)
    triflow_addon._on_undo()                                     # what undo_pre calls
    assert run.ended() and run.op._aborted == "undo or redo during the run"
    run.op.modal(bpy.context, type("E", (), {"type": "TIMER"})())
    assert not operators._ACTIVE


def test_a_source_deleted_during_the_run_makes_nothing(scene):
    from triflow.triflow_addon import operators
    ob = _suzanne()
    reports = []
    op = type("Op", (operators._TriflowOperator,), {"report": lambda s, kind, text: reports.append(text)})()
    built = []
    req = operators._Request("retopo", {}, {}, lambda context, res: built.append(1) or [], [ob])
    bpy.data.objects.remove(ob)                                   # deleted (or undone) while the worker ran
    n = {k: len(getattr(bpy.data, k)) for k in ("objects", "meshes", "collections")}
    assert op._build(bpy.context, [req], [{}]) == {"CANCELLED"}
    assert not built and "deleted during the run" in reports[0]
    assert {k: len(getattr(bpy.data, k)) for k in n} == n


def test_uvs_stay_on_one_island_and_groups_and_colours_come_over(scene):
    """A cube projected into six UV islands: each result polygon's corners take their UVs
    from one island (Data Transfer's nearest-face interpolation spans seams); its vertex
    group and colour attribute come over."""
    from triflow.extraction.uvs import uv_islands
    from triflow.triflow_addon import bridge
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    ob = bpy.context.active_object
    bpy.ops.object.mode_set(mode="EDIT")
    bpy.ops.mesh.select_all(action="SELECT")
    bpy.ops.uv.smart_project(island_margin=0.05)
    bpy.ops.object.mode_set(mode="OBJECT")
    sub = ob.modifiers.new("sub", "SUBSURF")
    sub.subdivision_type, sub.levels = "SIMPLE", 4
    top = ob.vertex_groups.new(name="top")
    top.add([v.index for v in ob.data.vertices if v.co.z > 0], 1.0, "REPLACE")
    col = ob.data.color_attributes.new("tint", "FLOAT_COLOR", "POINT")
    for k, v in enumerate(ob.data.vertices):
        col.data[k].color = (v.co.x > 0, 0.0, 0.0, 1.0)
    _select(ob)
    dg = bpy.context.evaluated_depsgraph_get()
    V, F, _, uvs = bridge.mesh_arrays(ob, dg, uvs=True)
    uv = uvs["UVMap"]
    island = uv_islands(F, uv)
    assert island.max() + 1 == 6
    boxes = np.array([[uv[island == k].reshape(-1, 2).min(0), uv[island == k].reshape(-1, 2).max(0)]
                      for k in range(6)])
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    new = bpy.data.objects["Cube_retopo"]
    me = new.data
    got = np.empty(2 * len(me.loops))
    me.uv_layers["UVMap"].data.foreach_get("uv", got)
    got = got.reshape(-1, 2)
    for p in me.polygons:
        c = got[p.loop_start:p.loop_start + p.loop_total]
        inside = [(c >= b[0] - 1e-6).all() and (c <= b[1] + 1e-6).all() for b in boxes]
        assert any(inside), f"polygon {p.index} spans islands: {c.tolist()}"
    assert "top" in new.vertex_groups and "tint" in me.color_attributes
    g = new.vertex_groups["top"].index
    w = [next((e.weight for e in v.groups if e.group == g), 0.0) for v in me.vertices]
    z = [v.co.z for v in me.vertices]
    # the source's weight, subdivided, rises linearly from the bottom (0) to the top (1)
    assert np.abs(np.array(w) - (np.array(z) + 1.0) / 2.0).max() < 0.1
    red = np.array([me.color_attributes["tint"].data[k].color[0] for k in range(len(me.vertices))])
    x = np.array([v.co.x for v in me.vertices])
    assert red[x > 0.5].min() > 0.6 and red[x < -0.5].max() < 0.4


def test_each_polygon_takes_the_material_of_the_source_under_it(scene):
    """A subdivided cube whose top is one material and whose sides another: the result has
    both slots, its polygons facing up take the top's (measured 34 of 35 at 64³), those on
    the sides' middle never (0 of 103)."""
    bpy.ops.mesh.primitive_cube_add(size=2.0)
    ob = bpy.context.active_object
    for name in ("side", "top"):
        ob.data.materials.append(bpy.data.materials.new(name))
    for p in ob.data.polygons:
        p.material_index = int(p.normal.z > 0.5)
    sub = ob.modifiers.new("sub", "SUBSURF")
    sub.subdivision_type, sub.levels = "SIMPLE", 4
    _select(ob)
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    me = bpy.data.objects["Cube_retopo"].data
    assert [m.name for m in me.materials] == ["side", "top"]
    up = np.array([p.normal.z for p in me.polygons])
    z = np.array([p.center.z for p in me.polygons])
    mat = np.array([p.material_index for p in me.polygons])
    assert (up > 0.9).sum() >= 10 and np.mean(mat[up > 0.9] == 1) >= 0.9
    assert (np.abs(z) < 0.5).sum() >= 10 and not mat[np.abs(z) < 0.5].any()


def test_symmetry_x_is_in_the_objects_local_space(scene):
    """A turned, moved Suzanne bent out of symmetry: its result is mirror-symmetric across
    its own YZ plane to 1e-6 of its box, quads and all (at 64³)."""
    from scipy.spatial import cKDTree
    ob = _suzanne()
    ob.modifiers.new("bend", "SIMPLE_DEFORM").deform_method = "BEND"           # no longer symmetric
    scene.triflow.symmetry, scene.triflow.join_quads = "X", True
    _select(ob)
    assert bpy.ops.triflow.retopologize() == {"FINISHED"}
    new = bpy.data.objects["Suzanne_retopo"]
    _valid(new)
    co = np.array([v.co for v in new.data.vertices])           # local space: the result is placed like the source
    size = np.ptp(co, axis=0).max()
    mirrored = co * (-1.0, 1.0, 1.0)
    assert cKDTree(co).query(mirrored)[0].max() < 1e-6 * size
    quads = np.array([co[list(p.vertices)].mean(0) for p in new.data.polygons if p.loop_total == 4])
    assert len(quads) and cKDTree(quads).query(quads * (-1.0, 1.0, 1.0))[0].max() < 1e-6 * size
    assert 0.95 * 300 <= len(new.data.polygons) <= 300


def test_follow_hard_edges_lays_the_result_along_the_helmets_rim(scene):
    """The panel's Follow Hard Edges (at its 30°) on an artist's helmet subdivided flat: the
    result follows more of its hard edges' length within one 256³ voxel than without."""
    import trimesh
    from test_creases import HELMET
    from triflow.extraction import metrics
    from triflow.extraction.meshfile import read_mesh
    Va, Fa = read_mesh(str(HELMET))
    m = trimesh.Trimesh(Va, Fa, process=False)
    while len(m.faces) < 20000:
        m = m.subdivide()
    me = bpy.data.meshes.new("helmet")
    me.from_pydata(m.vertices.tolist(), [], m.faces.tolist())
    ob = bpy.data.objects.new("helmet", me)
    scene.collection.objects.link(ob)
    scene.triflow.faces, scene.triflow.join_quads = len(Fa), False
    shares = []
    for on in (False, True):
        scene.triflow.hard_edges = on
        _select(ob)
        assert bpy.ops.triflow.retopologize() == {"FINISHED"}
        new = bpy.data.objects["helmet_retopo"]
        _valid(new)
        V = np.array([v.co for v in new.data.vertices])
        F = np.array([p.vertices[:] for p in new.data.polygons])
        shares.append(metrics.sharp_edge_share(Va, Fa, V, F, np.ptp(Va, axis=0).max() / 256))
        bpy.data.objects.remove(new)
    assert shares[1] > shares[0] + 0.03, shares              # measured 0.287 → 0.337


def test_edges_marked_sharp_are_followed(scene):
    """A smooth UV sphere whose equator is marked sharp (its faces meet there at 5°): with
    Follow Hard Edges the result follows most of it within one 256³ voxel, without the marks
    little of it."""
    from test_creases import _followed
    bpy.ops.mesh.primitive_uv_sphere_add(segments=64, ring_count=32, radius=1.0)
    ob = bpy.context.active_object
    co = np.array([v.co for v in ob.data.vertices])
    ring = [e for e in ob.data.edges if all(abs(co[i, 2]) < 1e-6 for i in e.vertices)]
    assert len(ring) == 64
    A, B = co[[e.vertices[0] for e in ring]], co[[e.vertices[1] for e in ring]]
    scene.triflow.faces, scene.triflow.join_quads, scene.triflow.hard_edges = 600, False, True
    shares = []
    for marked in (False, True):
        for e in ring:
            e.use_edge_sharp = marked
        _select(ob)
        assert bpy.ops.triflow.retopologize() == {"FINISHED"}
        new = bpy.data.objects["Sphere_retopo"]
        _valid(new)
        V = np.array([v.co for v in new.data.vertices])
        shares.append(_followed(V, np.array([p.vertices[:] for p in new.data.polygons]), A, B, 2.0 / 256))
        bpy.data.objects.remove(new)
    # without the marks the share is the chance that edges lie along the ring: 0.30, and 0.36
    # after the runtime's attention changed the field by 2e-6 voxel (with them 0.71, 0.73)
    assert shares[0] < 0.45 and shares[1] > 0.6 and shares[1] > shares[0] + 0.25, shares
