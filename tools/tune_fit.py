"""Choose the surface fit's weights on a tuning subset (not the meshes the evaluation judges on).

``python tools/tune_fit.py --limit 40 --seed 1 [--variants NAME ...]``

Per mesh (cached in ``out/tune``): the artist mesh, its dense input (marching cubes at
256³, as ``make evaluate``), the unfitted extraction of the artist's exact field at 256³
(unconstrained and capped at the artist's triangle count; :mod:`triflow.evaluation.recovery`)
and Blender's Decimate at that count. Per variant of :data:`VARIANTS`: the capped
extraction's Chamfer to the artist mesh (``make evaluate`` units) ÷ Decimate's, its quad
ratio, and the unconstrained extraction's resolvable-vertex recovery; medians over all
meshes and over the faithful ones (one closed part, dense input within 0.00025 of the artist).
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from triflow.evaluation import recovery
from triflow.evaluation.evaluate import FAITHFUL_DENSE, one_closed_part
from triflow.evaluation.peers import blender_decimate
from triflow.extraction import metrics
from triflow.extraction.fit import Surface, fit_surface
from triflow.extraction.meshfile import read_mesh
from triflow.extraction.meshin import Frame, check_mesh
from triflow.extraction.pipeline import densify
from triflow.training.split import DEFAULT_DATA, validation_files

VARIANTS = {
    "none": None,
    "proxy-flat100": dict(surface="proxy", w_flat=100.0, flat_tolerance=None),   # the fit before issue 22
    "input-flat0": dict(),                                                       # the default now
    "input-flat100": dict(w_flat=100.0, flat_tolerance=None),
    "input-flat100-t0.1": dict(w_flat=100.0, flat_tolerance=0.1),
    "input-flat100-t0.25": dict(w_flat=100.0, flat_tolerance=0.25),
    "input-flat10-t0.25": dict(w_flat=10.0, flat_tolerance=0.25),
    "input-flat0-d0.1": dict(w_detail=0.1),
    "input-flat0-d1": dict(w_detail=1.0),
}


def cached(path, out_dir):
    name = os.path.splitext(os.path.basename(path))[0]
    out = os.path.join(out_dir, name + ".npz")
    if os.path.exists(out):
        with np.load(out) as z:
            return {k: z[k] for k in z.files}
    V, F = check_mesh(*read_mesh(path))
    Vd, Fd = densify(V, F, 256)
    frame = Frame.fit(Vd[np.unique(Fd)], 256)
    unc = recovery.diagnose(V, F, dense=(Vd, Fd), fit=False)
    cap = recovery.diagnose(V, F, dense=(Vd, Fd), fit=False, max_faces=len(F))
    Vx, Fx = blender_decimate(Vd, Fd, len(F))
    from triflow.extraction.sdf import voxel_sdf
    from triflow.extraction.pipeline import proxy_parts
    Vp, Fp, _ = proxy_parts(voxel_sdf(Vd, Fd, frame=frame))
    one_closed = one_closed_part(V, F)
    d = dict(V=frame.to_voxel(V), F=F, Vd=frame.to_voxel(Vd), Fd=Fd, Vu=unc.V, Fu=unc.F, res=unc.resolvable,
             Vc=cap.V, Fc=cap.F, Vx=frame.to_voxel(Vx), Fx=Fx, Vp=Vp, Fp=Fp,
             dense_ch=metrics.chamfer_hausdorff(Vd, Fd, V, F)[0], one_closed=one_closed)
    os.makedirs(out_dir, exist_ok=True)
    np.savez(out, **d)
    return d


def run_variant(d, kw):
    out = {}
    for key, Vk, Fk in (("unc", "Vu", "Fu"), ("cap", "Vc", "Fc")):
        V, F = d[Vk], d[Fk]
        if kw is not None:
            kw = dict(kw)
            surf = Surface(d["Vp"], d["Fp"]) if kw.pop("surface", "input") == "proxy" else Surface(d["Vd"], d["Fd"])
            V = fit_surface(V, F, surf, **kw).V
        out[key] = (V, F)
    ch = metrics.chamfer_hausdorff(*out["cap"], d["V"], d["F"])[0]
    chx = metrics.chamfer_hausdorff(d["Vx"], d["Fx"], d["V"], d["F"])[0]
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(out["unc"][0]).query(d["V"][d["res"]])
    return dict(ratio=ch / chx, chamfer=ch, quad=metrics.quad_ratio(*out["cap"]),
                rec=float(np.mean(dist <= recovery.NEAR)) if len(dist) else 1.0,
                decimate_ok=abs(len(d["Fx"]) - len(d["F"])) <= 0.02 * len(d["F"]))


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default="out/tune")
    p.add_argument("--variants", nargs="*", default=list(VARIANTS))
    a = p.parse_args(argv)
    files = validation_files(DEFAULT_DATA, a.limit, a.seed)
    judged = set(validation_files(DEFAULT_DATA, 40, 0))
    files = [f for f in files if f not in judged]          # never tune on the judged meshes
    data = []
    for f in files:
        data.append(cached(f, a.out))
        print(f"cached {os.path.basename(f)}", file=sys.stderr, flush=True)
    faithful = [bool(d["one_closed"]) and float(d["dense_ch"]) < FAITHFUL_DENSE for d in data]
    print(f"{len(data)} meshes, {sum(faithful)} faithful")
    print(f"{'variant':<22} {'ratio med':>9} {'(faithful)':>10} {'chamfer':>8} {'quad':>6} {'artist':>6} "
          f"{'recovery':>8} {'worst':>6}")
    quad_artist = np.median([metrics.quad_ratio(d["V"], d["F"]) for d in data])
    for name in a.variants:
        rows = [run_variant(d, VARIANTS[name]) for d in data]
        ok = [r["decimate_ok"] for r in rows]
        ratio = np.median([r["ratio"] for r, o in zip(rows, ok) if o])
        ratio_f = np.median([r["ratio"] for r, o, fa in zip(rows, ok, faithful) if o and fa] or [np.nan])
        print(f"{name:<22} {ratio:>9.3f} {ratio_f:>10.3f} {np.median([r['chamfer'] for r in rows]):>8.5f} "
              f"{np.median([r['quad'] for r in rows]):>6.3f} {quad_artist:>6.3f} "
              f"{np.median([r['rec'] for r in rows]):>8.1%} {min(r['rec'] for r in rows):>6.1%}", flush=True)


if __name__ == "__main__":
    main()
