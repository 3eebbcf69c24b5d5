"""The bundled weights, both sets (``fine`` at 256³, the default, and ``draft`` at 64³): they
load, pass their checksums, fit the size limits, and a corrupted or truncated copy is
refused; ``python -m triflow retopo`` runs with the default set."""

import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from triflow.errors import TriflowError
from triflow.extraction import metrics
from triflow.extraction.meshfile import read_mesh
from triflow.model import weights
from triflow.options import RetopoOptions
from triflow.model.generate import BUNDLED, NAMES, SETS, load_models, weights_dir


@pytest.mark.parametrize("name, resolution", [("fine", 256), ("draft", 64)])
def test_bundled_weights_load_and_are_documented(name, resolution):
    m = load_models(name, device="cpu")
    assert m.resolution == resolution and m.directory == SETS[name]
    total = 0
    for n in NAMES:
        size = os.path.getsize(os.path.join(SETS[name], f"{n}.safetensors"))
        assert size <= 16 * 2 ** 20
        total += size + os.path.getsize(os.path.join(SETS[name], f"{n}.json"))
        cfg = m.configs[n]
        for key in ("class", "args", "resolution", "sha256", "data", "steps", "hardware", "samples"):
            assert key in cfg, (n, key)
        assert cfg["steps"] > 0 and cfg["sha256"] == weights.sha256_file(os.path.join(SETS[name], f"{n}.safetensors"))
    assert total <= 25e6
    assert 4 <= m.faces_range[0] < m.faces_range[1]
    # the sampler's defaults are the ones recorded with the flow weights
    flow = m.configs["flow"]
    assert m.steps == flow.get("sampling_steps", 25) and m.temperature == flow.get("temperature", 1.0)
    assert m.views == flow.get("views", 1)


def test_the_default_is_the_fine_set_and_a_folder_is_a_folder(tmp_path):
    assert weights_dir(None) == weights_dir("fine") == BUNDLED and load_models(device="cpu").resolution == 256
    assert weights_dir(str(tmp_path)) == str(tmp_path)
    with pytest.raises(TriflowError, match="weights must be fine, draft or a folder, got ''"):
        RetopoOptions(weights="")
    with pytest.raises(TriflowError, match=r"weights 'fien' is neither a bundled set \(fine, draft\) nor a folder"):
        load_models("fien", "cpu")


@pytest.mark.parametrize("damage", ["flip", "truncate", "truncate-and-rehash"])
def test_damaged_weights_are_refused(tmp_path, damage):
    d = tmp_path / "w"
    shutil.copytree(BUNDLED, d, ignore=shutil.ignore_patterns("*.ckpt.pt", "*.png"))
    st = d / "nvf_vae.safetensors"
    raw = bytearray(st.read_bytes())
    if damage == "flip":
        raw[len(raw) // 2] ^= 0xFF
    else:
        raw = raw[: len(raw) // 2]
    st.write_bytes(bytes(raw))
    if damage == "truncate-and-rehash":        # the checksum matches, the file is still broken
        cfg = json.loads((d / "nvf_vae.json").read_text())
        cfg["sha256"] = weights.sha256_file(str(st))
        (d / "nvf_vae.json").write_text(json.dumps(cfg))
        match = "cannot read"
    else:
        match = "does not match its recorded sha256"
    with pytest.raises(TriflowError, match=match):
        load_models(str(d), "cpu")


def test_cli_retopo_with_the_bundled_model(tmp_path):
    from triflow.examples import beveled_cube, sculpted
    from triflow.extraction.meshfile import write_mesh
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    src = tmp_path / "dense.ply"
    write_mesh(str(src), V, F)
    before = src.read_bytes()
    out = tmp_path / "retopo.obj"
    r = subprocess.run([sys.executable, "-m", "triflow", "retopo", str(src), str(out), "--faces", "300",
                        "--resolution", "64", "--device", "cpu"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "model" in r.stderr and "qem" in r.stderr        # the per-stage progress
    Vo, Fo = read_mesh(str(out))
    assert len(Fo) >= 4 and metrics.edge_stats(Fo)["nonmanifold_edge_ratio"] == 0.0
    assert src.read_bytes() == before
    bad = subprocess.run([sys.executable, "-m", "triflow", "retopo", str(src), str(tmp_path / "x.obj"),
                          "--faces", "2"], capture_output=True, text=True, timeout=600)
    assert bad.returncode == 2 and "faces must be an integer >= 4" in bad.stderr


def test_lods_of_the_fine_set_meet_their_budgets():
    """At 128³: the fine networks' field alone implies far fewer faces than these budgets on a
    smooth blob (its unconstrained extraction: 4 faces for 400 asked, measured); each LOD is
    matched to 90–100 % of its budget and capped at it, as the panel's budget is."""
    import trimesh
    from triflow.retopo import lods, retopo
    m = trimesh.creation.icosphere(subdivisions=5)
    V, F = m.vertices * (1.0, 0.6, 0.8), np.asarray(m.faces)
    models = load_models("fine", "cpu")
    free = retopo(V, F, RetopoOptions(faces=400, resolution=128), models=models)
    assert len(free.F) < 0.5 * 400 and any("--max-faces 400 --match-faces" in w for w in free.warnings)
    for b, r in zip((400, 150), lods(V, F, [400, 150], RetopoOptions(resolution=128), models=models)):
        assert 0.9 * b <= len(r.F) <= b and metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0.0
