"""The bundled runtime against its references: the numpy networks against torch on the
bundled weights (the draft set's field and the mesh ``retopo`` makes of it; the fine set's
field on a window of its 256³ band), and libigl's marching
cubes in PyMCubes' order against PyMCubes itself (an evaluation peer, installed with
``.[peers]``)."""

import numpy as np
import pytest

from triflow.errors import TriflowError
from triflow.examples import beveled_cube, sculpted
from triflow.extraction.meshin import Frame
from triflow.extraction.proxy import marching_cubes
from triflow.extraction.sdf import voxel_sdf
from triflow.model import runtime
from triflow.model.generate import BUNDLED, load_models, predict_nvf, sample_offsets
from triflow.options import RetopoOptions
from triflow.retopo import retopo

torch = pytest.importorskip("torch", reason="torch is the reference: pip install -e '.[model]'")


@pytest.fixture(scope="module")
def both():
    return load_models("draft", "cpu"), load_models("draft", "torch-cpu")


def test_bundled_weights_give_torchs_field_and_mesh(both):
    """At 64³ the two runtimes' fields agree to 1e-3 voxel (float32 sums in another
    order), with the 4 mirrored views the weights record; ``retopo`` makes the same mesh."""
    np_models, torch_models = both
    assert isinstance(np_models.nets, runtime.Networks) and np_models.views == 4
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    sdf = voxel_sdf(V, F, frame=Frame.fit(V, np_models.resolution))
    a = predict_nvf(np_models, sdf, 300, 0.95, None, np.random.default_rng(0))
    b = predict_nvf(torch_models, sdf, 300, 0.95, None, np.random.default_rng(0))
    assert np.array_equal(a.coords, b.coords)
    err = np.abs(a.targets - b.targets).max()
    assert 0 < err < 1e-3, err                    # two computations, one field
    ra = retopo(V, F, RetopoOptions(faces=300, max_faces=300, match_faces=True, resolution=128), models=np_models)
    rb = retopo(V, F, RetopoOptions(faces=300, max_faces=300, match_faces=True, resolution=128), models=torch_models)
    assert np.array_equal(ra.F, rb.F)
    np.testing.assert_allclose(ra.V, rb.V, atol=1e-6)


def test_fine_weights_give_torchs_field_on_a_window_of_their_band():
    """The fine set at 256³, on the band's voxels in a 64 × 128 × 128 window through one side
    of the shape (a whole band's torch pass takes minutes on a 2-core CPU): the two runtimes'
    offsets agree to 1e-3 voxel."""
    a, b = load_models(device="cpu"), load_models(device="torch-cpu")
    assert a.resolution == 256 and a.views == 1
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    sdf = voxel_sdf(V, F, frame=Frame.fit(V, 256))
    c = np.asarray(sdf.coords, np.int64)
    keep = (c[:, 0] < 64) & (c[:, 1] >= 64) & (c[:, 1] < 192) & (c[:, 2] >= 64) & (c[:, 2] < 192)
    assert keep.sum() > 10000
    ta, tb = (sample_offsets(m, c[keep], sdf.values[keep], 300, 0.95, None, np.random.default_rng(0))
              for m in (a, b))
    err = np.abs(ta - tb).max()
    assert 0 < err < 1e-3 and np.abs(ta).max() > 0.5, err


def test_weights_are_read_without_unpickling_and_checked(tmp_path):
    from safetensors.torch import load_file
    w = runtime.read_safetensors(f"{BUNDLED}/flow.safetensors")
    ref = load_file(f"{BUNDLED}/flow.safetensors")
    assert set(w) == set(ref)
    for k, v in ref.items():
        assert w[k].dtype == np.float32 and np.array_equal(w[k], v.numpy()), k
    bad = tmp_path / "x.safetensors"
    bad.write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{not json")
    with pytest.raises(TriflowError, match="cannot read"):
        runtime.read_safetensors(str(bad))


def test_marching_cubes_is_pymcubes_vertex_for_vertex():
    mcubes = pytest.importorskip("mcubes", reason="PyMCubes is the reference: pip install -e '.[peers]'")
    rng = np.random.default_rng(0)
    for _ in range(60):                            # noise reaches all 256 cube cases, boundaries too
        vol = rng.normal(size=rng.integers(2, 18, 3))
        vol[np.abs(vol) < 1e-3] = 1e-3
        v1, f1 = mcubes.marching_cubes(vol, 0.0)
        v2, f2 = marching_cubes(vol)
        assert np.array_equal(v1, v2) and np.array_equal(f1.astype(np.int64), f2)
    x, y, z = np.mgrid[:40, :36, :30].astype(float)
    vol = np.sqrt((x - 20) ** 2 + (y - 17.5) ** 2 + (z - 14) ** 2) - 11.3
    v1, f1 = mcubes.marching_cubes(vol, 0.0)
    v2, f2 = marching_cubes(vol)
    assert len(f1) > 1000 and np.array_equal(v1, v2) and np.array_equal(f1, f2)
    assert marching_cubes(np.ones((4, 4, 4)))[1].shape == (0, 3)


def test_chunked_convolutions_and_attention_give_the_whole_computation(both, monkeypatch):
    """The runtime gathers a convolution's neighbours and pads attention windows a chunk at
    a time (memory and time at 256³); forced into chunks of 50 rows and of two windows, the
    field at 128³ is the one computed in one piece, and the attention is a per-window
    softmax computed window by window."""
    from triflow.model.generate import _sample_view
    nets = both[0].nets
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    sdf = voxel_sdf(V, F, frame=Frame.fit(V, 128))
    order = runtime.sort_band(sdf.coords, 128)
    c, d = np.asarray(sdf.coords, np.int64)[order], sdf.values[order]
    whole = _sample_view(nets, c, 128, d, 300, 0.95, 2, np.random.default_rng(0), 1.0)
    monkeypatch.setattr(runtime, "_GATHER_FLOATS", 27 * 48 * 50)
    monkeypatch.setattr(runtime, "_SCORE_FLOATS", 2 * 8 ** 6)
    band, _ = nets.encode_sdf(c, 128, d)
    assert len(band.windows[0].chunks) > 2
    chunked = _sample_view(nets, c, 128, d, 300, 0.95, 2, np.random.default_rng(0), 1.0)
    assert np.abs(whole - chunked).max() < 1e-4 * max(np.abs(whole).max(), 1.0)

    rng = np.random.default_rng(1)
    coords = np.unique(rng.integers(0, 40, (600, 3)), axis=0)
    coords = coords[runtime.sort_band(coords, 40)]
    C, heads = 8, 2
    w = {"a.qkv.weight": rng.normal(size=(3 * C, C)).astype(np.float32), "a.qkv.bias": np.zeros(3 * C, np.float32),
         "a.proj.weight": np.eye(C, dtype=np.float32), "a.proj.bias": np.zeros(C, np.float32)}
    x = rng.normal(size=(len(coords), C)).astype(np.float32)
    got = runtime.attention(w, "a", x, runtime.Windows(coords, 40, 8, 4), heads)
    qkv = (x @ w["a.qkv.weight"].T).reshape(len(x), 3, heads, C // heads)
    key = (coords + 4) // 8
    want = np.empty_like(x)
    for k in np.unique(key, axis=0):
        rows = np.flatnonzero((key == k).all(1))
        q, kk, v = (qkv[rows, i].transpose(1, 0, 2) for i in range(3))
        s = q @ kk.transpose(0, 2, 1) / np.sqrt(C // heads)
        p = np.exp(s - s.max(-1, keepdims=True))
        want[rows] = ((p / p.sum(-1, keepdims=True)) @ v).transpose(1, 0, 2).reshape(len(rows), C)
    np.testing.assert_allclose(got, want, atol=1e-5)
