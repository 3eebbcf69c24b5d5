"""The geometric half of TriFlow (numpy, scipy, libigl and numba; no torch).

Importing it first gives this copy of the package its own numba cache when the package
is imported under another name than ``triflow`` (:func:`_own_numba_cache`), before any
kernel is defined.
"""


def _own_numba_cache(package: str) -> None:
    """Give this copy of the package a numba cache of its own when it is imported under
    another name than ``triflow`` (Blender's ``bl_ext.<repo>.triflow``; a script run by
    file path imports it by its directory's name). numba keys its on-disk cache by source
    path but records the module's import name, and a process that cannot import that name
    fails to load it. The environment is left alone, so a worker process started from
    here (importing ``triflow``) keeps the usual cache."""
    if package == "triflow":
        return
    import os
    import tempfile

    from numba.core import config
    base = config.CACHE_DIR or os.path.join(tempfile.gettempdir(), "triflow-numba")
    config.CACHE_DIR = os.path.join(base, "as-" + package)


_own_numba_cache(__name__.rpartition(".")[0])
