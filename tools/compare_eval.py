"""Two ``evaluate --out`` runs of the same inputs compared per mesh: the ship decision's numbers.

``python tools/compare_eval.py NEW OLD [--method "triflow (budget)"] [--worst 5]``: per input that
both ``NEW/results.csv`` and ``OLD/results.csv`` hold the method for, NEW's Chamfer over OLD's
and NEW's quad ratio and slivers beside OLD's; prints the median ratio, on how many NEW is lower,
the same on the faithful inputs, and the inputs where NEW is worst and best.
"""
import argparse
import os
import sys

import numpy as np


def main(argv=None) -> int:
    from triflow.evaluation.evaluate import read_results
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("new")
    p.add_argument("old")
    p.add_argument("--method", default="triflow (budget)")
    p.add_argument("--worst", type=int, default=5)
    a = p.parse_args(argv)
    new, old = ({r["input"]: r for r in read_results(os.path.join(d, "results.csv"))
                 if r["method"] == a.method and "failed" not in r} for d in (a.new, a.old))
    both = sorted(set(new) & set(old))
    if not both:
        print(f"no input holds {a.method!r} in both runs", file=sys.stderr)
        return 2
    ratio = np.array([new[n]["chamfer"] / old[n]["chamfer"] for n in both])
    faithful = np.array([bool(new[n].get("faithful")) for n in both])
    print(f"{a.method}: {len(both)} inputs; Chamfer {a.new} ÷ {a.old}: median {np.median(ratio):.3f}, "
          f"lower on {int((ratio < 1).sum())} of {len(both)}")
    if faithful.any():
        print(f"faithful inputs ({int(faithful.sum())}): ratios {', '.join(f'{x:.2f}' for x in ratio[faithful])}")
    for key in ("chamfer", "quad_ratio", "slivers", "face_error"):
        a_, b_ = (np.array([d[n].get(key, np.nan) for n in both], float) for d in (new, old))
        print(f"{key}: mean {np.nanmean(a_):.5f} against {np.nanmean(b_):.5f}, median {np.nanmedian(a_):.5f} "
              f"against {np.nanmedian(b_):.5f}; higher on {int((a_ > b_).sum())}, lower on {int((a_ < b_).sum())}")
    order = np.argsort(ratio)
    for label, idx in (("worst", order[::-1][:a.worst]), ("best", order[:a.worst])):
        print(f"{label}: " + "; ".join(f"{both[i]} {ratio[i]:.2f}×" for i in idx))
    return 0


if __name__ == "__main__":
    sys.exit(main())
