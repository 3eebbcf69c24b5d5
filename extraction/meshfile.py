"""Reading and writing mesh files (whatever trimesh reads/writes: obj, ply, glb, stl, off).

Data form: a path in; ``V (n,3) float64``, ``F (m,k) int64`` out (scenes are flattened
with their transforms). Writing never overwrites the input it was read from.
"""

from __future__ import annotations

import os

import numpy as np
import trimesh

from ..errors import TriflowError

FORMATS = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


def read_mesh(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Load a mesh file as ``V (n,3) float64``, ``F (m,3) int64`` (triangulated by trimesh)."""
    if not os.path.isfile(path):
        raise TriflowError(f"no such file: {path}")
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise TriflowError(f"{path}: unsupported format {ext or '(none)'}; use one of {', '.join(FORMATS)}")
    try:
        m = trimesh.load(path, force="mesh", process=False)
    except Exception as exc:  # trimesh raises many types for broken files
        raise TriflowError(f"{path}: cannot read the file ({type(exc).__name__}: {exc})") from None
    if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
        raise TriflowError(f"{path}: the file holds no triangle mesh")
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def write_mesh(path: str, V: np.ndarray, F: np.ndarray, *, protect: tuple[str, ...] = ()) -> None:
    """Write ``V (n,3)``, ``F (m,3)`` to ``path``; refuses to overwrite any path in ``protect``."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise TriflowError(f"{path}: unsupported output format {ext or '(none)'}; use one of {', '.join(FORMATS)}")
    for p in protect:
        if os.path.exists(path) and os.path.exists(p) and os.path.samefile(path, p):
            raise TriflowError(f"refusing to overwrite the input file {p}")
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    m = trimesh.Trimesh(np.asarray(V, np.float64), np.asarray(F, np.int64), process=False)
    tmp = os.path.join(d, f".{os.path.basename(path)}.tmp{ext}")
    m.export(tmp)
    os.replace(tmp, path)
