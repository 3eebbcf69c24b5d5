"""The batch job behind ``batch.py`` (module doc there): one line per asset, a
summary, non-zero exit when any asset failed; a failing asset never stops the rest.

Data form: file paths in and out; each asset is imported into an empty scene, its mesh
objects' evaluated geometry merged in world space, retopologized in this process and
exported with only the results selected.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import bpy

from ..errors import TriflowError
from . import bridge

IMPORT = {".obj": ("wm", "obj_import"), ".ply": ("wm", "ply_import"), ".stl": ("wm", "stl_import"),
          ".glb": ("import_scene", "gltf"), ".gltf": ("import_scene", "gltf"),
          ".fbx": ("import_scene", "fbx")}


def _op(pair):
    return getattr(getattr(bpy.ops, pair[0]), pair[1])


def export(path: str) -> None:
    """Write the selected objects to ``path`` in the format of its extension."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".obj":
        bpy.ops.wm.obj_export(filepath=path, export_selected_objects=True, export_materials=False)
    elif ext == ".ply":
        bpy.ops.wm.ply_export(filepath=path, export_selected_objects=True)
    elif ext == ".stl":
        bpy.ops.wm.stl_export(filepath=path, export_selected_objects=True)
    elif ext in (".glb", ".gltf"):
        bpy.ops.export_scene.gltf(filepath=path, use_selection=True,
                                  export_format="GLB" if ext == ".glb" else "GLTF_SEPARATE")
    elif ext == ".fbx":
        bpy.ops.export_scene.fbx(filepath=path, use_selection=True)
    else:
        raise TriflowError(f"cannot write {ext} files")


def inputs(spec: list[str]) -> list[str]:
    out = []
    for s in spec:
        if os.path.isdir(s):
            out += sorted(os.path.join(s, f) for f in os.listdir(s) if os.path.splitext(f)[1].lower() in IMPORT)
        else:
            out.append(s)
    return out


def shard(items: list, text: str | None) -> list:
    if not text:
        return items
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise TriflowError(f"--shard must be K/N, got {text!r}") from None
    if not (n >= 1 and 0 <= k < n):
        raise TriflowError(f"--shard K/N needs 0 <= K < N, got {text!r}")
    return items[k::n]


def _merged(objs):
    """``(V, F, E, uvs)``: the objects' geometry merged in world space, its edges marked
    sharp or as seams, and the UVs at its triangles' corners where it is one object (else none)."""
    dg = bpy.context.evaluated_depsgraph_get()
    if len(objs) == 1:
        V, F, _, uvs = bridge.mesh_arrays(objs[0], dg, uvs=True)
        return V, F, bridge.marked_edges(objs[0], dg), uvs
    Vs, Fs, Es, off = [], [], [], 0
    for o in objs:
        V, F, _ = bridge.mesh_arrays(o, dg)
        Vs.append(V)
        Fs.append(F + off)
        Es.append(bridge.marked_edges(o, dg) + off)
        off += len(V)
    import numpy as np
    return np.concatenate(Vs), np.concatenate(Fs), np.concatenate(Es), {}


def run_asset(objs, stem: str, ext: str, outdir: str, a) -> list[str]:
    """Retopologize the geometry of ``objs`` as one asset; returns the written paths. The
    results get the panel's output options (``a.join_quads``, ``a.sharp_angle``; the UVs
    and normals of the source with ``a.transfer`` where the asset is one mesh object)."""
    from ..options import RetopoOptions
    from ..tasks import run_task
    objs = [o for o in objs if o.type in bridge.GEOMETRY_TYPES]
    if not objs:
        raise TriflowError("no geometry in it")
    V, F, E, uvs = _merged(objs)
    o = RetopoOptions.budget(a.faces, resolution=a.resolution, steps=a.steps, views=a.views, seed=a.seed,
                             device=a.device, quad_ratio=a.quad_ratio, weights=a.weights,
                             up="z", one_sheet=a.sheets == "one",   # Blender's world is z-up
                             count="polygons" if a.count == "polygons" and a.join_quads else "triangles",
                             symmetry=a.symmetry, hard_edges=a.hard_edges, local_frame=(tuple(v for row in objs[0].matrix_world for v in row)
                                                               if a.symmetry and len(objs) == 1 else None))
    if a.max_faces:
        o = o.replace(max_faces=a.max_faces)
    if a.lods:
        budgets = [int(x) for x in a.lods.split(",")]
        res = run_task("lods", {**o.params(), "budgets": budgets}, {"V": V, "F": F, "E": E})
        meshes = [(f"{stem}_LOD{k}", res[f"V{k}"], res[f"F{k}"], res[f"pairs{k}"]) for k in range(len(budgets))]
    else:                                                     # like the operator: the budget is a cap
        res = run_task("retopo", o.params(), {"V": V, "F": F, "E": E})
        meshes = [(f"{stem}_retopo", res["V"], res["F"], res["pairs"])]
    written = []
    for name, Vo, Fo, pairs in meshes:
        me = bpy.data.meshes.new(name)
        bridge.write_mesh(me, Vo, Fo, pairs if a.join_quads else None)   # world space: the asset's own frame
        ob = bpy.data.objects.new(name, me)
        bpy.context.scene.collection.objects.link(ob)
        src = objs[0] if len(objs) == 1 else None        # Data Transfer matches in world space
        if a.transfer and src is not None:
            bridge.write_uvs(ob, None, V, F, uvs)
        bridge.finish(ob, src, sharp_angle=math.radians(a.sharp_angle) if a.sharp_angle >= 0 else None,
                      transfer=a.transfer and src is not None)
        bpy.ops.object.select_all(action="DESELECT")
        ob.select_set(True)
        bpy.context.view_layer.objects.active = ob
        path = os.path.join(outdir, name + ext)
        export(path)
        written.append(path)
    return written


def main(argv=None) -> int:
    argv = sys.argv[sys.argv.index("--") + 1:] if argv is None and "--" in sys.argv else (argv or [])
    from ..options import RetopoOptions
    R = RetopoOptions()                                   # the defaults, held there once
    p = argparse.ArgumentParser(prog="blender -b --python batch.py --", description=__doc__.splitlines()[0])
    p.add_argument("--input", nargs="*", default=None, help="mesh files or folders (default: the scene)")
    p.add_argument("--output", required=True)
    p.add_argument("--faces", type=int, default=6000)
    p.add_argument("--count", choices=["triangles", "polygons"], default=R.count,
                   help="what --faces, --max-faces and --lods count: triangles, or the polygons once "
                        "joined into quads (what Blender's statistics show; with --triangles, triangles)")
    p.add_argument("--max-faces", type=int, default=None, help="hard cap (default: faces)")
    p.add_argument("--lods", default=None, help="comma-separated triangle caps")
    p.add_argument("--quad-ratio", type=float, default=R.quad_ratio, help="target quad ratio in [0, 1]")
    p.add_argument("--resolution", type=int, default=R.resolution, help="extraction grid")
    p.add_argument("--steps", type=int, default=None, help="flow sampling steps (default: the weights' own)")
    p.add_argument("--views", type=int, default=None, help="mirrored views averaged, 1-4 (default: the weights' own)")
    p.add_argument("--seed", type=int, default=R.seed)
    p.add_argument("--device", default=R.device)
    p.add_argument("--weights", default=None,
                   help="the bundled 'fine' (default) or 'draft' set, or a folder of other weights")
    p.add_argument("--shard", default=None, help="K/N: take every N-th asset from K")
    p.add_argument("--format", default=".glb", help="output format for scene objects")
    p.add_argument("--sheets", choices=["one", "shell"], default="one" if R.one_sheet else "shell",
                   help="open parts (leaves, cloth, cards): one sheet with a boundary, or the closed shell")
    p.add_argument("--symmetry", choices=["x", "y", "z"], default=None,
                   help="mirror-symmetric results, in the object's local space (one-object assets; "
                        "else in world space)")
    p.add_argument("--hard-edges", type=float, default=R.hard_edges, metavar="DEGREES",
                   help="lay the results' edges along the inputs' creases sharper than this (0: off)")
    p.add_argument("--per-object", action="store_true",
                   help="each geometry object of a file (or the scene) is an asset of its own: "
                        "<stem>_<object>_retopo.<ext>")
    p.add_argument("--triangles", dest="join_quads", action="store_false",
                   help="write the triangles (default: joined into quads, as the panel does)")
    p.add_argument("--sharp-angle", type=float, default=30.0,
                   help="smooth shading with sharp edges above this angle in degrees (-1: flat)")
    p.add_argument("--no-transfer", dest="transfer", action="store_false",
                   help="do not carry UVs and custom normals over (one-object assets only)")
    a = p.parse_args(argv)
    os.makedirs(a.output, exist_ok=True)
    try:
        if a.input:
            jobs = [(f, os.path.splitext(os.path.basename(f))[0], os.path.splitext(f)[1].lower())
                    for f in shard(inputs(a.input), a.shard)]
        else:
            objs = [o for o in bpy.context.scene.objects if o.type in bridge.GEOMETRY_TYPES]
            jobs = [(o.name, o.name, a.format) for o in shard(objs, a.shard)]
    except TriflowError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    failed = 0
    for k, (src, stem, ext) in enumerate(jobs):
        t0 = time.perf_counter()
        try:
            if a.input:
                if ext not in IMPORT:
                    raise TriflowError(f"cannot read {ext or 'extension-less'} files")
                bpy.ops.wm.read_factory_settings(use_empty=True)
                try:
                    _op(IMPORT[ext])(filepath=os.path.abspath(src))
                except RuntimeError as exc:             # the importer's own report
                    raise TriflowError(f"could not import: {str(exc).strip().splitlines()[-1]}") from None
                objs = list(bpy.context.scene.objects)
            else:
                objs = [bpy.context.scene.objects[src]]
            groups = ([(f"{stem}_{o.name}", [o]) for o in objs if o.type in bridge.GEOMETRY_TYPES]
                      if a.per_object else [(stem, objs)])
            if not groups:
                raise TriflowError("no geometry in it")
            written = [w for name, group in groups for w in run_asset(group, name, ext, a.output, a)]
            print(f"[{k + 1}/{len(jobs)}] ok     {src} → {', '.join(os.path.basename(w) for w in written)} "
                  f"({time.perf_counter() - t0:.1f} s)", flush=True)
        except Exception as exc:               # any failure ends this asset, never the batch
            failed += 1
            why = str(exc) if isinstance(exc, TriflowError) else f"{type(exc).__name__}: {exc}"
            print(f"[{k + 1}/{len(jobs)}] FAILED {src}: {why}", flush=True)
    print(f"batch: {len(jobs) - failed} of {len(jobs)} assets done, {failed} failed", flush=True)
    return 1 if failed else 0
