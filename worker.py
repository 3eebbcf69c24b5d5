"""The worker process: runs one :func:`triflow.tasks.run_task` job from a job directory.

Usage: ``python -m triflow.worker JOBDIR``, or by file path ``python /path/to/pkg/worker.py
JOBDIR`` where the package is not importable as ``triflow`` (inside Blender it is named
e.g. ``bl_ext.user_default.triflow``); then the package is imported by its directory's
basename from the directory above it.

Data form, all files in ``JOBDIR``:

* in: ``request.json`` ``{"kind": str, "params": {...}, "field": path or null}`` and
  ``input.npz`` (the job's arrays: world-space ``V (n,3) float64``, ``F (m,3) int64``, see
  :mod:`triflow.tasks`); a retopo job's ``field`` file (:func:`triflow.retopo.save_reuse`)
  is read where it exists (a field sampled for the same input and conditions is not
  sampled again) and written once the job is done;
* ``progress.jsonl``: one flushed JSON line per progress call,
  ``{"stage": str, "fraction": float, "time": unix seconds}``;
* ``output.npz``: the result arrays, written to a temporary name in ``JOBDIR`` and
  ``os.replace``-d into place, then ``status.json`` ``{"state": "done"}``;
* on a :class:`~triflow.errors.TriflowError`: ``status.json``
  ``{"state": "failed", "message": str(exc)}`` and exit status 2;
* on any other exception: ``{"state": "crashed", "message": <last traceback line>,
  "traceback": <full text>}`` and exit status 1.

Environment: ``TRIFLOW_THREADS`` sets the CPU threads of numba's kernels and, where
torch is installed, torch's (:func:`triflow.model.generate.set_threads`). Test hook: ``TRIFLOW_TEST_CRASH=1`` makes the
worker ``os._exit(3)`` right after writing its first progress line, to simulate a hard
crash that leaves no status (used by ``tests/test_jobs.py``).
"""

from __future__ import annotations

import importlib
import json
import os
import sys
import tempfile
import time
import traceback

if not __package__:
    # run by file path: import the package this file lives in by its directory name
    _here = os.path.dirname(os.path.abspath(__file__))
    # the script's own directory is sys.path[0]; its modules (tasks, model, ...) must
    # not be importable as top-level names
    sys.path[:] = [p for p in sys.path if os.path.abspath(p or os.curdir) != _here]
    sys.path.insert(0, os.path.dirname(_here))
    _pkg = importlib.import_module(os.path.basename(_here))
    run_task = importlib.import_module(_pkg.__name__ + ".tasks").run_task
    TriflowError = importlib.import_module(_pkg.__name__ + ".errors").TriflowError
    set_threads = importlib.import_module(_pkg.__name__ + ".model.generate").set_threads
    _retopo = importlib.import_module(_pkg.__name__ + ".retopo")
    load_reuse, save_reuse = _retopo.load_reuse, _retopo.save_reuse
else:
    from .errors import TriflowError
    from .model.generate import set_threads
    from .retopo import load_reuse, save_reuse
    from .tasks import run_task

import numpy as np


def _write_json_atomic(path: str, obj: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path), prefix=".status-", suffix=".tmp")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(obj, f)
    os.replace(tmp, path)


def _set_threads() -> None:
    n = os.environ.get("TRIFLOW_THREADS")
    if n:
        set_threads(int(n))


def run(jobdir: str) -> int:
    """Run the job in ``jobdir`` (module doc); returns the exit status."""
    status_path = os.path.join(jobdir, "status.json")
    crash_hook = os.environ.get("TRIFLOW_TEST_CRASH") == "1"
    try:
        _set_threads()
        with open(os.path.join(jobdir, "request.json"), encoding="utf-8") as f:
            req = json.load(f)
        with np.load(os.path.join(jobdir, "input.npz"), allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        log = open(os.path.join(jobdir, "progress.jsonl"), "a", encoding="utf-8")

        def progress(stage: str, fraction: float) -> None:
            log.write(json.dumps({"stage": str(stage), "fraction": float(fraction),
                                  "time": time.time()}) + "\n")
            log.flush()
            if crash_hook:
                os._exit(3)

        field = req.get("field")
        reuse = load_reuse(field) if field and req["kind"] == "retopo" else None
        try:
            out = run_task(req["kind"], req.get("params") or {}, arrays, progress,
                           **({"reuse": reuse} if reuse is not None else {}))
        finally:
            log.close()
        if reuse:
            save_reuse(reuse, field)
        fd, tmp = tempfile.mkstemp(dir=jobdir, prefix=".output-", suffix=".npz.tmp")
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **out)
        os.replace(tmp, os.path.join(jobdir, "output.npz"))
        _write_json_atomic(status_path, {"state": "done"})
        return 0
    except TriflowError as exc:
        _write_json_atomic(status_path, {"state": "failed", "message": str(exc)})
        return 2
    except BaseException:  # noqa: BLE001 - everything else is a crash to report
        tb = traceback.format_exc()
        last = tb.strip().splitlines()[-1] if tb.strip() else "unknown error"
        _write_json_atomic(status_path, {"state": "crashed", "message": last, "traceback": tb})
        sys.stderr.write(tb)
        return 1


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1 or not os.path.isdir(argv[0]):
        sys.stderr.write("usage: python -m triflow.worker JOBDIR\n")
        return 2
    return run(argv[0])


if __name__ == "__main__":
    sys.exit(main())
