"""Joining triangle pairs into quads (extraction/quads.py), the polygon count the Blender
panel's Target Faces means (RetopoOptions.count), and the sampled field kept for a redo."""

import numpy as np
import pytest
import trimesh

from triflow.errors import TriflowError
from triflow.extraction.quads import join_quads, polygons
from triflow.options import RetopoOptions


def _grid(n=6, fold=0.0, shear=0.0):
    """An n×n grid of unit squares, each cut into two triangles; the second half of the
    columns folded up by ``fold`` degrees and every row sheared by ``shear`` (x per y)."""
    xs = np.arange(n + 1, dtype=float)
    X, Y = np.meshgrid(xs, xs, indexing="ij")
    V = np.stack([X + shear * Y, Y, np.zeros_like(X)], -1).reshape(-1, 3)
    h = n / 2
    bend = V[:, 0] > h
    a = np.radians(fold)
    V[bend, 2] = (V[bend, 0] - h) * np.sin(a)
    V[bend, 0] = h + (V[bend, 0] - h) * np.cos(a)
    i = lambda x, y: x * (n + 1) + y                           # noqa: E731
    F = [f for x in range(n) for y in range(n)
         for f in ([i(x, y), i(x + 1, y), i(x + 1, y + 1)], [i(x, y), i(x + 1, y + 1), i(x, y + 1)])]
    return V, np.array(F)


def test_a_grid_of_squares_joins_whole_and_polygons_keep_the_winding():
    V, F = _grid()
    pairs = join_quads(V, F)
    assert len(pairs) == len(F) // 2
    loops, starts = polygons(F, pairs)
    assert len(starts) == len(F) - len(pairs)
    assert starts.tolist() == list(range(0, 4 * len(starts), 4)) and len(loops) == 4 * len(starts)
    # every side of every quad is a directed edge of its triangles: the winding is theirs
    directed = {(int(a), int(b)) for f in F for a, b in zip(f, np.roll(f, -1))}
    for s in starts:
        q = loops[s:s + 4]
        assert all((int(a), int(b)) in directed for a, b in zip(q, np.roll(q, -1)))
    # unjoined triangles come first, as they were
    loops, starts = polygons(F, pairs[1:])
    assert starts[:3].tolist() == [0, 3, 6] and loops[:6].tolist() == F[np.sort(pairs[0])].ravel().tolist()


def test_the_thresholds_are_blenders():
    """Normals within 40° and corners within 90° ± 40°: a fold of 50° along a grid line
    between squares still joins every square (the fold is between quads), a shear that
    makes 45° corners does not."""
    V, F = _grid(fold=50.0)
    assert len(join_quads(V, F)) == len(F) // 2
    V, F = _grid(shear=1.0)                                    # corners of 45° and 135°
    assert len(join_quads(V, F)) == 0
    assert len(join_quads(V, F, shape_angle=50.0)) == len(F) // 2
    with pytest.raises(ValueError, match=r"shape_angle in \[0, 90\], got 40.0, 120.0"):
        join_quads(V, F, shape_angle=120.0)


def test_a_pair_across_a_sharp_fold_stays_two_triangles():
    V = np.array([[0., 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    assert len(join_quads(V, F)) == 1
    V[3, 2] = 1.0                                              # the second triangle folded 45° about the diagonal
    assert len(join_quads(V, F, face_angle=40.0)) == 0 and len(join_quads(V, F, face_angle=60.0)) == 1


def test_count_and_condition_are_checked_and_the_condition_counts_triangles():
    o = RetopoOptions(faces=1000, quad_ratio=0.5, count="polygons")
    assert o.conditioned_on == 1500                            # P polygons at ratio r: P·(1 + r) triangles
    assert RetopoOptions(faces=1000).conditioned_on == 1000
    assert o.replace(condition=777).conditioned_on == 777
    with pytest.raises(TriflowError, match="count must be 'triangles' or 'polygons', got 'quads'"):
        RetopoOptions(count="quads")
    with pytest.raises(TriflowError, match="condition must be an integer >= 4"):
        RetopoOptions(condition=2)


@pytest.fixture(scope="module")
def blob():
    m = trimesh.creation.icosphere(subdivisions=4)
    V = m.vertices * (1.0, 0.6, 0.8)
    return V, m.faces


@pytest.mark.parametrize("faces", [150, 400])
def test_counting_polygons_lands_within_5_percent_under_the_cap(blob, faces):
    """At 128³ with the bundled draft networks: the joined result's polygons, not its triangles."""
    from triflow.retopo import retopo
    r = retopo(*blob, RetopoOptions.budget(faces, resolution=128, count="polygons", weights="draft"))
    n = len(r.F) - len(r.pairs)
    assert 0.95 * faces <= n <= faces and len(r.F) > faces
    assert np.array_equal(r.pairs, join_quads(r.V, r.F))


def test_a_kept_field_re_extracts_without_the_networks(blob, tmp_path, monkeypatch):
    from triflow.model import generate
    from triflow.retopo import load_reuse, retopo, save_reuse
    o = RetopoOptions.budget(300, resolution=128)
    reuse = {}
    first = retopo(*blob, o, reuse=reuse)
    save_reuse(reuse, str(tmp_path / "field.npz"))
    monkeypatch.setattr(generate, "load_models", lambda *a, **k: (_ for _ in ()).throw(AssertionError))
    kept = load_reuse(str(tmp_path / "field.npz"))
    again = retopo(*blob, o, reuse=kept)
    assert np.array_equal(again.F, first.F) and np.allclose(again.V, first.V)
    fewer = retopo(*blob, o.replace(faces=200, max_faces=200, condition=300), reuse=load_reuse(str(tmp_path / "field.npz")))
    assert 0.9 * 200 <= len(fewer.F) <= 200
    (tmp_path / "bad.npz").write_bytes(b"not a field")
    assert load_reuse(str(tmp_path / "bad.npz")) == {} and load_reuse(str(tmp_path / "none.npz")) == {}
