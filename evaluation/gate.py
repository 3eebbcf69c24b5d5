"""The gate before the flow at 256³ (issue 23): the NVF VAE's reconstruction of the exact
field, run through the extraction in budget mode, against the networks' budget row.

Data form: validation meshes in (their artist meshes; the dense input is the marching
cubes of their SDF at the extraction grid, as ``make evaluate``'s); rows out, one per
input and field — ``networks`` (the bundled draft set's sampled field, the 64³ networks the
gate was set against: the row to beat), ``exact`` (the artist mesh's own NVF at 256³) and ``vae`` (that field encoded to
the VAE's posterior mean and decoded again, window by window: :func:`reconstruct`), and for
a VAE whose decoder sees the SDF ``geometry`` (its field from a zero latent: what the SDF
alone gives it, the floor a flow on its latents must beat) — each extracted as the panel
does (budget = the artist's triangle count, the sampled field's extraction options) and
measured by ``make evaluate``'s metrics.

The VAE comes from a training config (``training/configs/nvf_vae256.json``): its
checkpoint ``out/name.ckpt.pt`` (loaded with ``weights_only``) or, when training has
ended, ``out/name.safetensors``.

``python -m triflow.evaluation.gate [FILES] [--limit 40 --seed 0] [--config CFG]
[--fields networks,geometry]``.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import numpy as np

from ..errors import TriflowError


def load_vae(config: str):
    """The NVF VAE of training config ``config`` and the step it is at."""
    import torch

    from ..model import nets
    from ..model.weights import load
    with open(config) as fh:
        cfg = json.load(fh)
    out, name = cfg["out"], cfg["name"]
    ckpt = os.path.join(out, f"{name}.ckpt.pt")
    if os.path.exists(ckpt):
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
        vae = nets.NVFVAE(**cfg.get("args", {}))
        vae.load_state_dict(state["model"])
        step = int(state["step"])
    elif os.path.exists(os.path.join(out, f"{name}.safetensors")):
        vae, meta = load(out, name)
        step = int(meta.get("steps", 0))
    else:
        raise TriflowError(f"no checkpoint or weights of {name} in {out}")
    vae.eval()
    return vae, step, cfg


def reconstruct(vae, coords, sdf, nvf, resolution: int, size: int, margin: int,
                zero: bool = False) -> np.ndarray:
    """``(k,3)`` vectors: the field ``nvf (k,3)`` (voxels) on the band ``coords (k,3)``,
    ``sdf (k,)``, encoded to ``vae``'s posterior mean and decoded (``t̂ = ŝ²·d̂``), window
    by window (:func:`~triflow.training.crops.windows`: each voxel from the window whose
    core holds it, as if the whole band had been run at once). ``zero``: decoded from a
    zero latent instead, the field a geometry VAE (``NVFVAE(geometry=True)``) gives from
    the SDF alone (``nvf`` is then not read)."""
    import torch

    from ..extraction.sdf import linear_keys
    from ..training.crops import crop, windows
    from ..training.batches import crop_batch

    s = {"coords": np.asarray(coords), "sdf": np.asarray(sdf, np.float32), "nvf": np.asarray(nvf, np.float32)}
    R = int(resolution)
    keys = linear_keys(s["coords"].astype(np.int64), R)
    order = np.argsort(keys)
    sorted_keys = keys[order]
    out = np.full((len(coords), 3), np.nan)
    with torch.no_grad():
        for o in windows(s["coords"], R, size, margin):
            c = crop(s, o, size, margin)
            if not c["core"].any():
                continue
            _, x, mask = crop_batch([c], "NVFVAE", R)
            mean, _, h, pyr = vae.encode(x)
            d, sq = vae.decode(h.with_feats(torch.zeros_like(mean) if zero else mean), pyr, x.feats[:, 4])
            t = (d * (sq ** 2)[:, None])[mask].numpy()
            at = order[np.searchsorted(sorted_keys, linear_keys(x.coords[mask][:, 1:].numpy(), R))]
            out[at] = t
    return out


def gate_field(vae, V, F, resolution: int, size: int, margin: int, zero: bool = False):
    """``nvf(sdf) → NVFGrid`` for :func:`~triflow.retopo.retopo`: the exact NVF of ``V, F``
    on the band at ``resolution``³, reconstructed by ``vae`` (:func:`reconstruct`; with
    ``zero``, ``vae``'s field from the SDF alone)."""
    from ..extraction.field import NVFGrid
    from ..extraction.nvf import mesh_nvf

    def nvf(sdf):
        P = sdf.centres()
        # from a zero latent the exact field is not read: it need not be computed
        T = np.zeros_like(P) if zero else mesh_nvf(sdf.frame.to_voxel(V), F, P)[0] - P
        t = reconstruct(vae, sdf.coords, sdf.values, T, sdf.frame.resolution, size, margin, zero)
        return NVFGrid(np.asarray(sdf.coords, np.int32), P + t, sdf.frame, None)
    nvf.resolution = resolution
    return nvf


#: the gate's rows (module doc); ``geometry`` only for a VAE whose decoder sees the SDF
FIELDS = ("networks", "exact", "vae", "geometry")


def run(files, vae, cfg, resolution: int = 256, fields=FIELDS) -> list[dict]:
    """Rows ``{input, field, chamfer, faces, …}`` of every file and of each of ``fields``
    (module doc)."""
    from ..extraction.meshfile import read_mesh
    from ..extraction.meshin import check_mesh
    from ..extraction.pipeline import densify
    from ..options import RetopoOptions
    from ..retopo import retopo
    from .evaluate import exact_field, mesh_metrics

    from ..model.generate import load_models

    size, margin = int(cfg["crop"]["size"]), int(cfg["crop"]["margin"])
    models = load_models("draft", "cpu")
    rows = []
    for path in files:
        V, F = check_mesh(*read_mesh(path))
        Vd, Fd = densify(V, F, resolution)
        o = RetopoOptions.budget(len(F), resolution=resolution)
        make = {"networks": lambda: None, "exact": lambda: exact_field(V, F, resolution),
                "vae": lambda: gate_field(vae, V, F, resolution, size, margin),
                "geometry": lambda: gate_field(vae, V, F, resolution, size, margin, zero=True)}
        for field in fields:
            if field == "geometry" and vae.geo is None:
                continue
            nvf = make[field]()
            t0 = time.perf_counter()
            try:
                r = retopo(Vd, Fd, o, models=models, nvf=nvf)
            except TriflowError as exc:
                rows.append({"input": os.path.basename(path), "field": field, "failed": str(exc)})
                continue
            rows.append({"input": os.path.basename(path), "field": field, "seconds": time.perf_counter() - t0,
                         **mesh_metrics(r.V, r.F, V, F, len(F))})
    return rows


def main(argv=None) -> int:
    from ..training.split import DEFAULT_DATA, validation_files

    p = argparse.ArgumentParser(prog="python -m triflow.evaluation.gate", description=__doc__.splitlines()[0])
    p.add_argument("files", nargs="*", help="artist meshes (default: the validation split's --limit)")
    p.add_argument("--limit", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--config", default="training/configs/nvf_vae256.json")
    p.add_argument("--out", default=None, help="write the rows as JSON here")
    p.add_argument("--fields", default=",".join(FIELDS),
                   help="comma-separated rows to run (default: all; geometry needs a geometry VAE)")
    a = p.parse_args(argv)
    fields = [f for f in a.fields.split(",") if f]
    if not fields or set(fields) - set(FIELDS):
        print(f"error: --fields must name some of {', '.join(FIELDS)}, got {a.fields!r}", file=sys.stderr)
        return 2
    try:
        vae, step, cfg = load_vae(a.config)
        files = a.files or validation_files(DEFAULT_DATA, a.limit, a.seed)
        rows = run(files, vae, cfg, int(cfg["resolution"]), fields)
    except TriflowError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"NVF VAE {cfg['name']} at step {step}; {len(files)} inputs, budget mode at {cfg['resolution']}³")
    for field in fields:
        ch = [r["chamfer"] for r in rows if r["field"] == field and "chamfer" in r]
        if ch:
            print(f"  {field:8s}: Chamfer mean {np.mean(ch):.5f}, median {np.median(ch):.5f} "
                  f"({len(ch)} measured)")
    if a.out:
        with open(a.out, "w") as fh:
            json.dump({"step": step, "rows": rows}, fh, indent=1, default=float)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
