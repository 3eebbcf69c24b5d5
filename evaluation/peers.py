"""The evaluation's peers: other retopology and simplification tools behind one call.

Data form: every peer is ``fn(V, F, faces) -> (V, F)`` — world ``V (n,3) float64``,
``F (m,3) int64`` and a triangle budget in, a triangle mesh out (quad results come back
triangulated). :data:`PEERS` names them with the module each needs;
:func:`available_peers` gives those installed here and a note for each one that is not.
A peer's own exception (a refusal included) is the caller's to record as a failure.
"""

from __future__ import annotations

import os
import sys

import numpy as np


def fast_simplification(V, F, faces):
    import fast_simplification as fs
    if len(F) <= faces:
        return V, F
    Vs, Fs = fs.simplify(V, F, target_reduction=1.0 - faces / len(F))
    return np.asarray(Vs, np.float64), np.asarray(Fs, np.int64)


def meshoptimizer(V, F, faces):
    import meshoptimizer as mo
    idx = np.ascontiguousarray(F, np.uint32).reshape(-1)
    pos = np.ascontiguousarray(V, np.float32)
    dst = np.zeros_like(idx)
    n = mo.simplify(dst, idx, pos, target_index_count=3 * int(faces), target_error=1.0)
    Fs = dst[:n].reshape(-1, 3).astype(np.int64)
    used, Fs = np.unique(Fs, return_inverse=True)
    return V[used], Fs.reshape(-1, 3)


def instant_meshes(V, F, faces):
    """Instant Meshes (``pyinstantmeshes``), quad-dominant, asked for ``faces // 2`` quads;
    deterministic mode; its console output silenced; the result fan-triangulated.

    Files in between, both read and written here: the binding's array path writes small
    coordinates in exponent notation, and its OBJ reader rejects both those and the
    two-vertex faces Instant Meshes itself sometimes writes ("Invalid vertex data"), so
    the input OBJ is fixed-point and the output OBJ is parsed by :func:`_read_obj_polygons`
    (faces of fewer than 3 vertices dropped)."""
    import tempfile
    import pyinstantmeshes as pim
    with tempfile.TemporaryDirectory(prefix="triflow-im-") as d:
        src, dst = os.path.join(d, "in.obj"), os.path.join(d, "out.obj")
        with open(src, "w") as fh:
            np.savetxt(fh, np.asarray(V, np.float64), fmt="v %.8f %.8f %.8f")
            np.savetxt(fh, np.asarray(F, np.int64) + 1, fmt="f %d %d %d")
        try:
            with _quiet_stdout():
                pim.remesh_file(src, dst, target_face_count=max(1, faces // 2), deterministic=True)
        except RuntimeError:
            if not os.path.exists(dst):      # it failed before writing: a real failure
                raise
        return _read_obj_polygons(dst)


def _read_obj_polygons(path: str):
    """``(V, F)`` of an OBJ's ``v`` and ``f`` lines, polygons fan-triangulated, faces of
    fewer than 3 vertices dropped; ``ValueError`` when no triangle is left."""
    V, F = [], []
    with open(path) as fh:
        for line in fh:
            tok = line.split()
            if not tok:
                continue
            if tok[0] == "v":
                V.append([float(x) for x in tok[1:4]])
            elif tok[0] == "f":
                idx = [int(t.split("/")[0]) - 1 for t in tok[1:]]
                F += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    if not F:
        raise ValueError(f"{path}: no faces")
    return np.asarray(V, np.float64), np.asarray(F, np.int64)


def acvd(V, F, faces):
    """ACVD (``pyacvd``): ``faces // 2`` Voronoi clusters (a closed genus-0 surface with
    n vertices has 2n − 4 triangles)."""
    import warnings
    import pyacvd
    import pyvista as pv
    cells = np.hstack([np.full((len(F), 1), 3, np.int64), np.asarray(F, np.int64)]).ravel()
    with warnings.catch_warnings():          # pyacvd 0.4.0 uses a deprecated pyvista accessor
        warnings.simplefilter("ignore")
        cl = pyacvd.Clustering(pv.PolyData(np.asarray(V, np.float64), cells))
        cl.cluster(max(4, faces // 2))
        out = cl.create_mesh()
    Fs = np.asarray(out.faces, np.int64).reshape(-1, 4)
    if not (Fs[:, 0] == 3).all():
        raise ValueError("ACVD returned non-triangles")
    return np.asarray(out.points, np.float64), Fs[:, 1:]


def blender_decimate(V, F, faces):
    """Blender's Decimate modifier (collapse), through the bpy module."""
    from ..triflow_addon.dev import peers
    return peers.decimate(V, F, faces)


def blender_quadriflow(V, F, faces):
    """Blender's QuadriFlow remesh, ``faces // 2`` quads after a merge by distance; a
    refusal raises and is recorded as a failure."""
    from ..triflow_addon.dev import peers
    return peers.quadriflow(V, F, faces)


#: name -> (function, the module it needs): every peer gets the dense input and the budget
PEERS = {"fast-simplification": (fast_simplification, "fast_simplification"),
         "meshoptimizer": (meshoptimizer, "meshoptimizer"),
         "instant meshes": (instant_meshes, "pyinstantmeshes"),
         "acvd": (acvd, "pyacvd"),
         "blender decimate": (blender_decimate, "bpy"),
         "blender quadriflow": (blender_quadriflow, "bpy")}


def available_peers() -> tuple[dict, list[str]]:
    """``({name: function}, notes)``: the peers whose module imports here; a note for
    each one skipped (never replaced by anything else)."""
    import importlib.util
    ok, notes = {}, []
    for name, (fn, module) in PEERS.items():
        if importlib.util.find_spec(module) is None:
            notes.append(f"{name} skipped: the module `{module}` is not installed here")
        else:
            ok[name] = fn
    return ok, notes


class _quiet_stdout:
    """Silence a C library's prints to file descriptor 1 for the ``with`` block."""

    def __enter__(self):
        sys.stdout.flush()
        self._saved = os.dup(1)
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.close(null)

    def __exit__(self, *exc):
        os.dup2(self._saved, 1)
        os.close(self._saved)
