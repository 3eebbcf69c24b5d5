"""Training samples from real meshes of the shared data set, at 64³ (cheap)."""

from pathlib import Path

import numpy as np

from triflow.extraction.meshfile import read_mesh
from triflow.extraction.meshin import Frame
from triflow.extraction.nvf import mesh_nvf
from triflow.model import data

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"
FILES = ["meshes/0ad__gaia_bamboo_1.ply", "meshes/0ad__gaia_banana.ply",
         "meshes/0ad__gaia_bamboo_2.ply"]


def test_prepare_cache_pack_roundtrip(tmp_path):
    paths = [data.prepare_file(str(DATA / f), str(tmp_path / "cache"), 64) for f in FILES]
    again = data.prepare_file(str(DATA / FILES[0]), str(tmp_path / "cache"), 64)
    assert again == paths[0]
    s = data.load_sample(paths[0])
    V, F = read_mesh(str(DATA / FILES[0]))
    assert s["faces"] == 234 and 0.0 <= s["quad_ratio"] <= 1.0
    assert s["coords"].dtype == np.int16 and s["nvf"].shape == (len(s["coords"]), 3)
    # the stored vectors are the exact NVF (to float16)
    fr = Frame.fit(V[np.unique(F)], 64)
    P = s["coords"].astype(np.float64) + 0.5
    tg, vid = mesh_nvf(fr.to_voxel(V), F, P)
    if s["thickened"] == 0:
        assert np.array_equal(vid, s["vertex"])
        assert np.max(np.abs((tg - P) - s["nvf"].astype(np.float64))) < 0.02
    assert np.all(np.abs(s["sdf"].astype(np.float32)) <= 1.74)
    info = data.pack(paths, str(tmp_path / "pack.npz"))
    assert info["samples"] == 3
    back = data.unpack(str(tmp_path / "pack.npz"), 1)
    one = data.load_sample(paths[1])
    for k in data.SAMPLE_KEYS:
        assert np.array_equal(back[k], one[k])
    assert back["faces"] == one["faces"]
