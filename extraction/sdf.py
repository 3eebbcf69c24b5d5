"""Stage 1 — the sparse narrow-band signed distance field of a triangle mesh.

Data form: a :class:`SparseSDF` holds ``coords (k,3) int32`` voxel indices (sorted by
their linear key ``(i*R + j)*R + k``), ``values (k,) float32`` signed distances at the
voxel centres in voxel units (negative inside), and the :class:`~.meshin.Frame`.

Distances are exact (point–triangle distances from a numba scan of each triangle's
plane slab). The sign comes from the
generalized winding number (GWN, so non-manifold, multi-shell and
self-intersecting inputs work): neighbouring voxels ``a, b`` whose distances satisfy
``d_a + d_b > |a − b|`` cannot have the surface between them, so they are joined into
one component; each large component is signed by the GWN at a few of its voxels when
those agree clearly, and voxel by voxel otherwise (open meshes, holes). Components of
the input that have no inside (open sheets, leaves, cloth, parts thinner than the
grid) are thickened into a closed shell ``|d| − 1`` voxel and counted in
``SparseSDF.thickened``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import igl
import numpy as np
import numba as nb
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import TriflowError
from .metrics import lone_edges
from .meshin import (MAX_BAND_VOXELS, MEMORY_LIMIT, Frame, band_half_width, check_mesh,
                     estimate_band_voxels, estimate_memory)


@dataclass
class SparseSDF:
    """Sparse band SDF. ``centres()`` gives the voxel centres ``(k,3) float64``."""

    coords: np.ndarray      # (k,3) int32
    values: np.ndarray      # (k,)  float32, voxel units, negative inside
    frame: Frame
    half_width: float       # voxels
    thickened: int = 0      # number of input components treated as open sheets
    closest_face: np.ndarray = field(default=None, repr=False)  # (k,) int64 input face per voxel
    sheet: np.ndarray = field(default=None, repr=False)  # (k,) bool, value from a thickened sheet
    sheet_faces: np.ndarray = field(default=None, repr=False)  # (m,) bool, input faces thickened

    @property
    def resolution(self) -> int:
        return self.frame.resolution

    def centres(self) -> np.ndarray:
        return self.coords.astype(np.float64) + 0.5

    def keys(self) -> np.ndarray:
        return linear_keys(self.coords, self.resolution)


def linear_keys(coords: np.ndarray, R: int) -> np.ndarray:
    """Linear keys ``(i*R + j)*R + k`` of ``coords (k,3)`` as int64."""
    c = coords.astype(np.int64)
    return (c[:, 0] * R + c[:, 1]) * R + c[:, 2]


def voxel_sdf(V, F, resolution: int = 256, *, frame: Frame | None = None,
              sheet_inside_fraction: float = 0.02, open_sheets: bool = False) -> SparseSDF:
    """Sparse narrow-band SDF of a mesh at ``resolution``³.

    Parameters
    ----------
    V : (n,3) float64 world positions;  F : (m,3) int64 (polygons are triangulated)
    resolution : grid size R (32–1024; 128–512 in practice, default 256)
    frame : voxel frame to use (default: fitted to ``V``)
    sheet_inside_fraction : a mesh component whose nearby band voxels are less than
        this fraction inside is treated as an open sheet and thickened
    open_sheets : also an open component (an edge used by one face) whose winding number
        a voxel off it is mostly an open sheet's ±½ (:func:`_half_wound`: a leaf, a cloth,
        a helmet modelled as one layer, whose sign is otherwise half the band's guess)

    Returns a :class:`SparseSDF` with voxels whose centre lies within
    :func:`~.meshin.band_half_width` voxels of the surface.

    >>> import trimesh
    >>> box = trimesh.creation.box((2, 2, 2))
    >>> sdf = voxel_sdf(box.vertices, box.faces, 32)
    >>> sdf.coords.shape, bool((sdf.values < 0).any() and (sdf.values > 0).any())
    ((9280, 3), True)
    """
    V, F = check_mesh(V, F)
    if frame is None:
        frame = Frame.fit(V[np.unique(F)], resolution)
    R = frame.resolution
    w = band_half_width(R)
    Vv = frame.to_voxel(V)
    est = estimate_band_voxels(Vv, F, w)
    need = estimate_memory(est, R)
    if est > MAX_BAND_VOXELS or need > MEMORY_LIMIT:
        raise TriflowError(
            f"at {R}³ the band would hold about {est:,} voxels and need about "
            f"{need / 2**30:.1f} GiB, above the limit of {MAX_BAND_VOXELS:,} voxels / "
            f"{MEMORY_LIMIT / 2**30:.0f} GiB; use a lower resolution")
    coords, d, tri = _unsigned_band(Vv, F, R, w)
    if len(coords) == 0:
        raise TriflowError("the mesh produced an empty band (is it smaller than a voxel?)")
    inside = _gwn_sign(Vv, F, coords, d, R)
    comp = _face_components(F, len(V))
    sdf_comp = comp[tri]
    ncomp = int(comp.max()) + 1
    n_in = np.bincount(sdf_comp, weights=inside, minlength=ncomp)
    n_all = np.bincount(sdf_comp, minlength=ncomp)
    sheet = (n_all > 0) & (n_in < sheet_inside_fraction * n_all)
    if open_sheets:
        sheet |= _half_wound(Vv, F, comp, ncomp, coords, d, sdf_comp)
    values = np.where(inside, -d, d)
    is_sheet = np.zeros(len(values), bool)
    thickened = int(sheet.sum())
    sheet_faces = sheet[comp]
    if thickened:
        # Sheets: offset |d| − 1, which needs the band one voxel wider around them.
        Fs = F[sheet_faces]
        c2, d2, t2 = _unsigned_band(Vv, Fs, R, w + 1.0)
        t2 = np.flatnonzero(sheet_faces)[t2]
        keys, keys2 = linear_keys(coords, R), linear_keys(c2, R)
        # union of both bands; a voxel takes the smaller of (solid value, sheet value)
        allk = np.union1d(keys, keys2)
        vals = np.full(len(allk), np.inf)
        tris = np.zeros(len(allk), np.int64)
        solid = ~sheet[sdf_comp]
        pos = np.searchsorted(allk, keys[solid])
        vals[pos] = values[solid]
        tris[pos] = tri[solid]
        pos2 = np.searchsorted(allk, keys2)
        sv = d2 - 1.0
        better = sv < vals[pos2]
        vals[pos2[better]] = sv[better]
        tris[pos2[better]] = t2[better]
        from_sheet = np.zeros(len(allk), bool)
        from_sheet[pos2[better]] = True
        keep = np.abs(vals) <= w
        allk, vals, tris = allk[keep], vals[keep], tris[keep]
        coords = np.stack([allk // (R * R), (allk // R) % R, allk % R], axis=1).astype(np.int32)
        values, tri, is_sheet = vals, tris, from_sheet[keep]
    # Values exactly on the iso-level would give marching cubes degenerate triangles.
    tiny = 1e-3  # keeps marching-cubes vertices >= 3e-4 voxel from grid points
    values = np.where(np.abs(values) < tiny, np.where(values < 0, -tiny, tiny), values)
    return SparseSDF(coords=coords, values=values.astype(np.float32), frame=frame,
                     half_width=w, thickened=thickened, closest_face=tri, sheet=is_sheet,
                     sheet_faces=sheet_faces)


def _unsigned_band(Vv, F, R, w):
    """Voxels within ``w`` of the triangles, with exact distances and closest faces.

    Every triangle visits the voxel centres of its plane slab (bounding box dilated by
    ``w``, ±``w`` along its dominant axis) and keeps, per voxel, the smallest exact
    point–triangle distance. Threads own disjoint x-slabs of the grid, so no two write
    the same voxel. Memory: two dense R³ arrays (float32 distance², int32 face).
    Returns ``coords (k,3) int32``, ``d (k,)`` and ``tri (k,) int64``."""
    best = np.full(R * R * R, np.inf, np.float32)
    face = np.full(R * R * R, -1, np.int32)
    nchunks = max(1, 4 * nb.get_num_threads())
    _scan_band(Vv, F.astype(np.int64), float(w), R, nchunks, best, face)
    keys = np.flatnonzero(best <= w * w)
    coords = np.stack([keys // (R * R), (keys // R) % R, keys % R], axis=1).astype(np.int32)
    return coords, np.sqrt(best[keys].astype(np.float64)), face[keys].astype(np.int64)


@nb.njit(cache=True, inline="always")
def _pt_tri_d2(px, py, pz, a, b, c):  # pragma: no cover - numba
    """Squared distance from point p to triangle abc (Ericson, Real-Time Collision Detection 5.1.5)."""
    abx = b[0] - a[0]; aby = b[1] - a[1]; abz = b[2] - a[2]
    acx = c[0] - a[0]; acy = c[1] - a[1]; acz = c[2] - a[2]
    apx = px - a[0]; apy = py - a[1]; apz = pz - a[2]
    d1 = abx * apx + aby * apy + abz * apz
    d2 = acx * apx + acy * apy + acz * apz
    if d1 <= 0.0 and d2 <= 0.0:
        return apx * apx + apy * apy + apz * apz
    bpx = px - b[0]; bpy = py - b[1]; bpz = pz - b[2]
    d3 = abx * bpx + aby * bpy + abz * bpz
    d4 = acx * bpx + acy * bpy + acz * bpz
    if d3 >= 0.0 and d4 <= d3:
        return bpx * bpx + bpy * bpy + bpz * bpz
    vc = d1 * d4 - d3 * d2
    if vc <= 0.0 and d1 >= 0.0 and d3 <= 0.0:
        t = d1 / (d1 - d3)
        qx = apx - t * abx; qy = apy - t * aby; qz = apz - t * abz
        return qx * qx + qy * qy + qz * qz
    cpx = px - c[0]; cpy = py - c[1]; cpz = pz - c[2]
    d5 = abx * cpx + aby * cpy + abz * cpz
    d6 = acx * cpx + acy * cpy + acz * cpz
    if d6 >= 0.0 and d5 <= d6:
        return cpx * cpx + cpy * cpy + cpz * cpz
    vb = d5 * d2 - d1 * d6
    if vb <= 0.0 and d2 >= 0.0 and d6 <= 0.0:
        t = d2 / (d2 - d6)
        qx = apx - t * acx; qy = apy - t * acy; qz = apz - t * acz
        return qx * qx + qy * qy + qz * qz
    va = d3 * d6 - d5 * d4
    if va <= 0.0 and (d4 - d3) >= 0.0 and (d5 - d6) >= 0.0:
        t = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        qx = bpx - t * (c[0] - b[0]); qy = bpy - t * (c[1] - b[1]); qz = bpz - t * (c[2] - b[2])
        return qx * qx + qy * qy + qz * qz
    den = 1.0 / (va + vb + vc)
    v = vb * den
    ww = vc * den
    qx = apx - abx * v - acx * ww; qy = apy - aby * v - acy * ww; qz = apz - abz * v - acz * ww
    return qx * qx + qy * qy + qz * qz


@nb.njit(parallel=True, cache=True)
def _scan_band(Vv, F, w, R, nchunks, best, face):  # pragma: no cover - numba
    w2 = w * w
    for ch in nb.prange(nchunks):
        xs = (R * ch) // nchunks
        xe = (R * (ch + 1)) // nchunks - 1
        lo = np.empty(3, np.int64)
        hi = np.empty(3, np.int64)
        for t in range(F.shape[0]):
            a = Vv[F[t, 0]]
            b = Vv[F[t, 1]]
            c = Vv[F[t, 2]]
            lo0 = max(int(np.ceil(min(a[0], b[0], c[0]) - w - 0.5)), xs)
            hi0 = min(int(np.floor(max(a[0], b[0], c[0]) + w - 0.5)), xe)
            if lo0 > hi0:
                continue
            e1x = b[0] - a[0]; e1y = b[1] - a[1]; e1z = b[2] - a[2]
            e2x = c[0] - a[0]; e2y = c[1] - a[1]; e2z = c[2] - a[2]
            n0 = e1y * e2z - e1z * e2y
            n1 = e1z * e2x - e1x * e2z
            n2 = e1x * e2y - e1y * e2x
            nn = np.sqrt(n0 * n0 + n1 * n1 + n2 * n2)
            if nn == 0.0:
                continue
            nv = np.empty(3)
            nv[0] = n0 / nn; nv[1] = n1 / nn; nv[2] = n2 / nn
            ax = 0
            if abs(nv[1]) > abs(nv[ax]):
                ax = 1
            if abs(nv[2]) > abs(nv[ax]):
                ax = 2
            u = (ax + 1) % 3
            v = (ax + 2) % 3
            for q in range(3):
                mn = min(a[q], b[q], c[q]) - w
                mx = max(a[q], b[q], c[q]) + w
                lo[q] = max(int(np.ceil(mn - 0.5)), 0)
                hi[q] = min(int(np.floor(mx - 0.5)), R - 1)
            lo[0] = lo0
            hi[0] = hi0
            dz = w / abs(nv[ax])
            for i in range(lo[u], hi[u] + 1):
                pu = i + 0.5
                for j in range(lo[v], hi[v] + 1):
                    pv = j + 0.5
                    z0 = a[ax] - (nv[u] * (pu - a[u]) + nv[v] * (pv - a[v])) / nv[ax]
                    k0 = max(int(np.ceil(z0 - dz - 0.5)), lo[ax])
                    k1 = min(int(np.floor(z0 + dz - 0.5)), hi[ax])
                    for k in range(k0, k1 + 1):
                        if ax == 0:
                            x = k; y = i; z = j
                        elif ax == 1:
                            x = j; y = k; z = i
                        else:
                            x = i; y = j; z = k
                        d2 = _pt_tri_d2(x + 0.5, y + 0.5, z + 0.5, a, b, c)
                        if d2 <= w2:
                            idx = (x * R + y) * R + z
                            if d2 < best[idx]:
                                best[idx] = d2
                                face[idx] = t


def _gwn_sign(Vv, F, coords, d, R, reps=12, small=48):
    """Inside flags ``(k,) bool`` from the generalized winding number: inside where
    ``|w| > ½`` (so parts wound inside-out count as solid, as in libigl).

    One GWN evaluation covers the small components voxel by voxel and ``reps``
    voxels of every large one; a large component whose samples are not all clearly
    on one side (all |w| > ¾ or all < ¼; not so e.g. through a hole) is then evaluated voxel by voxel.
    """
    keys = linear_keys(coords, R)
    ia, ib = _same_side_pairs(keys, d, R)
    k = len(keys)
    g = coo_matrix((np.ones(len(ia), np.int8), (ia, ib)), shape=(k, k))
    ncomp, lab = connected_components(g, directed=False)
    order = np.argsort(lab, kind="stable")
    starts = np.searchsorted(lab[order], np.arange(ncomp + 1))
    sizes = np.diff(starts)
    P = coords.astype(np.float64) + 0.5
    small_idx = order[np.repeat(sizes < small, sizes)]
    big = np.flatnonzero(sizes >= small)
    pick = (starts[big, None] + np.linspace(0, 1, reps)[None, :] * (sizes[big, None] - 1)).astype(np.int64)
    rep = order[pick.reshape(-1)]
    wn = igl.fast_winding_number(Vv, F, P[np.concatenate([small_idx, rep])])
    inside = np.zeros(k, bool)
    inside[small_idx] = np.abs(wn[:len(small_idx)]) > 0.5
    wr = wn[len(small_idx):].reshape(len(big), reps)
    aw = np.abs(wr)
    clear_in, clear_out = (aw > 0.75).all(axis=1), (aw < 0.25).all(axis=1)
    comp_inside = np.zeros(ncomp, bool)
    comp_inside[big[clear_in]] = True
    big_member = np.zeros(ncomp, bool)
    big_member[big] = True
    inside |= big_member[lab] & comp_inside[lab]
    unclear = big[~(clear_in | clear_out)]
    if len(unclear):
        is_unclear = np.zeros(ncomp, bool)
        is_unclear[unclear] = True
        idx = np.flatnonzero(is_unclear[lab])
        inside[idx] = np.abs(igl.fast_winding_number(Vv, F, P[idx])) > 0.5
    return inside


@nb.njit(cache=True)
def _same_side_pairs(keys, d, R):  # pragma: no cover - numba
    n = keys.shape[0]
    ia = np.empty(3 * n, np.int64)
    ib = np.empty(3 * n, np.int64)
    m = 0
    steps = (R * R, R, 1)
    for s in range(3):
        step = steps[s]
        for i in range(n):
            kk = keys[i]
            # the +1 neighbour along this axis must not wrap around the grid edge
            if s == 0 and kk // (R * R) == R - 1:
                continue
            if s == 1 and (kk // R) % R == R - 1:
                continue
            if s == 2 and kk % R == R - 1:
                continue
            j = np.searchsorted(keys, kk + step)
            if j < n and keys[j] == kk + step and d[i] + d[j] > 1.0 + 1e-6:
                ia[m] = i
                ib[m] = j
                m += 1
    return ia[:m], ib[:m]


def _face_components(F, n_vertices):
    """Vertex-connected component id of every face, ``(m,) int64``."""
    m = len(F)
    g = coo_matrix((np.ones(3 * m, np.int8),
                    (F[:, [0, 1, 2]].reshape(-1), F[:, [1, 2, 0]].reshape(-1))),
                   shape=(n_vertices, n_vertices))
    lab_v = connected_components(g, directed=False)[1]
    return lab_v[F[:, 0]].astype(np.int64)


#: :func:`_half_wound`: band voxels sampled per component, their distance range (voxels),
#: the winding numbers that count as an open sheet's ±½, and the share of them needed
HALF_WOUND_SAMPLES = 48
HALF_WOUND_BAND = (0.5, 1.5)
HALF_WOUND_RANGE = (0.2, 0.8)
HALF_WOUND_SHARE = 0.5
#: ... and the faces a component needs: foliage cards of a few triangles each, crossing
#: in clumps, come back nearer the input without (measured in docs/experiments.md)
HALF_WOUND_MIN_FACES = 8


def _half_wound(Vv, F, comp, ncomp, coords, d, vcomp) -> np.ndarray:
    """``(ncomp,) bool``: the open components (an edge used by one face; at least
    :data:`HALF_WOUND_MIN_FACES` faces) whose band
    voxels between :data:`HALF_WOUND_BAND` voxels off them mostly (:data:`HALF_WOUND_SHARE`)
    have a winding number ``|w|`` within :data:`HALF_WOUND_RANGE`. Next to a closed
    surface ``|w|`` is near 0 or 1 (a hole in it changes that only near the hole); next
    to an open sheet near ½, on both sides."""
    lone = lone_edges(F).ravel()
    is_open = np.zeros(ncomp, bool)
    is_open[np.tile(comp, 3)[lone]] = True
    is_open &= np.bincount(comp, minlength=ncomp) >= HALF_WOUND_MIN_FACES
    lo, hi = HALF_WOUND_BAND
    cand = np.flatnonzero(is_open[vcomp] & (d >= lo) & (d <= hi))
    out = np.zeros(ncomp, bool)
    if len(cand) == 0:
        return out
    cand = cand[np.argsort(vcomp[cand], kind="stable")]
    starts = np.searchsorted(vcomp[cand], np.arange(ncomp + 1))
    sizes = np.diff(starts)
    has = np.flatnonzero(sizes > 0)
    k = np.minimum(sizes[has], HALF_WOUND_SAMPLES)
    owner = np.repeat(has, k)
    t = np.concatenate([np.linspace(0, 1, n) if n > 1 else np.zeros(1) for n in k])
    pick = cand[starts[owner] + np.round(t * (sizes[owner] - 1)).astype(np.int64)]
    w = np.abs(igl.fast_winding_number(Vv, F, coords[pick].astype(np.float64) + 0.5))
    half = (w > HALF_WOUND_RANGE[0]) & (w < HALF_WOUND_RANGE[1])
    share = np.bincount(owner, weights=half, minlength=ncomp) / np.maximum(np.bincount(owner, minlength=ncomp), 1)
    out[has] = share[has] >= HALF_WOUND_SHARE
    return out


def thin_voxels(sdf: SparseSDF) -> int:
    """Inside band voxels on a run of at most 2 inside voxels bounded by outside band
    voxels along some axis: the solid there is thinner than about 2 voxels, so the grid
    cannot resolve it. Thickened open sheets are not counted."""
    keys = sdf.keys()
    order = np.argsort(keys)
    sk, sv = keys[order], sdf.values[order]
    inside = sdf.values < 0
    if sdf.sheet is not None:
        inside &= ~sdf.sheet
    c = sdf.coords[inside].astype(np.int64)
    R = sdf.resolution

    def outside(ax, step):
        q = c.copy()
        q[:, ax] += step
        ok = (q[:, ax] >= 0) & (q[:, ax] < R)
        k = linear_keys(np.clip(q, 0, R - 1), R)
        pos = np.searchsorted(sk, k).clip(0, len(sk) - 1)
        return ok & (sk[pos] == k) & (sv[pos] > 0)

    thin = np.zeros(len(c), bool)
    for ax in range(3):
        o = {d: outside(ax, d) for d in (-2, -1, 1, 2)}
        thin |= (o[-1] & o[1]) | (o[-1] & o[2]) | (o[-2] & o[1])
    return int(np.count_nonzero(thin))
