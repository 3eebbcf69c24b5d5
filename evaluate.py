"""``python -m triflow.evaluate``: the learned model and its peers on the validation split.

Data form: artist meshes (the committed split's validation files) in; a table on
stdout and ``OUT/results.csv`` (one row per input and method), ``OUT/summary.md`` and
``OUT/sheets/<input>.png`` (artist mesh, dense input and every output, shaded with a black
wireframe, through one camera) out.

Two parts.

1. **Networks** on the prepared samples of *all* validation meshes (after the training
   filters) at the model grid: SDF-AE error
   (mean |ŝdf − sdf| in voxels over the band), NVF-VAE direction cosine
   (mean cos(d̂, d) over band voxels, decoding the posterior mean), also where
   |t| ≤ 1.5 voxels (near a vertex).
2. **End to end**: each artist mesh is densified (marching cubes of its SDF at
   ``--densify`` ³, default 256); TriFlow's ``retopo`` (asked for the artist mesh's
   triangle count, *no* cap) and each peer (fast-simplification, meshoptimizer's
   ``simplify`` with an unbounded error, so it always reaches the budget) get that
   dense mesh and that budget; "triflow (matched, cap +10 %)" is the same sampled field
   extracted as the Blender operator does (root thresholds raised until ≥ 90 % of the
   budget, capped 10 % above it; its time includes the first run's). Per method: the share of outputs with 0 non-manifold
   edges, face-count error ``(faces − budget) / budget`` (mean and mean absolute),
   Chamfer to the artist mesh (the metrics module's definition: mean two-sided surface
   distance, units of the artist mesh's bounding-box size), quad ratio (metrics
   module), share of slivers (smallest angle < 10°), share of valence-6 vertices (the
   full valence histogram 0…≥12 is in results.csv) and wall time; for TriFlow also the
   time per stage.

``python -m triflow.evaluate [DIR_OR_FILES] [--faces N | --reference] [--densify R]
[--limit K --seed S] [--resume]``: without inputs, the validation split (reference
mode); ``--faces N`` takes the inputs as dense meshes with budget N; ``--limit K --seed
S`` takes a seeded subset; results.csv is rewritten after every input and ``--resume``
skips the inputs already in it.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np

from .errors import TriflowError
from .extraction import metrics
from .extraction.meshfile import read_mesh
from .extraction.meshin import check_mesh

DEFAULT_DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "shared", "data", "train")


def validation_files(data_dir: str, limit: int | None = None, seed: int = 0) -> list[str]:
    """Paths of the committed split's validation meshes (a seeded subset of ``limit``)."""
    from .model.split import read_split
    from .model.data import SPLIT_FILE
    files = sorted(f for f, s in read_split(SPLIT_FILE).items() if s == "validation")
    if limit and limit < len(files):
        rng = np.random.default_rng(seed)
        files = sorted(rng.choice(files, size=limit, replace=False).tolist())
    return [os.path.join(data_dir, f) for f in files]


# ------------------------------------------------------------------ peers
def fast_simplification(V, F, faces):
    import fast_simplification as fs
    if len(F) <= faces:
        return V, F
    Vs, Fs = fs.simplify(V, F, target_reduction=1.0 - faces / len(F))
    return np.asarray(Vs, np.float64), np.asarray(Fs, np.int64)


def meshoptimizer(V, F, faces):
    import meshoptimizer as mo
    idx = np.ascontiguousarray(F, np.uint32).reshape(-1)
    pos = np.ascontiguousarray(V, np.float32)
    dst = np.zeros_like(idx)
    n = mo.simplify(dst, idx, pos, target_index_count=3 * int(faces), target_error=1.0)
    Fs = dst[:n].reshape(-1, 3).astype(np.int64)
    used, Fs = np.unique(Fs, return_inverse=True)
    return V[used], Fs.reshape(-1, 3)


PEERS = {"fast-simplification": fast_simplification, "meshoptimizer": meshoptimizer}


def mesh_metrics(V, F, Vref, Fref, budget) -> dict:
    """The per-output numbers of the module doc."""
    if len(F) == 0:
        return {"faces": 0, "manifold": False, "face_error": -1.0, "chamfer": float("nan"),
                "quad_ratio": 0.0, "slivers": 1.0, "valence6": 0.0, "valence_hist": ""}
    es = metrics.edge_stats(F)
    ch, _ = metrics.chamfer_hausdorff(V, F, Vref, Fref, n_samples=10000, seed=0)
    hist = metrics.valence_histogram(F, 12)
    return {"faces": int(len(F)), "manifold": es["nonmanifold_edge_ratio"] == 0.0,
            "face_error": (len(F) - budget) / budget, "chamfer": float(ch),
            "quad_ratio": float(metrics.quad_ratio(V, F)), "slivers": metrics.sliver_share(V, F),
            "valence6": float(hist[6] / max(hist.sum(), 1)), "valence_hist": " ".join(map(str, hist))}


# --------------------------------------------------------------- networks
def network_quality(models, samples) -> dict:
    """SDF-AE error and NVF-VAE cosines (module doc) over prepared ``samples``."""
    import torch
    from .model.sparse import SparseVoxels
    from .model.train import SDF_SCALE, batch
    err, cos, near = [], [], []
    dev = models.device
    with torch.no_grad():
        for k in range(len(samples)):
            xs, xn, _ = batch(samples, [k], "NVFVAE", models.resolution)
            xs = SparseVoxels(xs.coords.to(dev), xs.feats.to(dev), xs.resolution)
            xn = SparseVoxels(xn.coords.to(dev), xn.feats.to(dev), xn.resolution)
            y, _ = models.sdf_ae(xs)
            err.append(float((y.feats - xs.feats).abs().mean()) * SDF_SCALE)
            mean, _, h, pyr = models.nvf_vae.encode(xn)
            d, _ = models.nvf_vae.decode(h.with_feats(mean), pyr)
            c = (d * xn.feats[:, :3]).sum(1)
            cos.append(float(c.mean()))
            m = xn.feats[:, 3] ** 2 <= 1.5
            if bool(m.any()):
                near.append(float(c[m].mean()))
    return {"sdf_error_voxels": float(np.mean(err)), "nvf_cosine": float(np.mean(cos)),
            "nvf_cosine_near": float(np.mean(near)) if near else float("nan"), "samples": len(samples)}


# ---------------------------------------------------------------- end to end
def evaluate_file(path, models, densify_res=256, resolution=256, steps=25, seed=0,
                  sheet_dir: str | None = None, faces: int | None = None) -> list[dict]:
    """Rows (one per method) for one input; with ``sheet_dir``, also its contact sheet
    ``sheet_dir/<name>.png`` (reference, dense input, each method; one camera).

    Without ``faces`` the input is an artist mesh (reference mode): it is densified at
    ``densify_res``³ and the budget is its own triangle count. With ``faces`` the input
    *is* the dense mesh, the budget is ``faces`` and outputs are compared with it."""
    from .extraction.pipeline import densify
    from .retopo import retopo
    Vref, Fref = check_mesh(*read_mesh(path))
    if faces is None:
        budget = len(Fref)
        Vd, Fd = densify(Vref, Fref, densify_res)
        outputs = {"artist mesh": (Vref, Fref), "dense input": (Vd, Fd)}
    else:
        budget, (Vd, Fd) = int(faces), (Vref, Fref)
        outputs = {"input": (Vref, Fref)}
    name = os.path.splitext(os.path.basename(path))[0]
    rows = []
    t0 = time.perf_counter()
    reuse = {}
    try:
        r = retopo(Vd, Fd, budget, resolution=resolution, steps=steps, seed=seed, models=models, reuse=reuse)
        row = {"method": "triflow", **mesh_metrics(r.V, r.F, Vref, Fref, budget),
               **{f"t_{k}": v for k, v in r.timings.items()}}
        outputs["triflow"] = (r.V, r.F)
    except TriflowError as exc:
        row = {"method": "triflow", "failed": str(exc)}
    row["seconds"] = time.perf_counter() - t0
    rows.append(row)
    if reuse:       # the same field, as the Blender operator uses it: matched to the budget, capped
        t0 = time.perf_counter()
        r = retopo(Vd, Fd, budget, resolution=resolution, steps=steps, seed=seed, models=models,
                   reuse=reuse, max_faces=-(-11 * budget // 10), match_faces=True)
        rows.append({"method": "triflow (matched, cap +10 %)", **mesh_metrics(r.V, r.F, Vref, Fref, budget),
                     "seconds": time.perf_counter() - t0 + rows[-1]["seconds"]})
        outputs["triflow (matched, cap +10 %)"] = (r.V, r.F)
    for peer, fn in PEERS.items():
        t0 = time.perf_counter()
        try:
            Vs, Fs = fn(Vd, Fd, budget)
            row = {"method": peer, **mesh_metrics(Vs, Fs, Vref, Fref, budget)}
            outputs[peer] = (Vs, Fs)
        except Exception as exc:  # a peer's own failure is a recorded result, not a crash
            row = {"method": peer, "failed": f"{type(exc).__name__}: {exc}"}
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
    for r_ in rows:
        r_.update(input=name, budget=budget, dense_faces=len(Fd))
    if sheet_dir:
        write_sheet(os.path.join(sheet_dir, f"{name}.png"), outputs, rows)
    return rows


def write_sheet(path: str, outputs: dict, rows: list[dict], size: int = 256) -> None:
    """One row of pictures: each mesh of ``outputs`` ({label: (V, F)}) through the
    artist mesh's camera, captioned with its triangle count and Chamfer."""
    from .render import View, render, sheet, write_png
    ref = next(iter(outputs.values()))
    view = View.fit(ref[0][np.unique(ref[1])])
    by = {r["method"]: r for r in rows}
    imgs, caps = [], []
    for label, (V, F) in outputs.items():
        imgs.append(render(V, F, view, size))
        r = by.get(label, {})
        sub = f"{len(F)} tris" + (f" ch {r['chamfer']:.4f}" if "chamfer" in r else "")
        caps.append([label.replace("fast-simplification", "fast-simpl").replace(" (matched, cap +10 %)",
                                                                              " matched"), sub])
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    write_png(path, sheet(imgs, caps))


def summarise(rows) -> list[dict]:
    """Per method: n, failed, manifold share, face error mean / mean-abs, Chamfer, quad ratio, time."""
    out = []
    for m in dict.fromkeys(r["method"] for r in rows):
        rs = [r for r in rows if r["method"] == m]
        ok = [r for r in rs if "failed" not in r]
        fe = np.array([r["face_error"] for r in ok]) if ok else np.array([np.nan])
        out.append({"method": m, "inputs": len(rs), "failed": len(rs) - len(ok),
                    "manifold_share": float(np.mean([r["manifold"] for r in ok])) if ok else 0.0,
                    "face_error_mean": float(np.mean(fe)), "face_error_mean_abs": float(np.mean(np.abs(fe))),
                    "chamfer_mean": float(np.nanmean([r["chamfer"] for r in ok])) if ok else np.nan,
                    "quad_ratio_mean": float(np.mean([r["quad_ratio"] for r in ok])) if ok else np.nan,
                    "slivers_mean": float(np.mean([r["slivers"] for r in ok])) if ok else np.nan,
                    "seconds_mean": float(np.mean([r["seconds"] for r in rs]))})
    return out


def markdown(net: dict | None, summ: list[dict], stage_times: dict, header: str) -> str:
    lines = [f"# TriFlow evaluation", "", header, ""]
    if net:
        lines += ["## Networks (validation samples at the model grid)", "",
                  "| samples | SDF-AE error (voxels) | NVF-VAE cosine | cosine where \\|t\\| ≤ 1.5 |",
                  "|---|---|---|---|",
                  f"| {net['samples']} | {net['sdf_error_voxels']:.3f} | {net['nvf_cosine']:.3f} | "
                  f"{net['nvf_cosine_near']:.3f} |", ""]
    lines += ["## End to end (dense marching-cubes input, the artist mesh's triangle budget)", "",
              "| method | inputs | failed | 0 non-manifold edges | face error mean | mean abs | Chamfer | quad ratio | slivers | s / input |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for s in summ:
        lines.append(f"| {s['method']} | {s['inputs']} | {s['failed']} | {100 * s['manifold_share']:.0f} % | "
                     f"{100 * s['face_error_mean']:+.1f} % | {100 * s['face_error_mean_abs']:.1f} % | "
                     f"{s['chamfer_mean']:.5f} | {s['quad_ratio_mean']:.3f} | {100 * s['slivers_mean']:.0f} % | "
                     f"{s['seconds_mean']:.1f} |")
    if stage_times:
        lines += ["", "TriFlow mean CPU time per stage (s): " +
                  ", ".join(f"{k} {v:.2f}" for k, v in stage_times.items())]
    return "\n".join(lines) + "\n"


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


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.evaluate", description=__doc__.splitlines()[0])
    p.add_argument("inputs", nargs="*", help="mesh files or folders (default: the validation split)")
    p.add_argument("--faces", type=int, default=None,
                   help="the inputs are dense meshes and this is every method's budget")
    p.add_argument("--reference", action="store_true",
                   help="the inputs are artist meshes: densify each, budget = its triangle count (default)")
    p.add_argument("--resume", action="store_true", help="continue a stopped run from OUT/results.csv")
    p.add_argument("--data", default=DEFAULT_DATA, help="the training data directory (its meshes/)")
    p.add_argument("--out", default="out/eval")
    p.add_argument("--limit", type=int, default=None, help="seeded subset of the validation files")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--densify", type=int, default=256)
    p.add_argument("--resolution", type=int, default=256, help="TriFlow's extraction grid")
    p.add_argument("--steps", type=int, default=25)
    p.add_argument("--weights", default=None)
    p.add_argument("--device", default="auto")
    p.add_argument("--cache", default="~/.cache/triflow/samples", help="prepared samples (networks part)")
    p.add_argument("--no-networks", action="store_true")
    p.add_argument("--no-sheets", action="store_true", help="skip the contact sheets")
    a = p.parse_args(argv)
    from .model.data import keep, prepare_file
    from .model.generate import load_models
    models = load_models(a.weights, a.device)
    if a.faces is not None and a.reference:
        p.error("--faces and --reference exclude each other")
    if a.inputs:
        files = sorted(os.path.join(d, f) for d in a.inputs if os.path.isdir(d) for f in os.listdir(d)
                       if os.path.splitext(f)[1].lower() in (".obj", ".ply", ".stl", ".glb", ".off"))
        files += [f for f in a.inputs if not os.path.isdir(f)]
        if a.limit and a.limit < len(files):
            files = sorted(np.random.default_rng(a.seed).choice(files, a.limit, replace=False).tolist())
    else:
        files = validation_files(a.data, a.limit, a.seed)
    os.makedirs(a.out, exist_ok=True)
    results = os.path.join(a.out, "results.csv")
    done_rows = []
    if a.resume and os.path.exists(results):
        with open(results, newline="") as fh:
            done_rows = [_typed(r) for r in csv.DictReader(fh)]
    done = {r["input"] for r in done_rows}
    net = None
    if not a.no_networks and not a.inputs:
        from .model.data import load_sample
        cache = os.path.expanduser(a.cache)
        samples = [load_sample(prepare_file(f, cache, models.resolution))
                   for f in validation_files(a.data)]          # every validation mesh: cheap
        net = network_quality(models, [s for s in samples if keep(s) is None])
        print(f"networks: {net}", file=sys.stderr)
    rows = list(done_rows)
    for k, f in enumerate(files):
        if os.path.splitext(os.path.basename(f))[0] in done:
            continue
        rs = evaluate_file(f, models, a.densify, a.resolution, a.steps, a.seed,
                           None if a.no_sheets else os.path.join(a.out, "sheets"), a.faces)
        rows += rs
        _write_csv(results, rows)                       # after every input: --resume can continue
        print(f"[{k + 1}/{len(files)}] {os.path.basename(f)} budget {rs[0]['budget']}: " + "; ".join(
            f"{r['method']} {r.get('faces', 'FAILED')} f, ch {r.get('chamfer', float('nan')):.4f}, "
            f"q {r.get('quad_ratio', float('nan')):.2f}" for r in rs), file=sys.stderr, flush=True)
    keys = list(dict.fromkeys(k for r in rows for k in r))
    tf = [r for r in rows if r["method"] == "triflow" and "failed" not in r]
    stage = {k[2:]: float(np.mean([r[k] for r in tf])) for k in keys if k.startswith("t_") and tf}
    what = (f"{len(files)} inputs, every method asked for {a.faces} triangles" if a.faces else
            f"{len(files)} {'given artist meshes' if a.inputs else 'validation meshes of `model/split.csv`'} "
            f"(seed {a.seed}, limit {a.limit}), densified at {a.densify}³, budget = the artist mesh's count")
    header = (f"{what}; TriFlow extraction at {a.resolution}³, {a.steps} steps; "
              f"weights: {a.weights or 'bundled'} on {models.device}.")
    md = markdown(net, summarise(rows), stage, header)
    with open(os.path.join(a.out, "summary.md"), "w") as fh:
        fh.write(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
