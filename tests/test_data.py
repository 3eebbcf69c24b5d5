"""Training data from real meshes of the shared data set: the mesh pack, prepared
samples and the Wendland augmentation, at 64³ (cheap)."""

import csv
from pathlib import Path

import numpy as np

from triflow.extraction.meshfile import read_mesh
from triflow.extraction.meshin import Frame, check_mesh
from triflow.extraction.nvf import mesh_nvf
from triflow.training import data

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "train"
FILES = ["meshes/0ad__gaia_bamboo_1.ply", "meshes/0ad__gaia_banana.ply",
         "meshes/0ad__gaia_bamboo_2.ply"]


def tiny_data(tmp_path, files=FILES):
    """A data directory of ``files`` (absolute paths in its index.csv)."""
    d = tmp_path / "data"
    d.mkdir()
    with open(d / "index.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["file"])
        for f in files:
            w.writerow([str(DATA / f)])
    return str(d)


def test_prepare_file_is_the_exact_nvf(tmp_path):
    paths = [data.prepare_file(str(DATA / f), str(tmp_path / "cache"), 64) for f in FILES]
    again = data.prepare_file(str(DATA / FILES[0]), str(tmp_path / "cache"), 64)
    assert again == paths[0]
    s = data.load_sample(paths[0])
    V, F = read_mesh(str(DATA / FILES[0]))
    assert s["faces"] == 234 and 0.0 <= s["quad_ratio"] <= 1.0
    assert s["coords"].dtype == np.int16 and s["nvf"].shape == (len(s["coords"]), 3)
    fr = Frame.fit(V[np.unique(F)], 64)
    P = s["coords"].astype(np.float64) + 0.5
    tg, vid = mesh_nvf(fr.to_voxel(V), F, P)
    if s["thickened"] == 0:
        assert np.array_equal(vid, s["vertex"])
        assert np.max(np.abs((tg - P) - s["nvf"].astype(np.float64))) < 0.02
    assert np.all(np.abs(s["sdf"].astype(np.float32)) <= 1.74)


def test_mesh_pack_roundtrip_and_materialise(tmp_path):
    info = data.pack_meshes(tiny_data(tmp_path), str(tmp_path / "pack.npz"))
    assert info["meshes"] == 3 and not info["skipped"]
    pk = data.read_pack(str(tmp_path / "pack.npz"))
    for i, f in enumerate(FILES):
        V0, F0 = check_mesh(*read_mesh(str(DATA / f)))
        V, F = data.pack_mesh(pk, i)
        assert len(F) == len(F0) == pk["faces"][i]
        ext = np.ptp(V0, axis=0).max()
        # same triangles, positions within the uint16 quantum of the bounding box
        assert np.abs(V[F] - V0[F0]).max() <= ext / 65535
    assert set(pk["split"]) <= {"train", "validation"}
    samples, rep = data.materialise(str(tmp_path / "pack.npz"), 32, str(tmp_path / "c"), split=None)
    assert rep["kept"] + sum(rep["dropped"].values()) == 3 and len(samples) == rep["kept"]
    # cached: a second call reads the same arrays back
    again, _ = data.materialise(str(tmp_path / "pack.npz"), 32, str(tmp_path / "c"), split=None)
    for a, b in zip(samples, again):
        assert np.array_equal(a["nvf"], b["nvf"]) and a["name"] == b["name"]


def test_filters():
    s = {"resolution": np.int64(64), "coords": np.zeros((1000, 3)), "short_edges": np.float32(0.1)}
    assert data.keep(s) is None
    assert data.keep({**s, "short_edges": np.float32(0.6)}) == "short edges"
    assert data.keep({**s, "coords": np.zeros((500, 3))}) == "small band"   # < 40k·(64/512)² = 625


def test_wendland_distortion_is_zero_at_vertices():
    rng = np.random.default_rng(0)
    assert data.wendland(np.array([0.0, 0.5, 1.0, 2.0])).tolist() == [1.0, (0.5 ** 4) * 3.0, 0.0, 0.0]
    V = rng.uniform(0, 32, (20, 3))
    A = rng.uniform(0, 32, (4, 3))
    D = rng.normal(size=(4, 3))
    D /= np.linalg.norm(D, axis=1, keepdims=True)
    assert np.abs(data.distortion(V, V, A, D, 10.0, 2.0)).max() == 0.0
    P = rng.uniform(0, 32, (500, 3))
    d = np.linalg.norm(data.distortion(P, V, A, D, 10.0, 2.0), axis=1)
    assert d.max() > 0.1 and d.max() <= 4.0        # ≤ Σ|d_i| = 4, Wendland weights ≤ 1


def test_augmented_sample_points_at_the_same_vertices(tmp_path):
    from triflow.examples import beveled_cube
    s = data.prepare_sample(*beveled_cube(), 64)
    assert s["thickened"] == 0
    a = data.augment(s, np.random.default_rng(1))
    assert 0.8 * len(s["coords"]) <= len(a["coords"]) <= len(s["coords"])
    C = a["coords"].astype(np.float64) + 0.5
    # every vector still ends at an (undistorted) vertex of the mesh
    end = C + a["nvf"].astype(np.float64)
    assert np.abs(end - s["mesh_v"][a["vertex"]]).max() < 0.05
    # the field moved: some voxels now point at other vertices or have other distances
    keep_rows = np.isin(s["coords"].view([("", s["coords"].dtype)] * 3).ravel(),
                        a["coords"].view([("", a["coords"].dtype)] * 3).ravel())
    assert np.abs(s["sdf"][keep_rows].astype(np.float32) - a["sdf"].astype(np.float32)).max() > 0.05
    assert np.all(np.abs(a["sdf"].astype(np.float32)) <= 1.74)
