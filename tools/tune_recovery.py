"""Choose the exact field's placement on a tuning subset (not the meshes the evaluation judges on).

``python tools/tune_recovery.py [--limit 40 --seed 1 --count 20] [--variants NAME ...] [--no-cap]``

Per mesh: the stages before the watershed once (:func:`triflow.evaluation.recovery.prepare`),
then per variant of :data:`VARIANTS` the rest (:func:`~triflow.evaluation.recovery.follow`),
unconstrained and capped at the artist's triangle count. Prints per variant the median and
worst resolvable-vertex recovery (unconstrained), the capped result's Chamfer to the artist
mesh ÷ Blender Decimate's at the same count (median over the meshes where Decimate lands
within 2 % of it) and the median per-mesh ratio of each Chamfer to the first variant's.
Decimate's meshes are cached in ``--out``. ``--no-cap``: the unconstrained runs only.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from triflow.evaluation import recovery  # noqa: E402
from triflow.extraction import metrics  # noqa: E402
from triflow.extraction.meshfile import read_mesh  # noqa: E402
from triflow.extraction.meshin import check_mesh  # noqa: E402
from triflow.extraction.pipeline import densify  # noqa: E402
from triflow.training.split import DEFAULT_DATA, validation_files  # noqa: E402

#: name -> keyword arguments of :func:`triflow.evaluation.recovery.follow`
VARIANTS = {
    "shipped": {},
    "rooted only": dict(settle_rootless=False),  # a region whose roots a relaxed collapse took is not settled
    "lone only": dict(settle_crowded=False),     # the settle before the crowded regions' (issue 22)
    "no flips": dict(settle_flips=None),         # undone settle moves not made with edge flips (issue 22)
    "any flip": dict(settle_flips=-1.0),         # ... made with flips however their two faces meet
    "slack 1.05": dict(settle_slack=1.05),       # only regions nothing was merged into settled
    "slack 1.5": dict(settle_slack=1.5),         # ... half their area more
    "hold 1": dict(refit_hold=1.0),              # the refit after the swaps holds the settled as the fit
    "hold 3": dict(refit_hold=3.0),              # ... 3x harder (shipped: 10, swaps.REFIT_HOLD)
    "hold 10": dict(refit_hold=10.0),
    "hold 30": dict(refit_hold=30.0),
    "no pairs": dict(pairs=0),                   # no swaps for quads in the fit (swaps.pair_swaps)
    "pairs 1": dict(pairs=1),                    # ... also where one of the edge's faces is in a quad
    "no split": dict(split=False),               # a leaf cluster's vertices beyond its proxy's get no root (issue 22)
    "no unnamed": dict(unnamed_roots=False),     # a vertex no proxy vertex points at gets no root (issue 22)
    "lambda 0.3": dict(lambda_t=0.3),            # the collapses pull a root region's vertex 3x harder to its target
    "lambda 1": dict(lambda_t=1.0),              # ... 10x (shipped: options.TRANSFER_LAMBDA_T)
    "lambda 3": dict(lambda_t=3.0),
}


def decimated(path, Vd, Fd, n, out_dir):
    out = os.path.join(out_dir, os.path.splitext(os.path.basename(path))[0] + ".decimate.npz")
    if not os.path.exists(out):
        from triflow.evaluation.peers import blender_decimate
        Vx, Fx = blender_decimate(Vd, Fd, n)
        os.makedirs(out_dir, exist_ok=True)
        np.savez(out, V=Vx, F=Fx)
    with np.load(out) as z:
        return z["V"], z["F"]


def measure(path, names, out_dir, capped=True):
    V, F = check_mesh(*read_mesh(path))
    Vd, Fd = densify(V, F, 256)
    p = recovery.prepare(V, F, dense=(Vd, Fd))
    ch_x, ok = np.nan, False
    if capped:
        Vx, Fx = decimated(path, Vd, Fd, len(F), out_dir)
        ch_x = metrics.chamfer_hausdorff(p.frame.to_voxel(Vx), Fx, p.Vv, F)[0]
        ok = abs(len(Fx) - len(F)) <= 0.02 * len(F)
    rows = {}
    for name in names:
        unc = recovery.follow(p, **VARIANTS[name])
        cap = recovery.follow(p, max_faces=len(F), **VARIANTS[name]) if capped else None
        rows[name] = dict(rec=unc.share, unc=metrics.chamfer_hausdorff(unc.V, unc.F, p.Vv, F)[0],
                          cap=metrics.chamfer_hausdorff(cap.V, cap.F, p.Vv, F)[0] / ch_x if cap is not None else np.nan,
                          lost=unc.counts, q_unc=metrics.quad_ratio(unc.V, unc.F),
                          q_cap=metrics.quad_ratio(cap.V, cap.F) if cap is not None else np.nan,
                          q_art=metrics.quad_ratio(p.Vv, F))
    return rows, ok


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--count", type=int, default=20)
    p.add_argument("--out", default="out/tune_recovery")
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--no-cap", action="store_true",
                   help="unconstrained only (variants of the flips and part-way moves, which a cap does not use)")
    a = p.parse_args(argv)
    judged = set(validation_files(DEFAULT_DATA, 40, 0))
    files = [f for f in validation_files(DEFAULT_DATA, a.limit, a.seed) if f not in judged][:a.count]
    all_rows, oks = [], []
    for f in files:
        rows, ok = measure(f, a.variants, a.out, capped=not a.no_cap)
        all_rows.append(rows)
        oks.append(ok)
        name = os.path.splitext(os.path.basename(f))[0][:40]
        print(f"{name:<40} " + "  ".join(f"{n} {r['rec']:.1%} {r['unc']:.5f} {r['cap']:.3f}"
                                          for n, r in rows.items()), flush=True)
    first = a.variants[0]
    print(f"{len(files)} meshes, Decimate within 2 % of the count on {sum(oks)}")
    print(f"{'variant':<12} {'recovery':>8} {'worst':>6} {'cap/Decimate':>12} {'unc/' + first:>12} {'cap/' + first:>12}")
    for n in a.variants:
        rec = [r[n]["rec"] for r in all_rows]
        capx = np.median([r[n]["cap"] for r, o in zip(all_rows, oks) if o]) if any(oks) else np.nan
        ru = np.median([r[n]["unc"] / r[first]["unc"] for r in all_rows])
        rc = np.median([r[n]["cap"] / r[first]["cap"] for r in all_rows])
        lost = {k: sum(r[n]["lost"][k] for r in all_rows) for k in recovery.STAGES}
        q = [np.median([r[n][k] for r in all_rows]) for k in ("q_unc", "q_cap", "q_art")]
        print(f"{n:<12} {np.median(rec):>8.1%} {min(rec):>6.1%} {capx:>12.3f} {ru:>12.3f} {rc:>12.3f}  "
              f"quad ratio {q[0]:.3f} / capped {q[1]:.3f} (artists {q[2]:.3f})  lost: "
              + ", ".join(f"{k} {v}" for k, v in lost.items() if v), flush=True)


if __name__ == "__main__":
    main()
