"""Jobs in a worker process (triflow_addon.jobs + worker.py): progress, results, cancel,
failures and crashes. Data form: ``V (n,3) float64``, ``F (m,3) int64`` in and out.

``jobs.py`` is loaded by file path: ``triflow_addon/__init__.py`` imports bpy, which this
module (and the worker) must not need."""

import importlib.util
import json
import os
import signal
import sys
import time

import numpy as np
import pytest

import triflow
from triflow.errors import TriflowError
from triflow.examples import beveled_cube, sculpted


def _load_jobs():
    path = os.path.join(os.path.dirname(triflow.__file__), "triflow_addon", "jobs.py")
    spec = importlib.util.spec_from_file_location("_triflow_jobs_under_test", path)
    mod = importlib.util.module_from_spec(spec)
    mod.__package__ = "triflow.triflow_addon"          # for its ``from ..errors import``
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


jobs = _load_jobs()
Job = jobs.Job

V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
GV, GF = beveled_cube()


def transfer_arrays(guide_F=GF):
    return {"guide_V": GV, "guide_F": guide_F, "V": V, "F": F}


def assert_mesh(Vo, Fo):
    assert Vo.dtype == np.float64 and Vo.ndim == 2 and Vo.shape[1] == 3
    assert Fo.dtype == np.int64 and Fo.ndim == 2 and Fo.shape[1] == 3 and len(Fo) > 0
    assert Fo.min() >= 0 and Fo.max() < len(Vo)
    assert np.isfinite(Vo).all()


def progress_lines(job):
    with open(os.path.join(job.workdir, "progress.jsonl")) as f:
        return [json.loads(line) for line in f]


def test_retopo_by_file_path_reports_progress(tmp_path):
    job = Job("retopo", {"faces": 200, "resolution": 64, "weights": "draft"}, {"V": V, "F": F},
              workdir=tmp_path / "job")
    assert job.command()[1] == jobs.WORKER and os.path.basename(jobs.WORKER) == "worker.py"
    job.start()
    seen = []
    deadline = time.time() + 120
    while time.time() < deadline:
        st = job.poll()
        seen.append(st)
        if st.state != "running":
            break
        time.sleep(0.02)
    assert seen[-1].state == "done", seen[-1]
    assert seen[-1].fraction == 1.0 and seen[-1].stage == "fit"
    fr = [s.fraction for s in seen]
    assert fr == sorted(fr)
    assert any(0 < s.fraction < 1 for s in seen if s.state == "running")
    assert "model" in {s.stage for s in seen if s.state == "running"}    # the slow stage
    lines = progress_lines(job)
    assert [l["stage"] for l in lines[::2]] == jobs.expected_stages("retopo", {})
    assert all(isinstance(l["time"], float) for l in lines)
    out = job.result()
    assert_mesh(out["V"], out["F"])
    assert 50 <= len(out["F"]) <= 2000
    job.cleanup()
    assert not os.path.exists(job.workdir)


def test_transfer_with_module_launch_and_wait(tmp_path):
    job = Job("transfer", {"resolution": 64}, transfer_arrays(), python=sys.executable,
              workdir=tmp_path / "job", env={"TRIFLOW_THREADS": "1"})
    assert job.command()[1:3] == ["-m", "triflow.worker"]
    job.start()
    assert job.wait(timeout=0.01).state == "running"      # the interpreter is still starting
    st = job.wait()
    assert st.state == "done" and st.fraction == 1.0, st
    assert job.proc.returncode == 0
    out = job.result()
    assert_mesh(out["V"], out["F"])
    assert bool(out["guide_faces_kept"][0])
    np.testing.assert_array_equal(out["F"], GF)
    assert [l["stage"] for l in progress_lines(job)[::2]] == jobs.expected_stages("transfer", {})


def test_cancel_kills_the_worker(tmp_path):
    # 256³ takes several seconds; it is killed right after its first progress line
    job = Job("transfer", {"resolution": 256}, transfer_arrays(), workdir=tmp_path / "job").start()
    log = os.path.join(job.workdir, "progress.jsonl")
    deadline = time.time() + 60
    while not (os.path.exists(log) and os.path.getsize(log) > 0) and time.time() < deadline:
        assert job.poll().state == "running"
        time.sleep(0.01)
    assert job.poll().state == "running"
    pid = job.proc.pid
    st = job.cancel()
    assert st.state == "cancelled"
    assert job.poll().state == "cancelled"
    assert job.cancel() == st                            # idempotent
    assert not os.path.exists(os.path.join(job.workdir, "output.npz"))
    assert not os.path.exists(os.path.join(job.workdir, "status.json"))
    if os.name == "posix":
        assert job.proc.returncode == -signal.SIGKILL
        with pytest.raises(ProcessLookupError):
            os.killpg(pid, 0)                             # nothing left in its group
    with pytest.raises(TriflowError, match="cancelled"):
        job.result()


def test_failing_job_reports_the_message(tmp_path):
    job = Job("transfer", {"resolution": 64}, transfer_arrays(guide_F=GF[:1]),
              workdir=tmp_path / "job").start()
    st = job.wait()
    assert st.state == "failed" and "single triangle" in st.message, st
    assert job.proc.returncode == 2
    with pytest.raises(TriflowError, match="single triangle"):
        job.result()

    job = Job("retopo", {"faces": 2}, {"V": V, "F": F}, workdir=tmp_path / "job2").start()
    st = job.wait()
    assert st.state == "failed" and "faces must be" in st.message, st


def test_hard_crash_without_status(tmp_path):
    job = Job("transfer", {"resolution": 64}, transfer_arrays(), workdir=tmp_path / "job",
              env={"TRIFLOW_TEST_CRASH": "1"}).start()
    st = job.wait()
    assert st.state == "crashed" and "status 3" in st.message, st
    assert st.stage == "sdf" and st.fraction < 1
    assert not os.path.exists(os.path.join(job.workdir, "status.json"))
    with pytest.raises(TriflowError, match="crashed"):
        job.result()


def test_python_exception_is_a_crash_with_traceback(tmp_path):
    arrays = transfer_arrays()
    del arrays["guide_F"]
    job = Job("transfer", {}, arrays, workdir=tmp_path / "job").start()
    st = job.wait()
    assert st.state == "crashed" and st.message == "KeyError: 'guide_F'", st
    assert job.proc.returncode == 1
    with open(os.path.join(job.workdir, "status.json")) as f:
        assert "Traceback" in json.load(f)["traceback"]
    with pytest.raises(TriflowError, match="guide_F"):
        job.result()


def test_lods_stage_list_and_fraction_from_log(tmp_path):
    assert jobs.expected_stages("lods", {"budgets": [100, 300]}) == ["sdf", "proxy", "LOD0", "LOD1"]
    job = Job("lods", {"budgets": [100, 300], "weights": "draft"}, {"V": V, "F": F}, workdir=tmp_path / "job")
    os.makedirs(job.workdir)
    with open(os.path.join(job.workdir, "progress.jsonl"), "w") as f:
        for s in ("sdf", "proxy", "LOD0"):
            f.write(json.dumps({"stage": s, "fraction": 0.0, "time": 0.0}) + "\n")
            f.write(json.dumps({"stage": s, "fraction": 1.0, "time": 0.0}) + "\n")
        f.write('{"stage": "LOD1", "fra')                 # a line still being written
    job._read_progress()
    assert job._fraction == 0.75 and job._stage == "LOD0"
