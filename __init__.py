"""TriFlow: automatic retopology from nearest-vertex vector fields.

The repository root is both this Python package and a Blender extension. Importing
it needs no bpy and imports nothing heavy (no numba, scipy or network runtime: they
load with the first job, so enabling the extension stays instant);
:func:`register`/:func:`unregister` reach into ``triflow_addon`` only when Blender
calls them.
"""

from .errors import TriflowError

__all__ = ["TriflowError", "register", "unregister"]
__version__ = "0.1.0"


def register():  # pragma: no cover - exercised by Blender
    from . import triflow_addon

    triflow_addon.register()


def unregister():  # pragma: no cover - exercised by Blender
    from . import triflow_addon

    triflow_addon.unregister()
