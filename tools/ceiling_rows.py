"""``python tools/ceiling_rows.py [--limit 40 --seed 0 | --clean] [--against docs/eval/fidelity40.csv] [--rows NAME ...]``:
the evaluation's two ceiling rows at the extraction grid alone — the artist mesh's exact NVF
at 256³, unconstrained and in budget mode (``evaluate --ceiling``'s *exact field 256* rows,
the same functions) — with each mesh's Chamfer divided by Blender Decimate's from a committed
``evaluate`` CSV of the same inputs (Decimate is deterministic: it need not run again). With
``--clean`` the inputs are the clean set (``evaluate.clean_files``; ``--against`` then the CSV
of ``evaluate --clean``).

Prints one line per mesh, then per row: Chamfer mean / median, the median per-mesh ratio to
Decimate where Decimate lands within 2 % of the budget (and on the faithful inputs), quad
ratio mean / median beside the artist meshes', the meshes with non-manifold edges and the
seconds each call took (the first call on a mesh includes its field and band, the second reuses them).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from triflow.evaluation.evaluate import (FAITHFUL_DENSE, RATIO_PEER, chamfer_ratios, clean_files,  # noqa: E402
                                         exact_field, mesh_metrics, one_closed_part)
from triflow.extraction.meshfile import read_mesh  # noqa: E402
from triflow.extraction.meshin import check_mesh  # noqa: E402
from triflow.extraction.pipeline import densify  # noqa: E402
from triflow.model.generate import load_models  # noqa: E402
from triflow.options import RetopoOptions  # noqa: E402
from triflow.retopo import retopo  # noqa: E402
from triflow.training.split import DEFAULT_DATA, validation_files  # noqa: E402

ROWS = ("exact field 256", "exact field 256 (budget)")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--clean", action="store_true", help="the clean set instead of the validation meshes")
    p.add_argument("--against", default=os.path.join(os.path.dirname(__file__), "..", "docs", "eval",
                                                     "fidelity40.csv"))
    p.add_argument("--rows", nargs="*", default=list(ROWS), choices=ROWS, help="the rows to run (default: both)")
    a = p.parse_args(argv)
    with open(a.against) as fh:
        ref = {(r["input"], r["method"]): r for r in csv.DictReader(fh)}
    models = load_models(None, "cpu")
    rows = [r for (_, meth), r in ref.items() if meth == RATIO_PEER]     # what chamfer_ratios divides by
    files = clean_files(DEFAULT_DATA) if a.clean else validation_files(DEFAULT_DATA, a.limit, a.seed)
    for path in files:
        name = os.path.splitext(os.path.basename(path))[0]
        if (name, ROWS[0]) not in ref:             # not in the CSV (an evaluation stopped early)
            continue
        V, F = check_mesh(*read_mesh(path))
        budget = len(F)
        Vd, Fd = densify(V, F, 256)
        base = RetopoOptions(faces=budget, resolution=256, seed=0).exact()
        faithful = one_closed_part(V, F) and float(ref[(name, "dense input")]["chamfer"]) < FAITHFUL_DENSE
        line, reuse = [f"{name[:40]:40}"], {}
        for method, cap in zip(ROWS, ({}, {"max_faces": budget, "match_faces": True})):
            if method not in a.rows:
                continue
            t0 = time.perf_counter()
            r = retopo(Vd, Fd, base.replace(**cap), models=models, reuse=reuse, nvf=exact_field(V, F, 256, (Vd, Fd)))
            seconds = time.perf_counter() - t0
            m = {"method": method, "input": name, "faithful": faithful, **mesh_metrics(r.V, r.F, V, F, budget),
                 "before": float(ref[(name, method)]["chamfer"]), "seconds": seconds}
            rows.append(m)
            line.append(f"{m['faces']:6d} f ch {m['chamfer']:.5f} (was {m['before']:.5f}) q {m['quad_ratio']:.2f} "
                        f"{seconds:.1f} s")
        print(" | ".join(line), flush=True)
    artist = [float(r["quad_ratio"]) for (n, meth), r in ref.items() if meth == "artist mesh"]
    for method in a.rows:
        ms = [m for m in rows if m["method"] == method]
        ch = np.array([m["chamfer"] for m in ms])
        was = np.array([m["before"] for m in ms])
        q = np.array([m["quad_ratio"] for m in ms])
        ratio, fa = chamfer_ratios(rows, method), chamfer_ratios(rows, method, faithful_only=True)
        print(f"{method}: Chamfer {ch.mean():.5f} / {np.median(ch):.5f} (before {was.mean():.5f} / "
              f"{np.median(was):.5f}; lower on {(ch < was).sum()} of {len(ch)}); ÷ Decimate median "
              f"{np.median(ratio) if len(ratio) else float('nan'):.2f} ({len(ratio)}), faithful "
              f"{np.median(fa) if len(fa) else float('nan'):.2f} ({len(fa)}); quad ratio {q.mean():.3f} / "
              f"{np.median(q):.3f} (artist {np.mean(artist):.3f} / {np.median(artist):.3f}); non-manifold on "
              f"{sum(not m['manifold'] for m in ms)}; "
              f"seconds {np.mean([m['seconds'] for m in ms]):.2f} / {np.median([m['seconds'] for m in ms]):.2f}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
