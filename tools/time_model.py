"""The model stage's time and peak memory, per bundled set, on the judged validation meshes' bands.

``python tools/time_model.py [--sets fine draft] [--limit 40] [--every 1] [--threads 1]``: per
mesh of the judged 40 (``--limit 40 --seed 0``, densified at 256³ as ``make evaluate`` does),
the band at each set's grid and the time and peak memory (:class:`~triflow.evaluation.evaluate.measured`)
of :func:`~triflow.model.generate.predict_nvf` with the set's own sampler (steps, views); then the
same for ``make bench-blender``'s input (the 500,000-face sculpted cube); a markdown table of the
median and the largest per set. The threads are numba's and the BLAS's (``OMP_NUM_THREADS`` is set
before numpy loads). Not a test: the numbers go in docs/model-card.md.
"""
import argparse
import os
import sys


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sets", nargs="+", default=["fine", "draft"])
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--every", type=int, default=1, help="every k-th of the judged meshes")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    os.environ["OMP_NUM_THREADS"] = str(a.threads)      # before numpy: the BLAS reads it once
    import numpy as np

    from triflow.evaluation.evaluate import measured
    from triflow.examples import beveled_cube, dense_cube
    from triflow.extraction.meshfile import read_mesh
    from triflow.extraction.meshin import Frame, check_mesh
    from triflow.extraction.pipeline import densify
    from triflow.extraction.sdf import voxel_sdf
    from triflow.model.generate import load_models, predict_nvf, set_threads
    from triflow.training.split import DEFAULT_DATA, validation_files

    set_threads(a.threads)
    models = {s: load_models(s, "cpu") for s in a.sets}
    V0, F0 = beveled_cube()
    for m in models.values():                            # numba's kernels compiled or loaded, untimed
        predict_nvf(m, voxel_sdf(V0, F0, frame=Frame.fit(V0, m.resolution)), 100, 0.95, None,
                    np.random.default_rng(0))
    inputs = [(os.path.splitext(os.path.basename(f))[0], f)
              for f in validation_files(os.path.realpath(DEFAULT_DATA), a.limit, 0)[::a.every]]
    inputs.append(("bench-blender input", None))
    rows = {s: [] for s in a.sets}
    for name, f in inputs:
        if f is None:
            Vd, Fd = dense_cube(500000)
            faces = 5000
        else:
            V, F = check_mesh(*read_mesh(f))
            Vd, Fd = densify(V, F, 256)
            faces = len(F)
        for s, m in models.items():
            sdf = voxel_sdf(Vd, Fd, frame=Frame.fit(Vd[np.unique(Fd)], m.resolution))
            with measured() as t:
                predict_nvf(m, sdf, faces, 0.95, None, np.random.default_rng(0))
            rows[s].append((name, len(sdf.coords), t.seconds, t.peak_mib))
            print(f"{s:6} {name[:48]:48} band {len(sdf.coords):9,d}  {t.seconds:7.2f} s  {t.peak_mib:7.0f} MiB",
                  file=sys.stderr, flush=True)
    print(f"| set | grid, views | inputs | band voxels, median / max | seconds, median / max | peak MiB, "
          f"median / max | bench-blender input: band, seconds, MiB |  (threads: {a.threads})")
    print("|---|---|---|---|---|---|---|")
    for s, rs in rows.items():
        judged, bench = rs[:-1], rs[-1]
        b, sec, mib = (np.array([r[k] for r in judged]) for k in (1, 2, 3))
        m = models[s]
        print(f"| {s} | {m.resolution}³, {m.views} | {len(judged)} | {np.median(b):,.0f} / {b.max():,.0f} | "
              f"{np.median(sec):.2f} / {sec.max():.2f} | {np.median(mib):.0f} / {mib.max():.0f} | "
              f"{bench[1]:,d}, {bench[2]:.2f} s, {bench[3]:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
