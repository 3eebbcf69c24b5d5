"""Input checking and the voxel frame.

Data form: ``V (n,3) float64`` vertex positions, ``F (m,3) int64`` triangle indices
(n-gons are accepted as a ragged sequence or an ``(m,k)`` array and fan-triangulated).
:func:`check_mesh` never modifies the caller's arrays: it returns fresh copies.

The :class:`Frame` maps world coordinates into *voxel units* of a grid of
resolution ``R``: the bounding box is centred in the unit cube with a margin and
scaled by ``R``, so voxel ``(i, j, k)`` has its centre at ``(i+.5, j+.5, k+.5)``.
All field and quadric arithmetic of the extraction happens in these units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import TriflowError

#: Largest input accepted, in triangles (about 0.5 GB of input arrays and trees).
MAX_INPUT_FACES = 12_000_000
#: Largest sparse band accepted, in voxels. The peak is the exact-NVF stage at about
#: 300 bytes per band voxel (measured by ``make bench``: +3.0 GiB for 10.3M voxels at
#: 512³), so this keeps one extraction below ~8 GiB.
MAX_BAND_VOXELS = 25_000_000
MIN_RESOLUTION, MAX_RESOLUTION = 32, 1024
#: Memory one extraction may plan for (refused up front above it).
MEMORY_LIMIT = 8 * 2**30


def check_mesh(V, F, *, name: str = "mesh") -> tuple[np.ndarray, np.ndarray]:
    """Validate and copy a mesh, triangulating polygons and dropping degenerate faces.

    Parameters
    ----------
    V : (n,3) array-like of float
    F : (m,k) array-like of int, k >= 3, or a sequence of index sequences (n-gons)

    Returns
    -------
    V : (n,3) float64, a copy
    F : (m',3) int64, fan-triangulated, without degenerate triangles

    Raises :class:`TriflowError` for an empty mesh, non-finite coordinates,
    out-of-range indices, a mesh whose faces are all degenerate, a mesh of a single
    triangle, or one above :data:`MAX_INPUT_FACES`.

    >>> V = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]]
    >>> V2, F2 = check_mesh(V, [[0, 1, 2, 3]])
    >>> F2.tolist()
    [[0, 1, 2], [0, 2, 3]]
    """
    try:
        Vc = np.array(V, dtype=np.float64, copy=True)
    except (TypeError, ValueError) as exc:
        raise TriflowError(f"{name}: vertex coordinates are not numbers ({exc})") from None
    if Vc.size == 0 or len(Vc) == 0:
        raise TriflowError(f"{name} is empty: it has no vertices")
    if Vc.ndim != 2 or Vc.shape[1] != 3:
        raise TriflowError(f"{name}: vertices must have shape (n, 3), got {Vc.shape}")
    if not np.all(np.isfinite(Vc)):
        bad = int(np.count_nonzero(~np.isfinite(Vc).all(axis=1)))
        raise TriflowError(f"{name}: {bad} vertices have NaN or infinite coordinates")
    Ft = _triangulate(F, name)
    if len(Ft) == 0:
        raise TriflowError(f"{name} is empty: it has no faces")
    if len(Ft) > MAX_INPUT_FACES:
        raise TriflowError(
            f"{name} has {len(Ft):,} triangles; the limit is {MAX_INPUT_FACES:,} "
            "(decimate it first or split it into parts)")
    lo, hi = int(Ft.min()), int(Ft.max())
    if lo < 0 or hi >= len(Vc):
        raise TriflowError(
            f"{name}: face indices must lie in [0, {len(Vc) - 1}], found {lo if lo < 0 else hi}")
    extent = float(np.ptp(Vc[np.unique(Ft)], axis=0).max())
    a, b, c = Vc[Ft[:, 0]], Vc[Ft[:, 1]], Vc[Ft[:, 2]]
    area2 = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    distinct = (Ft[:, 0] != Ft[:, 1]) & (Ft[:, 1] != Ft[:, 2]) & (Ft[:, 0] != Ft[:, 2])
    keep = distinct & (area2 > (extent * 1e-9) ** 2)
    if extent <= 0 or not keep.any():
        raise TriflowError(f"{name}: all {len(Ft):,} faces are degenerate (zero area)")
    Ft = Ft[keep]
    if len(Ft) == 1:
        raise TriflowError(f"{name} is a single triangle: there is nothing to retopologize")
    return Vc, Ft


def _triangulate(F, name):
    if isinstance(F, np.ndarray) and F.dtype != object:
        if F.size == 0:
            return np.zeros((0, 3), np.int64)
        if F.ndim != 2 or F.shape[1] < 3:
            raise TriflowError(f"{name}: faces must have shape (m, k) with k >= 3, got {F.shape}")
        if F.shape[0] * (F.shape[1] - 2) > MAX_INPUT_FACES:
            raise TriflowError(
                f"{name} has {F.shape[0] * (F.shape[1] - 2):,} triangles; the limit is "
                f"{MAX_INPUT_FACES:,} (decimate it first or split it into parts)")
        if not np.issubdtype(F.dtype, np.integer):
            if not np.all(np.isfinite(F)) or np.any(F != np.round(F)):
                raise TriflowError(f"{name}: face indices must be integers")
        Fi = F.astype(np.int64)
        k = Fi.shape[1]
        if k == 3:
            return Fi.copy()
        tris = [Fi[:, [0, j, j + 1]] for j in range(1, k - 1)]
        return np.stack(tris, axis=1).reshape(-1, 3)
    out = []
    for face in F:
        idx = list(face)
        if len(idx) < 3:
            raise TriflowError(f"{name}: a face has {len(idx)} vertices; faces need at least 3")
        try:
            idx = [int(i) for i in idx]
        except (TypeError, ValueError):
            raise TriflowError(f"{name}: face indices must be integers") from None
        out.extend((idx[0], idx[j], idx[j + 1]) for j in range(1, len(idx) - 1))
    return np.array(out, dtype=np.int64).reshape(-1, 3)


def band_half_width(resolution: int) -> float:
    """Half-width of the sparse band in voxels: 1/128 of the grid, as in the paper
    (2 voxels at 256³, 4 at 512³), never below √3 so that every cell the surface
    crosses has all eight corners in the band (marching cubes needs them)."""
    return max(resolution / 128.0, float(np.sqrt(3.0)) + 1e-3)


def check_resolution(resolution) -> int:
    """Return ``resolution`` as an int in [32, 1024] or raise :class:`TriflowError`."""
    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)):
        raise TriflowError(f"resolution must be an integer, got {resolution!r}")
    r = int(resolution)
    if not MIN_RESOLUTION <= r <= MAX_RESOLUTION:
        raise TriflowError(f"resolution must lie in [{MIN_RESOLUTION}, {MAX_RESOLUTION}], got {r}")
    return r


@dataclass(frozen=True)
class Frame:
    """World ↔ voxel-unit map of one grid: ``p_vox = (p - centre) * scale + offset``."""

    centre: np.ndarray  # (3,) float64, world
    scale: float        # voxels per world unit
    resolution: int

    @property
    def offset(self) -> float:
        return self.resolution / 2.0

    @classmethod
    def fit(cls, V: np.ndarray, resolution: int, margin_voxels: float | None = None) -> "Frame":
        """Frame that centres the bounding box of ``V (n,3)`` in the grid, leaving
        ``margin_voxels`` (default: band half-width + 3) free on every side."""
        resolution = check_resolution(resolution)
        if margin_voxels is None:
            margin_voxels = max(resolution / 32.0, band_half_width(resolution) + 3.0)
        lo, hi = V.min(axis=0), V.max(axis=0)
        extent = float((hi - lo).max())
        if not np.isfinite(extent) or extent <= 0:
            raise TriflowError("the mesh has zero extent")
        scale = (resolution - 2.0 * margin_voxels) / extent
        return cls(centre=(lo + hi) / 2.0, scale=float(scale), resolution=resolution)

    def to_voxel(self, P: np.ndarray) -> np.ndarray:
        """World ``P (n,3)`` → voxel units ``(n,3) float64``."""
        return (np.asarray(P, np.float64) - self.centre) * self.scale + self.offset

    def to_world(self, P: np.ndarray) -> np.ndarray:
        """Voxel units ``P (n,3)`` → world ``(n,3) float64``."""
        return (np.asarray(P, np.float64) - self.offset) / self.scale + self.centre

    def voxel_size(self) -> float:
        """Edge length of one voxel in world units."""
        return 1.0 / self.scale


def estimate_band_voxels(V_vox: np.ndarray, F: np.ndarray, half_width: float) -> int:
    """Upper estimate of the band size: surface area (voxel²) × band thickness, plus
    the shell around every triangle's rim (tiny triangles fill whole voxels)."""
    a, b, c = V_vox[F[:, 0]], V_vox[F[:, 1]], V_vox[F[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1).sum()
    return int(area * (2 * half_width + 1) * 1.3) + 1000


def estimate_memory(band_voxels: int, resolution: int) -> int:
    """Bytes an extraction needs at its peak: ~300 per band voxel (the exact-NVF
    stage) plus 9 per grid cell (the SDF scan's dense distance and face arrays, the
    proxy's sign grid and component labels)."""
    return int(300 * band_voxels + 9 * resolution ** 3)
