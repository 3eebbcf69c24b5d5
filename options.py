"""The options of a job, each default held once and checked once, at the boundary.

Data form: frozen dataclasses. :class:`RetopoOptions` is what ``retopo`` and ``lods``
take, and what the command line, the Blender panel, the batch script, the worker's job
file and the evaluation build; :class:`TransferOptions` the same for topology transfer;
:class:`ExtractOptions` what the extraction (``extraction.pipeline.extract``) is told,
built by those two from theirs.
:meth:`RetopoOptions.params` / :meth:`RetopoOptions.from_params` are the JSON form a job
file carries. Building one raises a :class:`~triflow.errors.TriflowError` with the exact
reason when a value is out of range; the pipeline below trusts what it is given.

    >>> RetopoOptions.budget(300, resolution=128).max_faces
    300
    >>> RetopoOptions(faces=2)
    Traceback (most recent call last):
    ...
    triflow.errors.TriflowError: faces must be an integer >= 4, got 2
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass

import numpy as np

from .errors import TriflowError

#: extractions run at once (``retopo._at_once``: a budget's root thresholds, its min-faces and
#: plain candidates; their kernels release the GIL): one a core; ``set_threads`` sets it
WORKERS = os.cpu_count() or 1

#: Axes mirrored by each of the sampler's views: none, x, y, x and y (model/generate.py).
MIRRORS = ((), (0,), (1,), (0, 1))
#: Up axes an input may have. The networks learned from y-up meshes (the game assets' own
#: convention); a z-up input (Blender's world) is turned y-up for them and the result back.
UP_AXES = ("y", "z")
#: Devices: ``cpu`` is the bundled numpy runtime; the others run torch.
DEVICES = ("auto", "cpu", "cuda", "mps", "torch-cpu")
#: Under a face cap, how far (RMS, in voxels of the *model* grid) one region's vertex may
#: stand from the surface it replaces before the region keeps several vertices (the
#: QEM's ``max_error``; the cap's collapses then choose among them by geometric cost).
#: The field cannot tell vertices apart closer than ~2 model voxels, so its regions are
#: trusted only to about half of one. ``None``: one vertex per region, as the paper.
TOLERANCE = 0.5
#: ... 1.0 for an exact one (a guide's, the evaluation's ceiling) at its own grid: the proxy's
#: marching cubes alone strays up to about half a voxel from the surface the field came from,
#: so at 0.5 the test refuses collapses into the field's own vertices, and the cap then takes
#: the vertices back elsewhere (docs/experiments.md).
EXACT_TOLERANCE = 1.0
#: Pull of the QEM towards the *sampled* targets. 0: the learned targets are too rough to
#: place vertices by, the surface fit places them better (measured in docs/experiments.md);
#: they still shape the regions.
LAMBDA_T = 0.0
#: ... and towards the *guide's* targets in a topology transfer: an exact field, whose
#: targets are the guide's own vertices, is worth following.
TRANSFER_LAMBDA_T = 0.1
#: The root threshold of the watershed, in voxels of the extraction grid.
TAU = 0.5
#: After the collapses, each vertex that alone stands for a region may be placed at the
#: minimiser of its merged quadric plus this times the squared distance (voxel²) to the
#: region's target: the planes fix it across the surface, the target along it (where the
#: planes leave it wherever the last collapse did). 0 for the *sampled* field (its rough
#: targets pull vertices off the surface)…
SETTLE = 0.0
#: ... 100 for an exact one (a guide's, the evaluation's ceiling): the vertex at its target,
#: the planes only breaking ties (a merged quadric's minimiser on a rounded part lies
#: inwards); held there by the fit (:data:`EXACT_ANCHOR`). Measured in docs/experiments.md.
EXACT_SETTLE = 100.0
#: Without a face cap, a settle move that would turn a face over (the proxy's ring round the
#: vertex is not the artist's) is made with edge flips round it, each flip's two faces meeting
#: at least at this cosine (:mod:`~triflow.extraction.flips`; None: such moves are undone).
#: Under a cap the faces are the artist's size or larger, and the fit held the vertices so
#: placed where the planes fit them worse (docs/experiments.md).
SETTLE_FLIP_COSINE = 0.9
#: ... and without a cap, a region's vertex is settled where the QEM merged at most this share
#: of the region's own area more into it (a neighbour's sliver the relaxed merge took; 1.05
#: under a cap, where a region that grew stands for more than its target)
SETTLE_SLACK = 1.25
#: A guide vertex farther than this (voxels) from the surface it is transferred onto gives a
#: target that is not where its vertex stood (a previous LOD on changed geometry): its
#: region is settled with the weight below and not held by the fit.
EXACT_SNAP = 0.5
#: ... the settle of such regions: the planes and the target together (96 % of a guide
#: pushed 1.5 voxels off the surface recovered, against 88 % at :data:`EXACT_SETTLE`).
OFF_SURFACE_SETTLE = 1.0
#: How strongly the surface fit holds each settled vertex where the settle put it (per
#: vertex, as the fit's detail term): 0 for the sampled field (nothing is settled)…
ANCHOR = 0.0
#: ... 3.0 for an exact one: the fit's point-to-point terms otherwise slide the vertices
#: the settle put on the artist's off it again (docs/experiments.md).
EXACT_ANCHOR = 3.0
#: How far (‖t‖∞, voxels) a local minimum of ‖t‖ on the proxy may stand from its target and
#: still become a root (:func:`~triflow.extraction.watershed.watershed`): 3τ for the
#: sampled field (further, its noise makes roots of its own)…
REACH = 1.5
#: ... 2.5 for an exact one: a sharp tip that marching cubes rounds twice (the dense input,
#: then the proxy of it) leaves the proxy up to ~2 voxels short of its vertex.
EXACT_REACH = 2.5
#: A vertex that no proxy vertex within the reach points at (an exact field that knows
#: where its vertices stand, :attr:`~.extraction.field.NVFGrid.points`: those within the
#: reach of the input) takes as its root one of the proxy vertices nearest it this near
#: (voxels): the proxy of a foliage card's thin shell stops up to ~4 voxels short of the
#: card's corner…
UNNAMED_REACH = 4.0
#: ... the first free one of this many nearest (where several vertices of a leaf cluster
#: share a nearest proxy vertex, each takes another)
UNNAMED_CANDIDATES = 8
#: ... and where all of those are taken (a leaf cluster holds more vertices than its thin
#: shell's proxy), the proxy face nearest it within the reach is split at its closest point,
#: one vertex per face in each of this many rounds (:func:`~.extraction.watershed.split_for_points`)
UNNAMED_ROUNDS = 8
#: Hard edges (:mod:`~.extraction.creases`): a crease of the input counts where the input is
#: flat on both hands this many voxels from it (a marching-cubes step is one voxel wide)…
CREASE_PROBE = 1.5
#: ... its chains at least this long (voxels), cut where they turn by more than this (degrees)…
CREASE_MIN_LENGTH = 3.0
CREASE_TURN = 45.0
#: ... and a result vertex moves onto one within this share of its edges' mean length
#: (about the farthest a crease passes from every vertex of the faces it crosses)…
CREASE_SNAP = 0.45
#: ... (a chain's ends; its insides within this share of that, farther from a marked edge,
#: whose faces may then stand up to this many voxels from the surface: on a smooth seam the
#: vertices the fit pushed out to balance their chords move onto the surface)…
CREASE_INSIDE = 0.5
CREASE_MARKED_INSIDE = 1.0
CREASE_MARKED_SLACK = 1.0
#: ... where the surface fit holds it (per vertex, as the fit's detail term). Before the
#: QEM the proxy's strip within CREASE_STRIP voxels of a crease becomes regions of its own,
#: one per point a polyline needs to stay within CREASE_TOL voxels of the chain.
CREASE_ANCHOR = 10.0
CREASE_STRIP = 1.5
CREASE_TOL = 1.0
#: ... points closer than this (voxels) one: chains stop short of a corner where the
#: input is not flat on both hands, so three chains' ends stand about a voxel from it.
CREASE_MERGE = 3.0
#: ... a strip vertex whose crease point stands more than this (voxels) behind its face is
#: on the far side of a thin part, and not in the strip.
CREASE_SIDE = 0.5
#: ... only chains at least this long (voxels) get regions (the snap still takes the shorter).
CREASE_REGION_LENGTH = 8.0
#: ... each strip vertex's QEM quadric gains this × its area × its squared distance to the
#: crease's line.
CREASE_LINE = 10.0
#: What ``faces`` and ``max_faces`` count: triangles (the networks' and the CLI's unit), or
#: the polygons once triangle pairs are joined into quads (:mod:`~.extraction.quads`; what
#: Blender's statistics show with the panel's *Join Triangles into Quads* on).
COUNTS = ("triangles", "polygons")
#: The bundled weight sets ``weights`` may name (else it is a folder of other weights):
#: ``fine``, the default, predicts the field on the extraction's 256³ grid; ``draft`` on a
#: 64³ one, faster and coarser (model/generate.py).
WEIGHT_SETS = ("fine", "draft")
#: Mirror planes a result can be made symmetric across: the plane where that coordinate is 0.
SYMMETRY = ("x", "y", "z")
#: The panel's first Target Faces, in polygons: about what the 2,000 triangles of
#: ``RetopoOptions.faces`` show once joined, and inside the triangle counts the bundled
#: networks learned at the default quad ratio.
PANEL_FACES = 1500


def root_reach(tau: float, reach: float) -> float:
    """How far (‖t‖∞, voxels) a proxy vertex may stand from its target and still be a root:
    ``max(3τ, reach)`` (:data:`REACH`)."""
    return max(3.0 * tau, reach)


def _is_int(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, np.integer))


def _is_number(x) -> bool:
    return not isinstance(x, bool) and isinstance(x, (int, float, np.integer, np.floating))


def check_faces(name: str, faces, optional: bool = False) -> int | None:
    """``faces`` as an int ≥ 4 (``None`` too where ``optional``), else a :class:`TriflowError`."""
    if faces is None and optional:
        return None
    if not _is_int(faces) or faces < 4:
        raise TriflowError(f"{name} must be an integer >= 4, got {faces!r}")
    return int(faces)


def check_device(device) -> str:
    """``device`` lower-cased, one of :data:`DEVICES`, else a :class:`TriflowError`."""
    if not isinstance(device, str) or device.lower() not in DEVICES:
        raise TriflowError(f"device must be auto, cpu, cuda, mps or torch-cpu, got {device!r}")
    return device.lower()


def check_temperature(temperature) -> float | None:
    """``None`` (the weights' own) or a float in [0, 1], else a :class:`TriflowError`."""
    if temperature is None:
        return None
    if not _is_number(temperature) or not 0.0 <= temperature <= 1.0:
        raise TriflowError(f"temperature must lie in [0, 1], got {temperature!r}")
    return float(temperature)


def check_views(views) -> int | None:
    """``None`` (the weights' own) or ``views`` as an int in 1…len(MIRRORS), else a
    :class:`TriflowError`."""
    if views is None:
        return None
    if not _is_int(views) or not 1 <= views <= len(MIRRORS):
        raise TriflowError(f"views must be an integer from 1 to {len(MIRRORS)}, got {views!r}")
    return int(views)


def check_tolerance(tolerance) -> float | None:
    """``None`` or a number > 0 (model-grid voxels), else a :class:`TriflowError`."""
    if tolerance is None:
        return None
    if not _is_number(tolerance) or not 0.0 < tolerance < np.inf:
        raise TriflowError(f"tolerance must be a number of model-grid voxels > 0, got {tolerance!r}")
    return float(tolerance)


def tolerance_arg(text: str) -> float | None:
    """A command line's ``--tolerance``: a number, or ``none``."""
    return None if text.strip().lower() == "none" else float(text)


def _check_common(o, resolution: bool = True) -> None:
    if resolution:
        from .extraction.meshin import check_resolution
        check_resolution(o.resolution)
    if not _is_number(o.tau) or not 0.0 < o.tau < np.inf:
        raise TriflowError(f"tau must be a positive number of voxels, got {o.tau!r}")
    if not _is_number(o.lambda_t) or not 0.0 <= o.lambda_t < np.inf:
        raise TriflowError(f"lambda_t must be >= 0, got {o.lambda_t!r}")
    if not _is_number(o.settle) or not 0.0 <= o.settle < np.inf:
        raise TriflowError(f"settle must be a number >= 0 (per voxel²), got {o.settle!r}")
    if not _is_number(o.anchor) or not 0.0 <= o.anchor < np.inf:
        raise TriflowError(f"anchor must be a number >= 0, got {o.anchor!r}")
    if not _is_number(o.reach) or not 0.0 <= o.reach < np.inf:
        raise TriflowError(f"reach must be a number of voxels >= 0, got {o.reach!r}")
    check_faces("max_faces", o.max_faces, optional=True)


def _numbers(x) -> bool:
    try:
        return all(_is_number(v) for v in x)
    except TypeError:
        return False


def check_flag(name: str, value) -> bool:
    """``value`` as a bool, else a :class:`TriflowError` (a string or a number is not one)."""
    if not isinstance(value, (bool, np.bool_)):
        raise TriflowError(f"{name} must be true or false, got {value!r}")
    return bool(value)


@dataclass(frozen=True)
class RetopoOptions:
    """Everything ``retopo`` and ``lods`` can be told, with its default.

    ``faces`` conditions the model (for LODs, each budget does); ``max_faces`` is a hard
    cap and ``match_faces`` adds vertices where the field implies fewer than 90 % of
    ``faces`` (:meth:`budget`: both, the Blender panel's mode); ``steps``,
    ``temperature`` and ``views`` (``None``: what the weights record) steer the sampler;
    ``tau``, ``lambda_t``, ``tolerance``, ``settle``, ``anchor`` and ``reach`` the extraction (how far
    it trusts the field's targets: :data:`SETTLE`, :data:`REACH`; :meth:`exact` for an exact
    field); ``up`` is the input's up axis; ``one_sheet``: open parts of the input (a leaf,
    a cloth, a card), which the band thickens into shells, come back as one sheet with a
    boundary, wound as the input (:mod:`~.extraction.sheets`), not as the closed shell.

    ``count`` (:data:`COUNTS`) is what ``faces`` and ``max_faces`` count; with
    ``"polygons"`` the model is conditioned on the triangles that many polygons take at
    the asked quad ratio, and the cap and the match hold for the joined result (each
    re-extraction of the one field, :func:`~.retopo.retopo`). ``condition``: the triangle
    count the model is conditioned on instead (``None``: from ``faces``), so that a redo
    with a new budget re-extracts the field already sampled. ``hard_edges`` (degrees; 0: off):
    the input's creases sharper than that are followed by the result's edges
    (:mod:`~.extraction.creases`). ``swaps``: the fit also swaps edges towards the
    input (:mod:`~.extraction.swaps`). ``weights``: a bundled set (:data:`WEIGHT_SETS`; ``None``:
    ``fine``) or a folder of other weights."""

    faces: int = 2000
    max_faces: int | None = None
    match_faces: bool = False
    quad_ratio: float = 0.95
    resolution: int = 256
    seed: int = 0
    device: str = "auto"
    weights: str | None = None
    steps: int | None = None
    temperature: float | None = None
    views: int | None = None
    tau: float = TAU
    lambda_t: float = LAMBDA_T
    tolerance: float | None = TOLERANCE
    up: str = "y"
    settle: float = SETTLE
    anchor: float = ANCHOR
    reach: float = REACH
    one_sheet: bool = True
    count: str = "triangles"
    condition: int | None = None
    symmetry: str | None = None
    local_frame: tuple | None = None
    hard_edges: float = 0.0
    swaps: bool = True

    def __post_init__(self):
        if self.symmetry is not None and self.symmetry not in SYMMETRY:
            raise TriflowError(f"symmetry must be 'x', 'y', 'z' or none, got {self.symmetry!r}")
        if self.local_frame is not None:
            M = np.asarray(self.local_frame, dtype=np.float64) if _numbers(self.local_frame) else None
            if M is None or M.shape != (16,) or not np.isfinite(M).all() or abs(np.linalg.det(M.reshape(4, 4))) < 1e-12:
                raise TriflowError("local_frame must be 16 finite numbers, an invertible 4×4 matrix by rows")
            object.__setattr__(self, "local_frame", tuple(float(v) for v in M))
        if not _is_number(self.hard_edges) or not 0.0 <= self.hard_edges < 180.0:
            raise TriflowError(f"hard_edges must be an angle in [0, 180) degrees (0: off), got {self.hard_edges!r}")
        check_faces("faces", self.faces)
        check_faces("condition", self.condition, optional=True)
        if not isinstance(self.count, str) or self.count not in COUNTS:
            raise TriflowError(f"count must be 'triangles' or 'polygons', got {self.count!r}")
        if not _is_number(self.quad_ratio) or not 0.0 <= self.quad_ratio <= 1.0:
            raise TriflowError(f"quad ratio must lie in [0, 1], got {self.quad_ratio!r}")
        if self.steps is not None and (not _is_int(self.steps) or not 1 <= self.steps <= 1000):
            raise TriflowError(f"steps must be an integer in [1, 1000], got {self.steps!r}")
        if not _is_int(self.seed) or self.seed < 0:
            raise TriflowError(f"seed must be an integer >= 0, got {self.seed!r}")
        check_device(self.device)
        if self.weights is not None and (not isinstance(self.weights, str) or not self.weights):
            raise TriflowError(f"weights must be {', '.join(WEIGHT_SETS)} or a folder, got {self.weights!r}")
        if not isinstance(self.up, str) or self.up not in UP_AXES:
            raise TriflowError(f"up must be 'y' or 'z', got {self.up!r}")
        check_flag("match_faces", self.match_faces)
        check_flag("one_sheet", self.one_sheet)
        check_flag("swaps", self.swaps)
        check_temperature(self.temperature)
        check_views(self.views)
        check_tolerance(self.tolerance)
        _check_common(self)

    @classmethod
    def budget(cls, faces: int, **options) -> "RetopoOptions":
        """The panel's mode: ``faces`` is a target (matched to 90–100 %) and a hard cap."""
        return cls(faces=faces, **options).as_budget()

    @property
    def conditioned_on(self) -> int:
        """The triangle count the model is conditioned on: ``condition``, else ``faces``
        (counting triangles) or the triangles ``faces`` polygons take at ``quad_ratio``
        (``quads / (quads + triangles)``: a mesh of P polygons has P·(1 + ratio) triangles)."""
        if self.condition is not None:
            return self.condition
        if self.count == "triangles":
            return self.faces
        return max(4, int(round(self.faces * (1.0 + self.quad_ratio))))

    def exact(self) -> "RetopoOptions":
        """These options with the extraction trusting the targets as an exact field's
        (a guide's, the evaluation's ceiling): as topology transfer does, but for the
        geometry tolerance under a budget (:data:`EXACT_TOLERANCE`; transfer passes none)."""
        return self.replace(lambda_t=TRANSFER_LAMBDA_T, settle=EXACT_SETTLE, anchor=EXACT_ANCHOR,
                            reach=EXACT_REACH, tolerance=EXACT_TOLERANCE)

    def as_budget(self) -> "RetopoOptions":
        """These options in the panel's mode (:meth:`budget`) for their own ``faces``."""
        return self.replace(max_faces=self.faces, match_faces=True)

    def replace(self, **changes) -> "RetopoOptions":
        """A copy with ``changes`` (checked like a new one)."""
        return dataclasses.replace(self, **changes)

    def params(self) -> dict:
        """The JSON form (a job file's ``params``)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_params(cls, params: dict) -> "RetopoOptions":
        """Options from their JSON form; an unknown key is an error."""
        return _from_params(cls, params)


@dataclass(frozen=True)
class TransferOptions:
    """What topology transfer can be told: the extraction grid, the root threshold, the
    pull towards the guide's vertices, a hard cap, and how far the guide's exact targets
    are trusted (``settle``, ``anchor``, ``reach``: :data:`EXACT_SETTLE`, :data:`EXACT_ANCHOR`,
    :data:`EXACT_REACH`), and
    whether open sheets come back as one sheet (``one_sheet``)."""

    resolution: int = 256
    tau: float = TAU
    lambda_t: float = TRANSFER_LAMBDA_T
    max_faces: int | None = None
    settle: float = EXACT_SETTLE
    anchor: float = EXACT_ANCHOR
    reach: float = EXACT_REACH
    one_sheet: bool = True

    def __post_init__(self):
        _check_common(self)
        check_flag("one_sheet", self.one_sheet)

    def params(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_params(cls, params: dict) -> "TransferOptions":
        return _from_params(cls, params)


#: Every field's default, for the places that must state them before building an object
#: (the Blender properties' defaults, argparse's).
DEFAULTS = {f.name: f.default for f in dataclasses.fields(RetopoOptions)}


@dataclass(frozen=True)
class ExtractOptions:
    """What one extraction is told (``extraction.pipeline.extract``), in voxels of the
    extraction grid: ``tau`` the root threshold; ``lambda_t`` the pull towards the
    targets; ``max_faces`` a hard cap; ``min_faces`` where the region collapses stop;
    ``max_error`` (voxel², mean square) the costliest region collapse allowed;
    ``cap_finish`` the cap's finishing passes' facing cosine; ``smooth`` the bilateral
    filter; ``fit`` the surface fit; ``settle`` the final placement's pull to the targets
    (:data:`SETTLE`; 0: where the collapses left each vertex); ``anchor`` how strongly the fit
    holds the settled vertices there (:data:`ANCHOR`); ``reach`` the watershed's
    farthest extra root (:data:`REACH`); ``swaps`` the fit's edge swaps towards ``surface``
    (:mod:`~.extraction.swaps`; topology transfer keeps the guide's faces without them)."""

    tau: float = TAU
    lambda_t: float = TRANSFER_LAMBDA_T
    max_faces: int | None = None
    min_faces: int | None = None
    max_error: float = float("inf")
    cap_finish: float | None = None
    smooth: bool = True
    fit: bool = True
    settle: float = SETTLE
    anchor: float = ANCHOR
    reach: float = REACH
    swaps: bool = True

    def __post_init__(self):
        _check_common(self, resolution=False)
        check_flag("swaps", self.swaps)
        if self.min_faces is not None and (not _is_int(self.min_faces) or self.min_faces < 0):
            raise TriflowError(f"min_faces must be an integer >= 0, got {self.min_faces!r}")
        if not _is_number(self.max_error) or not self.max_error > 0:
            raise TriflowError(f"max_error must be a number > 0 (voxels²), got {self.max_error!r}")
        if self.cap_finish is not None and (not _is_number(self.cap_finish) or not -1.0 <= self.cap_finish <= 1.0):
            raise TriflowError(f"cap_finish must be a cosine in [-1, 1], got {self.cap_finish!r}")

    def replace(self, **changes) -> "ExtractOptions":
        return dataclasses.replace(self, **changes)


def _from_params(cls, params: dict):
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - names)
    if unknown:
        raise TriflowError(f"unknown option {unknown[0]!r} (known: {', '.join(sorted(names))})")
    return cls(**params)
