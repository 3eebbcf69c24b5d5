"""``batch.py`` under the bpy module: a folder of mixed formats with one broken file
(extraction at 64³, 3 sampling steps)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("bpy")

from triflow.examples import beveled_cube, sculpted  # noqa: E402
from triflow.extraction import metrics  # noqa: E402
from triflow.extraction.meshfile import read_mesh, write_mesh  # noqa: E402

BATCH = Path(__file__).resolve().parents[1] / "batch.py"


def _folder(tmp_path):
    d = tmp_path / "in"
    d.mkdir()
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    for name, s in (("a.obj", 1.0), ("b.ply", 2.0), ("c.stl", 0.5), ("d.glb", 1.0)):
        write_mesh(str(d / name), V * s, F)
    (d / "broken.obj").write_text("v 1 2\nf 1 2 3 4 5\nthis is not an obj file\n")
    return d


def _run(*args):
    return subprocess.run([sys.executable, str(BATCH), "--", *args], capture_output=True, text=True,
                          timeout=900, cwd=os.path.dirname(BATCH))


def test_batch_mixed_formats_reports_the_broken_file(tmp_path):
    d = _folder(tmp_path)
    before = {p.name: p.read_bytes() for p in d.iterdir()}
    out = tmp_path / "out"
    r = _run("--input", str(d), "--output", str(out), "--faces", "300", "--resolution", "64", "--steps", "3",
             "--weights", "draft",
             "--triangles")                     # trimesh reads them back (its PLY reader takes no quads)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "FAILED" in r.stdout and "broken.obj" in r.stdout
    assert "batch: 4 of 5 assets done, 1 failed" in r.stdout
    assert sorted(p.name for p in out.iterdir()) == ["a_retopo.obj", "b_retopo.ply", "c_retopo.stl",
                                                     "d_retopo.glb"]
    for p in out.iterdir():
        V, F = read_mesh(str(p))
        assert 4 <= len(F) <= 330 and metrics.edge_stats(F)["nonmanifold_edge_ratio"] == 0.0
    assert {p.name: p.read_bytes() for p in d.iterdir()} == before


def test_batch_shards_and_lods(tmp_path):
    d = _folder(tmp_path)
    out = tmp_path / "out"
    r = _run("--input", str(d / "a.obj"), str(d / "b.ply"), str(d / "c.stl"), "--output", str(out),
             "--lods", "200,60", "--resolution", "64", "--steps", "3", "--shard", "1/2", "--triangles",
             "--hard-edges", "30", "--weights", "draft")
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["b_LOD0.ply", "b_LOD1.ply"]
    assert len(read_mesh(str(out / "b_LOD1.ply"))[1]) <= 60
    bad = _run("--input", str(d), "--output", str(out), "--shard", "2/2")
    assert bad.returncode == 2 and "--shard K/N needs 0 <= K < N" in bad.stderr


def test_batch_per_object_output_options_and_any_failure(tmp_path):
    import numpy as np
    import trimesh
    d = tmp_path / "in"
    d.mkdir()
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    two = trimesh.util.concatenate([trimesh.Trimesh(V, F), trimesh.Trimesh(V + [3.0, 0, 0], F)])
    scene = trimesh.Scene({"left": trimesh.Trimesh(V, F), "right": trimesh.Trimesh(V + [3.0, 0, 0], F)})
    scene.export(str(d / "pair.glb"))
    write_mesh(str(d / "one.obj"), two.vertices, two.faces)
    (d / "zero.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                                 b"property float z\nend_header\n0 0 0\n1 0 0\n0 1 0\n")   # no faces
    out = tmp_path / "out"
    r = _run("--input", str(d), "--output", str(out), "--faces", "300", "--resolution", "64", "--steps", "3",
             "--weights", "draft",
             "--per-object")
    assert r.returncode == 1, r.stdout + r.stderr
    names = sorted(p.name for p in out.iterdir())
    assert [n for n in names if n.startswith("pair_")] == ["pair_left_retopo.glb", "pair_right_retopo.glb"]
    assert "FAILED" in r.stdout and "zero.ply" in r.stdout and "1 failed" in r.stdout
    # the panel's output: quads joined (the OBJ keeps them), unless --triangles
    one = [n for n in names if n.startswith("one_") and n.endswith("_retopo.obj")]
    assert len(one) == 1                                  # one object in the OBJ: <stem>_<object>_retopo
    quads = [ln for ln in (out / one[0]).read_text().splitlines() if ln.startswith("f ") and len(ln.split()) == 5]
    assert quads
    r2 = _run("--input", str(d / "one.obj"), "--output", str(tmp_path / "tri"), "--faces", "300",
              "--resolution", "64", "--steps", "3", "--triangles", "--weights", "draft")
    assert r2.returncode == 0, r2.stdout + r2.stderr
    faces = [ln.split() for ln in (tmp_path / "tri" / "one_retopo.obj").read_text().splitlines() if ln.startswith("f ")]
    assert faces and all(len(f) == 4 for f in faces)
    assert np.isfinite(read_mesh(str(tmp_path / "tri" / "one_retopo.obj"))[0]).all()
