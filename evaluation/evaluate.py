"""``python -m triflow.evaluation.evaluate``: TriFlow beside its peers, in numbers and pictures.

Data form: mesh files in (artist meshes, or dense meshes with ``--faces``); out, in
``--out``: ``results.csv`` (one row per input and method, rewritten after every input),
``summary.md`` (per method and metric: mean and median, failures, valences, every
definition written out), ``sheets/<input>.png`` (reference, then each method, shaded
with a black wireframe through one camera) and ``summary.png`` (the sheets as one grid).

Two parts.

1. **Networks** (validation split only): :func:`model.quality.network_quality` on the
   prepared samples of the validation meshes that pass the training filters (the same
   ``--limit``/``--seed`` subset): the NVF direction cosines — all band voxels, near a
   vertex, tangential — of the sampled model, the VAE's reconstruction and the two
   geometric baselines, and the SDF autoencoder's error.
2. **End to end**: every method gets the same dense mesh and the same triangle budget:
   TriFlow's ``retopo`` (no cap), "triflow (budget)" (the same sampled field
   extracted as the Blender operator does), and the peers of :data:`PEERS` —
   fast-simplification, meshoptimizer's ``simplify`` (unbounded error), Instant Meshes
   and Blender's QuadriFlow (each asked for budget / 2 quads), ACVD (budget / 2
   clusters) and Blender's Decimate (collapse). A peer whose module is missing is
   skipped with a note in the summary; a peer that raises or refuses is a *failed* row.
   The metrics and their definitions are :data:`METRICS` (also written into summary.md);
   wall time and peak memory come from :class:`measured`. ``--ceiling`` adds two rows
   that take the artist mesh's exact NVF at the model grid in place of the network's
   (:func:`exact_field`): the most a perfect network at that grid could reach through
   the same extraction; and two more with the exact NVF at the extraction grid itself (the
   extraction's own ceiling). In reference mode the artist mesh and the dense input are
   rows too, and the summary gives each method's Chamfer ÷ Decimate's per input (median),
   also over the *faithful* inputs (one closed part, densified within 0.00025).

Inputs: without any, the committed split's validation meshes. In reference mode (the
default, ``--reference``) each input is an artist mesh: it is densified (marching cubes
of its SDF at ``--densify``³, default 256), the budget is its triangle count and every
output is compared with it. With ``--faces N`` the inputs are the dense meshes, the
budget is N and outputs are compared with their input. ``--limit K --seed S`` takes a
seeded subset; ``--resume`` skips the inputs already in results.csv.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np

from ..errors import TriflowError
from ..extraction import metrics
from ..extraction.meshfile import read_mesh
from ..extraction.meshin import check_mesh
from ..training.split import DEFAULT_DATA, SPLIT_FILE, read_split, validation_files  # noqa: F401  (the split's, re-used)
from .peers import PEERS, available_peers  # noqa: F401  (PEERS: the module doc's peers)
from ..options import TOLERANCE, ExtractOptions, RetopoOptions, tolerance_arg

class measured:
    """Wall time and peak memory of the ``with`` block: ``.seconds`` and ``.peak_mib``.

    Where ``/proc/self/status`` exists (Linux), the peak resident set size during the
    block above the resident size at its start, by :class:`.bench.PeakRSS` (the
    kernel's high-water mark reset at entry, else resident size sampled every 10 ms),
    so memory of C/C++ libraries counts; the freed heap is trimmed first. Elsewhere,
    the peak of the allocations Python's ``tracemalloc`` sees (numpy's included, C++
    libraries' not). ``.how`` says which: "rss" or "tracemalloc"."""

    def __enter__(self):
        self.how = "rss" if os.path.exists("/proc/self/status") else "tracemalloc"
        if self.how == "rss":
            from .bench import PeakRSS
            _trim_heap()
            self._rss = PeakRSS().__enter__()
        else:
            import tracemalloc
            tracemalloc.start()
            tracemalloc.reset_peak()
        self._t0 = time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.seconds = time.perf_counter() - self._t0
        if self.how == "rss":
            self._rss.__exit__(*exc)
            self.peak_mib = self._rss.peak / 2**20
        else:
            import tracemalloc
            self.peak_mib = tracemalloc.get_traced_memory()[1] / 2**20
            tracemalloc.stop()


def _trim_heap() -> None:
    """Give freed heap memory back to the system (glibc ``malloc_trim``), so a method's
    allocations show in the resident size instead of reusing pages an earlier one freed."""
    import ctypes
    import ctypes.util
    try:
        ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):
        pass


_WARM: set = set()


def warm_up(models, peers: dict) -> None:
    """Run every method once on a tiny mesh (per process), so no method's first
    measured call pays imports, library set-up or numba's cache loading."""
    from ..examples import beveled_cube
    from ..retopo import retopo
    V, F = beveled_cube()
    if "triflow" not in _WARM:
        retopo(V, F, RetopoOptions(faces=40, resolution=64, steps=2), models=models)
        _WARM.add("triflow")
    for name, fn in peers.items():
        if name not in _WARM:
            try:
                fn(V, F, 20)
            except Exception:       # its real calls record their own failures
                pass
            _WARM.add(name)


def mesh_metrics(V, F, Vref, Fref, budget) -> dict:
    """The per-output numbers of the module doc."""
    if len(F) == 0:
        return {"faces": 0, "manifold": False, "face_error": -1.0, "chamfer": float("nan"),
                "hausdorff": float("nan"), "quad_ratio": 0.0, "slivers": 1.0, "valence_hist": ""}
    es = metrics.edge_stats(F)
    ch, hd = metrics.chamfer_hausdorff(V, F, Vref, Fref, n_samples=10000, seed=0)
    hist = metrics.valence_histogram(F, 12)
    return {"faces": int(len(F)), "manifold": es["nonmanifold_edge_ratio"] == 0.0,
            "face_error": (len(F) - budget) / budget, "chamfer": float(ch), "hausdorff": float(hd),
            "quad_ratio": float(metrics.quad_ratio(V, F)), "slivers": metrics.sliver_share(V, F),
            "valence_hist": " ".join(map(str, hist))}


# ---------------------------------------------------------------- end to end
def evaluate_file(path, models, densify_res=256, resolution=256, steps=None, seed=0,
                  sheet_dir: str | None = None, faces: int | None = None,
                  temperature: float | None = None, peers: list[str] | None = None,
                  ceiling: bool = False, control: bool = True,
                  tolerance: float | None = TOLERANCE) -> list[dict]:
    """Rows (one per method) for one input; with ``sheet_dir``, also its contact sheet
    ``sheet_dir/<name>.png`` (reference, dense input, each method; one camera).

    Without ``faces`` the input is an artist mesh (reference mode): it is densified at
    ``densify_res``³ and the budget is its own triangle count. With ``faces`` the input
    *is* the dense mesh, the budget is ``faces`` and outputs are compared with it.
    ``peers``: the names of :data:`PEERS` to run (default: every available one).
    ``ceiling`` (reference mode only) adds the :data:`EXACT` rows: the artist mesh's own
    NVF at the model grid in place of the network's, through the same extraction — what a
    perfect network at that grid would reach. ``control`` adds the :data:`NO_FIELD` row:
    the budget met by the same proxy, QEM and surface fit without any field."""
    from ..extraction.pipeline import densify, extract
    from ..retopo import retopo
    if ceiling and faces is not None:
        raise TriflowError("the ceiling needs the artist mesh: reference mode only")
    Vref, Fref = check_mesh(*read_mesh(path))
    if faces is None:
        budget = len(Fref)
        Vd, Fd = densify(Vref, Fref, densify_res)
        outputs = {"artist mesh": (Vref, Fref), "dense input": (Vd, Fd)}
    else:
        budget, (Vd, Fd) = int(faces), (Vref, Fref)
        outputs = {"input": (Vref, Fref)}
    name = os.path.splitext(os.path.basename(path))[0]
    chosen, _ = available_peers()
    if peers is not None:
        chosen = {k: v for k, v in chosen.items() if k in peers}
    warm_up(models, chosen)
    rows, reuse = [], {}
    base = RetopoOptions(faces=budget, resolution=resolution, steps=steps, seed=seed, temperature=temperature,
                         tolerance=tolerance)

    def run(method, fn, catch):
        """One method under :class:`measured` (its metrics computed outside the timing)."""
        row, outputs[method] = {"method": method}, None
        with measured() as m:
            try:
                Vs, Fs, extra = fn()
            except catch as exc:     # a method's own failure is a recorded result, not a crash
                row["failed"] = f"{type(exc).__name__}: {exc}"
        if "failed" not in row:
            try:
                row.update(mesh_metrics(Vs, Fs, Vref, Fref, budget), **extra)
                outputs[method] = (Vs, Fs)
            except ValueError as exc:           # e.g. an output without area
                row["failed"] = f"unmeasurable output: {exc}"
        row.update(seconds=m.seconds, peak_mib=m.peak_mib)
        rows.append(row)

    def triflow():
        r = retopo(Vd, Fd, base, models=models, reuse=reuse)
        return r.V, r.F, {f"t_{k}": v for k, v in r.timings.items()}

    def matched():   # the same field, as the Blender operator uses it: matched to the budget, capped at it
        if not reuse:
            raise TriflowError("no sampled field to match: the unconstrained run failed")
        r = retopo(Vd, Fd, base.as_budget(), models=models, reuse=reuse)
        return r.V, r.F, {}

    def no_field():  # the control: the same proxy and extraction with every vertex a region
        if not reuse:
            raise TriflowError("no proxy: the unconstrained run failed")
        ex = extract(reuse["sdf_e"], None, ExtractOptions(max_faces=budget), proxy=reuse["proxy"],
                     surface=reuse["surface"])
        return ex.V, ex.F, {}

    run("triflow", triflow, TriflowError)
    run(MATCHED, matched, TriflowError)
    rows[-1]["seconds"] += rows[0]["seconds"]          # it needs the first run's field
    rows[-1]["peak_mib"] = max(rows[-1]["peak_mib"], rows[0]["peak_mib"])
    if control:
        run(NO_FIELD, no_field, TriflowError)
    if ceiling:     # the artist mesh's own field at the model grid and at the extraction's, unconstrained and matched
        def ceiling_run(exact, reuse_x, cap):
            r = retopo(Vd, Fd, base.replace(steps=None, seed=0, temperature=None, **cap).exact(), models=models,
                       reuse=reuse_x, nvf=exact)
            return r.V, r.F, {}
        for names, at in ((EXACT, None), (exact_rows(resolution), resolution)):
            exact, reuse_x = exact_field(Vref, Fref, at, (Vd, Fd)), {}
            for method, cap in zip(names, ({}, {"max_faces": budget, "match_faces": True})):
                run(method, lambda exact=exact, reuse_x=reuse_x, cap=cap: ceiling_run(exact, reuse_x, cap),
                    TriflowError)
    for peer, fn in chosen.items():
        run(peer, lambda fn=fn: (*fn(Vd, Fd, budget), {}), Exception)
    if faces is None:                # the floors: the artist mesh (the quad-ratio target) and the dense input
        rows[:0] = [{"method": m, **mesh_metrics(*outputs[m], Vref, Fref, budget)} for m in REFERENCE_ROWS]
    faithful = faces is None and one_closed_part(Vref, Fref) and rows[1]["chamfer"] < FAITHFUL_DENSE
    for r_ in rows:
        r_.update(input=name, budget=budget, dense_faces=len(Fd), faithful=faithful)
    if sheet_dir:
        write_sheet(os.path.join(sheet_dir, f"{name}.png"), outputs, rows)
    return rows


#: reference mode's rows of the meshes themselves: the artist mesh (Chamfer 0, the quad-ratio
#: target) and the dense input every method gets (its Chamfer is an error every method shares)
REFERENCE_ROWS = ("artist mesh", "dense input")
#: an input is *faithful* when its artist mesh is one closed part and the dense input lies
#: within this Chamfer of it (the densification loses nothing every method would share)
FAITHFUL_DENSE = 0.00025
#: the clean set's largest artist mesh (:func:`clean_files`; one of 9,706 triangles would take
#: as long as the rest together)
CLEAN_MOST_FACES = 5000
#: how the summary's header names the clean set
CLEAN_SET = "meshes of the clean set (every artist mesh of the data that is one closed part, either split)"
#: the peer the per-mesh Chamfer ratio divides by, counted where it lands within this of the budget
RATIO_PEER, RATIO_FACE_ERROR = "blender decimate", 0.02


def one_closed_part(V, F) -> bool:
    """Whether ``V (n,3)``, ``F (m,3)`` is one connected, closed, edge-manifold surface once
    vertices at the same place are welded (artist meshes split them along UV seams)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    V, F = np.asarray(V, np.float64), np.asarray(F, np.int64)
    size = max(float(np.ptp(V[np.unique(F)], axis=0).max()), 1e-300)
    _, weld = np.unique(np.round(V / size * 1e6).astype(np.int64), axis=0, return_inverse=True)
    F = weld.reshape(-1)[F]
    F = F[(F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])]
    if len(F) == 0:
        return False
    es = metrics.edge_stats(F)
    if es["boundary_edge_ratio"] or es["nonmanifold_edge_ratio"]:
        return False
    used, G = np.unique(F, return_inverse=True)
    G = G.reshape(-1, 3)
    e = np.concatenate([G[:, [0, 1]], G[:, [1, 2]]])
    n = len(used)
    return connected_components(coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)))[0] == 1


def chamfer_ratios(rows, method: str, faithful_only: bool = False) -> np.ndarray:
    """Per input, ``method``'s Chamfer ÷ :data:`RATIO_PEER`'s, over the inputs where both
    succeeded and the peer landed within :data:`RATIO_FACE_ERROR` of the budget."""
    peer = {r.get("input"): r for r in rows if r["method"] == RATIO_PEER and "failed" not in r
            and abs(float(r["face_error"])) <= RATIO_FACE_ERROR and float(r["chamfer"]) > 0}
    return np.array([float(r["chamfer"]) / float(peer[r.get("input")]["chamfer"]) for r in rows
                     if r["method"] == method and "failed" not in r and r.get("input") in peer
                     and (bool(r.get("faithful")) or not faithful_only)], float)


def exact_field(V, F, resolution: int | None = None, dense=None):
    """``nvf(sdf) → NVFGrid`` for :func:`.retopo.retopo`: the exact NVF of the mesh
    ``V (n,3) float64, F (m,3) int64`` (world units) at the band's voxel centres, on the
    model's grid or (``resolution``) on that one; its vertex points (the roots of the
    vertices no voxel points at) on ``dense`` (the input ``(Vd, Fd)`` the band is
    of; default the mesh itself): those within the exact field's reach of it, as they stand."""
    from ..extraction.field import NVFGrid, vertex_points
    from ..extraction.nvf import mesh_nvf
    from ..options import EXACT_REACH, TAU, root_reach
    Vd, Fd = (V, F) if dense is None else dense

    def nvf(sdf):
        Vv = sdf.frame.to_voxel(V)
        X, vid = mesh_nvf(Vv, F, sdf.centres())
        points = vertex_points(Vv, F, sdf.frame.to_voxel(Vd), Fd, root_reach(TAU, EXACT_REACH), snap=False)
        return NVFGrid(np.asarray(sdf.coords, np.int32), X, sdf.frame, vid, points=points)
    nvf.resolution = resolution
    return nvf


#: the short labels of the pictures (a caption holds ~30 characters)
SHORT = {"fast-simplification": "fast-simpl", "blender decimate": "decimate",
         "blender quadriflow": "quadriflow"}
MATCHED = "triflow (budget)"
SHORT[MATCHED] = "triflow budget"
#: the control row: TriFlow's extraction without a field (a plain QEM to the budget on the
#: same proxy, then the surface fit) — what the field adds, end to end
NO_FIELD = "qem, no field"
#: the ceiling's rows (``--ceiling``): unconstrained and as the operator extracts, at the model
#: grid; :func:`exact_rows` names those at the extraction grid
EXACT = ("exact field", "exact field (budget)")
SHORT[EXACT[1]] = "exact budget"


def exact_rows(resolution: int) -> tuple[str, str]:
    """The ceiling's rows at the extraction grid ``resolution``³ (the field the extraction
    itself could be handed)."""
    names = (f"exact field {resolution}", f"exact field {resolution} (budget)")
    SHORT[names[0]], SHORT[names[1]] = f"exact {resolution}", f"exact {resolution} budget"
    return names


def write_sheet(path: str, outputs: dict, rows: list[dict], size: int = 256) -> None:
    """One row of pictures: each mesh of ``outputs`` ({label: (V, F) or None for a
    failed method}) through the first mesh's camera, captioned with its triangle count
    and Chamfer; a failed method is a blank picture captioned "failed"."""
    from .render import View, caption, render, sheet, write_png
    ref = next(iter(outputs.values()))
    view = View.fit(ref[0][np.unique(ref[1])])
    by = {r["method"]: r for r in rows}
    imgs, caps = [], []
    for label, mesh in outputs.items():
        r = by.get(label, {})
        if mesh is None:
            blank = np.full((size, size, 3), 255, np.uint8)
            caption(blank, "failed", size // 2 - 24, size // 2 - 5)
            imgs.append(blank)
            caps.append([SHORT.get(label, label), "failed"])
            continue
        imgs.append(render(*mesh, view, size))
        sub = f"{len(mesh[1])} tris" + (f" ch {r['chamfer']:.4f}" if "chamfer" in r else "")
        caps.append([SHORT.get(label, label), sub])
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    write_png(path, sheet(imgs, caps, columns=SHEET_COLUMNS))


#: pictures per row of a contact sheet
SHEET_COLUMNS = 5


def write_grid(path: str, sheets: list[tuple[str, str]], labels: list[str], rows: int = 12,
               size: int = 256, strip: int = 30) -> None:
    """The summary grid: up to ``rows`` contact sheets (``[(input name, sheet path)]``,
    pictures of ``size`` px under ``strip`` px captions, :data:`SHEET_COLUMNS` a row),
    one input per line at half size, with one header of method ``labels`` and a name
    strip per input instead of the captions."""
    from .render import caption, read_png, write_png
    cells = []
    for name, sp in sheets[:rows]:
        im = read_png(sp)
        pics = [im[r * (size + strip) + strip:(r + 1) * (size + strip), c * size:(c + 1) * size]
                for r in range(im.shape[0] // (size + strip)) for c in range(im.shape[1] // size)]
        line = np.concatenate(pics[:len(labels)], axis=1).astype(np.float32)
        h, w = line.shape[0] // 2 * 2, line.shape[1] // 2 * 2
        line = line[:h, :w].reshape(h // 2, 2, w // 2, 2, 3).mean((1, 3)).astype(np.uint8)
        cells.append((name, line))
    if not cells:
        return
    width = max(c.shape[1] for _, c in cells)
    cell = size // 2
    head = np.full((16, width, 3), 255, np.uint8)
    for k, lab in enumerate(labels):
        caption(head, lab[: cell // 8 - 1], k * cell + 4, 3)
    parts = [head]
    for name, im in cells:
        band = np.full((14, width, 3), 235, np.uint8)
        caption(band, name[: width // 8], 4, 2)
        body = np.full((im.shape[0], width, 3), 255, np.uint8)
        body[:, :im.shape[1]] = im
        parts += [band, body]
    write_png(path, np.concatenate(parts))


#: (key, column, format, definition) of the numbers summarised per method
METRICS = [
    ("face_error", "face error", "{:+.1%}",
     "(triangles out − budget) / budget; \\|face error\\| is its absolute value"),
    ("chamfer", "Chamfer", "{:.5f}",
     "mean two-sided distance between the output and the artist mesh (reference mode) or the "
     "input: 10,000 area-uniform samples on each, exact point-to-triangle distances, both meshes "
     "scaled so the reference's bounding box has longest side 1 (`extraction.metrics.chamfer_hausdorff`)"),
    ("hausdorff", "Hausdorff", "{:.4f}", "the largest of those sampled distances, same units"),
    ("quad_ratio", "quad ratio", "{:.3f}",
     "share of the triangles that pair into near-planar (≤ 5°) convex quads in a maximum "
     "matching, as in the TriFlow paper (`extraction.metrics.quad_ratio`)"),
    ("slivers", "slivers", "{:.1%}", "share of triangles whose smallest angle is below 10°"),
    ("seconds", "seconds", "{:.2f}", "wall time of the method alone on this machine (metrics not included)"),
    ("peak_mib", "peak MiB", "{:.0f}",
     "peak resident memory during the method above the process's resident memory at its "
     "start (Linux: the kernel's high-water mark, reset per method, or the resident size sampled "
     "every 10 ms where it cannot be reset; elsewhere the peak of "
     "the allocations Python's tracemalloc sees)"),
]
VALENCE_BINS = ["≤2", "3", "4", "5", "6", "7", "≥8"]


def _valence_shares(rows) -> list[float]:
    """Pooled vertex-valence histogram of ``rows`` as shares of :data:`VALENCE_BINS`."""
    tot = np.zeros(13)
    for r in rows:
        if r.get("valence_hist"):
            tot += np.array(str(r["valence_hist"]).split(), float)
    tot /= max(tot.sum(), 1.0)
    return [float(tot[:3].sum()), *map(float, tot[3:8]), float(tot[8:].sum())]


def summarise(rows) -> list[dict]:
    """Per method: inputs, failed, outputs with 0 non-manifold edges, and for every key
    of :data:`METRICS` its mean and median over the successful outputs (``<key>_mean``,
    ``<key>_median``), the mean absolute face error, and the pooled valence shares."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        ok = [r for r in rs if "failed" not in r]
        s = {"method": m, "inputs": len(rs), "failed": len(rs) - len(ok),
             "manifold": sum(bool(r["manifold"]) for r in ok)}
        for key, *_ in METRICS:
            v = np.array([float(r[key]) for r in ok if key in r], float)
            v = v[np.isfinite(v)]
            s[f"{key}_mean"] = float(v.mean()) if len(v) else float("nan")
            s[f"{key}_median"] = float(np.median(v)) if len(v) else float("nan")
        fe = np.array([float(r["face_error"]) for r in ok], float)
        s["face_error_mean_abs"] = float(np.abs(fe).mean()) if len(fe) else float("nan")
        s["valence"] = _valence_shares(ok)
        for key, only in (("ratio", False), ("ratio_faithful", True)):
            v = chamfer_ratios(rows, m, only)
            s[key], s[key + "_n"] = (float(np.median(v)) if len(v) else float("nan")), len(v)
        out.append(s)
    return out


def _fmt(fmt: str, v: float) -> str:
    return "—" if not np.isfinite(v) else fmt.format(v)


def table(summ: list[dict]) -> str:
    """The per-method table (mean / median per metric) as markdown."""
    head = ["method", "inputs", "failed", "0 non-manifold edges", "\\|face error\\| mean"]
    head += [f"{col} mean / median" for _, col, _, _ in METRICS]
    ratios = any(s["ratio_n"] for s in summ)
    if ratios:
        head += ["Chamfer ÷ Decimate, median (inputs)", "the same, faithful inputs"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for s in summ:
        ok = s["inputs"] - s["failed"]
        cells = [s["method"], str(s["inputs"]), str(s["failed"]), f"{s['manifold']} / {ok}",
                 _fmt("{:.1%}", s["face_error_mean_abs"])]
        cells += [f"{_fmt(fmt, s[key + '_mean'])} / {_fmt(fmt, s[key + '_median'])}"
                  for key, _, fmt, _ in METRICS]
        if ratios:
            cells += [f"{_fmt('{:.2f}', s[k])} ({s[k + '_n']})" for k in ("ratio", "ratio_faithful")]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def valence_table(summ: list[dict]) -> str:
    """Pooled vertex valences per method as markdown (shares of all output vertices)."""
    lines = ["| method | " + " | ".join(f"valence {b}" for b in VALENCE_BINS) + " |",
             "|" + "---|" * (len(VALENCE_BINS) + 1)]
    for s in summ:
        lines.append(f"| {s['method']} | " + " | ".join(f"{v:.1%}" for v in s["valence"]) + " |")
    return "\n".join(lines) + "\n"


def markdown(net: dict | None, summ: list[dict], stage_times: dict, header: str, notes=()) -> str:
    lines = ["# TriFlow evaluation", "", header, ""]
    if net:
        from .quality import markdown as skill
        lines += ["## Networks (validation samples at the model grid)", "",
                  skill(net, f"{net['samples']} filtered validation samples; direction cosines "
                             "of the NVF (definitions: `evaluation/quality.py`)"), ""]
    lines += ["## End to end (every method: the same dense input, the same triangle budget)", "",
              table(summ), "Vertex valences (all outputs pooled; a regular quad mesh has valence 4, a "
              "regular triangle mesh 6):", "", valence_table(summ)]
    if stage_times:
        lines += ["TriFlow mean CPU time per stage (s): " +
                  ", ".join(f"{k} {v:.2f}" for k, v in stage_times.items()), ""]
    lines += ["## Definitions", "",
              "- *failed*: the method raised (a refusal included) or returned nothing measurable; its "
              "other columns are over the successful outputs only.",
              "- *0 non-manifold edges*: outputs in which every edge has at most two triangles."]
    lines += [f"- *{col}*: {d}." for _, col, _, d in METRICS]
    lines += ["- *valence*: the number of edges at a vertex.",
              f"- *{MATCHED}*: TriFlow's sampled field extracted as the Blender operator does it "
              "(root thresholds raised until at least 90 % of the budget, and if that falls short the "
              "region collapses stopped at the budget; regions keep vertices beyond the geometry "
              "tolerance; capped at it: the smallest whole parts are left out when the collapses alone "
              "cannot reach it); its time includes the first run's."]
    if any(s["method"] == NO_FIELD for s in summ):
        lines += [f"- *{NO_FIELD}*: the control — TriFlow's own extraction (the same proxy, QEM and "
                  "surface fit) with every proxy vertex its own region: a plain quadric decimation to the "
                  "budget, no network and no field. What the field adds is the difference to it; its "
                  "time excludes the proxy's."]
    if any(s["method"] in EXACT for s in summ):
        lines += [f"- *{EXACT[0]}*, *{EXACT[1]}*: the ceiling of the model grid — the artist mesh's own "
                  "NVF at the model's band voxels in place of the network's sampled field, through the "
                  "same extraction (trusting its targets as topology transfer does: `RetopoOptions.exact`), "
                  "unconstrained and as the operator does it."]
    if any(s["method"].startswith("exact field ") for s in summ):
        lines += ["- *exact field R*, *exact field R (budget)*: the ceiling of the extraction itself — the "
                  "artist mesh's own NVF at the extraction grid's band voxels (R³), unconstrained and as the "
                  "operator does it: what a perfect network at that grid would reach."]
    if any(s["method"] in REFERENCE_ROWS for s in summ):
        lines += [f"- *{REFERENCE_ROWS[0]}*, *{REFERENCE_ROWS[1]}*: the meshes themselves, measured like "
                  "the outputs: the artist mesh is the quad-ratio target; the dense input's Chamfer is an "
                  "error every method shares.",
                  f"- *Chamfer ÷ Decimate*: per input, the method's Chamfer over Blender Decimate's on the "
                  f"same input, median over the inputs where Decimate lands within {RATIO_FACE_ERROR:.0%} of "
                  f"the budget (how many, in brackets); *faithful inputs*: those whose artist mesh is one "
                  f"closed part and whose dense input lies within Chamfer {FAITHFUL_DENSE} of it."]
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def with_peer_rows(rows: list[dict], earlier: list[dict]) -> tuple[list[dict], list[str]]:
    """``rows`` with, after each input's own, the rows of :data:`PEERS` that ``earlier`` (a
    ``results.csv`` of the same inputs) holds for it, with the same budget and dense input, and
    ``rows`` lack, marked faithful as the input is; and the inputs ``earlier`` has none for."""
    by: dict = {}
    for r in rows:
        by.setdefault(r["input"], []).append(r)
    out, lacking = [], []
    for name, own in by.items():
        have = {r["method"] for r in own}
        same = lambda r: all(r.get(k) == own[0].get(k) for k in ("input", "budget", "dense_faces"))  # noqa: E731
        add = [{**r, "faithful": own[0].get("faithful", False)} for r in earlier
               if same(r) and r["method"] in PEERS and r["method"] not in have]
        if not add and not have & set(PEERS):
            lacking.append(name)
        out += own + add
    return out, lacking


def _write_csv(path: str, rows: list[dict]) -> None:
    keys = list(dict.fromkeys(k for r in rows for k in r))
    with open(path + ".tmp", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    os.replace(path + ".tmp", path)


def _typed(r: dict) -> dict:
    """A results.csv row with its numbers and booleans back; empty cells dropped."""
    out = {}
    for k, v in r.items():
        if v == "":
            continue
        if v in ("True", "False"):
            out[k] = v == "True"
            continue
        try:
            out[k] = float(v) if k not in ("input", "method", "failed", "valence_hist") else v
        except ValueError:
            out[k] = v
    return out


def read_results(path: str) -> list[dict]:
    """The rows of a ``results.csv``, numbers and booleans typed back."""
    with open(path, newline="") as fh:
        return [_typed(r) for r in csv.DictReader(fh)]


def clean_files(data_dir: str = DEFAULT_DATA, most_faces: int = CLEAN_MOST_FACES) -> list[str]:
    """The *clean set*: the paths, sorted, of every mesh of ``data_dir`` (``meshes/``, both
    sides of the split) whose artist mesh is one closed part (:func:`one_closed_part`) of at
    most ``most_faces`` triangles. Their dense input keeps the artist's surface (no union of
    parts, no thickened sheet), so the rows without networks there — the exact field, the
    peers — show each method's own error, which the densification's hides on most of the
    validation meshes. The networks trained on most of them: their rows mean nothing there."""
    out = []
    for f in sorted(read_split(SPLIT_FILE)):
        path = os.path.join(data_dir, f)
        try:
            V, F = check_mesh(*read_mesh(path))
        except (TriflowError, OSError, ValueError):
            continue
        if len(F) <= most_faces and one_closed_part(V, F):
            out.append(path)
    return out


def _input_files(a) -> list[str]:
    """The command line's inputs: the files given (and those in the folders given), the clean
    set, or the validation split; a seeded subset of ``a.limit``."""
    if not (a.inputs or a.clean):
        return validation_files(a.data, a.limit, a.seed)
    if a.clean:
        files = clean_files(a.data)
    else:
        files = sorted(os.path.join(d, f) for d in a.inputs if os.path.isdir(d) for f in os.listdir(d)
                       if os.path.splitext(f)[1].lower() in (".obj", ".ply", ".stl", ".glb", ".off"))
        files += [f for f in a.inputs if not os.path.isdir(f)]
    if a.limit and a.limit < len(files):
        files = sorted(np.random.default_rng(a.seed).choice(files, a.limit, replace=False).tolist())
    return files


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.evaluation.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="*", help="mesh files or folders (default: the validation split)")
    p.add_argument("--faces", type=int, default=None,
                   help="the inputs are dense meshes and this is every method's budget")
    p.add_argument("--reference", action="store_true",
                   help="the inputs are artist meshes: densify each, budget = its triangle count (default)")
    p.add_argument("--resume", action="store_true", help="continue a stopped run from OUT/results.csv")
    p.add_argument("--data", default=DEFAULT_DATA, help="the training data directory (its meshes/)")
    p.add_argument("--out", default="out/eval")
    p.add_argument("--clean", action="store_true",
                   help="the inputs are the clean set: the data's artist meshes that are one closed part, "
                        "either split (only the rows without networks mean anything there)")
    p.add_argument("--limit", type=int, default=None, help="seeded subset of the validation files (or of the inputs)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--densify", type=int, default=256)
    p.add_argument("--resolution", type=int, default=256, help="TriFlow's extraction grid")
    p.add_argument("--steps", type=int, default=None, help="flow sampling steps (default: the weights' own)")
    p.add_argument("--temperature", type=float, default=None,
                   help="the flow's starting-noise scale (default: the weights' own)")
    p.add_argument("--weights", default=None, help="a bundled set (fine, draft) or a weights folder")
    p.add_argument("--device", default="auto")
    p.add_argument("--cache", default="~/.cache/triflow/samples", help="prepared samples (networks part)")
    p.add_argument("--no-networks", action="store_true")
    p.add_argument("--no-sheets", action="store_true", help="skip the contact sheets")
    p.add_argument("--peers", default=None, help="comma-separated peers to run (default: all; "
                   "'none': TriFlow only)")
    p.add_argument("--peer-rows", default=None, metavar="CSV",
                   help="take the peers' rows from this earlier results.csv of the same inputs and --densify "
                        "instead of running them (they do not depend on TriFlow's weights; most of a run's time)")
    p.add_argument("--tolerance", type=tolerance_arg, default=TOLERANCE,
                   help=f"budget rows: retopo's tolerance in model-grid voxels (default {TOLERANCE}; 'none')")
    p.add_argument("--no-control", action="store_true",
                   help=f"skip the '{NO_FIELD}' row (the extraction without a field)")
    p.add_argument("--ceiling", action="store_true",
                   help="also extract the artist mesh's exact NVF at the model grid (what a perfect "
                        "network would reach; reference mode only)")
    a = p.parse_args(argv)
    peers = None if a.peers is None else [x.strip() for x in a.peers.split(",") if x.strip() not in ("", "none")]
    unknown = sorted(set(peers or []) - set(PEERS))
    if unknown:
        p.error(f"unknown peer {unknown[0]!r}; choose from {', '.join(PEERS)}")
    if a.peer_rows and a.peers is not None:
        p.error("--peer-rows takes the peers' rows from the file: not with --peers")
    if a.clean and (a.inputs or a.faces is not None):
        p.error("--clean chooses the inputs (artist meshes, reference mode): not with inputs or --faces")
    if a.faces is not None and a.reference:
        p.error("--faces and --reference exclude each other")
    if a.faces is not None and a.ceiling:
        p.error("--ceiling needs the artist meshes: not with --faces")
    if a.faces is not None and a.faces < 4:
        p.error(f"--faces must be at least 4, got {a.faces}")
    missing = [f for f in a.inputs if not os.path.exists(f)]
    if a.peer_rows and not os.path.isfile(a.peer_rows):
        missing.append(a.peer_rows)
    if missing:
        p.error(f"no such file or folder: {missing[0]}")
    earlier = None
    if a.peer_rows:
        earlier, peers = read_results(a.peer_rows), []
    from ..model.generate import load_models
    models = load_models(a.weights, a.device)
    files = _input_files(a)
    os.makedirs(a.out, exist_ok=True)
    results = os.path.join(a.out, "results.csv")
    done_rows = read_results(results) if a.resume and os.path.exists(results) else []
    done = {r["input"] for r in done_rows}
    net = None
    if not a.no_networks and not a.inputs and not a.clean:
        from .quality import network_quality, validation_samples
        net = network_quality(models, validation_samples(models, a.data, a.cache, a.limit, a.seed),
                              a.steps, a.seed, a.temperature)
        print(f"networks: {net}", file=sys.stderr)
    rows, skipped = list(done_rows), []
    for k, f in enumerate(files):
        if os.path.splitext(os.path.basename(f))[0] in done:
            continue
        try:
            rs = evaluate_file(f, models, a.densify, a.resolution, a.steps, a.seed,
                               None if a.no_sheets else os.path.join(a.out, "sheets"), a.faces,
                               a.temperature, peers, a.ceiling, not a.no_control, a.tolerance)
        except TriflowError as exc:                 # the input itself is unusable
            skipped.append(f"input {os.path.basename(f)} skipped: {exc}")
            print(skipped[-1], file=sys.stderr)
            continue
        rows += rs
        _write_csv(results, rows)                       # after every input: --resume can continue
        print(f"[{k + 1}/{len(files)}] {os.path.basename(f)} budget {rs[0]['budget']}: " + "; ".join(
            f"{r['method']} {r.get('faces', 'FAILED')} f, ch {r.get('chamfer', float('nan')):.4f}, "
            f"q {r.get('quad_ratio', float('nan')):.2f}" for r in rs), file=sys.stderr, flush=True)
    if earlier is not None:
        rows, lacking = with_peer_rows(rows, earlier)
        skipped += [f"peer rows from {a.peer_rows} (an earlier run of the same inputs)"] + [
            f"no peer rows for {n} in {a.peer_rows}" for n in lacking]
        _write_csv(results, rows)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    tf = [r for r in rows if r["method"] == "triflow" and "failed" not in r]
    stage = {k[2:]: float(np.mean([r[k] for r in tf])) for k in keys if k.startswith("t_") and tf}
    what = (f"{len(files)} inputs, every method asked for {a.faces} triangles" if a.faces else
            f"{len(files)} {'given artist meshes' if a.inputs else CLEAN_SET if a.clean else 'validation meshes of `training/split.csv`'}"
            f"{f' (seeded subset: --limit {a.limit} --seed {a.seed})' if a.limit else ''}, densified at "
            f"{a.densify}³, budget = the artist mesh's triangle count")
    temp = models.temperature if a.temperature is None else a.temperature
    views = "one view" if models.views == 1 else f"{models.views} mirrored views averaged"
    header = (f"{what}; TriFlow extraction at {a.resolution}³, {a.steps or models.steps} steps, temperature {temp}, "
              f"{views}, budget tolerance {a.tolerance} model voxels; "
              f"weights: {a.weights or 'fine'} on {models.device}.")
    _, notes = available_peers()
    md = markdown(net, summarise(rows), stage, header, notes + skipped)
    if not a.no_sheets:
        sheet_dir = os.path.join(a.out, "sheets")
        names = list(dict.fromkeys(r["input"] for r in rows))
        found = [(n, os.path.join(sheet_dir, f"{n}.png")) for n in names
                 if os.path.exists(os.path.join(sheet_dir, f"{n}.png"))]
        labels = (["input"] if a.faces else []) + [SHORT.get(m, m) for m in dict.fromkeys(r["method"] for r in rows)]
        write_grid(os.path.join(a.out, "summary.png"), found, labels)
    with open(os.path.join(a.out, "summary.md"), "w") as fh:
        fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
