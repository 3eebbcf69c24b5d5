"""The NVF skill measure: cosines by hand, the geometric baselines, and one real run of
the bundled networks on a prepared sample at 64³."""

import numpy as np
import pytest

from triflow.examples import beveled_cube
from triflow.evaluation import quality
from triflow.training.data import prepare_sample


def test_cosines_by_hand():
    n = np.tile([[0.0, 0.0, 1.0]], (4, 1))                         # surface direction +z
    true = np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [2.0, 0, 0], [0.1, 0, 0]])
    r = quality.cosines(true, true, n)
    assert r["all"] == pytest.approx(1.0) and r["near"] == pytest.approx(1.0)
    assert r["tangential"] == pytest.approx(1.0)
    r = quality.cosines(-true, true, n)
    assert r["all"] == pytest.approx(-1.0) and r["tangential"] == pytest.approx(-1.0)
    # a purely normal predictor has no tangential part: it scores 0 there, not NaN
    r = quality.cosines(np.tile([[0, 0, 1.0]], (4, 1)), true, n)
    assert r["tangential"] == 0.0
    # near = |t| ≤ 1.5: rows 0, 1 and 3; tangential needs |t⊥| > 0.05: all four rows
    pred = np.array([[1.0, 0, 0.5], [0, -1.0, -0.5], [0, 1.0, 0], [0, 0.1, 0]])
    r = quality.cosines(pred, true, n)
    assert r["near"] == pytest.approx((1.0 - 1.0 + 0.0) / 3)
    assert r["tangential"] == pytest.approx((1.0 - 1.0 + 0.0 + 0.0) / 4)


@pytest.fixture(scope="module")
def sample():
    return prepare_sample(*beveled_cube(), resolution=64)


def test_baselines_on_a_real_sample(sample):
    qp = quality.closest_points(sample)
    # the closest-point distance is the band's |sdf| (both exact, in voxels)
    assert np.allclose(np.linalg.norm(qp, axis=1), np.abs(sample["sdf"].astype(float)), atol=0.01)
    cv = quality.curvature_offsets(sample)
    assert cv.shape == qp.shape and np.isfinite(cv).all()
    ends = np.round(sample["coords"] + 0.5 + cv - 0.5).astype(int)
    band = {tuple(c) for c in sample["coords"].tolist()}
    assert all(tuple(e) in band for e in ends[:500].tolist())      # they end on band voxels
    r = quality.cosines(qp, sample["nvf"].astype(float), qp / np.linalg.norm(qp, axis=1)[:, None])
    assert r["tangential"] == 0.0 and 0.0 < r["all"] < 1.0


def test_network_quality_with_the_bundled_weights(sample):
    from triflow.model.generate import load_models
    res = quality.network_quality(load_models("draft", "cpu"), [sample], steps=3, seed=0)
    assert res["samples"] == 1 and 0.0 < res["sdf_error_voxels"] < 2.0
    for p in quality.PREDICTORS:
        assert all(-1.0 <= res[p][m] <= 1.0 for m in ("all", "near", "tangential")), p
    assert res["closest point"]["tangential"] == 0.0
    assert res["vae"]["all"] > 0.3                      # the VAE reconstructs its own input
    md = quality.markdown(res, "one sample")
    assert "| closest point |" in md and "tangential cos" in md
