"""The extraction pipeline: an NVF grid and the input geometry in, an artist-like mesh out.

Data form: world-space ``V (n,3) float64``, ``F (m,3) int64``; the field as an
:class:`~.field.NVFGrid`. :func:`extract` reads as its stage calls; :func:`transfer_topology`
re-fits a guide mesh's topology onto new geometry; :func:`densify` is the proxy alone.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import igl
import numpy as np
from scipy.spatial import cKDTree

from ..errors import TriflowError
from ..options import (EXACT_SNAP, OFF_SURFACE_SETTLE, SETTLE_FLIP_COSINE, SETTLE_SLACK, UNNAMED_REACH,
                       ExtractOptions, TransferOptions, root_reach)
from .cleanup import clean_mesh, drop_small_parts, keep_largest_parts
from .creases import crease_regions
from .field import NVFGrid, smooth_targets, transfer_to_proxy, vertex_points
from .fit import Surface, fit_surface, input_surface
from .meshin import Frame, check_mesh, check_resolution
from .nvf import mesh_nvf, offset_to_shell
from .proxy import proxy_mesh
from .qem import QEMReport, constrained_qem
from .sheets import back_share, one_sheet
from .sdf import SparseSDF, voxel_sdf
from .swaps import REFIT_HOLD, REFIT_ROUNDS, pair_swaps, swap_edges
from .watershed import Regions, split_for_points, watershed


def _silent(stage: str, fraction: float) -> None:
    pass


def stager(timings: dict, progress=None):
    """``stage(name, fn, *args, **kw)``: calls ``fn`` between ``progress(name, 0)`` and
    ``progress(name, 1)`` and records its wall time in ``timings[name]``."""
    progress = progress or _silent

    def stage(name, fn, *args, **kw):
        progress(name, 0.0)
        t0 = time.perf_counter()
        out = fn(*args, **kw)
        timings[name] = time.perf_counter() - t0
        progress(name, 1.0)
        return out
    return stage


@dataclass
class Extraction:
    """Result of :func:`extract`: world-space ``V (n,3)``, ``F (m,3)`` and what happened."""

    V: np.ndarray
    F: np.ndarray
    region_ids: np.ndarray        # (n,) guide-vertex id of each output vertex (−1 unknown)
    regions: int                  # regions the watershed found
    unreached_regions: int
    proxy_faces: int
    qem: QEMReport
    specks: int                   # proxy parts dropped as smaller than the grid resolves
    dropped_parts: int            # output parts dropped to meet max_faces (every part needs ≥ 4)
    thickened: int                # input components thickened as open sheets
    settled: np.ndarray           # (n,) bool, vertices settled on exact targets (the fit holds them)
    back_faces: int = 0           # faces of the shells' back layers cut away (one sheet)
    timings: dict = field(default_factory=dict)
    field_faces: int = -1         # faces the field alone gave (before a budget's match; −1: not told)


#: a proxy part whose area is below that of a cube this many voxels a side is a speck
MIN_PART_VOXELS = 2.0


def proxy_parts(sdf: SparseSDF, min_part: float = MIN_PART_VOXELS, keep=None):
    """The proxy (:func:`~.proxy.proxy_mesh`) without its specks: parts of area below
    ``6·min_part²`` voxel² (less than a ``min_part``-voxel cube's surface, finer than the
    grid resolves: thin strands and sign noise), the largest part always kept, and so is
    a speck within :data:`~..options.UNNAMED_REACH` of a point of ``keep (g,3)`` (an exact
    field's vertices near the input, :attr:`~.field.NVFGrid.points` in ``sdf``'s voxels;
    NaN rows ignored): a foliage card's shell that its vertices stand on (without a face
    cap only: :func:`capped_proxy`).
    Returns ``(Vp (n,3), Fp (m,3), dropped)``; ``min_part = 0`` keeps every part."""
    if min_part < 0 or not np.isfinite(min_part):
        raise TriflowError(f"min_part must be >= 0 voxels, got {min_part}")
    Vp, Fp = proxy_mesh(sdf)
    if min_part == 0:
        return Vp, Fp, 0
    held = None
    if keep is not None:
        keep = np.asarray(keep, np.float64)
        keep = keep[np.isfinite(keep).all(axis=1)]
        if len(keep) and len(Vp):
            d, _ = cKDTree(keep).query(Vp, distance_upper_bound=UNNAMED_REACH)
            held = np.isfinite(d)
    Vp, Fp, _, dropped = drop_small_parts(Vp, Fp, 6.0 * min_part ** 2, held)
    return Vp, Fp, dropped


def capped_proxy(Vp, Fp, on_proxy=None):
    """Under a face cap, the proxy without the specks :func:`proxy_parts` kept for an exact
    field's vertices (each costs a closed part's faces, which the cap takes from the rest:
    a shipwreck's 296 specks left a tenth of its vertices), with ``on_proxy`` (its
    :func:`field_on_proxy`, or None) to match → ``(Vp, Fp, on_proxy, specks left out)``."""
    Vs, Fs, src, dropped = drop_small_parts(Vp, Fp, 6.0 * MIN_PART_VOXELS ** 2)
    if not dropped:
        return Vp, Fp, on_proxy, 0
    return Vs, Fs, None if on_proxy is None else (on_proxy[0][src], on_proxy[1][src]), dropped


def extract(sdf: SparseSDF, grid: NVFGrid | None, options: ExtractOptions = ExtractOptions(), *,
            progress=None, proxy=None, surface=None, creases=None, on_proxy=None) -> Extraction:
    """Mesh from a (predicted or exact) NVF grid and the input's band SDF, as ``options``
    say (:class:`~triflow.options.ExtractOptions`, checked when built).

    ``tau`` (root threshold) is in voxels of the proxy grid; ``lambda_t`` weighs the
    pull towards predicted targets; ``max_faces`` is a hard cap (when the collapses
    stop above it, the smallest whole parts are dropped); ``min_faces`` stops the
    region collapses there, keeping the costliest extra vertices inside regions
    (:func:`~.qem.constrained_qem`: a budget the field alone falls short of);
    ``max_error`` (voxel²) refuses region collapses whose mean squared distance to the
    merged surface's planes exceeds it (a region that one vertex cannot stand for keeps
    several); ``fit`` moves the vertices onto ``surface`` (:func:`~.fit.fit_surface`; a
    :class:`~.fit.Surface` in voxel units of ``sdf``'s grid: the input's own triangles,
    :func:`~.fit.input_surface`), without it onto the proxy; ``creases`` (a
    :class:`~.creases.Creases` in the same voxel units) cut regions of their own along the
    input's hard edges (:func:`~.creases.crease_regions`); ``proxy`` an already computed ``proxy_parts(sdf)``
    (``(Vp, Fp, specks)``, reused across LODs); ``on_proxy`` an already computed
    :func:`field_on_proxy` of ``grid`` on it (reused across the extractions of one field);
    ``cap_finish`` the cap's finishing passes (:func:`~.qem.constrained_qem`).

    ``grid=None`` is the control without a field: every proxy vertex its own region,
    so the QEM is a plain decimation to ``max_faces`` (which it then needs).

    The exact field of a box gives the box back:

    >>> import trimesh
    >>> from triflow.extraction.nvf import mesh_nvf
    >>> box = trimesh.creation.box((2, 2, 2))
    >>> sdf = voxel_sdf(box.vertices, box.faces, 32)
    >>> t, vid = mesh_nvf(sdf.frame.to_voxel(box.vertices), box.faces, sdf.centres())
    >>> ex = extract(sdf, NVFGrid(sdf.coords, t, sdf.frame, vid))
    >>> len(ex.V), len(ex.F), bool(np.abs(ex.V - box.vertices[ex.region_ids]).max() < 0.05)
    (8, 12, True)
    """
    o = options
    timings = {}
    stage = stager(timings, progress)
    points = None if grid is None else grid.points_in(sdf.frame)
    Vp, Fp, specks = proxy if proxy is not None else stage("proxy", proxy_parts, sdf, keep=points)
    if o.max_faces is not None:
        Vp, Fp, on_proxy, dropped = stage("specks", capped_proxy, Vp, Fp, on_proxy)
        specks += dropped
    if grid is None:
        if o.max_faces is None:
            raise TriflowError("without a field the extraction needs max_faces")
        reg = Regions(label=np.arange(len(Vp)), target=Vp, root=np.arange(len(Vp)),
                      ids=np.full(len(Vp), -1, np.int64), unreached=0, is_root=np.zeros(len(Vp), bool))
    else:
        X, ids = on_proxy if on_proxy is not None else field_on_proxy(grid, Vp, sdf.frame, o.smooth, stage)
        # under a face cap the extra regions only raise the floor the cap stops at (the
        # parts left out to meet it then cost far more than the vertices bring)
        if points is not None and o.max_faces is None:
            Vp, Fp, X, ids, _ = stage("split", split_for_points, Vp, Fp, X, ids, points, o.tau, o.reach)
        reg = stage("watershed", watershed, Vp, Fp, X, o.tau, ids, o.reach, o.max_faces is None, points)
        if creases is not None:
            reg = stage("crease regions", crease_regions, Vp, Fp, reg, creases)
    settle, trusted = _settle_weights(reg, grid, o.settle)
    Vc, Fc, src, lab, rep, back = _collapse(stage, Vp, Fp, reg, o, sdf.frame, surface, settle)
    dropped = 0
    if o.max_faces is not None and len(Fc) > o.max_faces:
        Vc, Fc, kept, dropped = keep_largest_parts(Vc, Fc, int(o.max_faces))
        src = src[kept]
    settled = rep.settled[src] & trusted[lab[src]]
    if o.fit:
        Vc, Fc = stage("fit", fit_and_swap, Vc, Fc, Surface(Vp, Fp) if surface is None else surface,
                       swaps=o.swaps, anchor=np.flatnonzero(settled), w_anchor=o.anchor)
    return Extraction(V=sdf.frame.to_world(Vc), F=Fc, region_ids=reg.ids[lab[src]],
                      regions=reg.count, unreached_regions=reg.unreached,
                      proxy_faces=len(Fp), qem=rep, specks=specks, dropped_parts=dropped,
                      thickened=sdf.thickened, back_faces=back, settled=settled, timings=timings)


def field_on_proxy(grid: NVFGrid, Vp, frame, smooth: bool = True, stage=None):
    """``grid``'s targets bilaterally filtered (with ``smooth``; :func:`~.field.smooth_targets`)
    and carried onto the proxy vertices ``Vp`` (:func:`~.field.transfer_to_proxy`) → ``(X (n,3)
    float64, ids (n,) int64)``: what :func:`extract` needs of the field, the same for every
    root threshold and budget."""
    stage = stage or stager({})
    if smooth:
        grid = stage("smoothing", smooth_targets, grid)
    return stage("transfer", transfer_to_proxy, grid, Vp, frame)


def fit_and_swap(V, F, surface: Surface, *, swaps: bool = True, keep=None, anchor=None, w_anchor=0.0,
                 refit_hold: float = REFIT_HOLD, pairs: int = 2):
    """The surface fit (:func:`~.fit.fit_surface`) of voxel-unit ``V, F`` to ``surface``
    (``anchor`` held with ``w_anchor``), then with ``swaps`` the edge swaps towards it
    (:func:`~.swaps.swap_edges`; ``keep``: edges never swapped), with ``pairs`` (1 or 2,
    :func:`~.swaps.pair_swaps`' ``free``; 0: none) also those that give unpaired triangles
    a quad and, where any was made, a shorter fit of the new faces
    (:data:`~.swaps.REFIT_ROUNDS`; ``anchor`` held ``refit_hold`` times as hard) →
    ``(V, F)``: the one stage *fit*."""
    V = fit_surface(V, F, surface, anchor=anchor, w_anchor=w_anchor).V
    if not swaps or len(F) < 2:
        return V, F
    G = swap_edges(V, F, surface, keep=keep)
    if pairs:
        G = pair_swaps(V, G, surface, keep=keep, free=pairs)
    if (G != F).any():
        V = fit_surface(V, G, surface, rounds=REFIT_ROUNDS, anchor=anchor,
                        w_anchor=np.asarray(w_anchor, np.float64) * refit_hold).V
    return V, G


def _settle_weights(reg, grid, settle: float):
    """``(per-region settle weight, per-region bool: its target is exact)``: the regions of
    guide vertices off the surface (``grid.exact``) settle at :data:`OFF_SURFACE_SETTLE`
    at most and are not held by the fit."""
    trusted = np.ones(len(reg.target), bool)
    if grid is not None and grid.exact is not None:
        known = reg.ids >= 0
        trusted[known] = np.asarray(grid.exact, bool)[reg.ids[known]]
    return np.where(trusted, settle, min(settle, OFF_SURFACE_SETTLE)), trusted


def uncapped_settle(max_faces) -> dict:
    """The settle's options that hold without a face cap only (:func:`.qem.constrained_qem`'s
    ``settle_flips`` and ``settle_slack``: :data:`~..options.SETTLE_FLIP_COSINE`,
    :data:`~..options.SETTLE_SLACK`; ``settle_rootless``: under a cap the cap's collapses
    take regions' roots too, and a vertex left of such a region stands for more than its
    target); under one, the defaults."""
    return {} if max_faces is not None else {"settle_flips": SETTLE_FLIP_COSINE, "settle_slack": SETTLE_SLACK,
                                             "settle_rootless": True}


def _collapse(stage, Vp, Fp, reg, o: ExtractOptions, frame, surface, settle):
    """The QEM, the clean-up and, where ``surface`` marks open sheets, the cut to one sheet
    (:func:`~.sheets.one_sheet`); the QEM's face counts are raised by the share of the
    proxy's area the cut will drop and, where the cut leaves more than ``max_faces`` (or,
    under ``min_faces``, fewer than 95 % of it), set again from what it kept and run again
    (twice at most). Where the cut still leaves more than the cap, the result is the shell,
    as without the cut (a whole part left out to meet the cap costs more).
    → ``(V, F, src, label, report, faces dropped by the cut)``."""
    sheets = surface is not None and surface.sheet is not None
    if sheets:
        to_surface = (lambda P: P) if surface.frame is None else (
            lambda P: surface.frame.to_voxel(frame.to_world(P)))
        voxel = 1.0 if surface.frame is None else surface.frame.scale / frame.scale
    capped = o.max_faces is not None or o.min_faces is not None
    share = stage("sheets", back_share, to_surface(Vp), Fp, surface, voxel) if sheets and capped else 0.0
    keep = 1.0 - min(share, 0.9)

    def scaled(n):
        return None if n is None else max(4, int(round(n / keep)))

    def collapse(cap, least):
        Vq, Fq, lab, rep = stage("qem", constrained_qem, Vp, Fp, reg.label, reg.target, reg.is_root,
                                 lambda_t=o.lambda_t, max_faces=cap, min_faces=least,
                                 max_error=o.max_error, cap_finish=o.cap_finish, settle=settle,
                                 quadrics=reg.quadrics, **uncapped_settle(o.max_faces))
        return (*stage("cleanup", clean_mesh, Vq, Fq), lab, rep)

    cap, least = scaled(o.max_faces), scaled(o.min_faces)
    for attempt in range(3):
        Vc, Fc, src, lab, rep = collapse(cap, least)
        back, shell = 0, len(Fc)
        if sheets:
            _, Fs, kept = one_sheet(to_surface(Vc), Fc, surface, voxel)
            back = len(Fc) - len(Fs)
            Vc, Fc, src = Vc[kept], Fs, src[kept]
        over = 0 if o.max_faces is None else len(Fc) - o.max_faces
        if over > 0 and (attempt == 2 or rep.reached == "floor"):
            break                         # the cut cannot meet the cap: the shell, as without it
        if not back or attempt == 2 or rep.reached == "floor":
            return Vc, Fc, src, lab, rep, back
        share = max(len(Fc) / max(shell, 1), 0.1)            # what the cut kept of this shell
        short = 0 if o.min_faces is None else int(np.ceil(0.95 * o.min_faces)) - len(Fc)
        if over > 0:                  # still too many: collapse the shell further
            cap = max(4, shell - int(np.ceil(over / share)))
            least = None if least is None else min(least, cap)
        elif short > 0 and rep.reached == "min_faces":       # too few: stop its collapses sooner
            least = shell + int(np.ceil(short / share))
            cap = None if cap is None else max(cap, least)
        else:
            return Vc, Fc, src, lab, rep, back
    return (*collapse(o.max_faces, o.min_faces), 0)


def densify(V, F, resolution: int = 256):
    """Dense marching-cubes proxy of a mesh: world ``V (n,3) float64``, ``F (m,3) int64``."""
    sdf = voxel_sdf(V, F, check_resolution(resolution))
    Vp, Fp = proxy_mesh(sdf)
    return sdf.frame.to_world(Vp), Fp


@dataclass
class Transfer:
    """Result of :func:`transfer_topology`. When ``guide_faces_kept`` is true, ``F`` *is*
    the guide's face array and ``V`` is in the guide's vertex order."""

    V: np.ndarray
    F: np.ndarray
    guide_faces_kept: bool
    kept_vertices: int        # guide vertices with exactly one output vertex
    kept_faces: int           # guide faces present in the output
    extraction: Extraction


def transfer_topology(guide_V, guide_F, target_V, target_F, options: TransferOptions = TransferOptions(), *,
                      progress=None) -> Transfer:
    """Re-fit the guide mesh's topology onto the target geometry.

    The guide's exact NVF is computed on the target's band voxels (regions by the
    guide's barycentric argmax, each target being the guide vertex snapped to the
    closest point of the target surface) and extracted on the target's proxy. Where
    every guide vertex maps to its own region and the extracted faces are the guide's,
    the result is the guide's own faces and vertex order with new positions (so UVs,
    weights and shape keys survive). ``options``: :class:`~triflow.options.TransferOptions`.
    """
    progress = progress or _silent
    gV, gF = check_mesh(guide_V, guide_F, name="guide mesh")
    tV, tF = check_mesh(target_V, target_F, name="target mesh")
    progress("sdf", 0.0)
    t0 = time.perf_counter()
    frame = Frame.fit(np.concatenate([tV[np.unique(tF)], gV[np.unique(gF)]]), options.resolution)
    sdf = voxel_sdf(tV, tF, frame=frame, open_sheets=options.one_sheet)
    t_sdf = time.perf_counter() - t0
    progress("sdf", 1.0)
    progress("nvf", 0.0)
    t0 = time.perf_counter()
    gVv, tVv, P = frame.to_voxel(gV), frame.to_voxel(tV), sdf.centres()
    _, vid = mesh_nvf(gVv, gF, P)
    # each guide vertex is snapped onto the target surface: regions come from the
    # guide, positions from the new geometry (identity when guide = target)
    d2, _, snapped = igl.point_mesh_squared_distance(gVv, tVv, tF)
    points = vertex_points(gVv, gF, tVv, tF, root_reach(options.tau, options.reach), closest=(d2, snapped))
    targets = snapped[vid]
    exact = _on_surface(gF, np.sqrt(d2))
    if sdf.thickened:
        targets = offset_to_shell(targets, P, tVv, tF, sdf.closest_face, sdf.sheet)
        # a shell's targets stand a voxel off the sheet its vertices lie on: the fit, not
        # the anchor, brings those back onto it
        exact[vid[np.linalg.norm(targets - snapped[vid], axis=1) > EXACT_SNAP]] = False
    t_nvf = time.perf_counter() - t0
    progress("nvf", 1.0)
    grid = NVFGrid(sdf.coords, targets, frame, vid, exact=exact, points=points)
    progress("proxy", 0.0)
    t0 = time.perf_counter()
    proxy = proxy_parts(sdf, keep=points)
    surface = input_surface(tVv, tF, proxy[0], proxy[1], sdf.sheet_faces, one_sheet=options.one_sheet,
                            frame=frame)
    t_proxy = time.perf_counter() - t0
    progress("proxy", 1.0)
    ex = extract(sdf, grid, ExtractOptions(tau=options.tau, lambda_t=options.lambda_t, max_faces=options.max_faces,
                                           settle=options.settle, anchor=options.anchor,
                                           reach=options.reach, swaps=False),
                 progress=progress, proxy=proxy, surface=surface)
    ex.timings = {"sdf": t_sdf, "nvf": t_nvf, "proxy": t_proxy, **ex.timings}
    return _match_guide(gV, gF, ex)


def _on_surface(gF, snap) -> np.ndarray:
    """``(g,) bool``: the guide vertices that, with every neighbour, stand within
    :data:`EXACT_SNAP` of the new surface (a vertex of a guide off it may land beside
    another part of it: its neighbours are still off)."""
    near = snap <= EXACT_SNAP
    near[gF[~near[gF].all(axis=1)]] = False      # every corner of a face with a far one
    return near


def _match_guide(gV, gF, ex: Extraction) -> Transfer:
    ids = ex.region_ids
    nG = len(gV)
    counts = np.bincount(ids[ids >= 0], minlength=nG)
    kept_vertices = int(np.count_nonzero(counts == 1))
    used_g = np.unique(gF)
    bijective = (len(ids) == len(used_g) and (ids >= 0).all()
                 and np.array_equal(np.sort(ids), used_g))
    out_faces = ids[ex.F]
    ok = (out_faces >= 0).all(axis=1)
    gkeys = _face_keys(gF, nG)
    okeys = _face_keys(out_faces[ok], nG)
    kept_faces = int(np.count_nonzero(np.isin(gkeys, okeys)))
    # the guide's faces come back only when they are exactly the output's, as a set
    # of *oriented* triangles (each once), so the result stays manifold and outward
    same = (bijective and ok.all() and len(ex.F) == len(gF)
            and len(np.unique(gkeys)) == len(gkeys)
            and np.array_equal(np.sort(_oriented_keys(gF, nG)),
                               np.sort(_oriented_keys(out_faces, nG))))
    if same:
        V = gV.copy()
        V[ids] = ex.V
        return Transfer(V=V, F=gF.copy(), guide_faces_kept=True, kept_vertices=kept_vertices,
                        kept_faces=kept_faces, extraction=ex)
    return Transfer(V=ex.V, F=ex.F, guide_faces_kept=False, kept_vertices=kept_vertices,
                    kept_faces=kept_faces, extraction=ex)


def _oriented_keys(F, n):
    """Keys of triangles up to rotation (not reflection): the smallest index first."""
    F = np.asarray(F, np.int64)
    r = np.argmin(F, axis=1)
    idx = (r[:, None] + np.arange(3)[None, :]) % 3
    G = np.take_along_axis(F, idx, axis=1)
    return (G[:, 0] * n + G[:, 1]) * n + G[:, 2]


def _face_keys(F, n):
    s = np.sort(F, axis=1).astype(np.int64)
    return (s[:, 0] * n + s[:, 1]) * n + s[:, 2]
