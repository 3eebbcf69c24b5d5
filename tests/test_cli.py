"""The command line, run as a user would (subprocess), writing only to tmp_path."""

import os
import subprocess
import sys

import numpy as np
import trimesh

import meshes


def run(*args, cwd):
    return subprocess.run([sys.executable, "-m", "triflow", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=600)


def test_example_then_transfer(tmp_path):
    r = run("example", str(tmp_path), "--subdivisions", "3", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    guide, dense = tmp_path / "guide.obj", tmp_path / "dense.ply"
    before = dense.read_bytes()
    out = tmp_path / "out" / "retopo.obj"
    r = run("transfer", "--guide", str(guide), str(dense), str(out), "--resolution", "128",
            cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    for stage in ("sdf", "nvf", "proxy", "watershed", "qem"):
        assert stage in r.stderr
    m = trimesh.load(out, force="mesh", process=False)
    assert 40 <= len(m.faces) <= 60
    assert m.is_watertight
    assert dense.read_bytes() == before
    # the learned retopology as the demo runs it (the Blender panel's budget), here at 64³
    out = tmp_path / "budget.obj"
    r = run("retopo", str(dense), str(out), "--faces", "200", "--max-faces", "200", "--match-faces",
            "--resolution", "64", "--weights", "draft", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m = trimesh.load(out, force="mesh", process=False)
    assert 180 <= len(m.faces) <= 200 and m.is_watertight
    assert dense.read_bytes() == before


def test_densify(tmp_path):
    V, F = meshes.torus()
    src = tmp_path / "torus.obj"
    trimesh.Trimesh(V, F, process=False).export(src)
    out = tmp_path / "dense.ply"
    r = run("densify", str(src), str(out), "--resolution", "64", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    m = trimesh.load(out, force="mesh", process=False)
    assert len(m.faces) > 5000 and m.is_watertight and m.volume > 0


def test_errors_exit_2_with_a_message_and_never_touch_inputs(tmp_path):
    r = run("densify", str(tmp_path / "missing.obj"), str(tmp_path / "o.ply"), cwd=tmp_path)
    assert r.returncode == 2 and "no such file" in r.stderr
    V, F = meshes.tetrahedron()
    src = tmp_path / "t.obj"
    trimesh.Trimesh(V, F, process=False).export(src)
    before = src.read_bytes()
    r = run("densify", str(src), str(src), "--resolution", "64", cwd=tmp_path)
    assert r.returncode == 2 and "refusing to overwrite" in r.stderr
    assert src.read_bytes() == before
    bad = tmp_path / "bad.obj"
    bad.write_text("v 0 0 0\nv 1 0 0\nv nan 1 0\nf 1 2 3\n")
    r = run("densify", str(bad), str(tmp_path / "o.ply"), cwd=tmp_path)
    assert r.returncode == 2 and "error:" in r.stderr
    assert not os.path.exists(tmp_path / "o.ply")
    r = run("densify", str(src), str(tmp_path / "o.xyz"), cwd=tmp_path)
    assert r.returncode == 2 and "unsupported" in r.stderr
    r = run("retopo", str(src), str(tmp_path / "o.ply"), "--faces", "8", "--views", "5", cwd=tmp_path)
    assert r.returncode == 2 and "views must be an integer from 1 to 4, got 5" in r.stderr
    assert not os.path.exists(tmp_path / "o.ply") and src.read_bytes() == before
