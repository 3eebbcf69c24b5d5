"""The bundled runtime against its references: the numpy networks against torch on the
bundled weights (the field, and the mesh ``retopo`` makes of it), and libigl's marching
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
from triflow.model.generate import BUNDLED, load_models, predict_nvf
from triflow.options import RetopoOptions
from triflow.retopo import retopo

torch = pytest.importorskip("torch", reason="torch is the reference: pip install -e '.[model]'")


@pytest.fixture(scope="module")
def both():
    return load_models(device="cpu"), load_models(device="torch-cpu")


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


def test_networks_trained_on_crops_run_window_by_window_as_on_the_whole_band(both):
    """The bundled weights told they were trained on 128³ crops (margin 32): the windowed
    runtime's field at 128³ (several windows) is the whole band's to float32 precision."""
    from triflow.model.generate import _sample_view
    nets = both[0].nets
    whole = runtime.Networks(nets.w, nets.configs)
    windowed = runtime.Networks(nets.w, {**nets.configs, "sdf_ae": {**nets.configs["sdf_ae"],
                                                                     "crop": {"size": 128, "margin": 32}}})
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    sdf = voxel_sdf(V, F, frame=Frame.fit(V, 128))
    order = runtime.sort_band(sdf.coords, 128)
    c, d = np.asarray(sdf.coords, np.int64)[order], sdf.values[order]
    band, _ = windowed.encode_sdf(c, 128, d)
    assert isinstance(band, runtime.WindowedBand) and len(band.origins) > 1
    a, b = (_sample_view(n, c, 128, d, 300, 0.95, 2, np.random.default_rng(0), 1.0) for n in (whole, windowed))
    assert np.abs(a - b).max() < 1e-4 * max(np.abs(a).max(), 1.0)
