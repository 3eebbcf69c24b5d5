"""Batch retopology in Blender: ``blender -b [scene.blend] --python batch.py -- --input
FILES_OR_DIR --output DIR --faces 6000 [--lods 6000,3000,1000] [--shard K/N] [--per-object]``
(``blender -b --python-exit-code 1 …`` so that a failure before the batch starts exits 1 too).

Data form: mesh files (obj, ply, stl, glb, gltf, fbx) or, without ``--input``, the
scene's mesh objects in; ``<stem>_retopo.<ext>`` / ``<stem>_LOD<i>.<ext>`` out, in the
input's format. Runs synchronously (timers never fire in background mode). This file
only finds the package it sits in; the work is :func:`triflow_addon.batch.main`.
"""

import importlib
import importlib.util
import os
import sys


def _package():
    """The package this file sits in: the one already imported from this folder (the
    enabled extension, ``bl_ext.<repo>.triflow``), else loaded from it by path —
    ``sys.path`` is left as it is."""
    here = os.path.dirname(os.path.abspath(__file__))
    for mod in list(sys.modules.values()):
        f = getattr(mod, "__file__", None)
        if f and os.path.basename(f) == "__init__.py" and os.path.dirname(os.path.abspath(f)) == here:
            return mod
    name = "triflow_batch_" + os.path.basename(here)
    spec = importlib.util.spec_from_file_location(name, os.path.join(here, "__init__.py"),
                                                  submodule_search_locations=[here])
    pkg = importlib.util.module_from_spec(spec)
    sys.modules[name] = pkg
    spec.loader.exec_module(pkg)
    return pkg


if __name__ == "__main__" or not __package__:
    sys.exit(importlib.import_module(_package().__name__ + ".triflow_addon.batch").main())
