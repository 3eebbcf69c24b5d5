"""The three jobs behind the Blender operators, batch and the worker process, with no bpy.

Data form: a ``kind`` ("retopo", "lods" or "transfer"), JSON-able ``params`` and a
dict of arrays in; a dict of arrays out. World-space ``V (n,3) float64``,
``F (m,3) int64`` throughout.

* ``retopo``: arrays ``V, F``; params ``faces``, optional ``quad_ratio``,
  ``resolution``, ``max_faces``, ``steps``, ``seed``, ``device``, ``weights``,
  ``tau``, ``lambda_t``, ``temperature``, ``match_faces``, ``tolerance`` (``None``:
  one vertex a region; absent: the default) → ``V, F``.
* ``lods``: arrays ``V, F``; params ``budgets`` (list of ints) and the same options →
  ``V0, F0, V1, F1, …`` (and ``warnings``, as for ``retopo``).
* ``transfer``: arrays ``guide_V, guide_F, V, F``; params optional ``resolution``,
  ``max_faces``, ``tau``, ``lambda_t`` → ``V, F`` and ``guide_faces_kept (1,) bool``.

``progress(stage: str, fraction: float)`` is called as each stage starts (0) and ends (1).
"""

from __future__ import annotations

import numpy as np

from .errors import TriflowError

KINDS = ("retopo", "lods", "transfer")
_MODEL_OPTS = ("quad_ratio", "resolution", "steps", "seed", "device", "weights", "tau", "lambda_t",
               "temperature", "views", "up")
_RETOPO_OPTS = ("match_faces",)


def run_task(kind: str, params: dict, arrays: dict, progress=None, reuse: dict | None = None) -> dict:
    """Run one job (module doc) and return its arrays. ``reuse`` (retopo only): see
    :func:`triflow.retopo.retopo` — a repeated call with new ``lambda_t``/``max_faces``
    only re-extracts."""
    if kind not in KINDS:
        raise TriflowError(f"unknown job kind {kind!r}; expected one of {', '.join(KINDS)}")
    opts = {k: params[k] for k in _MODEL_OPTS if params.get(k) is not None}
    if kind != "transfer" and "tolerance" in params:        # None is a value here: off
        opts["tolerance"] = params["tolerance"]
    if kind == "retopo":
        from .retopo import retopo
        extra = {k: params[k] for k in _RETOPO_OPTS if params.get(k) is not None}
        r = retopo(arrays["V"], arrays["F"], params["faces"], max_faces=params.get("max_faces"),
                   progress=progress, reuse=reuse, **opts, **extra)
        return {"V": r.V, "F": r.F, "warnings": np.array(r.warnings, dtype=str)}
    if kind == "lods":
        from .retopo import lods
        out, warn = {}, []
        for k, r in enumerate(lods(arrays["V"], arrays["F"], params["budgets"], progress=progress, **opts)):
            out[f"V{k}"], out[f"F{k}"] = r.V, r.F
            warn += [w for w in r.warnings if w not in warn]
        out["warnings"] = np.array(warn, dtype=str)
        return out
    from .extraction.pipeline import transfer_topology
    t = transfer_topology(arrays["guide_V"], arrays["guide_F"], arrays["V"], arrays["F"],
                          params.get("resolution", 256), tau=params.get("tau", 0.5),
                          lambda_t=params.get("lambda_t", 0.1), max_faces=params.get("max_faces"),
                          progress=progress)
    return {"V": t.V, "F": t.F, "guide_faces_kept": np.array([t.guide_faces_kept])}
