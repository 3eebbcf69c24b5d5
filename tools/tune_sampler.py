"""Choose the sampler's defaults for a set of weights on a tuning subset (not the judged meshes).

``python tools/tune_sampler.py WEIGHTS_DIR [--limit 40 --seed 1 --count 12] [--variants 25,1.0,1 1,0.0,1 ...]``

A variant is ``steps,temperature,views``. Per mesh of the tuning subset (``validation_files``
``--limit --seed`` minus the 40 that ``make evaluate`` judges, the first ``--count``): the
artist mesh densified at 256³ as ``make evaluate`` does, then per variant TriFlow in budget
mode (the panel's: matched to the artist's triangle count and capped at it) with those
sampler settings. Prints per mesh each variant's Chamfer to the artist mesh ÷ Blender
Decimate's at the same count and its model-stage seconds; then per variant the median of
that ratio (over the meshes where Decimate lands within 2 % of the count), the median
per-mesh ratio to the first variant and the median model seconds. Decimate's meshes are
cached in ``--out`` (the cache ``tools/tune_recovery.py`` keeps).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from triflow.evaluation.evaluate import mesh_metrics  # noqa: E402
from triflow.extraction.meshfile import read_mesh  # noqa: E402
from triflow.extraction.meshin import check_mesh  # noqa: E402
from triflow.extraction.pipeline import densify  # noqa: E402
from triflow.model.generate import load_models  # noqa: E402
from triflow.options import RetopoOptions  # noqa: E402
from triflow.retopo import retopo  # noqa: E402
from triflow.training.split import DEFAULT_DATA, validation_files  # noqa: E402
from tune_recovery import decimated  # noqa: E402  (tools/ is the script's own directory)


def parse_variant(text: str) -> tuple[int, float, int]:
    steps, temperature, views = text.split(",")
    return int(steps), float(temperature), int(views)


def measure(path, models, variants, out_dir):
    """``({variant: (Chamfer ÷ Decimate, model seconds)}, Decimate within 2 %)`` for one mesh."""
    V, F = check_mesh(*read_mesh(path))
    Vd, Fd = densify(V, F, 256)
    n = len(F)
    Vx, Fx = decimated(path, Vd, Fd, n, out_dir)
    ch_x = mesh_metrics(Vx, Fx, V, F, n)["chamfer"]
    rows = {}
    for text in variants:
        steps, temperature, views = parse_variant(text)
        r = retopo(Vd, Fd, RetopoOptions.budget(n, steps=steps, temperature=temperature, views=views),
                   models=models)
        rows[text] = (mesh_metrics(r.V, r.F, V, F, n)["chamfer"] / ch_x, r.timings.get("model", float("nan")))
    return rows, abs(len(Fx) - n) <= 0.02 * n


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("weights")
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--count", type=int, default=12)
    p.add_argument("--out", default="out/tune_recovery")
    p.add_argument("--variants", nargs="*", default=["25,1.0,1", "8,1.0,1", "1,0.0,1"])
    a = p.parse_args(argv)
    models = load_models(a.weights, "cpu")
    judged = set(validation_files(DEFAULT_DATA, 40, 0))
    files = [f for f in validation_files(DEFAULT_DATA, a.limit, a.seed) if f not in judged][:a.count]
    all_rows, oks = [], []
    for f in files:
        rows, ok = measure(f, models, a.variants, a.out)
        all_rows.append(rows)
        oks.append(ok)
        name = os.path.splitext(os.path.basename(f))[0][:40]
        print(f"{name:<40} {'' if ok else '(Decimate misses) '}"
              + "  ".join(f"{v} {r[0]:.3f} {r[1]:.1f}s" for v, r in rows.items()), flush=True)
    first = a.variants[0]
    print(f"{len(files)} meshes, Decimate within 2 % of the count on {sum(oks)}")
    print(f"{'variant':<12} {'÷ Decimate':>10} {'÷ ' + first:>12} {'model s':>8}")
    for v in a.variants:
        rx = np.median([r[v][0] for r, o in zip(all_rows, oks) if o])
        rf = np.median([r[v][0] / r[first][0] for r in all_rows])
        t = np.median([r[v][1] for r in all_rows])
        print(f"{v:<12} {rx:>10.3f} {rf:>12.3f} {t:>8.1f}", flush=True)


if __name__ == "__main__":
    main()
