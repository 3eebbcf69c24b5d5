"""Property test at 64³: every random small mesh gives a TriflowError or a manifold output."""

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from triflow import TriflowError
from triflow.extraction import metrics
from triflow.extraction.pipeline import transfer_topology
from triflow.options import TransferOptions


@st.composite
def small_meshes(draw):
    n = draw(st.integers(3, 10))
    coords = draw(st.lists(st.tuples(*[st.floats(-1, 1, allow_nan=False, width=32)] * 3),
                           min_size=n, max_size=n))
    m = draw(st.integers(1, 16))
    faces = draw(st.lists(st.tuples(*[st.integers(0, n - 1)] * 3), min_size=m, max_size=m))
    return np.array(coords, np.float64), np.array(faces, np.int64)


# derandomize: CI sees the same 50 examples every run (wider random hunts: see the note)
@settings(max_examples=50, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(small_meshes())
def test_random_meshes_error_cleanly_or_give_manifold_meshes(mesh):
    V, F = mesh
    V0, F0 = V.copy(), F.copy()
    try:
        r = transfer_topology(V, F, V, F, TransferOptions(resolution=64))
    except TriflowError as exc:
        assert str(exc)
        return
    finally:
        assert np.array_equal(V, V0) and np.array_equal(F, F0)
    cut = r.extraction.back_faces > 0          # open parts cut back to one sheet: a boundary, maybe one face
    assert len(r.F) >= (1 if cut else 4)
    assert (r.F >= 0).all() and (r.F < len(r.V)).all()
    e = metrics.edge_stats(r.F)
    assert e["nonmanifold_edge_ratio"] == 0.0 and (cut or e["boundary_edge_ratio"] == 0.0)
    assert metrics.nonmanifold_vertices(r.F) == 0
    assert metrics.winding_consistency(r.F) == 1.0
    assert np.isfinite(r.V).all()
