"""The three jobs behind the Blender operators, batch and the worker process, with no bpy.

Data form: a ``kind`` ("retopo", "lods" or "transfer"), JSON-able ``params`` and a
dict of arrays in; a dict of arrays out. World-space ``V (n,3) float64``,
``F (m,3) int64`` throughout.

* ``retopo``: arrays ``V, F`` (and optionally ``E (k,2)``, edges marked as hard edges); params: a :class:`~.options.RetopoOptions` in its JSON
  form (:meth:`~.options.RetopoOptions.params`; keys left out take their defaults) → ``V, F``
  and ``warnings``.
* ``lods``: arrays ``V, F`` (``E``); params ``budgets`` (list of ints) and the same options →
  ``V0, F0, pairs0, V1, F1, pairs1, …`` (and ``warnings``, as for ``retopo``).
* ``transfer``: arrays ``guide_V, guide_F, V, F``; params: a
  :class:`~.options.TransferOptions` in its JSON form → ``V, F``, ``pairs`` and
  ``guide_faces_kept (1,) bool``.

``progress(stage: str, fraction: float)`` is called as each stage starts (0) and ends (1).
"""

from __future__ import annotations

import numpy as np

from .errors import TriflowError

KINDS = ("retopo", "lods", "transfer")


def run_task(kind: str, params: dict, arrays: dict, progress=None, reuse: dict | None = None) -> dict:
    """Run one job (module doc) and return its arrays. ``reuse`` (retopo only): see
    :func:`triflow.retopo.retopo` — a repeated call with new ``lambda_t``/``max_faces``
    only re-extracts."""
    from .extraction.quads import join_quads
    from .options import RetopoOptions, TransferOptions

    if kind not in KINDS:
        raise TriflowError(f"unknown job kind {kind!r}; expected one of {', '.join(KINDS)}")
    if kind == "retopo":
        from .retopo import retopo
        r = retopo(arrays["V"], arrays["F"], RetopoOptions.from_params(params), progress=progress, reuse=reuse,
                   marked=arrays.get("E"))
        return {"V": r.V, "F": r.F, "pairs": _pairs(r), "warnings": np.array(r.warnings, dtype=str)}
    if kind == "lods":
        from .retopo import lods
        rest = {k: v for k, v in params.items() if k != "budgets"}
        out, warn = {}, []
        for k, r in enumerate(lods(arrays["V"], arrays["F"], params["budgets"], RetopoOptions.from_params(rest),
                                   progress=progress, marked=arrays.get("E"))):
            out[f"V{k}"], out[f"F{k}"], out[f"pairs{k}"] = r.V, r.F, _pairs(r)
            warn += [w for w in r.warnings if w not in warn]
        out["warnings"] = np.array(warn, dtype=str)
        return out
    from .extraction.pipeline import transfer_topology
    o = TransferOptions.from_params(params)
    t = transfer_topology(arrays["guide_V"], arrays["guide_F"], arrays["V"], arrays["F"], o, progress=progress)
    return {"V": t.V, "F": t.F, "pairs": join_quads(t.V, t.F), "guide_faces_kept": np.array([t.guide_faces_kept])}


def _pairs(r) -> np.ndarray:
    """The triangle pairs of a :class:`~.retopo.Retopo` joined into quads: those its
    polygon count was met with, else :func:`~.extraction.quads.join_quads`'s."""
    from .extraction.quads import join_quads
    return r.pairs if r.pairs is not None else join_quads(r.V, r.F)
