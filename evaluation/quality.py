"""How much of the NVF the networks know beyond geometry (``python -m triflow.evaluation.quality``).

Data form: prepared samples (``model.data``: band ``coords (n,3)``, ``sdf (n,)``, exact
offsets ``nvf (n,3)`` = nearest vertex − voxel centre, the mesh in voxel units) at the
model grid in; per predictor, three direction cosines out, each the mean over a mesh's
band voxels, then the mean over meshes:

- *all*: ``cos(p, t)`` over every band voxel (``p`` predicted, ``t`` exact offset);
- *near*: the same where ``|t| ≤ 1.5`` voxels (near a vertex);
- *tangential*: ``cos(p⊥, t⊥)`` with ``x⊥ = x − (x·n) n`` the part along the surface,
  ``n`` the unit vector from the voxel centre to its closest surface point; over voxels
  with ``|t⊥| > 0.05`` voxels; a predictor with no tangential part scores 0 there.

Predictors: **model** (the SDF latent → flow sample, Euler steps, sampling
temperature and mirrored views the weights' own unless given, conditioned on the mesh's own face count and quad ratio → NVF-VAE
decoding; what ``retopo`` uses),
**vae** (the NVF VAE decoding its own posterior mean: an upper bound for the flow), and
two geometric baselines that need no learning: **closest point** (``q − p``, the vector
to the closest surface point: no tangential part by construction) and **curvature**
(towards the nearest high-curvature voxel: the 10 % of near-surface voxels,
``|sdf| ≤ 1``, with the largest ``|Δ sdf|``, the 6-neighbour Laplacian over the band).
Also the SDF autoencoder's mean ``|ŝdf − sdf|`` in voxels.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np
import torch

PREDICTORS = ("model", "vae", "closest point", "curvature")
NEAR = 1.5
TANGENTIAL_MIN = 0.05


def _unit(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.linalg.norm(x, axis=1)
    return x / np.maximum(n, 1e-12)[:, None], n


def cosines(pred: np.ndarray, true: np.ndarray, normal: np.ndarray) -> dict:
    """``{"all", "near", "tangential"}`` cosines (module doc) of ``pred (n,3)`` against
    ``true (n,3)`` with unit surface directions ``normal (n,3)``; NaN where no voxel
    qualifies."""
    pu, pn = _unit(pred)
    tu, tn = _unit(true)
    c = np.where(pn > 1e-9, (pu * tu).sum(1), 0.0)
    pt = pred - (pred * normal).sum(1, keepdims=True) * normal
    tt = true - (true * normal).sum(1, keepdims=True) * normal
    ptu, ptn = _unit(pt)
    ttu, ttn = _unit(tt)
    ct = np.where(ptn > 1e-9, (ptu * ttu).sum(1), 0.0)
    near, tang = tn <= NEAR, ttn > TANGENTIAL_MIN
    return {"all": float(c.mean()) if len(c) else np.nan,
            "near": float(c[near].mean()) if near.any() else np.nan,
            "tangential": float(ct[tang].mean()) if tang.any() else np.nan}


def closest_points(sample: dict) -> np.ndarray:
    """``q − p (n,3)``: from each band voxel centre to its closest point on the mesh."""
    import igl
    P = sample["coords"].astype(np.float64) + 0.5
    V = np.asarray(sample["mesh_v"], np.float64)
    F = np.asarray(sample["mesh_f"], np.int64)
    _, _, Q = igl.point_mesh_squared_distance(P, V, F)
    return Q - P


def curvature_offsets(sample: dict, share: float = 0.10) -> np.ndarray:
    """Offsets towards the nearest high-curvature voxel (module doc), ``(n,3)``."""
    from scipy.spatial import cKDTree

    from ..extraction.sdf import linear_keys
    C = sample["coords"].astype(np.int64)
    s = sample["sdf"].astype(np.float64)
    R = int(sample["resolution"])
    keys = linear_keys(C, R)
    order = np.argsort(keys)
    sk = keys[order]
    total, complete = -6.0 * s, np.ones(len(C), bool)
    for step in np.eye(3, dtype=np.int64).tolist() + (-np.eye(3, dtype=np.int64)).tolist():
        q = C + step
        inside = ((q >= 0) & (q < R)).all(1)
        k = linear_keys(np.clip(q, 0, R - 1), R)
        pos = np.searchsorted(sk, k).clip(0, len(sk) - 1)
        found = inside & (sk[pos] == k)
        complete &= found
        total += np.where(found, s[order[pos]], 0.0)
    lap = np.where(complete, np.abs(total), np.nan)
    cand = np.flatnonzero(complete & (np.abs(s) <= 1.0))
    if len(cand) == 0:
        return np.zeros((len(C), 3))
    k = max(1, int(round(share * len(cand))))
    hot = cand[np.argsort(-lap[cand])[:k]]
    P = C.astype(np.float64) + 0.5
    _, j = cKDTree(P[hot]).query(P)
    return P[hot][j] - P


@torch.no_grad()
def network_quality(models, samples, steps: int | None = None, seed: int = 0,
                    temperature: float | None = None, views: int | None = None) -> dict:
    """``{"sdf_error_voxels", "samples", "<predictor>": {"all", "near", "tangential"}}``
    over ``samples`` (module doc); the flow's noise for sample k from ``seed + k``."""
    from ..model.generate import reorder, sample_offsets
    from ..model.sparse import SparseVoxels
    from ..training.batches import SDF_SCALE, batch
    tn = models.torch_networks()
    dev = tn.device
    per = {p: [] for p in PREDICTORS}
    err = []
    for k, smp in enumerate(samples):
        true = smp["nvf"].astype(np.float64)
        qp = closest_points(smp)
        normal, _ = _unit(qp)
        xs, xn, _ = batch(samples, [k], "NVFVAE", models.resolution)
        xs = SparseVoxels(xs.coords.to(dev), xs.feats.to(dev), xs.resolution)
        xn = SparseVoxels(xn.coords.to(dev), xn.feats.to(dev), xn.resolution)
        with torch.no_grad():           # no graph: a 256³ band's would hold gigabytes
            y, _ = tn.sdf_ae(xs)
            err.append(float((y.feats - xs.feats).abs().mean()) * SDF_SCALE)
            mean, _, h, pyr = tn.nvf_vae.encode(xn)
            d, sq = tn.nvf_vae.decode(h.with_feats(mean), pyr, xn.feats[:, 4])
        C = smp["coords"].astype(np.int64)
        out = reorder((d * (sq ** 2)[:, None]).double().cpu().numpy(), xn.coords[:, 1:].cpu().numpy(), C)
        g = np.random.default_rng(seed + k)
        model = sample_offsets(models, C, smp["sdf"], int(smp["faces"]), float(smp["quad_ratio"]), steps, g,
                               temperature, views)
        for name, pred in (("model", model), ("vae", out), ("closest point", qp),
                           ("curvature", curvature_offsets(smp))):
            per[name].append(cosines(pred, true, normal))
    res = {"sdf_error_voxels": float(np.mean(err)) if err else np.nan, "samples": len(samples)}
    for name, rows in per.items():
        res[name] = {m: float(np.nanmean([r[m] for r in rows])) if rows else np.nan
                     for m in ("all", "near", "tangential")}
    return res


def validation_samples(models, data_dir: str, cache: str, limit: int | None = None, seed: int = 0):
    """The prepared samples (at the model grid) of the committed split's validation
    meshes that pass the training filters; a seeded subset of ``limit``."""
    from ..training.split import validation_files
    from ..training.data import keep, load_sample, prepare_file
    samples = [load_sample(prepare_file(f, os.path.expanduser(cache), models.resolution))
               for f in validation_files(data_dir)]
    samples = [s for s in samples if keep(s) is None]
    if limit and limit < len(samples):
        pick = np.random.default_rng(seed).choice(len(samples), limit, replace=False)
        samples = [samples[i] for i in sorted(pick)]
    return samples


def markdown(res: dict, header: str) -> str:
    lines = [header, "", "| predictor | cos, all band voxels | cos where \\|t\\| ≤ 1.5 | tangential cos |",
             "|---|---|---|---|"]
    for p in PREDICTORS:
        r = res[p]
        lines.append(f"| {p} | {r['all']:.3f} | {r['near']:.3f} | {r['tangential']:.3f} |")
    lines += ["", f"SDF autoencoder: {res['sdf_error_voxels']:.3f} voxels mean |ŝdf − sdf|."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    from ..training.split import DEFAULT_DATA
    from ..model.generate import load_models
    p = argparse.ArgumentParser(prog="python -m triflow.evaluation.quality", description=__doc__.splitlines()[0])
    p.add_argument("--weights", default=None, help="a bundled set (fine, draft) or a weights folder (default: fine)")
    p.add_argument("--data", default=DEFAULT_DATA)
    p.add_argument("--cache", default="~/.cache/triflow/samples")
    p.add_argument("--limit", type=int, default=None, help="seeded subset of the validation samples")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="flow sampling steps (default: the weights' own)")
    p.add_argument("--temperature", type=float, default=None, help="the flow's starting-noise scale "
                   "(default: the weights' own)")
    p.add_argument("--views", type=int, default=None, help="mirrored views averaged, 1–4 "
                   "(model/generate.py; default: the weights' own)")
    p.add_argument("--device", default="auto")
    p.add_argument("--out", default=None, help="also write the table here")
    a = p.parse_args(argv)
    models = load_models(a.weights, a.device)
    samples = validation_samples(models, a.data, a.cache, a.limit, a.seed)
    temp = models.temperature if a.temperature is None else a.temperature
    views = models.views if a.views is None else a.views
    res = network_quality(models, samples, a.steps, a.seed, temp, views)
    md = markdown(res, f"NVF skill on {len(samples)} filtered validation samples at {models.resolution}³ "
                       f"(weights: {a.weights or 'fine'}, {a.steps or models.steps} steps, temperature {temp}, "
                       f"{views} view{'s' if views > 1 else ''}, seed {a.seed})")
    print(md)
    if a.out:
        with open(a.out, "w") as fh:
            fh.write(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
