"""Run a :mod:`triflow.tasks` job in a separate worker process (no bpy here).

Data form: a ``kind`` ("retopo", "lods" or "transfer"), JSON-able ``params`` and a dict
of numpy arrays in (world-space ``V (n,3) float64``, ``F (m,3) int64``); the result is
the worker's dict of arrays. The job directory holds ``request.json``, ``input.npz``,
``progress.jsonl``, ``output.npz``, ``status.json``, ``stdout.txt`` and ``stderr.txt``
(see :mod:`triflow.worker`).

ESC is a clean kill of the worker's whole process group, and a crash in the worker
(segfault, out-of-memory kill, Python exception) is reported as state ``"crashed"``
instead of taking Blender down. :meth:`Job.poll` is cheap enough for a modal timer;
:meth:`Job.wait` serves background/batch mode where timers never fire.
"""

from __future__ import annotations

import glob
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass

import numpy as np

from ..errors import TriflowError

PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WORKER = os.path.join(PACKAGE_DIR, "worker.py")

STATES = ("running", "done", "failed", "crashed", "cancelled")
FINAL = ("done", "failed", "crashed", "cancelled")
_EXTRACT = ["proxy", "smoothing", "transfer", "watershed", "qem", "cleanup", "fit"]
_STAGES = {
    "retopo": ["load", "sdf (model)", "model", "sdf"] + _EXTRACT,
    # a guide's exact field: the proxy gains the vertices a leaf cluster lacks (pipeline's "split")
    "transfer": ["sdf", "nvf"] + _EXTRACT[:3] + ["split"] + _EXTRACT[3:],
}


def expected_stages(kind: str, params: dict) -> list[str]:
    """The stage names a ``kind`` job reports, in order (lods: one per budget)."""
    if kind == "lods":
        return ["sdf", "proxy"] + [f"LOD{k}" for k in range(len(params.get("budgets") or []))]
    return list(_STAGES.get(kind, []))


#: this Blender session's sampled fields (one file per source object, a few MB each), for
#: the redo panel: removed when a file is loaded, the add-on disabled or Blender quits
FIELDS = os.path.join(tempfile.gettempdir(), f"triflow-fields-{os.getpid()}")


def field_path(name: str) -> str:
    """The field file of the source object ``name`` (:data:`FIELDS`)."""
    import hashlib
    return os.path.join(FIELDS, hashlib.sha1(name.encode("utf-8")).hexdigest()[:16] + ".npz")


def clear_fields() -> None:
    """Remove every field file of this session."""
    shutil.rmtree(FIELDS, ignore_errors=True)


@dataclass(frozen=True)
class JobState:
    """What :meth:`Job.poll` reports: ``state`` (one of :data:`STATES`), the last
    reported ``stage``, the overall ``fraction`` in [0, 1] (never decreasing) and a
    ``message`` (the error for failed/crashed jobs, else empty)."""

    state: str
    stage: str
    fraction: float
    message: str


def _json_default(o):
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"parameter of type {type(o).__name__} is not JSON-serialisable")


def _tail(path: str, lines: int = 15, chars: int = 2000) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(0, os.SEEK_END)
            f.seek(max(0, f.tell() - 8 * chars))
            text = f.read().decode("utf-8", "replace")
    except OSError:
        return ""
    return "\n".join(text.strip().splitlines()[-lines:])[-chars:]


class Job:
    """One job in a worker process: ``Job(kind, params, arrays).start()``, then
    :meth:`poll` until the state is final, then :meth:`result` and :meth:`cleanup`.

    ``python`` defaults to ``sys.executable`` (Blender's bundled Python in Blender 4.2+);
    the worker is then started by file path with ``PYTHONPATH`` set to this process's
    ``sys.path``, so the extension's bundled wheels are found. Another ``python`` (an
    environment with CUDA torch and this package installed) runs ``-m triflow.worker``
    with the environment left as it is. ``env`` adds variables (e.g. ``TRIFLOW_THREADS``)
    and ``workdir`` (default: a fresh temporary directory) holds the job files. ``field``
    (retopo): a file (:func:`field_path`) the worker reads the sampled field from where it
    was sampled for the same input and conditions (then the networks do not run) and
    writes it to afterwards (:func:`triflow.retopo.save_reuse`).
    """

    def __init__(self, kind: str, params: dict, arrays: dict, python: str | None = None,
                 workdir: str | os.PathLike | None = None, env: dict | None = None, field: str | None = None):
        self.kind, self.params, self.arrays, self.field = kind, dict(params or {}), arrays, field
        self.python = python or sys.executable
        self.by_path = python is None
        self.workdir = os.fspath(workdir) if workdir is not None else tempfile.mkdtemp(prefix="triflow-job-")
        self.env = dict(env or {})
        self.stages = expected_stages(kind, self.params)
        self.proc: subprocess.Popen | None = None
        self._state: JobState | None = None      # the final state, once known
        self._cancelled = False
        self._offset = 0
        self._stage = ""
        self._fraction = 0.0
        self._done_stages: set[str] = set()

    def _path(self, name: str) -> str:
        return os.path.join(self.workdir, name)

    def command(self) -> list[str]:
        """The worker's command line."""
        if self.by_path:
            return [self.python, WORKER, self.workdir]
        return [self.python, "-m", "triflow.worker", self.workdir]

    def start(self) -> "Job":
        """Write the request and input, launch the worker; returns ``self``."""
        if self.proc is not None:
            raise RuntimeError("job already started")
        os.makedirs(self.workdir, exist_ok=True)
        request = json.dumps({"kind": self.kind, "params": self.params, "field": self.field},
                             default=_json_default)
        with open(self._path("request.json"), "w", encoding="utf-8") as f:
            f.write(request)
        with open(self._path("input.npz"), "wb") as f:
            np.savez(f, **self.arrays)
        env = dict(os.environ)
        if self.by_path:
            env["PYTHONPATH"] = os.pathsep.join(p for p in sys.path if p)
        env.update({k: str(v) for k, v in self.env.items()})
        kw = {}
        if os.name == "nt":
            kw["creationflags"] = subprocess.CREATE_NEW_PROCESS_GROUP
        else:
            kw["start_new_session"] = True
        with open(self._path("stdout.txt"), "wb") as out, open(self._path("stderr.txt"), "wb") as err:
            self.proc = subprocess.Popen(self.command(), cwd=self.workdir, env=env,
                                         stdin=subprocess.DEVNULL, stdout=out, stderr=err, **kw)
        return self

    def _read_progress(self) -> None:
        try:
            with open(self._path("progress.jsonl"), "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except OSError:
            return
        end = data.rfind(b"\n") + 1          # only whole lines; a partial one waits
        self._offset += end
        for line in data[:end].splitlines():
            try:
                rec = json.loads(line)
            except ValueError:
                continue
            self._stage = str(rec.get("stage", ""))
            if float(rec.get("fraction", 0.0)) >= 1.0 and self._stage in self.stages:
                self._done_stages.add(self._stage)
        if self.stages:
            self._fraction = max(self._fraction, len(self._done_stages) / len(self.stages))

    def _final_state(self) -> JobState:
        rc = self.proc.returncode
        try:
            with open(self._path("status.json"), encoding="utf-8") as f:
                status = json.load(f)
        except (OSError, ValueError):
            status = None
        if status and status.get("state") == "done" and os.path.exists(self._path("output.npz")):
            return JobState("done", self._stage, 1.0, "")
        if status and status.get("state") in ("failed", "crashed"):
            return JobState(status["state"], self._stage, self._fraction, str(status.get("message", "")))
        why = (f"worker was killed by signal {-rc}" if rc < 0 else f"worker exited with status {rc}")
        tail = _tail(self._path("stderr.txt"))
        return JobState("crashed", self._stage, self._fraction, f"{why}: {tail}" if tail else why)

    def poll(self) -> JobState:
        """The job's current :class:`JobState` (never blocks)."""
        if self._state is not None:
            return self._state
        if self.proc is None:
            raise RuntimeError("job not started")
        self._read_progress()
        if self.proc.poll() is None:
            return JobState("running", self._stage, self._fraction, "")
        self._read_progress()
        self._state = self._final_state()
        return self._state

    def wait(self, timeout: float | None = None) -> JobState:
        """Block until the worker finishes (or ``timeout`` seconds pass: then the
        returned state is still ``"running"``); returns :meth:`poll`'s state."""
        if self.proc is None:
            raise RuntimeError("job not started")
        if self._state is None:
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        return self.poll()

    def cancel(self) -> JobState:
        """Kill the worker's whole process group, wait for it and discard any output;
        the state becomes ``"cancelled"``. Idempotent."""
        if self._cancelled:
            return self._state
        if self.proc is not None:
            # while the worker is not reaped its pid (= process group id) cannot be reused
            if self.proc.returncode is None:
                self._kill_tree()
            self.proc.wait()
            self._read_progress()
        for p in [self._path("output.npz")] + glob.glob(self._path(".output-*.npz.tmp")):
            try:
                os.remove(p)
            except FileNotFoundError:
                pass
        self._cancelled = True
        self._state = JobState("cancelled", self._stage, self._fraction, "cancelled")
        return self._state

    def _kill_tree(self) -> None:
        pid = self.proc.pid
        if os.name == "nt":
            try:
                subprocess.run(["taskkill", "/T", "/F", "/PID", str(pid)], capture_output=True,
                               timeout=30, creationflags=getattr(subprocess, "CREATE_NO_WINDOW", 0))
            except (OSError, subprocess.SubprocessError):
                pass
            if self.proc.poll() is None:
                self.proc.kill()
            return
        try:
            os.killpg(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        except PermissionError:
            self.proc.kill()

    def result(self) -> dict:
        """The output arrays; raises :class:`TriflowError` unless the job is done."""
        st = self.poll()
        if st.state == "running":
            raise RuntimeError("job still running")
        if st.state != "done":
            what = {"failed": "", "crashed": "the worker crashed: ",
                    "cancelled": "the job was cancelled"}[st.state]
            raise TriflowError(what + (st.message if st.state != "cancelled" else ""))
        with np.load(self._path("output.npz"), allow_pickle=False) as z:
            return {k: z[k] for k in z.files}

    def cleanup(self) -> None:
        """Remove the job directory (cancelling the worker first if it still runs)."""
        if self.proc is not None and self._state is None and self.proc.poll() is None:
            self.cancel()
        shutil.rmtree(self.workdir, ignore_errors=True)

    def __repr__(self) -> str:
        st = self._state.state if self._state else ("running" if self.proc else "new")
        return f"Job({self.kind!r}, {st}, {self.workdir!r})"
