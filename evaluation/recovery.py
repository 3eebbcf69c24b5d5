"""``python -m triflow.evaluation.recovery``: which artist vertices the extraction of their own
exact field keeps, and at which stage it loses the others.

Data form: an artist mesh ``V (n,3) float64``, ``F (m,3) int64`` (world units). It is
densified as the evaluation does (marching cubes of its SDF at ``densify``³), its exact
NVF is computed on the dense mesh's band at the extraction grid, and the extraction's
stages are run one by one (the same functions :func:`..extraction.pipeline.extract`
composes), so each artist vertex can be followed through them.

A vertex is **resolvable** when all its edges are at least :data:`MIN_EDGE` voxels long
and it lies within :data:`NEAR` voxel of the dense input (so parts the densification
itself loses do not count). It is **recovered** when an output vertex lies within
:data:`NEAR` voxel of it. Each resolvable vertex that is not recovered is put down to
the first stage that lost it (:data:`STAGES`):

* ``no root``: no proxy vertex pointing at it became a root (no root within τ);
* ``watershed``: it had roots, but no region stands for it (its roots were merged into
  another vertex's region);
* ``relaxed merge``: it had a region, which the region phase of the QEM collapsed into
  a neighbour (a short cross-region edge);
* ``cap``: its region survived the region phase, and the cap's collapses removed it;
* ``clean-up``: its vertex was dropped by the clean-up or with a part left out;
* ``placement``: its region kept a vertex, farther than :data:`NEAR` from it after the
  QEM;
* ``fit``: the QEM placed it within :data:`NEAR`, the surface fit moved it away.

The artist's quads need its edges too. Each artist edge whose two ends are resolvable and
recovered is kept when an output edge joins the vertices of their two regions; else it is put
down to the first stage that lost it (:data:`EDGE_STAGES`): ``regions apart`` (no proxy edge
joins the two regions after the watershed), ``collapses`` (the QEM's collapses, a cap's
included, left no edge between them), ``clean-up``, ``swaps`` (the fit's edge swaps).
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ..extraction.cleanup import clean_mesh, keep_largest_parts
from ..extraction.field import NVFGrid, smooth_targets, transfer_to_proxy, vertex_points
from ..extraction.fit import input_surface
from ..extraction.meshin import Frame, check_mesh
from ..extraction.metrics import face_edges
from ..extraction.nvf import mesh_nvf
from ..extraction.pipeline import capped_proxy, densify, fit_and_swap, proxy_parts, uncapped_settle
from ..extraction.qem import constrained_qem
from ..extraction.sdf import voxel_sdf
from ..extraction.swaps import REFIT_HOLD
from ..extraction.watershed import split_for_points, watershed
from ..options import EXACT_ANCHOR, EXACT_REACH, EXACT_SETTLE, TAU, TRANSFER_LAMBDA_T, root_reach

#: an artist vertex is resolvable when all its edges are at least this long (voxels)
MIN_EDGE = 2.0
#: ... and it lies this close to the dense input (voxels); recovered = an output vertex this close
NEAR = 1.0
STAGES = ("no root", "watershed", "relaxed merge", "cap", "clean-up", "placement", "fit")
#: where an artist edge between two recovered vertices is lost (module doc)
EDGE_STAGES = ("regions apart", "collapses", "clean-up", "swaps")


@dataclass
class Recovery:
    """Per artist vertex: ``resolvable (n,) bool``, ``recovered (n,) bool``, ``lost_at (n,)
    object`` (a :data:`STAGES` name, "" when recovered or not resolvable); the output mesh
    (voxel units) and the counts."""

    resolvable: np.ndarray
    recovered: np.ndarray
    lost_at: np.ndarray
    V: np.ndarray
    F: np.ndarray
    resolution: int
    counts: dict = field(default_factory=dict)
    edge_counts: dict = field(default_factory=dict)

    @property
    def share(self) -> float:
        """Recovered share of the resolvable vertices (1.0 when there are none)."""
        n = int(self.resolvable.sum())
        return float((self.recovered & self.resolvable).sum() / n) if n else 1.0


def resolvable_vertices(Vv, F, dense_Vv, dense_F) -> np.ndarray:
    """``(n,) bool``: vertices of ``Vv (n,3)``, ``F`` (voxel units) whose every edge is at
    least :data:`MIN_EDGE` long and that lie within :data:`NEAR` of the dense mesh."""
    import igl
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    length = np.linalg.norm(Vv[e[:, 0]] - Vv[e[:, 1]], axis=1)
    shortest = np.full(len(Vv), np.inf)
    np.minimum.at(shortest, e[:, 0], length)
    np.minimum.at(shortest, e[:, 1], length)
    used = np.zeros(len(Vv), bool)
    used[F.reshape(-1)] = True
    d2, _, _ = igl.point_mesh_squared_distance(Vv, dense_Vv, dense_F)
    return used & (shortest >= MIN_EDGE) & (np.sqrt(d2) <= NEAR)


@dataclass
class Prepared:
    """The stages of :func:`diagnose` before the watershed, for one artist mesh (voxel units):
    the artist mesh ``Vv, F``, its resolvable vertices, the dense input ``Vd, Fd``, the proxy
    ``Vp, Fp`` and the field transferred onto it (targets ``X``, vertex ``ids``; ``points``
    each artist vertex within the reach of the dense input, NaN for the others); ``frame``
    the extraction grid's."""

    Vv: np.ndarray
    F: np.ndarray
    resolvable: np.ndarray
    Vd: np.ndarray
    Fd: np.ndarray
    Vp: np.ndarray
    Fp: np.ndarray
    sheet_faces: np.ndarray
    X: np.ndarray
    ids: np.ndarray
    points: np.ndarray
    tau: float
    reach: float
    frame: Frame


def prepare(V, F, *, resolution: int = 256, densify_res: int = 256, tau: float = TAU,
            dense=None, reach: float = EXACT_REACH) -> Prepared:
    """The artist mesh ``V, F`` densified (or ``dense``, an already densified ``(Vd, Fd)``),
    its exact field at ``resolution``³ on the dense band and the proxy."""
    V, F = check_mesh(V, F)
    Vd, Fd = dense if dense is not None else densify(V, F, densify_res)
    sdf = voxel_sdf(Vd, Fd, frame=Frame.fit(Vd[np.unique(Fd)], resolution))
    Vv = sdf.frame.to_voxel(V)
    Vdv = sdf.frame.to_voxel(Vd)
    resolvable = resolvable_vertices(Vv, F, Vdv, Fd)
    targets, vid = mesh_nvf(Vv, F, sdf.centres())
    grid = smooth_targets(NVFGrid(sdf.coords, targets, sdf.frame, vid))
    points = vertex_points(Vv, F, Vdv, Fd, root_reach(tau, reach), snap=False)
    Vp, Fp, _ = proxy_parts(sdf, keep=points)
    X, ids = transfer_to_proxy(grid, Vp, sdf.frame)
    return Prepared(Vv, F, resolvable, Vdv, Fd, Vp, Fp, sdf.sheet_faces, X, ids, points, tau, reach, sdf.frame)


def diagnose(V, F, *, resolution: int = 256, densify_res: int = 256, tau: float = TAU,
             lambda_t: float = TRANSFER_LAMBDA_T, max_faces: int | None = None, fit: bool = True,
             dense=None, settle: float = EXACT_SETTLE, anchor: float = EXACT_ANCHOR,
             reach: float = EXACT_REACH) -> Recovery:
    """Follow each vertex of the artist mesh ``V, F`` through the extraction of its exact
    field at ``resolution``³ (module doc), with topology transfer's trust in the targets
    (``lambda_t``, ``settle``, ``anchor``, ``reach``); ``max_faces`` a cap (``None``: the field alone);
    ``dense`` an already densified ``(Vd, Fd)``."""
    p = prepare(V, F, resolution=resolution, densify_res=densify_res, tau=tau, dense=dense, reach=reach)
    return follow(p, lambda_t=lambda_t, max_faces=max_faces, fit=fit, settle=settle, anchor=anchor)


def follow(p: Prepared, *, lambda_t: float = TRANSFER_LAMBDA_T, max_faces: int | None = None,
           fit: bool = True, settle: float = EXACT_SETTLE, anchor: float = EXACT_ANCHOR,
           refit_hold: float = REFIT_HOLD, unnamed_roots: bool = True, split: bool = True,
           pairs: int = 2, **qem) -> Recovery:
    """:func:`diagnose`'s stages from the watershed on, on a mesh from :func:`prepare` (as the
    pipeline: the named roots only without a cap; ``refit_hold`` as
    :func:`..extraction.pipeline.fit_and_swap`'s; ``unnamed_roots``: the watershed knows
    the artist vertices' positions, as topology transfer's does; ``split``: with them, the proxy
    gains the vertices a leaf cluster lacks, :func:`..extraction.watershed.split_for_points`;
    ``pairs``: the fit's swaps for quads, :func:`..extraction.pipeline.fit_and_swap`'s);
    ``qem`` more options of
    :func:`..extraction.qem.constrained_qem`."""
    ids, Vv, Vp, Fp, X = p.ids, p.Vv, p.Vp, p.Fp, p.X
    if max_faces is not None:
        Vp, Fp, (X, ids), _ = capped_proxy(Vp, Fp, (X, ids))
    points = p.points if unnamed_roots else None
    if points is not None and max_faces is None and split:
        Vp, Fp, X, ids, _ = split_for_points(Vp, Fp, X, ids, points, p.tau, p.reach)
    reg = watershed(Vp, Fp, X, p.tau, ids, p.reach, max_faces is None, points)
    n = len(Vv)
    had_root = np.zeros(n, bool)
    had_root[ids[reg.is_root & (ids >= 0)]] = True
    had_region = np.zeros(n, bool)
    had_region[reg.ids[reg.ids >= 0]] = True
    qem = dict(uncapped_settle(max_faces), **qem, lambda_t=lambda_t, settle=settle)
    Vq, Fq, lab, rep = constrained_qem(Vp, Fp, reg.label, reg.target, reg.is_root, **qem)
    after_regions = _regions_of(reg.ids, lab, n)
    if max_faces is not None:        # the same run, on to the cap
        Vq, Fq, lab, rep = constrained_qem(Vp, Fp, reg.label, reg.target, reg.is_root, max_faces=max_faces, **qem)
    after_cap = _regions_of(reg.ids, lab, n)
    Vc, Fc, src = clean_mesh(Vq, Fq)
    if max_faces is not None and len(Fc) > max_faces:
        Vc, Fc, kept, _ = keep_largest_parts(Vc, Fc, int(max_faces))
        src = src[kept]
    after_clean = _regions_of(reg.ids, lab[src], n)
    placed = _near(Vv, Vc)
    # the dense input is closed (marching cubes): nothing is cut to one sheet here
    surface = input_surface(p.Vd, p.Fd, Vp, Fp, p.sheet_faces, one_sheet=False)
    held = np.flatnonzero(rep.settled[src])
    Vo, Fo = fit_and_swap(Vc, Fc, surface, anchor=held, w_anchor=anchor,
                          refit_hold=refit_hold, pairs=pairs) if fit else (Vc, Fc)
    recovered = _near(Vv, Vo)
    lost_at = np.full(n, "", object)
    resolvable = p.resolvable
    todo = resolvable & ~recovered
    for stage, kept in zip(STAGES, (had_root, had_region, after_regions, after_cap, after_clean, placed)):
        lost_at[todo & ~kept] = stage
        todo &= kept
    lost_at[todo] = "fit"
    counts = {"resolvable": int(resolvable.sum()), "recovered": int((recovered & resolvable).sum())}
    counts.update({s: int(np.count_nonzero(lost_at == s)) for s in STAGES})
    vertex_of = reg.ids                       # region label -> artist vertex (-1: none)
    edges = edge_losses(p.F, resolvable & recovered, (
        _artist_edges(Fp, vertex_of[reg.label], n), _artist_edges(Fq, vertex_of[lab], n),
        _artist_edges(Fc, vertex_of[lab[src]], n), _artist_edges(Fo, vertex_of[lab[src]], n)))
    return Recovery(resolvable, recovered, lost_at, Vo, Fo, p.frame.resolution, counts, edges)


def edge_losses(F, found, stages) -> dict:
    """Counts over the artist edges of ``F`` whose two ends are ``found`` (``(n,) bool``):
    ``edges``, ``kept`` (an edge of the output between their regions' vertices) and, per
    :data:`EDGE_STAGES` name, those lost there; ``stages`` the artist-edge keys present after
    each (:func:`_artist_edges`), in that order.

    >>> F = np.array([[0, 1, 2], [0, 2, 3]])
    >>> keys = lambda *e: np.array([a * 4 + b for a, b in e])
    >>> c = edge_losses(F, np.ones(4, bool), (keys((0, 1), (1, 2), (0, 2), (2, 3), (0, 3)),
    ...                 keys((0, 1), (1, 2), (0, 2), (2, 3)), keys((0, 1), (1, 2), (0, 2), (2, 3)),
    ...                 keys((0, 1), (1, 2), (2, 3))))
    >>> c["edges"], c["kept"], c["regions apart"], c["collapses"], c["swaps"]
    (5, 3, 0, 1, 1)
    """
    n = len(found)
    E = np.unique(np.sort(face_edges(F), axis=1), axis=0)
    E = E[found[E].all(axis=1)]
    todo = E[:, 0] * n + E[:, 1]
    out = {"edges": len(todo)}
    for stage, present in zip(EDGE_STAGES, stages):
        here = np.isin(todo, present)
        out[stage] = int(np.count_nonzero(~here))
        todo = todo[here]
    out["kept"] = len(todo)
    return out


def _artist_edges(F, vertex, n) -> np.ndarray:
    """``(k,) int64`` keys ``a·n + b`` (a < b) of the artist edges the faces ``F`` join:
    their edges between vertices whose ``vertex`` (the artist vertex of each one's
    region, -1 for none) are two different artist vertices."""
    g = np.sort(vertex[face_edges(F)], axis=1)
    g = g[(g[:, 0] >= 0) & (g[:, 0] != g[:, 1])]
    return np.unique(g[:, 0] * n + g[:, 1])


def _regions_of(region_ids, labels, n) -> np.ndarray:
    """``(n,) bool``: the artist vertices whose region some output vertex belongs to."""
    out = np.zeros(n, bool)
    g = region_ids[np.unique(labels)]
    out[g[g >= 0]] = True
    return out


def _near(P, V) -> np.ndarray:
    if len(V) == 0:
        return np.zeros(len(P), bool)
    d, _ = cKDTree(V).query(P)
    return d <= NEAR


def main(argv=None) -> int:
    from ..extraction.meshfile import read_mesh
    from ..training.split import DEFAULT_DATA, validation_files
    p = argparse.ArgumentParser(prog="python -m triflow.evaluation.recovery", description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="*", help="artist meshes (default: the validation split)")
    p.add_argument("--data", default=DEFAULT_DATA)
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--budget", action="store_true", help="cap at the artist mesh's triangle count")
    a = p.parse_args(argv)
    files = a.inputs or validation_files(a.data, a.limit, a.seed)
    shares, edges, total = [], [], {}
    print(f"{'input':<48} {'resolvable':>10} {'recovered':>9}  lost at", flush=True)
    for path in files:
        V, F = check_mesh(*read_mesh(path))
        r = diagnose(V, F, resolution=a.resolution, max_faces=len(F) if a.budget else None)
        shares.append(r.share)
        lost = ", ".join(f"{s} {r.counts[s]}" for s in STAGES if r.counts[s])
        e = r.edge_counts
        edges.append(e["kept"] / e["edges"] if e["edges"] else 1.0)
        lost += f"; edges kept {e['kept']} of {e['edges']}" + "".join(
            f", {s} {e[s]}" for s in EDGE_STAGES if e[s])
        for k, v in {**r.counts, **{"edge " + k: v for k, v in e.items()}}.items():
            total[k] = total.get(k, 0) + v
        name = os.path.splitext(os.path.basename(path))[0]
        print(f"{name[:48]:<48} {r.counts['resolvable']:>10} {r.share:>9.1%}  {lost}", flush=True)
    if shares:
        print(f"median {np.median(shares):.1%}, worst {min(shares):.1%} over {len(shares)} meshes; lost: "
              + ", ".join(f"{s} {total[s]}" for s in STAGES), flush=True)
        print(f"artist edges between recovered vertices kept: median {np.median(edges):.1%}, "
              f"{total['edge kept']} of {total['edge edges']}; lost: "
              + ", ".join(f"{s} {total['edge ' + s]}" for s in EDGE_STAGES), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
