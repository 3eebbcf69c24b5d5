"""Batch retopology in Blender: ``blender -b [scene.blend] --python batch.py -- --input
FILES_OR_DIR --output DIR --faces 6000 [--lods 6000,3000,1000] [--shard K/N]``.

Data form: mesh files (obj, ply, stl, glb, gltf, fbx) or, without ``--input``, the
scene's mesh objects in; ``<stem>_retopo.<ext>`` / ``<stem>_LOD<i>.<ext>`` out, in the
input's format. Runs synchronously (timers never fire in background mode). This file
only finds the package it sits in; the work is :func:`triflow_addon.batch.main`.
"""

import importlib
import os
import sys

if __name__ == "__main__" or not __package__:
    here = os.path.dirname(os.path.abspath(__file__))
    sys.path.insert(0, os.path.dirname(here))
    pkg = importlib.import_module(os.path.basename(here))
    sys.exit(importlib.import_module(pkg.__name__ + ".triflow_addon.batch").main())
