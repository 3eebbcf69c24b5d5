"""Stage 4 — smoothing the predicted field and transferring it onto the proxy.

Data form: an :class:`NVFGrid` — sparse voxel ``coords (k,3) int32`` of a grid with
its :class:`~.meshin.Frame`, predicted ``targets (k,3) float64`` (target *positions*
``x = p + t`` in that grid's voxel units) and optionally ``ids (k,) int64`` (the
guide vertex each voxel points at, for topology transfer; −1 = unknown). Proxy
vertices ``Vp (n,3) float64`` are in the proxy frame's voxel units.

Because targets are positions, the NVF grid and the proxy may have different
resolutions: everything is mapped through world coordinates.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numba as nb
import numpy as np
from scipy.spatial import cKDTree

from .meshin import Frame
from .sdf import linear_keys


@dataclass
class NVFGrid:
    coords: np.ndarray     # (k,3) int32, voxel indices of `frame`
    targets: np.ndarray    # (k,3) float64, target positions in `frame` voxel units
    frame: Frame
    ids: np.ndarray | None = None  # (k,) int64 guide-vertex ids or None
    exact: np.ndarray | None = None  # (g,) bool per guide vertex: its target is where it
    #                                  stands (a guide off the new surface: not; None: all)
    points: np.ndarray | None = None  # (g,3) float64 per guide vertex: its target (`frame`
    #                 voxel units; NaN: none), so one no voxel points at still gets a region

    def points_in(self, frame: Frame) -> np.ndarray | None:
        """:attr:`points` in ``frame``'s voxel units (None without them)."""
        return None if self.points is None else frame.to_voxel(self.frame.to_world(self.points))


def vertex_points(P: np.ndarray, F: np.ndarray, Vs: np.ndarray, Fs: np.ndarray, reach: float,
                  snap: bool = True, closest=None) -> np.ndarray:
    """:attr:`NVFGrid.points` of a mesh's vertices ``P (g,3)`` on the surface ``Vs, Fs``
    (the input; the same units): each snapped to its closest point on it (with ``snap``,
    where the field's targets are snapped too: topology transfer) or as it stands, NaN
    for those no face of ``F`` uses and those farther than ``reach`` from it (a hidden
    part's vertex, snapped, would land on the skin). ``closest``: ``(squared distances,
    closest points)`` of ``P`` on the surface, where the caller has them already."""
    if closest is None:
        d2, _, snapped = igl.point_mesh_squared_distance(np.ascontiguousarray(P, np.float64),
                                                         np.ascontiguousarray(Vs, np.float64),
                                                         np.ascontiguousarray(Fs, np.int64))
    else:
        d2, snapped = closest
    on = np.zeros(len(P), bool)
    on[np.unique(F)] = True
    on &= d2 <= reach * reach
    return np.where(on[:, None], snapped if snap else P, np.nan)


def smooth_targets(grid: NVFGrid, sigma_space: float = 1.0, sigma_range: float = 1.0,
                   radius: int = 1, iterations: int = 1) -> NVFGrid:
    """Bilateral filter of target positions over the sparse grid.

    Each voxel's target becomes the average of the targets of band voxels within
    ``radius`` (Chebyshev, voxels), weighted by ``exp(−|Δp|²/2σs²)·exp(−|Δx|²/2σr²)``,
    where neighbours whose targets differ by more than ``3σr`` get weight 0 — so
    regions that agree are denoised and distinct targets never blend. ``σ`` are in
    voxels of the grid. Returns a new grid; the input is not modified.
    """
    R = grid.frame.resolution
    keys = linear_keys(grid.coords, R)
    order = np.argsort(keys)
    sk = keys[order]
    coords = grid.coords[order].astype(np.int64)
    X = grid.targets[order].astype(np.float64)
    for _ in range(iterations):
        X = _bilateral(sk, coords, X, R, radius, sigma_space, sigma_range)
    out = np.empty_like(X)
    out[order] = X
    return NVFGrid(grid.coords, out, grid.frame, grid.ids, grid.exact, grid.points)


@nb.njit(parallel=True, cache=True)
def _bilateral(keys, coords, X, R, r, ss, sr):  # pragma: no cover - numba
    # keys are sorted by (x, y, z): the z-neighbours of one (x, y) column are
    # consecutive, so each of the (2r+1)² columns costs one binary search
    n = keys.shape[0]
    out = np.empty_like(X)
    cut = (3.0 * sr) ** 2
    ws = np.empty(3 * r * r + 1)            # spatial weight by squared offset
    for q in range(3 * r * r + 1):
        ws[q] = np.exp(-q / (2 * ss * ss))
    for i in nb.prange(n):
        acc0 = 0.0
        acc1 = 0.0
        acc2 = 0.0
        wsum = 0.0
        cx = coords[i, 0]
        cy = coords[i, 1]
        cz = coords[i, 2]
        for dx in range(-r, r + 1):
            x = cx + dx
            if x < 0 or x >= R:
                continue
            for dy in range(-r, r + 1):
                y = cy + dy
                if y < 0 or y >= R:
                    continue
                base = (x * R + y) * R
                j = np.searchsorted(keys, base + max(cz - r, 0))
                while j < n and keys[j] <= base + min(cz + r, R - 1):
                    dz = keys[j] - base - cz
                    d0 = X[j, 0] - X[i, 0]
                    d1 = X[j, 1] - X[i, 1]
                    d2 = X[j, 2] - X[i, 2]
                    dr = d0 * d0 + d1 * d1 + d2 * d2
                    if dr <= cut:
                        wgt = ws[dx * dx + dy * dy + dz * dz]
                        if dr > 0.0:
                            wgt *= np.exp(-dr / (2 * sr * sr))
                        acc0 += wgt * X[j, 0]
                        acc1 += wgt * X[j, 1]
                        acc2 += wgt * X[j, 2]
                        wsum += wgt
                    j += 1
        out[i, 0] = acc0 / wsum
        out[i, 1] = acc1 / wsum
        out[i, 2] = acc2 / wsum
    return out


def transfer_to_proxy(grid: NVFGrid, Vp: np.ndarray, proxy_frame: Frame):
    """Paper eq. 5: each proxy vertex takes the target of its nearest voxel centre.

    Returns ``X (n,3) float64`` target positions in proxy voxel units and
    ``ids (n,) int64`` (−1 where the grid carries none).

    >>> import trimesh
    >>> from triflow.extraction.nvf import mesh_nvf
    >>> from triflow.extraction.proxy import proxy_mesh
    >>> from triflow.extraction.sdf import voxel_sdf
    >>> box = trimesh.creation.box((2, 2, 2))
    >>> sdf = voxel_sdf(box.vertices, box.faces, 32)
    >>> t, vid = mesh_nvf(sdf.frame.to_voxel(box.vertices), box.faces, sdf.centres())
    >>> grid = NVFGrid(sdf.coords, t, sdf.frame, vid)
    >>> X, ids = transfer_to_proxy(grid, proxy_mesh(sdf)[0], sdf.frame)
    >>> sorted(set(ids.tolist()))                 # every proxy vertex points at a box corner
    [0, 1, 2, 3, 4, 5, 6, 7]
    >>> float(np.abs(smooth_targets(grid).targets - grid.targets).max()) < 1e-9   # one target per region: kept
    True
    """
    P = grid.frame.to_voxel(proxy_frame.to_world(Vp))
    R = grid.frame.resolution
    keys = linear_keys(grid.coords, R)
    order = np.argsort(keys)
    sk = keys[order]
    # the nearest centre is the voxel containing the point, when that voxel is in the band
    cell = np.clip(np.floor(P).astype(np.int64), 0, R - 1)
    ck = (cell[:, 0] * R + cell[:, 1]) * R + cell[:, 2]
    pos = np.minimum(np.searchsorted(sk, ck), len(sk) - 1)
    nearest = order[pos]
    miss = sk[pos] != ck
    if miss.any():
        centres = grid.coords.astype(np.float64) + 0.5
        _, nearest[miss] = cKDTree(centres).query(P[miss], k=1, workers=-1)
    X = proxy_frame.to_voxel(grid.frame.to_world(grid.targets[nearest]))
    ids = grid.ids[nearest] if grid.ids is not None else np.full(len(Vp), -1, np.int64)
    return X, ids
