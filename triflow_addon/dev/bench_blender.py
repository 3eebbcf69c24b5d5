"""``make bench-blender``: click-to-object time for a dense input, TriFlow beside
Blender's own Decimate (collapse) and QuadriFlow remesh, on the same object in the same
run (the bpy module, background mode: the operators' synchronous path).

Data form: a markdown table on stdout (and ``--out``). Ratios are against Decimate.
"""

from __future__ import annotations

import argparse
import time

import bpy
import numpy as np

from ...examples import beveled_cube, dense_cube, midpoint_sculpt
from .. import bridge


def _object(V, F, name="dense"):
    me = bpy.data.meshes.new(name)
    bridge.write_mesh(me, V, F)
    ob = bpy.data.objects.new(name, me)
    bpy.context.scene.collection.objects.link(ob)
    return ob


def _select(ob):
    bpy.ops.object.select_all(action="DESELECT")
    ob.select_set(True)
    bpy.context.view_layer.objects.active = ob


def _tris(ob):
    ob.data.calc_loop_triangles()
    return len(ob.data.loop_triangles)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.triflow_addon.dev.bench_blender")
    p.add_argument("--faces", type=int, default=500_000, help="input triangles (about)")
    p.add_argument("--target", type=int, default=5000)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--out", default=None)
    a = p.parse_args(argv)
    import triflow
    bpy.ops.wm.read_factory_settings(use_empty=True)
    triflow.register()
    V, F = dense_cube(a.faces)
    src = _object(V, F)
    rows = []

    # warm-up (numba compile, torch import) on a tiny object, not timed
    tiny = _object(*midpoint_sculpt(*beveled_cube(), subdivisions=2, seed=0), name="tiny")
    s = bpy.context.scene.triflow
    s.resolution, s.faces, s.join_quads = 64, 100, False
    for model in ("DRAFT", "FINE"):
        s.weights = model
        _select(tiny)
        bpy.ops.triflow.retopologize()

    s.resolution, s.faces = a.resolution, a.target
    for model, label in (("FINE", ""), ("DRAFT", ", Draft model")):
        s.weights = model
        before = set(bpy.data.objects)
        _select(src)
        t0 = time.perf_counter()
        bpy.ops.triflow.retopologize()
        made = [o for o in bpy.data.objects if o not in before]
        rows.append((f"TriFlow Retopologize{label} (execute)", time.perf_counter() - t0, _tris(made[0])))

    dec = src.copy()
    dec.data = src.data.copy()
    bpy.context.scene.collection.objects.link(dec)
    _select(dec)
    t0 = time.perf_counter()
    m = dec.modifiers.new("dec", "DECIMATE")
    m.decimate_type, m.ratio = "COLLAPSE", a.target / len(F)
    bpy.ops.object.modifier_apply(modifier=m.name)
    rows.append(("Blender Decimate (collapse)", time.perf_counter() - t0, _tris(dec)))

    qf = src.copy()
    qf.data = src.data.copy()
    bpy.context.scene.collection.objects.link(qf)
    _select(qf)
    t0 = time.perf_counter()
    try:
        bpy.ops.object.quadriflow_remesh(target_faces=a.target // 2)
        rows.append(("Blender QuadriFlow remesh (½ budget in quads)", time.perf_counter() - t0, _tris(qf)))
    except RuntimeError as exc:
        rows.append((f"Blender QuadriFlow remesh: refused ({str(exc).strip()[:60]})", time.perf_counter() - t0, 0))
    base = rows[2][1]
    lines = [f"# Click to new object: {len(F):,}-triangle input, target {a.target:,} triangles, "
             f"TriFlow at {a.resolution}³", "",
             "| method | seconds | × Decimate | triangles out |", "|---|---|---|---|"]
    lines += [f"| {n} | {t:.2f} | {t / base:.1f}× | {k:,} |" for n, t, k in rows]
    text = "\n".join(lines) + "\n"
    print(text)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(text)
    triflow.unregister()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
