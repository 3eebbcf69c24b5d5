"""Choose the hard-edge handling on a tuning subset (not the meshes the evaluation judges on).

``python tools/tune_creases.py [--variants NAME ...] [--names SUBSTRING ...] [--weights SET]``

Inputs: the hard-surface meshes of the tuning subset (``--limit 40 --seed 1``, :data:`NAMES`)
that are not among the judged 40 (``--seed 0``; 6 of the 8), each artist mesh subdivided flat
to at least :data:`MIN_TRIANGLES` triangles (its creases kept exactly, so the input's sharp
edges are the artist's). Per mesh and budget the networks' field (``--weights``: the draft
set by default, the one the committed table was measured with) is sampled once
(``retopo(reuse=…)``), then per variant of :data:`VARIANTS` the extraction runs again in
budget mode at the artist's triangle count (or a multiple of it) with Follow Hard Edges at
30° (or off). Prints per mesh and variant the share of the input's sharp-edge length within
1 voxel (256³) of a result edge
(:func:`~triflow.extraction.metrics.sharp_edge_share`) and the Chamfer to the artist mesh;
then per variant the median and mean share, the mean Chamfer and the median per-mesh
Chamfer ratio to the first variant (compare variants at the same budget).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))

from triflow.extraction import metrics  # noqa: E402
from triflow.extraction.meshfile import read_mesh  # noqa: E402
from triflow.extraction.meshin import check_mesh  # noqa: E402
from triflow.options import RetopoOptions  # noqa: E402
from triflow.retopo import retopo  # noqa: E402
from triflow.training.split import DEFAULT_DATA, validation_files  # noqa: E402

NAMES = ("stonemine_large", "pine_maritime_4_needles", "celt_sb_shields", "gaul_fortress_props",
         "gaul_standard_boar", "blacksmith_bucket", "hele_house_b_props", "helmet_hele_thracian")
MIN_TRIANGLES = 20_000
ANGLE = 30.0

#: name -> (RetopoOptions overrides, the budget as a multiple of the artist's triangle count)
VARIANTS = {
    "off": ({"hard_edges": 0.0}, 1.0),
    "shipped": ({"hard_edges": ANGLE}, 1.0),
    "off 1.5x": ({"hard_edges": 0.0}, 1.5),
    "shipped 1.5x": ({"hard_edges": ANGLE}, 1.5),
    "off 2x": ({"hard_edges": 0.0}, 2.0),
    "shipped 2x": ({"hard_edges": ANGLE}, 2.0),
}


def subdivided(V, F, least: int = MIN_TRIANGLES):
    """``V, F`` split 1→4 (midpoints, flat) until it has at least ``least`` triangles."""
    import trimesh
    while len(F) < least:
        V, F = trimesh.remesh.subdivide(V, F)
    return np.asarray(V, np.float64), np.asarray(F, np.int64)


def measure(path, names, models):
    V, F = check_mesh(*read_mesh(path))
    Vs, Fs = subdivided(V, F)
    reuse, rows = {}, {}
    voxel = float(np.ptp(V, axis=0).max()) / 256.0
    for name in names:
        over, scale = VARIANTS[name]
        o = RetopoOptions.budget(int(round(scale * len(F))), resolution=256, **over)
        r = retopo(Vs, Fs, o, models=models, reuse=reuse)
        share = metrics.sharp_edge_share(Vs, Fs, r.V, r.F, voxel, ANGLE)
        ch = metrics.chamfer_hausdorff(r.V, r.F, V, F, n_samples=10000, seed=0)[0]
        rows[name] = dict(share=share, chamfer=ch, faces=len(r.F))
    return rows


def main(argv=None):
    from triflow.model.generate import load_models
    p = argparse.ArgumentParser()
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    p.add_argument("--names", nargs="*", default=list(NAMES), help="substrings of the meshes' names")
    p.add_argument("--weights", default="draft", help="a bundled set (fine, draft) or a weights folder")
    a = p.parse_args(argv)
    judged = set(validation_files(DEFAULT_DATA, 40, 0))
    files = [f for f in validation_files(DEFAULT_DATA, 40, 1)
             if f not in judged and any(n in os.path.basename(f) for n in a.names)]
    models = load_models(a.weights, "cpu")
    all_rows = []
    for f in files:
        rows = measure(f, a.variants, models)
        all_rows.append(rows)
        name = os.path.splitext(os.path.basename(f))[0][:36]
        print(f"{name:<36} " + "  ".join(f"{n} {r['share']:.3f} {r['chamfer']:.5f} ({r['faces']})"
                                          for n, r in rows.items()), flush=True)
    first = a.variants[0]
    print(f"{len(files)} meshes")
    print(f"{'variant':<16} {'share median':>12} {'mean':>6} {'Chamfer mean':>12} {'÷ ' + first:>10}")
    for n in a.variants:
        share = [r[n]["share"] for r in all_rows]
        ch = [r[n]["chamfer"] for r in all_rows]
        ratio = np.median([r[n]["chamfer"] / r[first]["chamfer"] for r in all_rows])
        print(f"{n:<16} {np.median(share):>12.3f} {np.mean(share):>6.3f} {np.mean(ch):>12.5f} {ratio:>10.3f}",
              flush=True)


if __name__ == "__main__":
    main()
