"""The Blender side of TriFlow: the only package that imports bpy.

Data form: Blender classes. :func:`register` adds the settings, preferences,
operators and the sidebar panel, and points numba's compile cache at the extension's
user directory (so the second click pays no compile); torch is never imported here.
"""

from __future__ import annotations

import os

import bpy

from . import operators, panel, prefs, props

CLASSES = (props.TriflowSettings, props.TriflowSession, prefs.TriflowPreferences, *operators.CLASSES,
           panel.TRIFLOW_PT_main)


def _cache_dirs():
    try:
        base = bpy.utils.extension_path_user(prefs.ADDON, path="cache", create=True)
    except (ValueError, AttributeError):    # not installed as an extension (source tree)
        return
    os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(base, "numba"))


def register():
    _cache_dirs()
    for c in CLASSES:
        bpy.utils.register_class(c)
    bpy.types.Scene.triflow = bpy.props.PointerProperty(type=props.TriflowSettings)
    bpy.types.WindowManager.triflow = bpy.props.PointerProperty(type=props.TriflowSession)
    bpy.types.VIEW3D_MT_object.append(panel.object_menu)


def unregister():
    bpy.types.VIEW3D_MT_object.remove(panel.object_menu)
    del bpy.types.WindowManager.triflow
    del bpy.types.Scene.triflow
    for c in reversed(CLASSES):
        bpy.utils.unregister_class(c)
