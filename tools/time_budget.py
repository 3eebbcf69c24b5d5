"""A budget run's time with one extraction worker and with several, alternating in one process.

``python tools/time_budget.py [--workers 1 2] [--rounds 3] [--faces 500000] [--target 5000]
[--weights fine] [--bpy]``: ``make bench-blender``'s input (:func:`triflow.examples.dense_cube`),
sampled once (``retopo(reuse=…)``, so each timed run is the extraction grid's SDF, proxy, the
extractions and the fits, not the model), then ``--rounds`` times each ``--workers`` count of
:data:`triflow.options.WORKERS` in turn: the total and the :func:`triflow.retopo._extract` calls'
seconds per run, and the median ratio of each count to the first. ``--bpy`` imports Blender's
module first, as inside Blender. The runs must give the same faces (checked). Not a test: the
numbers go in docs/experiments.md, *A budget's extractions at once*.
"""
import argparse
import sys
import time


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--faces", type=int, default=500_000)
    p.add_argument("--target", type=int, default=5000)
    p.add_argument("--weights", default="fine")
    p.add_argument("--bpy", action="store_true")
    a = p.parse_args(argv)
    if a.bpy:
        import bpy  # noqa: F401
    import numpy as np

    import triflow.options as opts
    import triflow.retopo as rt
    from triflow.examples import dense_cube
    from triflow.options import RetopoOptions

    spent = []
    real = rt._extract

    def timed(*args, **kw):
        t0 = time.perf_counter()
        try:
            return real(*args, **kw)
        finally:
            spent.append(time.perf_counter() - t0)

    rt._extract = timed
    V, F = dense_cube(a.faces)
    o, reuse = RetopoOptions.budget(a.target, weights=a.weights), {}
    first = rt.retopo(V, F, o, reuse=reuse).F
    totals = {w: [] for w in a.workers}
    for _ in range(a.rounds):
        for w in a.workers:
            opts.WORKERS, spent[:] = w, []
            t0 = time.perf_counter()
            r = rt.retopo(V, F, o, reuse=reuse)
            totals[w].append(time.perf_counter() - t0)
            if not np.array_equal(r.F, first):
                raise SystemExit(f"{w} workers gave other faces")
            print(f"{w} workers: total {totals[w][-1]:.2f} s, extractions {sum(spent):.2f} s", flush=True)
    base = np.array(totals[a.workers[0]])
    for w in a.workers:
        print(f"{w} workers: median {np.median(totals[w]):.2f} s, "
              f"÷ {a.workers[0]} worker(s) {np.median(np.array(totals[w]) / base):.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
