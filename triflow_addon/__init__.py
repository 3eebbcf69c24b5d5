"""The Blender side of TriFlow: the only package that imports bpy.

Data form: Blender classes. :func:`register` adds the settings, preferences,
operators and the sidebar panel and the handlers that end a run on a file load or an
undo, and points numba's compile cache at the extension's user directory (so the second
click pays no compile); torch is never imported here.
"""

from __future__ import annotations

import atexit
import os

import bpy

from bpy.app.handlers import persistent

from . import jobs, operators, panel, prefs, props

CLASSES = (props.TriflowSettings, props.TriflowSession, prefs.TriflowPreferences, *operators.CLASSES,
           panel.TRIFLOW_PT_main)


def _cache_dirs():
    try:
        base = bpy.utils.extension_path_user(prefs.ADDON, path="cache", create=True)
    except (ValueError, AttributeError):    # not installed as an extension (source tree)
        return
    os.environ.setdefault("NUMBA_CACHE_DIR", os.path.join(base, "numba"))


@persistent
def _on_load(*_):
    """A file is loaded: a run ends (its objects are gone) and the kept fields go."""
    operators.abort_all("a file was loaded during the run")
    jobs.clear_fields()


@persistent
def _on_undo(*_):
    operators.abort_all("undo or redo during the run")


#: (handler list, function): what register adds and unregister removes
HANDLERS = (("load_pre", _on_load), ("undo_pre", _on_undo), ("redo_pre", _on_undo))


def register():
    _cache_dirs()
    for name, fn in HANDLERS:
        getattr(bpy.app.handlers, name).append(fn)
    atexit.register(jobs.clear_fields)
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
    operators.abort_all("the add-on was disabled")
    for name, fn in HANDLERS:
        if fn in getattr(bpy.app.handlers, name):
            getattr(bpy.app.handlers, name).remove(fn)
    atexit.unregister(jobs.clear_fields)
    jobs.clear_fields()
