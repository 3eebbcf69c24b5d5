"""Tests for triflow.extraction.metrics on tiny hand-checkable meshes."""

import math
import time

import networkx as nx
import numpy as np
import pytest
import trimesh

from triflow.extraction import metrics


# ---------------------------------------------------------------------------
# mesh builders
# ---------------------------------------------------------------------------

def unit_cube():
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(b.vertices, dtype=np.float64), np.asarray(b.faces, dtype=np.int64)


def tetrahedron():
    V = np.array([[1, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]], dtype=np.float64)
    F = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]], dtype=np.int64)
    return V, F


def grid(nx_, ny, diag="alt", noise=0.0, seed=0):
    """Flat nx_ x ny grid of unit quads, each split into two triangles."""
    xs, ys = np.meshgrid(np.arange(nx_ + 1, dtype=float), np.arange(ny + 1, dtype=float), indexing="ij")
    V = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    if noise:
        V[:, :2] += np.random.default_rng(seed).uniform(-noise, noise, size=(len(V), 2))
    idx = lambda i, j: i * (ny + 1) + j  # noqa: E731
    F = []
    for i in range(nx_):
        for j in range(ny):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            if diag == "alt" and (i + j) % 2:
                F += [[a, b, d], [b, c, d]]
            else:
                F += [[a, b, c], [a, c, d]]
    return V, np.array(F, dtype=np.int64)


def single_triangle():
    return np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]])


def notch_pair(eps):
    """Two coplanar triangles (a,b,c), (b,a,d) whose quad a-d-b-c has the
    interior angle 180 + 2*atan(eps) degrees at a (reflex for eps > 0)."""
    V = np.array([[0, 0, 0], [1, 0, 0], [-eps, 1, 0], [-eps, -1, 0]], dtype=np.float64)
    F = np.array([[0, 1, 2], [1, 0, 3]], dtype=np.int64)
    return V, F


# ---------------------------------------------------------------------------
# chamfer / hausdorff / normals
# ---------------------------------------------------------------------------

def expected_mean_offset_scaled_cube():
    """Mean distance from the 1.1-scaled cube (half side 0.55) to the unit
    cube (half side 0.5): on the face x = 0.55 a point (y, z) is at
    sqrt(0.05^2 + a^2 + b^2), a = max(|y| - 0.5, 0), b = max(|z| - 0.5, 0)."""
    k = 2000
    t = (np.arange(k) + 0.5) / k * 0.55  # midpoint rule for |y| in [0, 0.55]
    a = np.maximum(t - 0.5, 0.0)
    d = np.sqrt(0.05**2 + a[:, None] ** 2 + a[None, :] ** 2)
    return float(d.mean())


def test_cube_vs_itself():
    V, F = unit_cube()
    ch, hd = metrics.chamfer_hausdorff(V, F, V, F, n_samples=2000)
    assert ch < 1e-9 and hd < 1e-9
    assert metrics.normal_consistency(V, F, V, F, n_samples=2000) == pytest.approx(1.0, abs=1e-12)


def test_cube_vs_scaled_cube():
    V, F = unit_cube()
    big = V * 1.1  # centred at the origin, so scaled about its centre
    r = metrics._surface_comparison(big, F, V, F, 10000, 0)
    # every point of the unit cube is exactly 0.05 inside the big cube
    assert r["mean_ref_to_mesh"] == pytest.approx(0.05, abs=1e-9)
    expected = expected_mean_offset_scaled_cube()
    assert 0.05 < expected < 0.06
    assert r["mean_mesh_to_ref"] == pytest.approx(expected, abs=5e-4)
    ch, hd = metrics.chamfer_hausdorff(big, F, V, F)
    assert ch == pytest.approx(0.5 * (0.05 + expected), abs=3e-4)
    assert ch == r["chamfer"]
    # true Hausdorff: big-cube corner to unit-cube corner, 0.05 * sqrt(3)
    assert 0.07 < hd <= 0.05 * math.sqrt(3) + 1e-9
    # unit->big samples all see a parallel face; big->unit samples do too
    # where the closest point is a face interior (fraction (0.5/0.55)^2); near
    # the big cube's edges the closest feature is a unit-cube edge, whose
    # reported triangle may belong to either adjacent (perpendicular) face.
    nc = metrics.normal_consistency(big, F, V, F)
    assert 0.5 * (1.0 + (0.5 / 0.55) ** 2) - 0.01 < nc < 1.0


def test_chamfer_is_reference_normalised_and_seeded():
    V, F = unit_cube()
    big = V * 1.1
    base = metrics.chamfer_hausdorff(big, F, V, F, n_samples=3000, seed=3)
    # moving and scaling both meshes together does not change the result
    T = np.array([5.0, -2.0, 1.0])
    moved = metrics.chamfer_hausdorff(big * 7 + T, F, V * 7 + T, F, n_samples=3000, seed=3)
    assert moved == pytest.approx(base, rel=1e-9, abs=1e-12)
    again = metrics.chamfer_hausdorff(big, F, V, F, n_samples=3000, seed=3)
    assert again == base


def test_normal_consistency_orientation_agnostic():
    V, F = unit_cube()
    assert metrics.normal_consistency(V, F[:, ::-1], V, F, n_samples=2000) == pytest.approx(1.0, abs=1e-12)


# ---------------------------------------------------------------------------
# topology
# ---------------------------------------------------------------------------

def test_edge_stats_tetrahedron():
    _, F = tetrahedron()
    assert metrics.edge_stats(F) == {"n_edges": 6, "nonmanifold_edge_ratio": 0.0, "boundary_edge_ratio": 0.0}


def test_edge_stats_single_triangle():
    _, F = single_triangle()
    s = metrics.edge_stats(F)
    assert s["n_edges"] == 3 and s["boundary_edge_ratio"] == 1.0 and s["nonmanifold_edge_ratio"] == 0.0


def test_edge_stats_three_triangles_on_one_edge():
    # edge {0,1} shared by three triangles; 6 more edges to apexes 2,3,4
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    s = metrics.edge_stats(F)
    assert s["n_edges"] == 7
    assert s["nonmanifold_edge_ratio"] == pytest.approx(1 / 7)
    assert s["boundary_edge_ratio"] == pytest.approx(6 / 7)
    assert metrics.edge_stats(np.zeros((0, 3), int))["n_edges"] == 0


def test_nonmanifold_vertices():
    _, F = tetrahedron()
    assert metrics.nonmanifold_vertices(F) == 0
    assert metrics.nonmanifold_vertices(single_triangle()[1]) == 0
    # bow tie: two triangles touching at vertex 0
    assert metrics.nonmanifold_vertices([[0, 1, 2], [0, 3, 4]]) == 1
    # two tetrahedra glued at one vertex (vertex 0 of both)
    F2 = np.concatenate([F, np.where(F == 0, 0, F + 3)])
    assert metrics.nonmanifold_vertices(F2) == 1
    # faces around vertex 0 edge-connected via a non-manifold edge: single fan
    assert metrics.nonmanifold_vertices([[0, 1, 2], [1, 0, 3], [0, 1, 4]]) == 0
    # an open fan (disk) around vertex 0 is fine; a second, separate fan is not
    assert metrics.nonmanifold_vertices([[0, 1, 2], [0, 2, 3], [0, 3, 4]]) == 0
    assert metrics.nonmanifold_vertices([[0, 1, 2], [0, 2, 3], [0, 5, 6]]) == 1
    # vertices 3..8 are not referenced by any face and are not counted
    assert metrics.nonmanifold_vertices([[0, 1, 2], [9, 10, 11]]) == 0


def test_components():
    _, F = tetrahedron()
    assert metrics.components(F) == 1
    assert metrics.components(np.concatenate([F, F + 4])) == 2
    # vertex-connectivity: a bow tie is one component; unreferenced vertices ignored
    assert metrics.components([[0, 1, 2], [0, 3, 4]]) == 1
    assert metrics.components([[0, 1, 2], [7, 8, 9]]) == 2
    assert metrics.components(np.zeros((0, 3), int)) == 0


def test_winding_consistency():
    _, F = tetrahedron()
    assert metrics.winding_consistency(F) == 1.0
    Fb = F.copy()
    Fb[0] = Fb[0, ::-1]
    # the flipped face's 3 edges become inconsistent: 3 of 6 remain consistent
    assert metrics.winding_consistency(Fb) == pytest.approx(0.5)
    assert metrics.winding_consistency(single_triangle()[1]) == 1.0


# ---------------------------------------------------------------------------
# quad ratio
# ---------------------------------------------------------------------------

def test_quad_ratio_simple_cases():
    V, F = grid(2, 2)
    assert len(F) == 8
    assert metrics.quad_ratio(V, F) == 1.0
    assert metrics.quad_ratio(*tetrahedron()) == 0.0
    assert metrics.quad_ratio(*single_triangle()) == 0.0
    assert metrics.quad_ratio(np.zeros((0, 3)), np.zeros((0, 3), int)) == 0.0
    # strip of three triangles: one quad + one triangle
    V3, F3 = grid(2, 1)
    assert metrics.quad_ratio(V3, F3[:3]) == pytest.approx(0.5)
    # cube: each square face is a coplanar pair -> 6 quads
    assert metrics.quad_ratio(*unit_cube()) == 1.0


def test_quad_ratio_arrowhead_and_convexity_threshold():
    # arrowhead (interior angle 270 deg at the notch) -> not a quad
    assert metrics.quad_ratio(*notch_pair(1.0)) == 0.0
    # kite / convex control
    assert metrics.quad_ratio(*notch_pair(-0.5)) == 1.0
    # 183 deg tolerated by the default 185 threshold, not by 180; 190 rejected
    V183 = notch_pair(math.tan(math.radians(1.5)))
    assert metrics.quad_ratio(*V183) == 1.0
    assert metrics.quad_ratio(*V183, convex_deg=180.0) == 0.0
    assert metrics.quad_ratio(*notch_pair(math.tan(math.radians(5.0)))) == 0.0


def test_quad_ratio_dihedral_threshold_and_winding():
    def folded(deg):
        t = math.radians(deg)
        V = np.array([[0, 0, 0], [0, 1, 0], [-1, 0.5, 0], [math.cos(t), 0.5, math.sin(t)]])
        return V, np.array([[0, 1, 2], [1, 0, 3]])

    assert metrics.quad_ratio(*folded(4.0)) == 1.0
    assert metrics.quad_ratio(*folded(6.0)) == 0.0
    assert metrics.quad_ratio(*folded(6.0), dihedral_deg=7.0) == 1.0
    # inconsistent winding of the second triangle does not matter
    V, F = folded(0.0)
    F[1] = F[1, ::-1]
    assert metrics.quad_ratio(V, F) == 1.0


def test_quad_ratio_large_grid_is_fast():
    V, F = grid(100, 100, noise=0.05, seed=1)  # 20000 triangles
    metrics.quad_ratio(*grid(3, 3))  # warm the compiled kernels
    t = time.perf_counter()
    r = metrics.quad_ratio(V, F)
    assert time.perf_counter() - t < 5.0
    assert r == 1.0


# ---------------------------------------------------------------------------
# matching internals vs networkx
# ---------------------------------------------------------------------------

def nx_reference(n, edges, q):
    G = nx.Graph()
    G.add_nodes_from(range(n))
    for (u, v), w in zip(edges.tolist(), q.tolist()):
        G.add_edge(u, v, weight=w)
    M = nx.max_weight_matching(G, maxcardinality=True)
    return len(M), sum(G[u][v]["weight"] for u, v in M)


def check_matching(n, edges, sel):
    used = edges[sel].ravel()
    assert len(np.unique(used)) == len(used), "not a matching"


def random_forest(rng):
    n = int(rng.integers(2, 40))
    edges = []
    for v in range(1, n):
        if rng.random() < 0.85:
            edges.append((int(rng.integers(0, v)), v))
    edges = np.array(edges, dtype=np.int64).reshape(-1, 2)
    return n, edges, rng.random(len(edges))


def random_graph(rng, max_deg=None):
    n = int(rng.integers(2, 30))
    m = int(rng.integers(1, 2 * n))
    deg = np.zeros(n, int)
    edges = set()
    for _ in range(4 * m):
        u, v = (int(x) for x in rng.integers(0, n, 2))
        if u == v or (min(u, v), max(u, v)) in edges:
            continue
        if max_deg is not None and (deg[u] >= max_deg or deg[v] >= max_deg):
            continue
        edges.add((min(u, v), max(u, v)))
        deg[u] += 1
        deg[v] += 1
        if len(edges) == m:
            break
    edges = np.array(sorted(edges), dtype=np.int64).reshape(-1, 2)
    return n, edges, rng.random(len(edges))


def test_tree_dp_matches_networkx():
    rng = np.random.default_rng(12345)
    for _ in range(30):
        n, edges, q = random_forest(rng)
        sel = metrics._forest_matching(n, edges, q)
        check_matching(n, edges, sel)
        count, weight = nx_reference(n, edges, q)
        assert int(sel.sum()) == count
        assert float(q[sel].sum()) == pytest.approx(weight, abs=1e-9)


def test_edmonds_cardinality_matches_networkx():
    rng = np.random.default_rng(777)
    for i in range(40):
        n, edges, q = random_graph(rng, max_deg=3 if i % 2 else None)
        sel = metrics._max_cardinality_matching(n, edges, q)
        check_matching(n, edges, sel)
        assert int(sel.sum()) == nx_reference(n, edges, q)[0]


def test_dispatcher_matches_networkx():
    rng = np.random.default_rng(99)
    for _ in range(30):
        n, edges, q = random_graph(rng, max_deg=3)
        count, weight = nx_reference(n, edges, q)
        sel = metrics._max_matching(n, edges, q)
        check_matching(n, edges, sel)
        assert int(sel.sum()) == count
        assert float(q[sel].sum()) == pytest.approx(weight, abs=1e-9)
        sel0 = metrics._max_matching(n, edges, q, nx_max_nodes=0)  # force Edmonds
        check_matching(n, edges, sel0)
        assert int(sel0.sum()) == count


def test_edmonds_on_medium_cubic_graph():
    # odd cycles everywhere: dual graph of a sphere with random weights
    s = trimesh.creation.icosphere(subdivisions=2)  # 320 faces
    edges = np.asarray(s.face_adjacency, dtype=np.int64)
    rng = np.random.default_rng(5)
    keep = rng.random(len(edges)) < 0.8
    edges = edges[keep]
    q = rng.random(len(edges))
    sel = metrics._max_cardinality_matching(len(s.faces), edges, q)
    check_matching(len(s.faces), edges, sel)
    assert int(sel.sum()) == nx_reference(len(s.faces), edges, q)[0]


# ---------------------------------------------------------------------------
# summary and input checking
# ---------------------------------------------------------------------------

def test_summary_keys():
    V, F = unit_cube()
    s = metrics.summary(V, F)
    assert set(s) == {
        "n_vertices", "n_faces", "nonmanifold_edge_ratio", "boundary_edge_ratio",
        "nonmanifold_vertices", "components", "winding_consistency", "quad_ratio",
    }
    assert s["n_vertices"] == 8 and s["n_faces"] == 12 and s["quad_ratio"] == 1.0
    s2 = metrics.summary(V, F, V, F)
    assert {"chamfer", "hausdorff", "normal_consistency"} <= set(s2)
    assert s2["chamfer"] < 1e-9 and s2["normal_consistency"] == pytest.approx(1.0)
    assert all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in s2.values())


@pytest.mark.parametrize(
    "V, F",
    [
        (np.zeros((3, 2)), [[0, 1, 2]]),  # V not (n, 3)
        ([[0, 0, 0], [1, 0, np.nan], [0, 1, 0]], [[0, 1, 2]]),  # non-finite
        ([[0, 0, 0], [1, 0, np.inf], [0, 1, 0]], [[0, 1, 2]]),
        (np.eye(3), [[0, 1, 3]]),  # index out of range
        (np.eye(3), [[0, 1, -1]]),  # negative index
        (np.eye(3), [[0.0, 1.0, 2.0]]),  # float faces
        (np.eye(3), [[0, 1]]),  # F not (m, 3)
        (np.eye(3), [0, 1, 2]),
    ],
)
def test_bad_input_raises(V, F):
    with pytest.raises(ValueError):
        metrics.quad_ratio(V, F)
    with pytest.raises(ValueError):
        metrics.summary(V, F)


def test_bad_input_other():
    V, F = unit_cube()
    with pytest.raises(ValueError):
        metrics.edge_stats([[0, 1]])
    with pytest.raises(ValueError):
        metrics.components([[0, -1, 2]])
    with pytest.raises(ValueError):
        metrics.summary(V, F, V_ref=V)
    with pytest.raises(ValueError):
        metrics.chamfer_hausdorff(V, F, V, F, n_samples=0)
    with pytest.raises(ValueError):  # zero-area reference
        metrics.chamfer_hausdorff(V, F, np.zeros((3, 3)), [[0, 1, 2]])
    with pytest.raises(ValueError):
        metrics.chamfer_hausdorff(V, np.zeros((0, 3), int), V, F)


def test_dispatcher_mixed_paths_and_parallel_edges():
    # several components: a tree, small cycles, and a larger cyclic graph,
    # with a tiny networkx budget so both cyclic code paths are used
    rng = np.random.default_rng(4)
    parts, off = [], 0
    for _ in range(6):
        n, e, _q = random_graph(rng, max_deg=3)
        parts.append(e + off)
        off += n
    n_f, e_f, _q = random_forest(rng)
    parts.append(e_f + off)
    off += n_f
    edges = np.concatenate(parts)
    edges = np.concatenate([edges, edges[:5, ::-1]])  # parallel copies
    q = rng.random(len(edges))
    count, weight = nx_reference(off, edges, q)  # nx keeps the last copy's weight
    for budget in (0, 40, 10**6):
        sel = metrics._max_matching(off, edges, q, nx_node_budget=budget)
        check_matching(off, edges, sel)
        assert int(sel.sum()) == count
    with pytest.raises(ValueError):
        metrics._max_matching(3, np.array([[1, 1]]), np.array([0.5]))


def test_kernels_run_as_plain_python():
    # the numba kernels double as the no-numba fallback: check the Python code
    rng = np.random.default_rng(8)
    n, edges, q = random_graph(rng)
    indptr, nbr, eid = metrics._csr(n, edges)
    kern = getattr(metrics._edmonds_kernel, "py_func", metrics._edmonds_kernel)
    mate = kern(n, indptr, nbr, edges, np.argsort(-q))
    assert np.count_nonzero(mate >= 0) == 2 * nx_reference(n, edges, q)[0]
    n, edges, q = random_forest(rng)
    indptr, nbr, eid = metrics._csr(n, edges)
    kern = getattr(metrics._forest_matching_kernel, "py_func", metrics._forest_matching_kernel)
    sel = kern(n, indptr, nbr, eid, q)
    assert int(sel.sum()) == nx_reference(n, edges, q)[0]


def test_sliver_share_and_valence_by_hand():
    from triflow.extraction.metrics import sliver_share, valence_histogram
    # an equilateral triangle (60° everywhere) and a 5°-sharp one
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, np.sqrt(3) / 2, 0],
                  [0, 0, 1], [1, 0, 1], [0.5, np.tan(np.radians(5.0)) * 0.5, 1]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    assert sliver_share(V, F) == 0.5
    assert sliver_share(V, F, min_angle_deg=4.0) == 0.0
    # tetrahedron: four vertices of valence 3
    T = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    h = valence_histogram(T, max_valence=6)
    assert h.tolist() == [0, 0, 0, 4, 0, 0, 0]
    # a fan of 8 triangles around vertex 0: valence 8 in the ≥ 6 bin, rim vertices 4 (closed fan)
    fan = np.array([[0, 1 + k, 1 + (k + 1) % 8] for k in range(8)])
    h = valence_histogram(fan, max_valence=6)
    assert h[6] == 1 and h[3] == 8


def test_sharp_edges_and_the_share_of_them_a_result_follows():
    box = trimesh.creation.box(extents=(2.0, 1.5, 1.0))
    V, F = box.vertices, box.faces
    for _ in range(3):
        V, F = trimesh.remesh.subdivide(V, F)
    S = metrics.sharp_edges(V, F)
    L = np.linalg.norm(V[S[:, 0]] - V[S[:, 1]], axis=1).sum()
    assert L == pytest.approx(4 * (2.0 + 1.5 + 1.0))           # the 12 edges of the box, nothing else
    assert len(metrics.sharp_edges(V, F, angle_deg=95.0)) == 0
    assert metrics.sharp_edge_share(V, F, box.vertices, box.faces, within=0.01) == pytest.approx(1.0)
    # the same box cut along other lines: its edges cross the creases, they do not follow them
    R = trimesh.transformations.rotation_matrix(np.radians(45.0), [1, 1, 1])[:3, :3]
    ico = trimesh.creation.icosphere(subdivisions=2)
    P = ico.vertices @ R.T
    P = P / np.abs(P / (1.0, 0.75, 0.5)).max(axis=1, keepdims=True)    # pushed onto the box
    share = metrics.sharp_edge_share(V, F, P, ico.faces, within=0.01)
    assert share < 0.3
    assert metrics.sharp_edge_share(V, F, P, ico.faces, within=10.0) == pytest.approx(1.0)


def test_row_keys_tell_rows_apart_as_unique_does():
    """Equal keys exactly where the rows are equal: as digits, and by ranks past 63 bits."""
    rng = np.random.default_rng(0)
    for A in (rng.integers(0, 6, (2000, 3)), rng.integers(0, 3, (500, 2))):
        B = A.copy()
        B[0, 0] = 2 ** 40                         # 2^120 past digits: the ranks
        for X in (A, B):
            k = metrics.row_keys(X)
            assert k.dtype == np.int64
            _, inv = np.unique(X, axis=0, return_inverse=True)
            same = inv.reshape(-1)[:, None] == inv.reshape(-1)[None, :]
            assert np.array_equal(same, k[:, None] == k[None, :])
    with pytest.raises(ValueError, match="row_keys needs a"):
        metrics.row_keys(np.arange(3))
