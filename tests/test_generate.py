"""Sampling the field with the networks and the ``retopo`` pipeline, with tiny untrained
models (CPU; CUDA and MPS where the machine has them, skipped visibly otherwise)."""

import numpy as np
import pytest
import torch

from triflow.errors import TriflowError
from triflow.examples import beveled_cube, sculpted
from triflow.extraction import metrics
from triflow.extraction.meshin import Frame
from triflow.extraction.sdf import voxel_sdf
from triflow.model import flownet, nets, weights
from triflow.model.generate import load_models, pick_device, predict_nvf, sample_offsets
from triflow.options import (RetopoOptions, TransferOptions, check_temperature, check_tolerance, check_views,
                             tolerance_arg)
from triflow.retopo import lods, retopo


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("tiny")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        a = {"widths": [8, 16, 16], "latent_channels": 4}
        fa = {"latent_channels": 4, "sdf_channels": 4, "width": 32, "depth": 2, "heads": 2, "window": 4}
        flow = flownet.LatentFlow(**fa)
        torch.nn.init.normal_(flow.out.weight, std=0.1)   # a non-zero velocity that
        for blk in flow.blocks:                             # depends on the conditions
            torch.nn.init.normal_(blk.ada.weight, std=0.1)
        for name, m, args in (("sdf_ae", nets.SDFAutoencoder(**a), a), ("nvf_vae", nets.NVFVAE(**a), a),
                              ("flow", flow, fa)):
            weights.save(m, str(d), name, args, resolution=32, faces_range=[50, 5000])
    return str(d)


def _band(R=32):
    V, F = beveled_cube()
    return V, F, voxel_sdf(V, F, frame=Frame.fit(V, R))


def test_sampler_is_deterministic_per_seed(tiny):
    models = load_models(tiny, "cpu")
    V, F, sdf = _band()
    a = predict_nvf(models, sdf, 44, 0.9, 4, np.random.default_rng(3))
    b = predict_nvf(models, sdf, 44, 0.9, 4, np.random.default_rng(3))
    c = predict_nvf(models, sdf, 44, 0.9, 4, np.random.default_rng(4))
    assert np.array_equal(a.targets, b.targets)
    assert not np.allclose(a.targets, c.targets)
    assert np.array_equal(a.coords, sdf.coords) and np.isfinite(a.targets).all()
    # the conditions reach the field
    d = predict_nvf(models, sdf, 4000, 0.9, 4, np.random.default_rng(3))
    assert not np.allclose(a.targets, d.targets)
    # temperature 0 starts from zero: the seed no longer matters; 0.5 lies in between
    z3 = predict_nvf(models, sdf, 44, 0.9, 4, np.random.default_rng(3), temperature=0.0)
    z4 = predict_nvf(models, sdf, 44, 0.9, 4, np.random.default_rng(4), temperature=0.0)
    assert np.array_equal(z3.targets, z4.targets)
    h = predict_nvf(models, sdf, 44, 0.9, 4, np.random.default_rng(3), temperature=0.5)
    assert not np.allclose(h.targets, a.targets) and not np.allclose(h.targets, z3.targets)
    assert models.temperature == 1.0 and models.steps == 25   # these weights record neither
    # steps=None: the weights' own sampling steps
    models.steps = 4
    n = predict_nvf(models, sdf, 44, 0.9, None, np.random.default_rng(3))
    assert np.array_equal(n.targets, a.targets)
    models.steps = 2
    assert not np.allclose(predict_nvf(models, sdf, 44, 0.9, None, np.random.default_rng(3)).targets,
                           a.targets)


def test_views_average_mirrors_into_a_mirror_symmetric_sampler(tiny):
    """Four views (none, x, y, both mirrored) make the sampler commute with mirroring the
    band in x or y (at temperature 0, where each view is deterministic); one view is the
    plain sampler and does not; the weights' own ``views`` is the default."""
    models = load_models(tiny, "cpu")
    assert models.views == 1                                  # these weights record none
    _, _, sdf = _band()
    R, C = 32, np.asarray(sdf.coords, np.int64)

    def offsets(coords, views):
        return sample_offsets(models, coords, sdf.values, 44, 0.9, 2, np.random.default_rng(0),
                              temperature=0.0, views=views)

    plain = offsets(C, None)
    assert np.array_equal(plain, offsets(C, 1))
    four = offsets(C, 4)
    assert not np.allclose(four, plain, atol=1e-3)
    for axis in (0, 1):
        M = C.copy()
        M[:, axis] = R - 1 - M[:, axis]
        flip = np.ones(3)
        flip[axis] = -1.0
        np.testing.assert_allclose(offsets(M, 4), four * flip, atol=1e-5)
        assert not np.allclose(offsets(M, 1), plain * flip, atol=1e-3)
    models.views = 4                                          # as if recorded in flow.json
    assert np.array_equal(offsets(C, None), four)
    for bad in (0, 5, 2.0, True, "4"):
        with pytest.raises(TriflowError, match=r"views must be an integer from 1 to 4, got "):
            check_views(bad)


def test_a_z_up_input_is_turned_for_the_model_and_back(tiny):
    """``up="z"`` (Blender's world) gives exactly the y-up input's mesh, turned back: the
    networks see the orientation they learned (y-up game meshes)."""
    models = load_models(tiny, "cpu")
    Vy, F = sculpted(*beveled_cube(), subdivisions=2, seed=0)
    Vy = Vy * np.array([1.0, 1.6, 0.8])                       # no symmetry that hides a wrong turn
    Vz = np.stack([Vy[:, 0], -Vy[:, 2], Vy[:, 1]], 1)          # the same mesh, z up
    ry = retopo(Vy, F, RetopoOptions(faces=44, resolution=64, steps=2, max_faces=120), models=models)
    rz = retopo(Vz, F, RetopoOptions(faces=44, resolution=64, steps=2, max_faces=120, up="z"), models=models)
    assert np.array_equal(rz.F, ry.F)
    np.testing.assert_allclose(rz.V, np.stack([ry.V[:, 0], -ry.V[:, 2], ry.V[:, 1]], 1), atol=1e-12)
    plain = retopo(Vz, F, RetopoOptions(faces=44, resolution=64, steps=2, max_faces=120), models=models)
    assert len(plain.F) != len(rz.F) or not np.allclose(plain.V, rz.V)   # the turn changes what is sampled
    (lz,) = lods(Vz, F, [120], RetopoOptions(resolution=64, steps=2, up="z"), models=models)
    (ly,) = lods(Vy, F, [120], RetopoOptions(resolution=64, steps=2), models=models)
    assert np.array_equal(lz.F, ly.F) and np.allclose(lz.V, np.stack([ly.V[:, 0], -ly.V[:, 2], ly.V[:, 1]], 1))
    for bad in ("x", "Z", None, 1):
        with pytest.raises(TriflowError, match=r"up must be 'y' or 'z', got "):
            RetopoOptions(up=bad)


def test_retopo_end_to_end_is_manifold_and_capped(tiny):
    V, F = sculpted(*beveled_cube(), subdivisions=3, seed=0)
    models = load_models(tiny, "cpu")
    r = retopo(V, F, RetopoOptions(faces=44, resolution=64, steps=3, max_faces=200), models=models)
    assert 4 <= len(r.F) <= 200
    assert metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0.0
    assert metrics.winding_consistency(r.F) == 1.0
    assert set(r.timings) >= {"sdf (model)", "model", "sdf", "proxy", "watershed", "qem"}
    r2 = retopo(V, F, RetopoOptions(faces=44, resolution=64, steps=3, max_faces=200), models=models)
    assert np.array_equal(r.F, r2.F)                      # same seed, same mesh
    assert retopo(V, F, RetopoOptions(faces=10, resolution=64, steps=1), models=models).warnings   # outside 50–5000


def test_conditions_and_devices_are_checked(tiny):
    """Options are checked when built, with the exact reason; the defaults live there once."""
    for bad, msg in (({"faces": 2}, "faces must be an integer >= 4, got 2"),
                     ({"quad_ratio": 1.5}, r"quad ratio must lie in \[0, 1\], got 1.5"),
                     ({"steps": 0}, r"steps must be an integer in \[1, 1000\], got 0"),
                     ({"max_faces": 3}, "max_faces must be an integer >= 4, got 3"),
                     ({"resolution": 16}, r"resolution must lie in \[32, 1024\], got 16"),
                     ({"tau": 0}, "tau must be a positive number of voxels, got 0"),
                     ({"lambda_t": -1.0}, "lambda_t must be >= 0, got -1.0"),
                     ({"device": "tpu"}, "device must be auto, cpu, cuda, mps or torch-cpu, got 'tpu'"),
                     ({"seed": -1}, "seed must be an integer >= 0, got -1"),
                     ({"views": 5}, "views must be an integer from 1 to 4, got 5"),
                     ({"up": "x"}, "up must be 'y' or 'z', got 'x'"),
                     ({"match_faces": "yes"}, "match_faces must be true or false, got 'yes'")):
        with pytest.raises(TriflowError, match=msg):
            RetopoOptions(**bad)
    o = RetopoOptions.budget(300, resolution=128)
    assert (o.faces, o.max_faces, o.match_faces, o.resolution, o.lambda_t) == (300, 300, True, 128, 0.0)
    assert RetopoOptions.from_params(o.params()) == o and RetopoOptions.from_params({"faces": 50}).tau == 0.5
    with pytest.raises(TriflowError, match="unknown option 'facez'"):
        RetopoOptions.from_params({"facez": 50})
    with pytest.raises(TriflowError, match="max_faces must be an integer >= 4"):
        o.replace(max_faces=0)
    assert TransferOptions().lambda_t == 0.1            # the guide's exact field is followed
    with pytest.raises(TriflowError, match=r"temperature must lie in \[0, 1\], got 1.5"):
        check_temperature(1.5)
    assert check_temperature(None) is None and check_temperature(0) == 0.0
    for bad in (0, -1.0, float("nan"), float("inf"), True, "0.5"):
        with pytest.raises(TriflowError, match="tolerance must be a number of model-grid voxels > 0"):
            check_tolerance(bad)
    assert check_tolerance(None) is None and check_tolerance(1) == 1.0
    assert tolerance_arg("None") is None and tolerance_arg("0.25") == 0.25
    with pytest.raises(TriflowError, match="device must be"):
        pick_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(TriflowError, match="not available"):
            pick_device("cuda")
    assert pick_device("cpu") == "cpu" and pick_device("torch-cpu") == "torch-cpu"


def _same_on(device, tiny, tol=1e-2):
    V, F, sdf = _band()
    cpu = predict_nvf(load_models(tiny, "cpu"), sdf, 44, 0.9, 3, np.random.default_rng(0), views=4)
    dev = predict_nvf(load_models(tiny, device), sdf, 44, 0.9, 3, np.random.default_rng(0), views=4)
    assert np.abs(cpu.targets - dev.targets).max() < tol


def test_the_numpy_runtime_matches_torch(tiny):
    """The CPU device runs the bundled numpy runtime; torch on the CPU gives the same field
    (to float32 rounding) from the same seed, noise and all."""
    assert type(load_models(tiny, "cpu").nets).__module__.endswith("model.runtime")
    _same_on("torch-cpu", tiny, tol=1e-4)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_cuda_matches_cpu(tiny):
    _same_on("cuda", tiny)


@pytest.mark.skipif(not (getattr(torch.backends, "mps", None) and torch.backends.mps.is_available()),
                    reason="no MPS device on this machine")
def test_mps_matches_cpu(tiny):
    _same_on("mps", tiny)


def test_thin_input_is_warned_about(tiny):
    import trimesh
    plate = trimesh.creation.box(extents=(1.0, 1.0, 0.02))   # ~1 voxel at 64³
    r = retopo(np.asarray(plate.vertices, float), np.asarray(plate.faces, np.int64), RetopoOptions(faces=100, resolution=64, steps=1), models=load_models(tiny, "cpu"))
    assert any("thinner than ~2 voxels at 64³" in w for w in r.warnings)


def test_budget_mode_coarsens_a_shape_whose_handles_outnumber_the_budget(tiny):
    import meshes
    V, F = meshes.lattice()                  # genus 121: ≳ 480 triangles at 128³, holes ~8 voxels
    models = load_models(tiny, "cpu")
    free = retopo(V, F, RetopoOptions(faces=60, resolution=128, steps=1), models=models)
    assert len(free.F) > 4 * 60
    r = retopo(V, F, RetopoOptions(faces=60, resolution=128, steps=1, max_faces=60, match_faces=True), models=models)
    assert len(r.F) <= 60
    assert any("it was extracted at" in w and "where the smaller ones close" in w for w in r.warnings)
    assert metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0
    lod = lods(V, F, [60], RetopoOptions(resolution=128, steps=1), models=models)[0]     # a LOD's budget is a cap too
    assert len(lod.F) <= 60 and any("it was extracted at" in w for w in lod.warnings)


def test_budget_mode_keeps_the_candidate_nearest_the_input(tiny):
    # at 128³ the lattice's collapses stop above a 1,400 cap on every grid down to 45³
    # (1,526 faces at 128³), 32³ is the first to meet it with the strict facing test, and
    # the finishing passes meet it on 128³, 91³ and 64³. Nearest the proxy is 91³'s:
    # Chamfer to the input 0.0037 (measured), where the first grid that fits, 32³, gave
    # 0.0045 (the rule before this one).
    import meshes
    V, F = meshes.lattice()
    r = retopo(V, F, RetopoOptions(faces=1400, resolution=128, steps=1, max_faces=1400, match_faces=True), models=load_models(tiny, "cpu"))
    assert len(r.F) <= 1400 and metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0
    assert not any("extracted at 32³" in w for w in r.warnings)
    assert metrics.chamfer_hausdorff(r.V, r.F, V, F)[0] < 0.0041


def _cylinder_and_box_field():
    import meshes
    from triflow.evaluation.evaluate import exact_field
    V, F = meshes.capped_cylinder()
    return (V, F, exact_field(*meshes.box_cage()))


def test_budget_mode_fills_a_budget_the_field_falls_short_of(tiny, monkeypatch):
    # a cylinder whose field points at only the 8 corners of a box cage (a few faces at
    # any root threshold): budget mode still gives 90–100 % of 200 faces, the extra
    # vertices where the region collapses would cost most (at 96³, without the
    # tolerance; measured: 4 faces, Chamfer 0.105, against 200 faces, 0.0002); the
    # extraction without the field, the other candidate, left out here
    import triflow.retopo as rt
    monkeypatch.setattr(rt, "FIELD_SHORT", 0.0)
    V, F, nvf = _cylinder_and_box_field()
    models = load_models(tiny, "cpu")
    free = retopo(V, F, RetopoOptions(faces=200, resolution=96), models=models, nvf=nvf)
    assert len(free.F) <= 16
    r = retopo(V, F, RetopoOptions(faces=200, resolution=96, max_faces=200, match_faces=True, tolerance=None), models=models, nvf=nvf)
    assert 180 <= len(r.F) <= 200 and r.extraction.qem.reached == "min_faces"
    assert metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0
    assert metrics.winding_consistency(r.F) == 1.0
    assert metrics.chamfer_hausdorff(r.V, r.F, V, F)[0] < 0.2 * metrics.chamfer_hausdorff(free.V, free.F, V, F)[0]


def test_budget_mode_keeps_the_nearer_of_the_field_and_the_plain_decimation(tiny, monkeypatch):
    # the same weak field: under a budget it meets less than FIELD_SHORT of, the extraction
    # without the field is a candidate too, and the one nearer the input is kept (a warning
    # names it: here the decimation, at 96³)
    import triflow.retopo as rt
    V, F, nvf = _cylinder_and_box_field()
    models = load_models(tiny, "cpu")
    o = RetopoOptions(faces=200, resolution=96, max_faces=200, match_faces=True)
    both = retopo(V, F, o, models=models, nvf=nvf)
    monkeypatch.setattr(rt, "FIELD_SHORT", 0.0)
    field = retopo(V, F, o, models=models, nvf=nvf)
    plain = [w for w in both.warnings if "extraction without it" in w]
    d_both, d_field = (metrics.chamfer_hausdorff(r.V, r.F, V, F)[0] for r in (both, field))
    assert 180 <= len(both.F) <= 200 and metrics.edge_stats(both.F)["nonmanifold_edge_ratio"] == 0
    assert plain and d_both < 0.8 * d_field         # measured 7.9e-5 against 1.7e-4
    assert not any("extraction without it" in w for w in field.warnings)


def test_a_budgets_extractions_run_at_once_and_choose_as_one_after_another(tiny, monkeypatch):
    # the same weak field under a budget: the root thresholds, the min-faces and the plain
    # candidates after the first extraction run in threads (options.WORKERS); the result is
    # the one they give run one at a time, face for face
    import triflow.options as opts
    import triflow.retopo as rt
    V, F, nvf = _cylinder_and_box_field()
    models = load_models(tiny, "cpu")
    o = RetopoOptions(faces=200, resolution=96, max_faces=200, match_faces=True)
    runs, calls = {}, []
    real = rt._at_once
    monkeypatch.setattr(rt, "_at_once", lambda jobs: calls.append(len(jobs)) or real(jobs))
    for workers in (1, 3):
        monkeypatch.setattr(opts, "WORKERS", workers)
        runs[workers] = retopo(V, F, o, models=models, nvf=nvf)
    assert calls[0] >= 3 and calls[0] == calls[len(calls) // 2]
    assert np.array_equal(runs[1].F, runs[3].F) and np.array_equal(runs[1].V, runs[3].V)
    assert runs[1].warnings == runs[3].warnings
    import numba

    from triflow.model.generate import set_threads
    n = numba.get_num_threads()                      # set back as it was: numba's count is global
    monkeypatch.setattr(opts, "WORKERS", n + 1)
    set_threads(n)                                   # the preferences' Threads, the worker's TRIFLOW_THREADS
    assert opts.WORKERS == n


def test_under_a_cap_regions_keep_vertices_beyond_the_tolerance(tiny):
    # the same field under a cap of 200 (no matching): each region keeps vertices until
    # it stands within the default tolerance (0.5 model voxels) of its surface; without it
    # (None) one vertex a region, as without a cap (at 96³, model grid 32³: 2.25 voxel²;
    # measured: 48 faces, Chamfer 0.0057, against ≤ 16 faces, 0.105)
    V, F, nvf = _cylinder_and_box_field()
    models = load_models(tiny, "cpu")
    r = retopo(V, F, RetopoOptions(faces=200, resolution=96, max_faces=200), models=models, nvf=nvf)
    assert 16 < len(r.F) <= 200
    assert metrics.edge_stats(r.F)["nonmanifold_edge_ratio"] == 0
    assert metrics.chamfer_hausdorff(r.V, r.F, V, F)[0] < 0.01
    assert len(retopo(V, F, RetopoOptions(faces=200, resolution=96, max_faces=200, tolerance=None), models=models, nvf=nvf).F) <= 16


def test_a_geometry_decoder_samples_through_the_pipeline(tiny, tmp_path):
    import shutil
    for f in ("sdf_ae", "flow"):
        for ext in (".safetensors", ".json"):
            shutil.copy(f"{tiny}/{f}{ext}", tmp_path / f"{f}{ext}")
    a = {"widths": [8, 16, 16], "latent_channels": 4, "geometry": True}
    with torch.random.fork_rng():
        torch.manual_seed(1)
        weights.save(nets.NVFVAE(**a), str(tmp_path), "nvf_vae", a, resolution=32, faces_range=[50, 5000])
    models = load_models(str(tmp_path), "cpu")
    assert models.nets.geometry
    V, F, sdf = _band()
    g = predict_nvf(models, sdf, 200, 0.9, 2, np.random.default_rng(0))
    assert g.targets.shape == (len(sdf.coords), 3) and np.isfinite(g.targets).all()
    t = predict_nvf(load_models(str(tmp_path), "torch-cpu"), sdf, 200, 0.9, 2, np.random.default_rng(0))
    assert np.abs(g.targets - t.targets).max() < 1e-4          # the numpy runtime's skip path is torch's
