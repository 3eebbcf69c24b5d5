"""Where the exact field's quads go: the artist's quads against the extraction of its own field.

``python tools/quad_recovery.py [--limit 40 --seed 1 | --clean] [--count 20] [--min-ratio 0.6] [--budget]``

Per mesh of the subset whose artist quad ratio is at least ``--min-ratio``: the artist
mesh's and the result's face counts and quad ratios (:func:`triflow.extraction.metrics.quad_ratio`),
the resolvable-vertex recovery (:func:`triflow.evaluation.recovery.diagnose`, unconstrained,
256³), the artist's quads (the pairs its quad ratio matches) whose four corners are recovered,
how many of those the result has as two faces on the same four vertices, and the result's
*extra* vertices: those with no artist vertex within 1 voxel (a surface the artist mesh does
not have, such as the densification's intersection curves and the far side of a thickened
sheet), with their median distance to the artist mesh. ``--clean``: the clean set
(``evaluate.clean_files``: one closed part, so no such surface); ``--budget``: capped at the
artist's triangle count, as the budget rows are.
"""

from __future__ import annotations

import argparse
import os
import sys

import igl
import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from triflow.evaluation import recovery  # noqa: E402
from triflow.evaluation.evaluate import clean_files  # noqa: E402
from triflow.extraction import metrics  # noqa: E402
from triflow.extraction.meshfile import read_mesh  # noqa: E402
from triflow.extraction.meshin import check_mesh  # noqa: E402
from triflow.extraction.pipeline import densify  # noqa: E402
from triflow.training.split import DEFAULT_DATA, validation_files  # noqa: E402


def matched_quads(V, F) -> np.ndarray:
    """``(q, 2)`` face pairs: the quads :func:`~triflow.extraction.metrics.quad_ratio` counts."""
    pairs, quality = metrics._quad_candidates(V, F, 5.0, 185.0)
    if len(pairs) == 0:
        return pairs
    return pairs[metrics._max_matching(len(F), pairs, quality)]


def measure(path, budget: bool = False) -> dict:
    V, F = check_mesh(*read_mesh(path))
    Vd, Fd = densify(V, F, 256)
    p = recovery.prepare(V, F, dense=(Vd, Fd))
    r = recovery.follow(p, max_faces=len(F) if budget else None)
    d, near = cKDTree(r.V).query(p.Vv)
    found = d <= recovery.NEAR
    faces = {frozenset(f) for f in r.F.tolist()}
    whole = kept = 0
    for a, b in matched_quads(p.Vv, F):
        corners = sorted(set(F[a]) | set(F[b]))
        if not found[corners].all():
            continue
        whole += 1
        q = set(near[corners].tolist())
        kept += len(q) == 4 and sum(f <= q for f in faces) >= 2
    extra = cKDTree(p.Vv).query(r.V)[0] > recovery.NEAR
    off = np.sqrt(igl.point_mesh_squared_distance(r.V[extra], p.Vv, F)[0]) if extra.any() else np.zeros(1)
    return dict(faces=len(F), q=metrics.quad_ratio(V, F), out_faces=len(r.F),
                out_q=metrics.quad_ratio(r.V, r.F), recovery=r.share, whole=whole, kept=kept,
                extra=int(extra.sum()), out_vertices=len(r.V), off=float(np.median(off)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--limit", type=int, default=40)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--count", type=int, default=20)
    ap.add_argument("--min-ratio", type=float, default=0.6)
    ap.add_argument("--clean", action="store_true", help="the clean set instead of the validation subset")
    ap.add_argument("--budget", action="store_true", help="cap at the artist mesh's triangle count")
    a = ap.parse_args(argv)
    files = clean_files(DEFAULT_DATA) if a.clean else validation_files(DEFAULT_DATA, a.limit, a.seed)
    print("mesh | faces, quad ratio | result's faces, quad ratio | recovery | artist quads "
          "recovered whole: kept as two faces | extra vertices of the result (median voxels off)")
    for path in files[:a.count]:
        V, F = check_mesh(*read_mesh(path))
        if metrics.quad_ratio(V, F) < a.min_ratio:
            continue
        m = measure(path, a.budget)
        print(f"{os.path.splitext(os.path.basename(path))[0][:40]:40s} | {m['faces']}, {m['q']:.2f} | "
              f"{m['out_faces']}, {m['out_q']:.2f} | {m['recovery']:.1%} | {m['whole']}: {m['kept']} | "
              f"{m['extra']} of {m['out_vertices']} ({m['off']:.2f})", flush=True)


if __name__ == "__main__":
    main()
