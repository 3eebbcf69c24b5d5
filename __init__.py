"""TriFlow: automatic retopology from nearest-vertex vector fields.

The repository root is both this Python package and a Blender extension. Importing
it needs no bpy; :func:`register`/:func:`unregister` reach into ``triflow_addon``
only when Blender calls them.
"""

from .errors import TriflowError


def _own_numba_cache(name: str) -> None:
    """Give this copy of the package a numba cache of its own when it is imported under
    another name than ``triflow`` (Blender's ``bl_ext.<repo>.triflow``; a script run by
    file path imports it by its directory's name). numba keys its on-disk cache by source
    path but records the module's import name, and a process that cannot import that name
    fails to load it. Set before any kernel is defined; the environment is left alone, so
    a worker process started from here (importing ``triflow``) keeps the usual cache."""
    try:
        from numba.core import config
    except ImportError:  # pragma: no cover - numba is a dependency
        return
    import os
    import tempfile
    base = config.CACHE_DIR or os.path.join(tempfile.gettempdir(), "triflow-numba")
    config.CACHE_DIR = os.path.join(base, "as-" + name)


if __name__ != "triflow":
    _own_numba_cache(__name__)

__all__ = ["TriflowError", "register", "unregister"]
__version__ = "0.1.0"


def register():  # pragma: no cover - exercised by Blender
    from . import triflow_addon

    triflow_addon.register()


def unregister():  # pragma: no cover - exercised by Blender
    from . import triflow_addon

    triflow_addon.unregister()
