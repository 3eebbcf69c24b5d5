"""Command line: ``python -m triflow {retopo,transfer,densify,example} ...``.

Reads and writes what trimesh reads/writes (obj, ply, glb, stl, off); prints one
progress line per stage on stderr; a :class:`TriflowError` prints its message and
exits with status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from .errors import TriflowError
from .options import DEVICES, SYMMETRY, RetopoOptions, TransferOptions, tolerance_arg


class _Progress:
    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.t0 = {}

    def __call__(self, stage: str, fraction: float) -> None:
        if fraction <= 0.0:
            self.t0[stage] = time.perf_counter()
            print(f"  {stage:<10} ...", end="", file=self.stream, flush=True)
        else:
            dt = time.perf_counter() - self.t0.get(stage, time.perf_counter())
            print(f" done in {dt:6.2f} s", file=self.stream, flush=True)


def _thickened_note(ex) -> None:
    if ex.thickened:
        how = (f"cut back to one sheet ({ex.back_faces:,} back faces dropped)" if ex.back_faces
               else "kept as shells")
        print(f"note: {ex.thickened} open part(s) had no inside; the band thickened them into shells, "
              f"{how}", file=sys.stderr)


def _sheets_argument(p, default: bool) -> None:
    p.add_argument("--sheets", choices=["one", "shell"], default="one" if default else "shell",
                   help="open parts (leaves, cloth, cards): 'one' sheet with a boundary, wound as the "
                        "input (default), or the closed 'shell' the band thickens them into")


def _cmd_retopo(a) -> int:
    from .extraction.meshfile import read_mesh, write_mesh
    from .retopo import retopo

    o = RetopoOptions(faces=a.faces, max_faces=a.max_faces, match_faces=a.match_faces, quad_ratio=a.quad_ratio,
                      resolution=a.resolution, seed=a.seed, device=a.device, weights=a.weights, steps=a.steps,
                      temperature=a.temperature, views=a.views, tau=a.tau, lambda_t=a.lambda_t,
                      tolerance=a.tolerance, up=a.up, one_sheet=a.sheets == "one", symmetry=a.symmetry,
                      hard_edges=a.hard_edges)
    V, F = read_mesh(a.input)
    print(f"retopo: {a.input} ({len(F):,} tris) → {o.faces:,} faces, quad ratio {o.quad_ratio}, "
          f"extraction at {o.resolution}³, seed {o.seed}, {o.steps or 'the weights’ own'} sampling steps",
          file=sys.stderr)
    r = retopo(V, F, o, progress=_Progress())
    for w in r.warnings:
        print(f"warning: {w}", file=sys.stderr)
    write_mesh(a.output, r.V, r.F, protect=(a.input,))
    ex = r.extraction
    print(f"wrote {a.output}: {len(r.V):,} vertices, {len(r.F):,} triangles "
          f"({ex.regions:,} regions; stopped by {ex.qem.reached}; {sum(r.timings.values()):.1f} s)")
    _thickened_note(ex)
    return 0


def _cmd_transfer(a) -> int:
    from .extraction.meshfile import read_mesh, write_mesh
    from .extraction.pipeline import transfer_topology

    o = TransferOptions(resolution=a.resolution, tau=a.tau, lambda_t=a.lambda_t, max_faces=a.max_faces,
                        one_sheet=a.sheets == "one")
    gV, gF = read_mesh(a.guide)
    tV, tF = read_mesh(a.input)
    print(f"transfer: guide {a.guide} ({len(gF):,} tris) onto {a.input} ({len(tF):,} tris) "
          f"at {o.resolution}³", file=sys.stderr)
    r = transfer_topology(gV, gF, tV, tF, o, progress=_Progress())
    write_mesh(a.output, r.V, r.F, protect=(a.input, a.guide))
    ex = r.extraction
    kept = "guide faces and vertex order kept" if r.guide_faces_kept else "new faces"
    print(f"wrote {a.output}: {len(r.V):,} vertices, {len(r.F):,} triangles ({kept}; "
          f"{r.kept_vertices}/{len(gV)} guide vertices, {r.kept_faces}/{len(gF)} guide faces; "
          f"stopped by {ex.qem.reached})")
    _thickened_note(ex)
    return 0


def _cmd_densify(a) -> int:
    from .extraction.meshfile import read_mesh, write_mesh
    from .extraction.pipeline import densify

    V, F = read_mesh(a.input)
    Vd, Fd = densify(V, F, a.resolution)
    write_mesh(a.output, Vd, Fd, protect=(a.input,))
    print(f"wrote {a.output}: {len(Vd):,} vertices, {len(Fd):,} triangles (marching cubes at {a.resolution}³)")
    return 0


def _cmd_example(a) -> int:
    from . import examples
    from .extraction.meshfile import write_mesh

    os.makedirs(a.outdir, exist_ok=True)
    V, F = examples.beveled_cube()
    Vd, Fd = examples.sculpted(V, F, subdivisions=a.subdivisions, seed=a.seed)
    g, d = os.path.join(a.outdir, "guide.obj"), os.path.join(a.outdir, "dense.ply")
    write_mesh(g, V, F)
    write_mesh(d, Vd, Fd)
    print(f"wrote {g} ({len(F)} tris, the low-poly cage) and {d} ({len(Fd):,} tris, its dense sculpt)")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    R, T = RetopoOptions(), TransferOptions()         # the defaults, held there once
    r = sub.add_parser("retopo", help="retopologise a mesh with the learned model")
    r.add_argument("input")
    r.add_argument("output")
    r.add_argument("--faces", type=int, required=True, help="target triangle count (conditions the model)")
    r.add_argument("--max-faces", type=int, default=None, help="hard cap on triangles")
    r.add_argument("--match-faces", action="store_true",
                   help="when the field implies fewer than 90%% of --faces, add vertices until it does "
                        "(with --max-faces N --faces N: the Blender panel's budget)")
    r.add_argument("--quad-ratio", type=float, default=R.quad_ratio, help="target quad ratio in [0, 1]")
    r.add_argument("--resolution", type=int, default=R.resolution, help="extraction grid")
    r.add_argument("--device", default=R.device, choices=list(DEVICES),
                   help="cpu: the bundled numpy runtime; cuda, mps: torch (auto: a GPU torch has, else cpu); "
                        "torch-cpu: torch on the CPU, the reference")
    r.add_argument("--seed", type=int, default=R.seed)
    r.add_argument("--steps", type=int, default=None, help="flow sampling steps (default: the weights' own)")
    r.add_argument("--temperature", type=float, default=None,
                   help="scale of the flow's starting noise in [0, 1] (default: the weights' own)")
    r.add_argument("--views", type=int, default=None,
                   help="mirrored views of the input averaged, 1-4 (default: the weights' own)")
    r.add_argument("--up", default=R.up, choices=["y", "z"],
                   help="the input's up axis (the model learned y-up meshes; z-up ones are turned for it)")
    r.add_argument("--weights", default=None,
                   help="the bundled 'fine' (default: the field at 256³) or 'draft' set (at 64³: faster, "
                        "coarser), or a folder of other weights")
    r.add_argument("--tau", type=float, default=R.tau, help="root threshold in voxels")
    r.add_argument("--lambda-t", type=float, default=R.lambda_t,
                   help=f"pull towards the sampled targets (default {R.lambda_t:g}: the surface fit places vertices)")
    r.add_argument("--tolerance", type=tolerance_arg, default=R.tolerance,
                   help="with --max-faces: how far (model-grid voxels, RMS) a region's one vertex may "
                        f"stand from its surface before it keeps more (default {R.tolerance}; 'none': "
                        "one vertex a region)")
    _sheets_argument(r, R.one_sheet)
    r.add_argument("--symmetry", choices=list(SYMMETRY), default=None,
                   help="make the result mirror-symmetric across the plane where this coordinate of "
                        "the input is 0 (the side above it is kept and mirrored)")
    r.add_argument("--hard-edges", type=float, default=R.hard_edges, metavar="DEGREES",
                   help="lay the result's edges along the input's creases sharper than this angle "
                        "(e.g. 30; default 0: off; creases the input shows flat on both sides)")
    r.set_defaults(fn=_cmd_retopo)
    t = sub.add_parser("transfer", help="re-fit a guide mesh's topology onto new geometry")
    t.add_argument("--guide", required=True, help="the existing low-poly mesh")
    t.add_argument("input", help="the new (dense) geometry")
    t.add_argument("output")
    t.add_argument("--resolution", type=int, default=T.resolution)
    t.add_argument("--max-faces", type=int, default=T.max_faces, help="hard cap on triangles")
    t.add_argument("--tau", type=float, default=T.tau, help="root threshold in voxels")
    t.add_argument("--lambda-t", type=float, default=T.lambda_t, help="pull towards the guide's vertices")
    _sheets_argument(t, T.one_sheet)
    t.set_defaults(fn=_cmd_transfer)
    d = sub.add_parser("densify", help="marching-cubes proxy of a mesh's SDF")
    d.add_argument("input")
    d.add_argument("output")
    d.add_argument("--resolution", type=int, default=256)
    d.set_defaults(fn=_cmd_densify)
    e = sub.add_parser("example", help="write the bundled example (a cage and its sculpt)")
    e.add_argument("outdir")
    e.add_argument("--subdivisions", type=int, default=5)
    e.add_argument("--seed", type=int, default=0)
    e.set_defaults(fn=_cmd_example)
    a = p.parse_args(argv)
    try:
        return a.fn(a)
    except TriflowError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
