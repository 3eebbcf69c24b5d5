"""Benchmark of the extraction stages against peer libraries (not a test).

Run ``python -m triflow.evaluation.bench [--resolutions 256 512] [--faces 1000000] [--out FILE.md]``.
It prints a markdown table: for every resolution, each stage's wall time and peak
memory beside a peer doing the comparable job in the same benchmark run (same input,
same machine, each in its own fresh process), with the time ratio ours / peer.

Input. A beveled cube cage (:func:`triflow.examples.beveled_cube`, 44 faces) is
*midpoint*-subdivided (so its sharp 90° edges, chamfers and corners stay features,
unlike loop subdivision), displaced radially by the smooth noise of
:func:`triflow.examples.sculpted` (peak 1 % of the bounding box; a smooth deformation
of space, so no self-intersections) and, where the subdivision overshoots, decimated
with fast-simplification to ``--faces`` triangles (default 1,000,000: the 2,883,584-face
subdivision → 1M). The guide is the same cage midpoint-subdivided fewer times, with the
same displacement (a function of position only, so its vertices are vertices of the
undecimated dense mesh), to the power-of-4 face count nearest ``--guide-faces``
(default 2,000 → 2,816 faces): a clean low-poly of the same shape. (Decimating the
dense input instead does not work: fast-simplification, asked for 2,000 faces of it,
stops at about 105,000.) Everything is in the voxel frame that
:func:`~triflow.extraction.pipeline.transfer_topology` fits.

Rows, per resolution R (as ``transfer_topology`` chains them):

* **voxel SDF** — ours :func:`voxel_sdf` (band selection, exact distances, GWN sign) vs
  ``igl.signed_distance`` with fast winding numbers evaluated on the *same* band
  voxel centres (the peer is handed the points; ours finds them). Goal ≤ 0.5×. The
  notes compare the two results (sign agreement, largest |d| difference).
* **NVF** (info) — :func:`mesh_nvf` of the guide on the band centres plus snapping the
  guide vertices onto the input (``igl.point_mesh_squared_distance``).
* **proxy** (info) — :func:`proxy_mesh` (signs for the non-band voxels, slabs of
  PyMCubes, welding; all timed) vs plain ``mcubes.marching_cubes`` on one dense volume
  over the band's box, handed to it ready (band values, and ``±(w+1)`` elsewhere,
  signed by connectivity to the outside; building it is not timed). Both face counts
  are in the notes.
* **smoothing + transfer + watershed** — ours vs marching cubes (:func:`proxy_mesh`,
  the stage that makes the mesh these three work on). Goal ≤ 1×.
* **constrained QEM** — ours on the proxy with ``max_faces`` = the guide's face count
  vs ``fast_simplification.simplify`` of the same proxy asked for the same count
  (``target_reduction = 1 − count/len(Fp)``); the notes give the faces each reached.
  Goal ≤ 2×.
* **numba compile/warm-up** — one run of the whole chain (ours and peers) on a tiny
  mesh at 64³ with an empty numba cache, in its own process, before anything is
  measured. Numba then loads the compiled code from that cache in every measuring
  process; each of them also runs the tiny chain once before its measurement, so no
  stage time includes compilation or first-call dispatch.

Time is ``time.perf_counter`` around the one call; with ``--repeat N`` each stage runs
N times in its process and the best time is shown (the peak is the largest of the N).
On a small shared machine single runs vary (up to 2× seen for the libigl peer), so
compare ratios across runs with care.

Memory. Every measured stage (ours and peer alike) runs in a fresh ``multiprocessing``
child (spawn) that loads its inputs from ``.npz`` files and warms up first. Right
before the stage the child resets the kernel's peak-RSS mark (``echo 5 >
/proc/self/clear_refs``, which sets ``VmHWM`` to the current ``VmRSS``); the reported
peak is ``VmHWM`` after the stage minus ``VmRSS`` before it: the most resident memory
the stage added at any moment, C extensions, numba and its outputs included. Where the
kernel refuses the reset, a thread samples ``VmRSS`` every 10 ms instead (the notes of
the compile row say which method ran); sampling can miss a spike shorter than that.
A stage that reuses memory its process freed earlier would show less than it needs,
which is why each stage gets its own process.

Every process hashes the ``extraction`` sources when it starts; if they differ between
stages (someone edited them during the run) a warning under the table says which
stage saw which version.

A stage that raises, is killed (e.g. out of memory: "killed by signal 9") or exceeds
``--stage-timeout`` is reported in the table as such; stages that need its output are
marked as skipped.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import shutil
import sys
import tempfile
import threading
import time
import traceback

import numpy as np

from ..options import TAU, TRANSFER_LAMBDA_T

GOALS = {"sdf": 0.5, "field": 1.0, "qem": 2.0}
MIB = 1024.0 * 1024.0


# ---------------------------------------------------------------- memory


def _status_kib(key: str) -> int:
    with open("/proc/self/status") as fh:
        for line in fh:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{key} not in /proc/self/status")


class PeakRSS:
    """Peak resident memory added during a ``with`` block, in bytes (``.peak``)."""

    def __init__(self):
        self.method = "VmHWM reset"
        self.peak = 0

    def __enter__(self):
        self.base = _status_kib("VmRSS")
        try:
            with open("/proc/self/clear_refs", "w") as fh:
                fh.write("5")
            ok = _status_kib("VmHWM") <= self.base + 1024
        except OSError:
            ok = False
        if not ok:
            self.method = "VmRSS sampled every 10 ms"
            self._max = self.base
            self._stop = threading.Event()
            self._thread = threading.Thread(target=self._sample, daemon=True)
            self._thread.start()
        self.base = _status_kib("VmRSS")
        return self

    def _sample(self):
        while not self._stop.is_set():
            self._max = max(self._max, _status_kib("VmRSS"))
            self._stop.wait(0.01)

    def __exit__(self, *exc):
        if self.method == "VmHWM reset":
            top = _status_kib("VmHWM")
        else:
            self._stop.set()
            self._thread.join()
            top = max(self._max, _status_kib("VmRSS"))
        self.peak = max(top - self.base, 0) * 1024
        return False


def _source_hash() -> str:
    """Hash of the extraction sources, to notice edits made while the benchmark runs."""
    import hashlib
    import pathlib

    import triflow.extraction as ex

    h = hashlib.sha1()
    for f in sorted(pathlib.Path(ex.__file__).parent.glob("*.py")):
        h.update(f.name.encode() + f.read_bytes())
    return h.hexdigest()[:10]


# ---------------------------------------------------------------- input


def decimate(V, F, faces):
    """fast-simplification of ``(V, F)`` to about ``faces`` triangles."""
    import fast_simplification

    if len(F) <= faces:
        return V, F
    Vs, Fs = fast_simplification.simplify(V, F, target_reduction=1.0 - faces / len(F))
    return np.ascontiguousarray(Vs, np.float64), np.ascontiguousarray(Fs, np.int64)


def make_input(faces, guide_faces):
    """The dense input and the low-poly guide, world ``V (n,3)``, ``F (m,3)`` each."""
    from triflow.examples import beveled_cube, midpoint_sculpt

    cV, cF = beveled_cube()
    k = 0
    while len(cF) * 4 ** k < faces:
        k += 1
    tV, tF = midpoint_sculpt(cV, cF, k)
    if len(tF) > 1.05 * faces:
        tV, tF = decimate(tV, tF, faces)
    kg = int(np.argmin([abs(np.log(len(cF) * 4 ** j / guide_faces)) for j in range(k + 1)]))
    gV, gF = midpoint_sculpt(cV, cF, kg)
    return tV, tF, gV, gF, k, kg


# ---------------------------------------------------------------- stages


def _frame(tV, tF, gV, gF, R):
    from triflow.extraction.meshin import Frame

    return Frame.fit(np.concatenate([tV[np.unique(tF)], gV[np.unique(gF)]]), R)


def _sdf_from(d, frame):
    from triflow.extraction.sdf import SparseSDF

    return SparseSDF(coords=d["coords"], values=d["values"], frame=frame,
                     half_width=float(d["half_width"]), thickened=int(d["thickened"]))


def _dense_volume(sdf):
    """The band as one dense, correctly signed volume (for the marching-cubes peer):
    band values where known, ``±(half_width + 1)`` elsewhere, negative in the
    non-band voxels that are not connected to the outside of the band's box."""
    from scipy import ndimage

    c = sdf.coords.astype(np.int64)
    lo = c.min(axis=0) - 1
    size = tuple(c.max(axis=0) - lo + 2)
    cl = c - lo
    inband = np.zeros(size, bool)
    inband[cl[:, 0], cl[:, 1], cl[:, 2]] = True
    lab, _ = ndimage.label(~inband)
    del inband
    border = np.unique(np.concatenate([lab[0].ravel(), lab[-1].ravel(), lab[:, 0].ravel(),
                                       lab[:, -1].ravel(), lab[:, :, 0].ravel(),
                                       lab[:, :, -1].ravel()]))
    fill = float(sdf.half_width) + 1.0
    vol = np.where(np.isin(lab, border[border > 0]), fill, -fill)
    del lab
    vol[cl[:, 0], cl[:, 1], cl[:, 2]] = sdf.values
    return vol


def _dense_mcubes(vol):
    """Peer of proxy_mesh: PyMCubes on the whole dense volume."""
    import mcubes

    return mcubes.marching_cubes(vol, 0.0)


def _qem_peer(Vp, Fp, count):
    import fast_simplification

    return fast_simplification.simplify(Vp, Fp, target_reduction=1.0 - count / len(Fp))


def run_chain(tV, tF, gV, gF, R, tau=TAU, lambda_t=TRANSFER_LAMBDA_T):
    """Every stage, ours and peers, in order (the warm-up). Returns the QEM report."""
    import igl
    from triflow.extraction.field import NVFGrid, smooth_targets, transfer_to_proxy
    from triflow.extraction.nvf import mesh_nvf
    from triflow.extraction.proxy import proxy_mesh
    from triflow.extraction.qem import constrained_qem
    from triflow.extraction.sdf import voxel_sdf
    from triflow.extraction.watershed import watershed

    frame = _frame(tV, tF, gV, gF, R)
    sdf = voxel_sdf(tV, tF, frame=frame)
    tVv = frame.to_voxel(tV)
    igl.signed_distance(sdf.centres(), tVv, tF,
                        sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
    gVv = frame.to_voxel(gV)
    _, vid = mesh_nvf(gVv, gF, sdf.centres())
    _, _, snapped = igl.point_mesh_squared_distance(gVv, tVv, tF)
    grid = NVFGrid(sdf.coords, snapped[vid], frame, vid)
    Vp, Fp = proxy_mesh(sdf)
    _dense_mcubes(_dense_volume(sdf))
    grid = smooth_targets(grid)
    X, ids = transfer_to_proxy(grid, Vp, frame)
    reg = watershed(Vp, Fp, X, tau, ids)
    _, _, _, rep = constrained_qem(Vp, Fp, reg.label, reg.target, reg.is_root,
                                   lambda_t=lambda_t, max_faces=len(gF))
    _qem_peer(Vp, Fp, len(gF))
    return rep


def _tiny_chain():
    from triflow.examples import beveled_cube, midpoint_sculpt

    cV, cF = beveled_cube()
    tV, tF = midpoint_sculpt(cV, cF, 3)
    return run_chain(tV, tF, cV, cF, 64)


def _stage(task, d, R, tau, lambda_t):
    """Run one measured stage. ``d`` holds the loaded inputs. Returns
    ``(fn, save)``: ``fn()`` is the timed call returning its output, ``save(out)``
    turns the output into arrays for later stages and notes."""
    import igl
    from triflow.extraction.field import NVFGrid, smooth_targets, transfer_to_proxy
    from triflow.extraction.nvf import mesh_nvf
    from triflow.extraction.proxy import proxy_mesh
    from triflow.extraction.qem import constrained_qem
    from triflow.extraction.sdf import voxel_sdf
    from triflow.extraction.watershed import watershed

    tV, tF, gV, gF = d["tV"], d["tF"], d["gV"], d["gF"]
    frame = _frame(tV, tF, gV, gF, R)

    if task == "sdf":
        def fn():
            return voxel_sdf(tV, tF, frame=frame)

        def save(s):
            return ({"coords": s.coords, "values": s.values, "half_width": s.half_width,
                     "thickened": s.thickened},
                    {"band voxels": len(s.coords), "thickened": s.thickened})
        return fn, save

    sdf = _sdf_from(d, frame) if "coords" in d else None

    if task == "sdf_peer":
        P = sdf.centres()
        tVv = frame.to_voxel(tV)

        def fn():
            return igl.signed_distance(P, tVv, tF,
                                       sign_type=igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)

        def save(out):
            S = out[0]
            ours = sdf.values.astype(np.float64)
            clear = np.abs(S) > 1e-3
            bad = int(np.count_nonzero((np.sign(S) != np.sign(ours)) & clear))
            diff = float(np.abs(np.abs(S) - np.abs(ours)).max())
            return {}, {"sign disagreements": bad, "points": len(S),
                        "largest difference of unsigned d vox": diff}
        return fn, save

    if task == "nvf":
        P = sdf.centres()

        def fn():
            gVv = frame.to_voxel(gV)
            _, vid = mesh_nvf(gVv, gF, P)
            _, _, snapped = igl.point_mesh_squared_distance(gVv, frame.to_voxel(tV), tF)
            return snapped[vid], vid

        def save(out):
            targets, vid = out
            return ({"targets": targets, "vid": vid},
                    {"guide vertices hit": int(len(np.unique(vid))), "guide vertices": len(gV)})
        return fn, save

    if task == "proxy":
        def fn():
            return proxy_mesh(sdf)

        def save(out):
            Vp, Fp = out
            return {"Vp": Vp, "Fp": Fp}, {"proxy faces": len(Fp), "proxy vertices": len(Vp)}
        return fn, save

    if task == "proxy_peer":
        vol = _dense_volume(sdf)

        def fn():
            return _dense_mcubes(vol)

        def save(out):
            return {}, {"faces": len(out[1])}
        return fn, save

    if task == "field":
        grid = NVFGrid(d["coords"], d["targets"], frame, d["vid"])
        Vp, Fp = d["Vp"], d["Fp"]
        sub = {}

        def fn():
            t0 = time.perf_counter()
            g = smooth_targets(grid)
            t1 = time.perf_counter()
            X, ids = transfer_to_proxy(g, Vp, frame)
            t2 = time.perf_counter()
            reg = watershed(Vp, Fp, X, tau, ids)
            t3 = time.perf_counter()
            if not sub or t3 - t0 < sum(sub.values()):  # the sub-times of the best run
                sub.update(smoothing=t1 - t0, transfer=t2 - t1, watershed=t3 - t2)
            return reg

        def save(reg):
            return ({"label": reg.label, "target": reg.target, "is_root": reg.is_root},
                    {"regions": reg.count, "unreached regions": reg.unreached,
                     "distinct guide ids": int(len(np.unique(reg.ids[reg.ids >= 0]))),
                     **{f"{k} s": v for k, v in sub.items()}})
        return fn, save

    if task == "qem":
        Vp, Fp = d["Vp"], d["Fp"]

        def fn():
            return constrained_qem(Vp, Fp, d["label"], d["target"], d["is_root"],
                                   lambda_t=lambda_t, max_faces=len(gF))

        def save(out):
            rep = out[3]
            return {}, {"faces": rep.faces, "reached": rep.reached,
                        "faces after regions": rep.faces_after_regions, "asked": len(gF)}
        return fn, save

    if task == "qem_peer":
        Vp, Fp = d["Vp"], d["Fp"]

        def fn():
            return _qem_peer(Vp, Fp, len(gF))

        def save(out):
            return {}, {"faces": int(len(out[1])), "asked": len(gF)}
        return fn, save

    raise ValueError(task)


# task -> files (besides the input mesh) it loads; and the file it writes
NEEDS = {
    "sdf": [], "sdf_peer": ["sdf"], "nvf": ["sdf"], "proxy": ["sdf"], "proxy_peer": ["sdf"],
    "field": ["sdf", "nvf", "proxy"], "qem": ["proxy", "field"], "qem_peer": ["proxy"],
}
ORDER = ["sdf", "sdf_peer", "nvf", "proxy", "proxy_peer", "field", "qem", "qem_peer"]


def _child(task, workdir, R, tau, lambda_t, repeat, result_path):
    """Body of one measuring process (spawned)."""
    res = {"task": task, "ok": False}
    try:
        if task == "compile":
            with PeakRSS() as mem:
                t0 = time.perf_counter()
                _tiny_chain()
                res["time"] = time.perf_counter() - t0
            res.update(peak=mem.peak, ok=True, notes={}, source=_source_hash())
            res["mem method"] = mem.method
            with open(result_path, "w") as fh:
                json.dump(res, fh, default=float)
            return
        res["source"] = _source_hash()
        t0 = time.perf_counter()
        _tiny_chain()
        res["warmup s"] = time.perf_counter() - t0
        d = dict(np.load(os.path.join(workdir, "input.npz")))
        for name in NEEDS[task]:
            d.update(np.load(os.path.join(workdir, f"{name}_{R}.npz")))
        fn, save = _stage(task, d, R, tau, lambda_t)
        import gc

        times, peaks, out = [], [], None
        for _ in range(repeat):
            out = None
            gc.collect()
            with PeakRSS() as mem:
                t0 = time.perf_counter()
                out = fn()
                times.append(time.perf_counter() - t0)
            peaks.append(mem.peak)
        res["time"], res["times"], res["peak"] = min(times), times, max(peaks)
        res["mem method"] = mem.method
        arrays, notes = save(out)
        if arrays:
            np.savez(os.path.join(workdir, f"{task}_{R}.npz"), **arrays)
        res["notes"] = notes
        res["ok"] = True
    except BaseException as exc:  # reported in the table
        res["error"] = f"{type(exc).__name__}: {exc}"
        res["traceback"] = traceback.format_exc()
    with open(result_path, "w") as fh:
        json.dump(res, fh, default=float)


def run_task(ctx, task, workdir, R, tau, lambda_t, timeout, repeat=1):
    path = os.path.join(workdir, f"result_{task}_{R}.json")
    p = ctx.Process(target=_child, args=(task, workdir, R, tau, lambda_t, repeat, path))
    t0 = time.perf_counter()
    p.start()
    p.join(timeout)
    wall = time.perf_counter() - t0
    if p.is_alive():
        p.kill()
        p.join()
        return {"task": task, "ok": False, "error": f"timed out after {timeout:.0f} s"}
    if not os.path.exists(path):
        code = p.exitcode
        why = f"killed by signal {-code}" if code and code < 0 else f"exit status {code}"
        if code == -9:
            why += " (likely out of memory)"
        return {"task": task, "ok": False, "error": f"child {why} after {wall:.0f} s"}
    with open(path) as fh:
        res = json.load(fh)
    res["wall"] = wall
    return res


# ---------------------------------------------------------------- table


def _fmt_s(x):
    if x is None:
        return "—"
    return f"{x:.3f}" if x < 10 else f"{x:.1f}"


def _fmt_mib(b):
    return "—" if b is None else f"{b / MIB:,.0f}"


def _notes(d, skip=()):
    out = []
    for k, v in d.items():
        if k in skip:
            continue
        if isinstance(v, float):
            v = f"{v:.3g}"
        elif isinstance(v, int):
            v = f"{v:,}"
        out.append(f"{k} {v}")
    return ", ".join(out)


def _cell(res):
    if res is None:
        return None, None, "skipped"
    if not res.get("ok"):
        return None, None, f"**FAILED: {res.get('error', '?')}**"
    return res["time"], res["peak"], None


def build_rows(R, results):
    rows = []

    def row(stage, ours, peer_name, peer, goal=None, notes=""):
        ot, om, oerr = _cell(ours)
        if peer is not None or peer_name != "—":
            pt, pm, perr = _cell(peer)
        else:
            pt, pm, perr = None, None, None
        ratio = f"{ot / pt:.2f}×" if ot is not None and pt else "—"
        n = [x for x in (oerr and f"ours {oerr}", perr and f"peer {perr}") if x]
        if goal is not None and ot is not None and pt:
            n.insert(0, f"goal ≤ {goal:g}×: {'met' if ot / pt <= goal else 'MISSED'}")
        if notes:
            n.append(notes)
        rows.append([str(R), stage, _fmt_s(ot), peer_name, _fmt_s(pt), ratio,
                     _fmt_mib(om), _fmt_mib(pm), "; ".join(n)])

    g = results.get
    nt = lambda t: (g(t) or {}).get("notes", {})  # noqa: E731
    row("voxel SDF", g("sdf"), "igl.signed_distance FWN (same points)", g("sdf_peer"),
        GOALS["sdf"], "; ".join(x for x in (_notes(nt("sdf")), _notes(nt("sdf_peer"))) if x))
    row("NVF (mesh_nvf + snap)", g("nvf"), "—", None, None, _notes(nt("nvf")))
    row("proxy (marching cubes)", g("proxy"), "mcubes, dense volume", g("proxy_peer"), None,
        "; ".join(x for x in (_notes(nt("proxy")),
                              nt("proxy_peer") and "peer " + _notes(nt("proxy_peer"))) if x))
    row("smoothing + transfer + watershed", g("field"), "proxy_mesh (marching cubes)",
        g("proxy"), GOALS["field"], _notes(nt("field")))
    qo, qp = nt("qem"), nt("qem_peer")
    qn = []
    if qo:
        qn.append(f"asked {qo['asked']:,} faces; ours reached {qo['faces']:,} ({qo['reached']}, "
                  f"{qo['faces after regions']:,} after the region phase"
                  + (", i.e. the region phase alone got there"
                     if qo['faces after regions'] <= qo['asked'] else "") + ")")
    if qp:
        qn.append(f"fast-simplification reached {qp['faces']:,}")
    row("constrained QEM", g("qem"), "fast_simplification.simplify", g("qem_peer"),
        GOALS["qem"], "; ".join(qn))
    parts = [g(t) for t in ("sdf", "nvf", "proxy", "field", "qem")]
    if all(p and p.get("ok") for p in parts):
        total = sum(p["time"] for p in parts)
        rows.append([str(R), "total ours (sdf+nvf+proxy+field+qem)", _fmt_s(total), "—", "—",
                     "—", "—", "—", "peak column: stages run apart, see rows"])
    return rows


HEADER = ["resolution", "stage", "ours s", "peer", "peer s", "time ratio", "ours peak MiB",
          "peer peak MiB", "notes"]


def markdown(rows):
    lines = ["| " + " | ".join(HEADER) + " |", "|" + "|".join("---" for _ in HEADER) + "|"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines)


# ---------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m triflow.evaluation.bench", description=__doc__.split("\n")[0])
    ap.add_argument("--resolutions", type=int, nargs="+", default=[256, 512])
    ap.add_argument("--faces", type=int, default=1_000_000, help="input triangles (about)")
    ap.add_argument("--guide-faces", type=int, default=2000, help="guide triangles (about)")
    ap.add_argument("--tau", type=float, default=0.5)
    ap.add_argument("--lambda-t", type=float, default=0.1)
    ap.add_argument("--repeat", type=int, default=1,
                    help="runs of each measured stage in its process; the best time is shown")
    ap.add_argument("--stage-timeout", type=float, default=600.0, help="seconds per stage")
    ap.add_argument("--out", help="also write the markdown table to this file")
    a = ap.parse_args(argv)

    t_start = time.perf_counter()
    workdir = tempfile.mkdtemp(prefix="triflow-bench-")
    # a fresh numba cache: the warm-up below compiles from scratch, the children load it
    os.environ["NUMBA_CACHE_DIR"] = os.path.join(workdir, "numba-cache")
    log = lambda *s: print(*s, file=sys.stderr, flush=True)  # noqa: E731
    try:
        t0 = time.perf_counter()
        tV, tF, gV, gF, k, kg = make_input(a.faces, a.guide_faces)
        t_input = time.perf_counter() - t0
        np.savez(os.path.join(workdir, "input.npz"), tV=tV, tF=tF, gV=gV, gF=gF)
        log(f"input: {len(tF):,} faces ({len(tV):,} vertices), guide {len(gF):,} faces; "
            f"built in {t_input:.1f} s")

        ctx = mp.get_context("spawn")
        comp = run_task(ctx, "compile", workdir, 0, a.tau, a.lambda_t, a.stage_timeout)
        if not comp.get("ok"):
            log(f"numba compile/warm-up FAILED: {comp.get('error')}\n{comp.get('traceback', '')}")
            return 1
        t_compile = comp["time"]
        log(f"numba compile/warm-up: {t_compile:.1f} s, peak +{comp['peak'] / MIB:,.0f} MiB")

        import numba

        rows = []
        warm, method = [], comp["mem method"]
        sources = {comp["source"]: ["compile"]}
        for R in a.resolutions:
            results = {}
            for task in ORDER:
                missing = [n for n in NEEDS[task] if not (results.get(n) or {}).get("ok")]
                if missing:
                    log(f"  {R}: {task:<10} skipped (needs {', '.join(missing)})")
                    continue
                log(f"  {R}: {task:<10} ...")
                res = run_task(ctx, task, workdir, R, a.tau, a.lambda_t, a.stage_timeout,
                               a.repeat)
                results[task] = res
                if "source" in res:
                    sources.setdefault(res["source"], []).append(f"{task}@{R}")
                if res.get("ok"):
                    warm.append(res["warmup s"])
                    method = res.get("mem method", method)
                    runs = ", ".join(f"{t:.2f}" for t in res["times"])
                    log(f"  {R}: {task:<10} {res['time']:8.2f} s (runs {runs}), "
                        f"peak +{res['peak'] / MIB:,.0f} MiB (warm-up {res['warmup s']:.1f} s)  "
                        f"{res.get('notes', '')}")
                else:
                    log(f"  {R}: {task:<10} FAILED: {res.get('error')}\n{res.get('traceback', '')}")
            rows += build_rows(R, results)

        cn = (f"tiny chain at 64³, empty cache; each measuring process then loads the cache "
              f"and reruns it in {min(warm):.1f}–{max(warm):.1f} s (not counted)" if warm
              else "tiny chain at 64³, empty cache")
        rows.insert(0, ["—", "numba compile/warm-up", _fmt_s(t_compile), "—", "—", "—",
                        _fmt_mib(comp["peak"]), "—", f"{cn}; memory by {method}"])
        total = time.perf_counter() - t_start
        n_sub = 44 * 4 ** k  # the cage has 44 faces
        dec = f", decimated to {len(tF):,} faces" if len(tF) < n_sub else ""
        head = (f"Input: sculpted beveled cube, midpoint-subdivided ×{k} ({n_sub:,} faces){dec} "
                f"(built in {t_input:.1f} s); guide: the same, subdivided ×{kg}, {len(gF):,} "
                f"faces. Machine: {os.cpu_count()} CPUs, numba {numba.__version__} with "
                f"{numba.config.NUMBA_NUM_THREADS} threads, Python {platform.python_version()}. "
                f"Times: best of {a.repeat} run(s) per stage; ratio = ours / peer.")
        text = f"{head}\n\n{markdown(rows)}\n\nTotal benchmark wall time: {total:.1f} s\n"
        if len(sources) > 1:
            text += ("\n**Warning: the extraction sources changed while the benchmark ran**; "
                     "stages saw these versions: "
                     + "; ".join(f"{h}: {', '.join(t)}" for h, t in sources.items()) + "\n")
        print(text)
        if a.out:
            os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
            with open(a.out, "w") as fh:
                fh.write(text)
        return 0
    finally:
        shutil.rmtree(workdir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
