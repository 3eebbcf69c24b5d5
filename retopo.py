"""Retopology with the learned model: mesh in, artist-like mesh out (paper §3).

Data form: world-space ``V (n,3) float64``, ``F (m,3) int64`` in and out.
:func:`retopo` reads as its stages: the band SDF at the model's grid → the sampled
NVF (:mod:`.model.generate`; on the CPU its numpy runtime, torch only on a GPU) → the
band SDF at the extraction grid → :func:`extract`.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from functools import partial

import numpy as np

from .errors import TriflowError
from .extraction.creases import follow_creases, surface_creases
from .extraction.meshin import Frame, check_mesh
from .extraction.metrics import face_edges
from .extraction.fit import input_surface
from .extraction.pipeline import (MIN_PART_VOXELS, Extraction, extract, field_on_proxy, fit_and_swap, proxy_parts,
                                  stager)
from .extraction.quads import join_quads
from .extraction.sdf import thin_voxels, voxel_sdf
from .extraction.symmetry import mirror_half
from . import options as _options
from .options import CREASE_ANCHOR, ExtractOptions, RetopoOptions, check_faces


@dataclass
class Retopo:
    V: np.ndarray
    F: np.ndarray
    extraction: Extraction
    warnings: list = field(default_factory=list)
    timings: dict = field(default_factory=dict)
    pairs: np.ndarray | None = None      # (k,2) faces joined into quads (counting polygons, or symmetric)


def range_warning(models, o: RetopoOptions) -> list[str]:
    """A warning when the triangles ``o`` conditions the model on are outside the counts it
    was trained on."""
    lo, hi = models.faces_range
    tris = o.conditioned_on
    if lo <= tris <= hi:
        return []
    asked = f"{tris} triangles" if o.count == "triangles" else f"{o.faces} faces ({tris} triangles)"
    return [f"{asked} is outside the range the model was trained on ({lo}–{hi} triangles); "
            f"the result may not follow it"]


def thin_warning(sdf) -> list[str]:
    """A warning when parts of the input are thinner than ~2 voxels of ``sdf``'s grid."""
    n = thin_voxels(sdf)
    inside = int(np.count_nonzero(sdf.values < 0))
    if n == 0 or n < 0.005 * max(inside, 1):
        return []
    return [f"parts thinner than ~2 voxels at {sdf.resolution}³ ({n:,} voxels) cannot be resolved "
            f"and may merge or vanish; raise the resolution (512 resolves half as thin)"]


def few_faces_warning(ex: Extraction, pairs, o: RetopoOptions) -> list[str]:
    """A warning when the field alone (no ``match_faces``) gave under half the faces asked,
    counted as ``o.count`` counts (``pairs``: the joined quads): the fine set's field on a
    smooth shape can imply a handful."""
    faces = len(ex.F) - (len(pairs) if o.count == "polygons" and pairs is not None else 0)
    want = min(o.faces, o.max_faces or o.faces)
    if o.match_faces or faces >= 0.5 * want:
        return []
    return [f"the field alone implies {faces:,} faces, far fewer than the {want:,} asked; for a face "
            f"budget match them (match_faces; --max-faces {want} --match-faces: the panel's mode)"]


def parts_warning(ex: Extraction, resolution: int) -> list[str]:
    """Warnings for the parts the extraction dropped (specks, and parts over a cap)."""
    out = []
    if ex.specks:
        out.append(f"{ex.specks:,} specks smaller than {MIN_PART_VOXELS:g} voxels at {resolution}³ were left out "
                   f"(raise the resolution to keep finer parts)")
    if ex.dropped_parts:
        out.append(f"the {ex.dropped_parts:,} smallest parts were left out to meet the face cap "
                   f"(each closed part needs at least 4 faces)")
    return out


def y_up(V: np.ndarray, up: str) -> np.ndarray:
    """``V (n,3)`` turned so that its up axis ``up`` becomes +y: z-up ``(x, y, z) → (x, z, −y)``,
    a rotation (faces keep their winding) that is exact in floating point."""
    return V if up == "y" else np.stack([V[:, 0], V[:, 2], -V[:, 1]], 1)


def from_y_up(V: np.ndarray, up: str) -> np.ndarray:
    """The inverse of :func:`y_up`."""
    return V if up == "y" else np.stack([V[:, 0], -V[:, 2], V[:, 1]], 1)


def lods(V, F, budgets, options: RetopoOptions = RetopoOptions(), *, models=None,
         progress=None, marked=None) -> list[Retopo]:
    """One mesh per budget in ``budgets`` (counting what the options' ``count`` says): each
    sampled for its own face count, matched to it and capped at it, as the panel's budget
    (:meth:`~.options.RetopoOptions.as_budget`: the fine set's field alone can imply far
    fewer faces than a LOD's budget; the options' ``faces``, ``max_faces``,
    ``match_faces`` and ``condition`` are the budget's; the rest, ``marked`` too, as in
    :func:`retopo`), all reusing the band SDFs and the proxy."""
    from .model.generate import load_models, predict_nvf

    o = options
    budgets = [check_faces("faces", b) for b in budgets]
    if not budgets:
        raise TriflowError("give at least one LOD budget")
    V, F = check_mesh(V, F)
    marked = check_marked(marked, len(V))
    V = y_up(V, o.up)
    progress = progress or (lambda stage, fraction: None)
    models = models or load_models(o.weights, o.device)
    used = V[np.unique(F)]
    progress("sdf", 0.0)
    sdf_m = voxel_sdf(V, F, frame=Frame.fit(used, models.resolution), open_sheets=o.one_sheet)
    sdf_e = (sdf_m if models.resolution == o.resolution       # the fine networks' band is the extraction's
             else voxel_sdf(V, F, frame=Frame.fit(used, o.resolution), open_sheets=o.one_sheet))
    progress("sdf", 1.0)
    progress("proxy", 0.0)
    proxy, surface = proxy_and_surface(V, F, sdf_e, o.one_sheet, marked)
    progress("proxy", 1.0)
    out = []
    for k, b in enumerate(budgets):
        progress(f"LOD{k}", 0.0)
        t0 = time.perf_counter()
        ob = o.replace(faces=b, condition=None).as_budget()
        grid = predict_nvf(models, sdf_m, ob.conditioned_on, o.quad_ratio, o.steps, np.random.default_rng(o.seed),
                           o.temperature, o.views)
        ex, fit_warn, pairs = _counted(V, F, sdf_e, grid, proxy, surface, ob, progress=None)
        warn = range_warning(models, ob) + (thin_warning(sdf_e) if k == 0 else []) + fit_warn
        ex.V = from_y_up(ex.V, o.up)
        out.append(Retopo(ex.V, ex.F, ex, warn, {"total": time.perf_counter() - t0, **ex.timings}, pairs))
        progress(f"LOD{k}", 1.0)
    return out


def max_error(sdf_e, grid, max_faces, tolerance) -> float:
    """The QEM's ``max_error`` (voxel² of ``sdf_e``'s grid) for a ``tolerance`` in voxels
    of the field's (model) grid: infinite without a cap or a tolerance."""
    if max_faces is None or tolerance is None:
        return np.inf
    return (tolerance * sdf_e.frame.resolution / grid.frame.resolution) ** 2


def _extract(sdf_e, grid, proxy, surface, faces, o: RetopoOptions, *, max_faces, match, progress,
             cap_finish=None, plain=False):
    """The extraction of ``grid`` for ``faces`` under ``o``'s tau, lambda_t and tolerance
    (its ``max_error`` on ``sdf_e``'s grid), cut to one sheet where ``surface`` marks open
    sheets (:func:`proxy_and_surface`; not fitted to it); with ``match``, also with larger root
    thresholds and then with the region collapses stopped at ``faces`` (:func:`retopo`),
    the one nearest ``faces`` kept. Those after the first run at once (:func:`_at_once`) and
    are chosen as if run one after another. → ``(extraction, [(kind, extraction), …]: the
    other candidates)``, those with ``plain`` under a cap: where a field that names its
    vertices (``grid.points``) alone meets 90 % of ``faces`` (without ``match``: always) and
    there is a tolerance, the extraction without it (:func:`_untolerant`; kept within the
    cap and, with ``match``, not below both the extraction and :data:`UNTOLERANT_BAND` of
    ``faces``); where it meets less than :data:`FIELD_SHORT` of them, the extraction without
    the field (:func:`_without_field`, where it meets them)."""
    eo = ExtractOptions(tau=o.tau, lambda_t=o.lambda_t, max_faces=max_faces, fit=False, cap_finish=cap_finish,
                        max_error=max_error(sdf_e, grid, max_faces, o.tolerance), settle=o.settle, anchor=o.anchor,
                        reach=o.reach)
    creases = None
    if o.hard_edges:                 # the surface's creases, in voxels of this extraction's grid
        creases = surface_creases(surface, o.hard_edges)
        if surface.frame is not None and surface.frame is not sdf_e.frame:
            creases = creases.moved(surface.frame, sdf_e.frame)
    timings = {}
    on = None if grid is None else field_on_proxy(grid, proxy[0], sdf_e.frame, eo.smooth, stager(timings, progress))
    kw = {"progress": _locked(progress), "proxy": proxy, "surface": surface, "creases": creases, "on_proxy": on}
    best = extract(sdf_e, grid, eo, **kw)
    alone = len(best.F)
    jobs, short, t = [], match and alone < 0.9 * faces, o.tau
    while short and t * 2 <= 4.0:
        t *= 2
        jobs.append(partial(extract, sdf_e, grid, eo.replace(tau=t), **kw))
    if short:
        jobs.append(partial(extract, sdf_e, grid, eo.replace(min_faces=min(faces, max_faces or faces)), **kw))
    tried, others, kinds = len(jobs), [], []
    # only for fields that name their vertices (an exact field, a guide's): on the fine
    # networks' fields it was never the one kept and cost time (docs/experiments.md)
    if plain and grid is not None and grid.points is not None and np.isfinite(eo.max_error) and not short:
        jobs.append(partial(_untolerant, sdf_e, grid, eo, kw))
        kinds.append("untolerant")
    if plain and match and max_faces is not None and alone < FIELD_SHORT * faces:
        jobs.append(partial(_without_field, sdf_e, proxy, surface, min(faces, max_faces), kw["progress"]))
        kinds.append("plain")
    done = _at_once(jobs)
    for ex in done[:tried]:                  # the order the loop of one after another tries them in
        if len(best.F) >= 0.9 * faces:
            break
        if abs(len(ex.F) - faces) < abs(len(best.F) - faces):
            best = ex
    low = min(len(best.F), UNTOLERANT_BAND * min(faces, max_faces or faces)) if match else 0
    for kind, ex in zip(kinds, done[tried:]):
        if ex is None or (kind == "untolerant" and not low <= len(ex.F) <= max_faces):
            continue
        ex.field_faces = alone
        others.append((kind, ex))
    best.field_faces = alone
    best.timings.update(timings)
    return best, others


def _untolerant(sdf_e, grid, eo: ExtractOptions, kw: dict) -> Extraction:
    """The extraction without the geometry tolerance (``eo`` without its ``max_error``):
    where the field's regions alone meet the cap, the tolerance's extra vertices only move
    the field's vertices to where the cap's collapses cost least, which is off an exact
    field's own mesh (docs/experiments.md, *The budget's extraction without the tolerance*)."""
    return extract(sdf_e, grid, eo.replace(max_error=np.inf), **kw)


def _without_field(sdf_e, proxy, surface, faces, progress):
    """The extraction without a field for ``faces`` (a plain quadric decimation of the proxy),
    or ``None`` where the decimation cannot meet them."""
    try:
        return extract(sdf_e, None, ExtractOptions(max_faces=faces, fit=False), progress=progress,
                       proxy=proxy, surface=surface)
    except TriflowError:
        return None


def _at_once(jobs) -> list:
    """The results of ``jobs`` (callables without arguments), in their order, computed by up
    to :data:`~.options.WORKERS` threads. The jobs must not call numba's ``parallel=True`` kernels (the
    SDF's scan, the field's smoothing): its default threading layer is not thread-safe."""
    workers = _options.WORKERS         # read at each call: set_threads sets it
    if workers <= 1 or len(jobs) <= 1:
        return [job() for job in jobs]
    with ThreadPoolExecutor(min(workers, len(jobs))) as pool:
        return list(pool.map(lambda job: job(), jobs))


def _locked(progress):
    """``progress`` called by one thread at a time (``None`` stays ``None``)."""
    if progress is None:
        return None
    lock = threading.Lock()

    def report(*args):
        with lock:
            progress(*args)
    return report


#: under a budget the field alone meets less than this share of, the extraction without the
#: field (every proxy vertex its own region: a plain quadric decimation to the budget) is
#: one more candidate, kept where it lies nearer the input (:func:`_fit`): the vertices the
#: match adds to a weak field's few regions stand where those regions put them, farther off
#: than the decimation's (docs/experiments.md)
FIELD_SHORT = 0.5
#: under a budget, the extraction without the tolerance is a candidate where it has at least
#: this share of the faces asked (or as many as the other): the budget's face error stays ≤ 2 %
UNTOLERANT_BAND = 0.98

#: under a cap that the cap phase's collapses stop above (their facing test refuses every
#: one left), finishing passes that refuse only faces turned more than 120° from the
#: surface they stand for (the QEM's ``cap_finish``, a cosine): one more candidate
CAP_FINISH = -0.5


def proxy_and_surface(V, F, sdf_e, one_sheet: bool = True, marked=None, grid=None):
    """The proxy of ``sdf_e`` (:func:`~.extraction.pipeline.proxy_parts`, keeping the specks
    ``grid``'s vertices stand on) and the surface
    the extractions are fitted to (:func:`~.extraction.fit.input_surface`: the input's own
    triangles, its open sheets marked for ``one_sheet``; without it the proxy where open
    parts were thickened), with the edges ``marked`` as hard edges, made once per input and
    band: every extraction of it (LODs, redo) re-uses both."""
    proxy = proxy_parts(sdf_e, keep=None if grid is None else grid.points_in(sdf_e.frame))
    surface = input_surface(sdf_e.frame.to_voxel(V), F, proxy[0], proxy[1], sdf_e.sheet_faces,
                            one_sheet=one_sheet, frame=sdf_e.frame)
    surface.marked = marked
    return proxy, surface


def _fit(V, F, sdf_e, grid, proxy, surface, faces, o: RetopoOptions, **kw):
    """:func:`_extract` (``kw``: its ``max_faces``, ``match`` and ``progress``), then each
    mesh fitted to ``surface`` (:func:`proxy_and_surface`;
    :func:`~.extraction.fit.fit_surface`). → ``(Extraction, warnings)``.

    When that leaves more faces than the cap ``max_faces`` (the cap's collapses stop at a
    floor: one part's handles need them, a genus-g surface needs ≳ 4g triangles, or the
    facing test refuses the rest), the candidates are: at this grid and at coarser ones
    (each 1/√2 of the last, down to 32³, where small handles close; until one fits the
    cap whole, no part left out) the extraction, and where it stops at the floor also
    the one whose cap collapses finish with a looser facing test (:data:`CAP_FINISH`).
    Under a budget (``match``) the field alone meets less than :data:`FIELD_SHORT` of, the
    extraction without the field is a candidate too (a warning says when it is kept); where
    a field that names its vertices alone meets the budget (or there is only a cap), the
    extraction without the geometry tolerance (:func:`_untolerant`).
    Of those within the cap, the one nearest that surface (sampled two-sided mean
    distance, :meth:`~.extraction.fit.Surface.distance`) is kept;
    when none is within it, the one with the fewest faces."""
    resolution, max_faces, progress = sdf_e.frame.resolution, kw["max_faces"], kw["progress"]
    ex, others = _extract(sdf_e, grid, proxy, surface, faces, o, plain=True, **kw)
    cands = [(ex, resolution)] + [(e, resolution) for _, e in others]
    plain = next((e for kind, e in others if kind == "plain"), None)
    if max_faces is not None and len(ex.F) > max_faces:
        r, sdf_r, proxy_r, used = resolution, sdf_e, proxy, V[np.unique(F)]
        while True:
            if ex.qem.reached == "floor":
                cands.append((_extract(sdf_r, grid, proxy_r, surface, faces, o, cap_finish=CAP_FINISH, **kw)[0], r))
            if r <= 32:
                break
            r = max(32, int(round(r / 2 ** 0.5)))
            sdf_r = voxel_sdf(V, F, frame=Frame.fit(used, r), open_sheets=o.one_sheet)
            proxy_r = proxy_parts(sdf_r)
            ex = _extract(sdf_r, grid, proxy_r, surface, faces, o, **kw)[0]
            cands.append((ex, r))
            if len(ex.F) <= max_faces and not ex.dropped_parts:
                break
    spent = []

    def fitted(e):
        t = {}
        Ve, held = sdf_e.frame.to_voxel(e.V), e.settled * o.anchor
        if o.hard_edges:
            creases = surface_creases(surface, o.hard_edges)
            Ve, e.F, on = stager(t, progress)("hard edges", follow_creases, Ve, e.F, creases, surface)
            held = np.where(on, np.maximum(held, CREASE_ANCHOR), held)
        keep = _crease_edges(e.F, on) if o.hard_edges else None
        Ve, e.F = stager(t, progress)("fit", fit_and_swap, Ve, e.F, surface, swaps=o.swaps, keep=keep,
                                      anchor=np.flatnonzero(held), w_anchor=held[held > 0])
        spent.append(sum(t.values()))
        return Ve

    within = [(e, q) for e, q in cands if len(e.F) <= max_faces] if len(cands) > 1 else []
    if within:
        scored = []
        for e, q in within:
            Ve = fitted(e)
            scored.append((surface.distance(Ve, e.F), len(scored), e, q, Ve))
        _, _, ex, at, Vfit = min(scored)
    else:
        ex, at = min(cands, key=lambda c: len(c[0].F))
        Vfit = fitted(ex)
    ex.timings["fit"] = sum(spent)
    warn = parts_warning(ex, at)
    if ex is plain:
        warn.append(f"the field alone gives {ex.field_faces:,} faces of the {min(faces, max_faces):,} asked: "
                    "the result is the extraction without it (a plain quadric decimation), which "
                    "lies nearer the input than the field's regions matched to the budget")
    ex.V = sdf_e.frame.to_world(Vfit)
    if at != resolution:
        warn.append(f"at {resolution}³ the shape needs more than {max_faces} faces (its handles and "
                    f"parts); it was extracted at {at}³, where the smaller ones close"
                    + ("" if len(ex.F) <= max_faces else f", and still needs {len(ex.F)}"))
    return ex, warn


def _crease_edges(F, on) -> np.ndarray:
    """``(k,2)``: the edges of ``F`` whose two ends follow a crease (``on (n,) bool``)."""
    E = np.sort(face_edges(F), axis=1)
    return np.unique(E[on[E[:, 0]] & on[E[:, 1]]], axis=0)


#: counting polygons under a cap, the joined result is aimed at POLYGON_AIM of the budget
#: and re-extracted (the one field, a new triangle target) until within POLYGON_BAND–1 of
#: it, at most POLYGON_ROUNDS extractions
POLYGON_AIM = 0.975
POLYGON_BAND = 0.95
POLYGON_ROUNDS = 6


def _next_target(tried, aim, under, over):
    """The next triangle target after ``tried`` (``[(tris, faces), …]``, in order): by
    the secant through the last two (the first step scales by how far the polygons
    missed ``aim``), kept between the largest target known to land under the cap and the
    smallest over it (``under``, ``over``: ``(tris, faces)`` or ``None``)."""
    (t1, n1) = tried[-1]
    if len(tried) > 1 and tried[-2][1] != n1:
        t0, n0 = tried[-2]
        t = t1 + (aim - n1) * (t1 - t0) / (n1 - n0)
    else:
        t = t1 * aim / max(n1, 1)
    lo = under[0] + 1 if under else 4
    hi = over[0] - 1 if over else np.inf
    return int(round(min(max(t, lo), hi)))


def _symmetric(ex: Extraction, o: RetopoOptions) -> int:
    """Make ``ex``'s mesh (y-up, :func:`y_up`) mirror-symmetric as ``o.symmetry`` says, in
    ``o.local_frame`` (:func:`~.extraction.symmetry.mirror_half`); returns the faces of one
    half (its first ones; the rest mirror them)."""
    M = np.asarray(o.local_frame if o.local_frame is not None else np.eye(4).ravel()).reshape(4, 4)
    Minv = np.linalg.inv(M)
    P = from_y_up(ex.V, o.up) @ Minv[:3, :3].T + Minv[:3, 3]
    P, ex.F, half = mirror_half(P, ex.F, "xyz".index(o.symmetry))
    ex.V = y_up(P @ M[:3, :3].T + M[:3, 3], o.up)
    return half


def _finished(ex: Extraction, o: RetopoOptions):
    """``ex`` made symmetric where ``o`` asks (:func:`_symmetric`) → ``(ex, pairs, faces)``:
    the triangle pairs joined into quads where counting polygons or symmetric (then on one
    half and mirrored, so the quads are symmetric too; else ``None``) and the faces counted
    as ``o.count`` says."""
    if not o.symmetry and o.count == "triangles":
        return ex, None, len(ex.F)
    half = _symmetric(ex, o) if o.symmetry else len(ex.F)
    pairs = join_quads(ex.V, ex.F[:half])
    if o.symmetry:
        pairs = np.concatenate([pairs, pairs + half])
    return ex, pairs, len(ex.F) - (len(pairs) if o.count == "polygons" else 0)


def _counted(V, F, sdf_e, grid, proxy, surface, o: RetopoOptions, progress):
    """:func:`_fit` for ``o``'s face count as ``o.count`` counts it, made symmetric where
    ``o`` asks → ``(Extraction, warnings, pairs)`` (:func:`_finished`). Where those change the
    count (polygons, symmetry) under a cap, the triangle target starts at the condition's and
    moves by :func:`_next_target` (each fewer triangle also joins fewer pairs, so the count
    moves less than the target: docs/experiments.md); the result within the
    cap nearest :data:`POLYGON_AIM` of the budget is kept, and where none is, the nearer of
    the best and the one extracted for as many triangles as the cap."""
    fit = lambda tris, cap: _fit(V, F, sdf_e, grid, proxy, surface, tris, o, max_faces=cap,  # noqa: E731
                                 match=o.match_faces, progress=progress)
    if o.count == "triangles" and not o.symmetry:
        return (*fit(o.faces, o.max_faces), None)
    if o.max_faces is None:
        ex, warn = fit(o.conditioned_on, None)
        ex, pairs, _ = _finished(ex, o)
        return ex, warn, pairs
    target = min(o.faces, o.max_faces)
    aim, tris, best, under, over, tried = POLYGON_AIM * target, o.conditioned_on, None, None, None, []

    def attempt(tris):
        ex, warn = fit(tris, max(4, int(round(tris * o.max_faces / o.faces))))
        ex, pairs, n = _finished(ex, o)
        return (n > o.max_faces, abs(n - aim)), ex, warn, pairs, n

    for _ in range(POLYGON_ROUNDS):
        *run, n = attempt(tris)
        tried.append((tris, n))
        best = run if best is None or run[0] < best[0] else best
        if POLYGON_BAND * target <= n <= o.max_faces:
            break
        if n > o.max_faces:
            over = (tris, n) if over is None or tris < over[0] else over
        else:
            under = (tris, n) if under is None or tris > under[0] else under
        nxt = _next_target(tried, aim, under, over)
        if nxt in [t for t, _ in tried] or (under and over and over[0] - under[0] <= 1):
            break
        tris = nxt
    if best[0][0] and o.max_faces not in [t for t, _ in tried]:
        best = min(best, attempt(o.max_faces)[:4], key=lambda r: r[0])
    return tuple(best[1:])


def retopo(V, F, options: RetopoOptions, *, models=None, progress=None, reuse: dict | None = None,
           nvf=None, marked=None) -> Retopo:
    """Retopologise ``V, F``: ``faces`` conditions the model (the extraction keeps what
    the field implies); ``max_faces`` is a hard cap; ``seed`` fixes the sampled field;
    ``steps`` is the flow's Euler steps, ``temperature`` scales its starting noise and
    ``views`` is how many mirrored views of the band are averaged (1–4,
    :mod:`.model.generate`; default, ``None``: the weights' own, recorded with them).

    ``reuse`` (a dict the caller keeps) holds the sampled field, the extraction band, the
    proxy and the fit's surface of the last call; a call with the same input and conditions only
    re-extracts (a new λ_t or cap takes a second). One read back by :func:`load_reuse` holds
    the field alone: the band and proxy are made again, the networks not run.

    ``match_faces``: when the field implies fewer than 90 % of ``faces``, re-extract the
    same field with larger root thresholds (2τ, 4τ, … up to 4 voxels: more roots, more
    vertices) and keep the extraction closest to ``faces``; when even that falls short
    (a smooth shape whose field points at few vertices), once more with the region
    collapses stopped at ``faces`` (``min_faces``: the extra vertices go where merging
    them would move the surface most); the cap still holds.

    ``tolerance`` (voxels of the model grid; only under a cap): a region whose one vertex
    would stand farther (RMS) than this from the surface it replaces keeps several, and
    the cap's collapses choose among them by geometric cost (:data:`~.options.TOLERANCE`; ``None``:
    one vertex a region, as the paper); where an exact field alone meets the budget, the
    extraction without it is a candidate too (:func:`_fit`).

    The cap is hard: where the collapses stop above it, the smallest whole parts are
    left out, and a shape whose handles alone need more faces is also extracted on coarser
    grids and with looser finishing collapses, the candidate nearest the input kept
    (:func:`_fit`); a part left out or a coarser grid adds a warning.

    ``nvf``: a callable ``nvf(sdf) → NVFGrid`` on the band at the model grid, used in
    place of the model's sampled field (the evaluation's ceiling: the exact NVF of the
    artist mesh); its ``resolution`` attribute, where it has one, is that grid's (else
    ``models``' resolution).

    ``up``: the input's up axis, ``"y"`` (the training meshes') or ``"z"`` (Blender's
    world): a z-up input is turned y-up for the whole pipeline (:func:`y_up`) and the
    result turned back.

    ``marked (k,2) int64``: pairs of ``V``'s vertices (edges) the result follows as hard
    edges whatever their angle (with ``hard_edges`` on; the edges marked sharp or as seams)."""
    import hashlib
    import json

    from .model.generate import load_models, predict_nvf

    o = options
    V, F = check_mesh(V, F)
    marked = check_marked(marked, len(V))
    V = y_up(V, o.up)
    timings, warnings = {}, []
    stage = stager(timings, progress)

    key = json.dumps([hashlib.sha256(np.ascontiguousarray(V).tobytes() + np.ascontiguousarray(F).tobytes())
                      .hexdigest(), o.conditioned_on, o.quad_ratio, o.steps, o.seed, o.resolution, str(o.weights),
                      str(o.device), o.temperature, o.views, o.one_sheet, None if nvf is None else id(nvf),
                      None if marked is None else hashlib.sha256(marked.tobytes()).hexdigest()])
    cached = reuse is not None and reuse.get("key") == key
    if cached and "sdf_e" in reuse:
        sdf_e, grid, proxy, warnings = reuse["sdf_e"], reuse["grid"], reuse["proxy"], list(reuse["warnings"])
        ex, warn, pairs = _counted(V, F, sdf_e, grid, proxy, reuse["surface"], o, progress=progress)
        ex.V = from_y_up(ex.V, o.up)
        warn += few_faces_warning(ex, pairs, o)
        return Retopo(ex.V, ex.F, ex, warnings + warn, dict(ex.timings), pairs)
    used = V[np.unique(F)]
    if cached:                           # the field alone (load_reuse): the band and proxy again
        grid, warnings, sdf_m = reuse["grid"], list(reuse["warnings"]), None
    else:
        models = models or stage("load", load_models, o.weights, o.device)
        warnings += range_warning(models, o)
        field_res = getattr(nvf, "resolution", None) or models.resolution
        sdf_m = stage("sdf (model)", voxel_sdf, V, F, frame=Frame.fit(used, field_res), open_sheets=o.one_sheet)
        gen = np.random.default_rng(o.seed)
        grid = (stage("model", predict_nvf, models, sdf_m, o.conditioned_on, o.quad_ratio, o.steps, gen,
                      o.temperature, o.views)
                if nvf is None else stage("model", nvf, sdf_m))
    # the field's grid may be the extraction's (an exact field at 256³): its band is the same band
    sdf_e = (stage("sdf", lambda: sdf_m) if sdf_m is not None and sdf_m.frame.resolution == o.resolution
             else stage("sdf", voxel_sdf, V, F, frame=Frame.fit(used, o.resolution), open_sheets=o.one_sheet))
    if not cached:
        warnings += thin_warning(sdf_e)
    proxy, surface = stage("proxy", proxy_and_surface, V, F, sdf_e, o.one_sheet, marked, grid)
    ex, warn, pairs = _counted(V, F, sdf_e, grid, proxy, surface, o, progress=progress)
    if reuse is not None:
        reuse.clear()
        reuse.update(key=key, sdf_e=sdf_e, grid=grid, proxy=proxy, surface=surface, warnings=list(warnings))
    timings.update(ex.timings)
    ex.V = from_y_up(ex.V, o.up)
    warn += few_faces_warning(ex, pairs, o)
    return Retopo(ex.V, ex.F, ex, warnings + warn, timings, pairs)


def check_marked(marked, n: int):
    """``marked`` as ``(k,2) int64`` pairs of ``n`` vertices (``None`` stays ``None``)."""
    if marked is None:
        return None
    E = np.asarray(marked)
    if E.size == 0:
        return np.zeros((0, 2), np.int64)
    if E.ndim != 2 or E.shape[1] != 2 or not np.issubdtype(E.dtype, np.integer) or E.min() < 0 or E.max() >= n:
        raise TriflowError(f"marked edges must be (k,2) integer vertex pairs in [0, {n}), got shape {E.shape}")
    return E.astype(np.int64)


def save_reuse(reuse: dict, path: str) -> None:
    """Write the sampled field of ``reuse`` (:func:`retopo`'s) to the ``.npz`` file ``path``
    (atomically; a few MB): what a redo in another process needs not to run the networks."""
    import os
    import tempfile
    g = reuse["grid"]
    arrays = dict(key=np.array(reuse["key"]), warnings=np.array(reuse["warnings"], dtype=str),
                  coords=g.coords, targets=g.targets, centre=g.frame.centre,
                  scale=np.array(g.frame.scale), resolution=np.array(g.frame.resolution))
    if g.ids is not None:
        arrays["ids"] = g.ids
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, suffix=".npz.tmp")
    with os.fdopen(fd, "wb") as f:
        np.savez(f, **arrays)
    os.replace(tmp, path)


def load_reuse(path: str) -> dict:
    """The ``reuse`` dict that :func:`save_reuse` wrote to ``path`` (the field alone); an
    empty one where there is no such file or it cannot be read (the field is sampled again)."""
    from .extraction.field import NVFGrid
    try:
        with np.load(path, allow_pickle=False) as z:
            frame = Frame(centre=z["centre"], scale=float(z["scale"]), resolution=int(z["resolution"]))
            grid = NVFGrid(z["coords"], z["targets"], frame, z["ids"] if "ids" in z.files else None)
            return {"key": str(z["key"]), "grid": grid, "warnings": [str(w) for w in z["warnings"]]}
    except (OSError, ValueError, KeyError):
        return {}
