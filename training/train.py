"""Training loop for the three networks, single-process or data-parallel.

Data form: a JSON config in — ``model`` (a registered class name: ``SDFAutoencoder``,
``NVFVAE`` or ``LatentFlow``), ``args``, ``pack`` (a mesh pack from
:func:`~.data.pack_meshes`), ``resolution`` (the model grid), ``cache`` (where prepared
samples are kept, outside the repository), ``split`` (default "train"), ``steps``,
``batch`` (samples per step and process), ``lr``, ``seed``, ``augment`` (probability
of the Wendland distortion per sample), ``out``/``name``, ``ckpt_every``, ``workers``
(preparation processes), ``limit`` (first samples only, for tests); for
``LatentFlow`` also ``sdf_model`` and ``nvf_model`` (``[directory, name]`` of trained,
frozen autoencoders), ``decoded`` (weight of the decoded loss below, default 0) and
``near_weight`` (default 2), ``root_weight`` (default 0), ``one_step`` (weight of the latent
one-step loss below, default 0); ``temperature``, ``sampling_steps`` and ``views``
(mirrored views averaged, :mod:`.generate`), when given, are recorded with the flow weights as the
sampler's defaults; ``latents`` (a directory of :mod:`.latents` files, encoded once by
``python -m triflow.training.latents CONFIG``): the flow reads whole latent bands from there
instead of holding the samples in memory and encoding them (the 256³ flow; not augmented). Out: ``out/name.safetensors`` + ``name.json`` (the
bundled-weights format), ``name.loss.png`` and a resumable ``out/name.ckpt.pt`` (model,
optimiser, step and loss history; loaded with ``weights_only=True``). A run whose
checkpoint is missing continues, with a fresh optimiser, from ``init`` (``[directory,
name]`` of weights, e.g. the committed ones) or else from ``out/name.safetensors`` when
either exists; its step count goes on from theirs, and its JSON's ``trained_from`` names
them (with their own ``trained_from``). ``lr`` applies after a resume too.

The flow model learns the velocity of :mod:`.flow`'s path on the NVF VAE's posterior
mean (normalised per channel by statistics measured on the first training samples and
stored in its args), conditioned on the SDF autoencoder's latent, the artist mesh's
triangle count and quad ratio. With ``decoded > 0`` it also learns through the frozen
NVF decoder (:func:`decoded_loss`): the clean latent the sampler's first Euler step
estimates, ``ẑ0 = z − v̂(z, 1)`` from its starting point ``z = temperature·ε`` (the
config's ``temperature``, recorded with the weights; 0 → ``z = 0``), is decoded onto
the fine band and compared with the exact field — direction (voxels within 1.5 of a
vertex weighted ``1 + near_weight``), the part along the surface (what says where
vertices sit, and what a latent L1 spreads over every channel alike) and ``s``, and with
``root_weight`` the offset itself near vertices (where the watershed's roots are). With
``one_step > 0`` the same first-step estimate ``ẑ0`` is held to the clean latent itself
(L1 in the normalised latent space): the one-step sampler's regression without the fine
band, which latent files do not hold (the 256³ flow). The un-augmented latents of all samples are encoded once
at the start; a sample drawn for augmentation is distorted and encoded on the fly.

Data parallelism: run under ``torchrun --nproc_per_node N`` (or call :func:`train`
with ``rank``/``world``); gradients are averaged by ``DistributedDataParallel`` over
gloo (CPU) or NCCL (CUDA), each process drawing its own samples from
``seed, step, rank``. ``python -m triflow.training.train CONFIG.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import numpy as np
import torch
from torch import nn

from ..model import flow, flownet, nets  # noqa: F401  (registers the model classes)
from .batches import batch, crop_batch, encode_latents
from .batches import to_device as _to
from .data import augment, materialise, split_names
from .plot import loss_curve
from ..model.sparse import SparseVoxels, gradient
from ..model.weights import REGISTRY, load, save

class _LossModule(nn.Module):
    """DDP needs the loss inside ``forward``; this wraps each model's loss."""

    def __init__(self, model, vae=None, decoded: float = 0.0, near_weight: float = 2.0,
                 temperature: float = 1.0, root_weight: float = 0.0, one_step: float = 0.0):
        super().__init__()
        self.model = model
        self.vae, self.decoded, self.near_weight, self.temperature = vae, decoded, near_weight, temperature
        self.root_weight, self.one_step = root_weight, one_step

    def forward(self, x_sdf, x_nvf, labels, generator, frozen=None, mask=None):
        m = self.model
        if isinstance(m, nets.SDFAutoencoder):
            return m.loss(x_sdf, mask)
        if isinstance(m, nets.NVFVAE):
            return m.loss(x_nvf, generator, mask)[0]
        z, c = frozen                                      # latents from encode_latents
        z0 = m.normalise(z.feats)
        b = z.coords[:, 0]
        faces, quad = labels["faces"].to(z0.device), labels["quad"].to(z0.device)
        zi, i, v = flow.training_pair(z0, generator, b)
        pred = m(z.with_feats(zi), c, i, faces, quad)
        loss = (pred - v).abs().mean()
        if self.decoded > 0 or self.one_step > 0:     # the sampler's first step, from its starting noise
            eps = torch.randn(z0.shape, generator=generator, device=generator.device).to(z0)
            start = self.temperature * eps
            one = torch.ones_like(i)
            x0 = start - m(z.with_feats(start), c, one, faces, quad)
            if self.one_step > 0:
                loss = loss + self.one_step * (x0 - z0).abs().mean()
            if self.decoded > 0:
                loss = loss + self.decoded * decoded_loss(self.vae, z.with_feats(m.denormalise(x0)), x_nvf,
                                                          self.near_weight, self.root_weight)
        return loss


def decoded_loss(vae, z: SparseVoxels, x_nvf: SparseVoxels, near_weight: float = 2.0,
                 root_weight: float = 0.0) -> torch.Tensor:
    """Loss of latent ``z`` (on the coarsest level of ``x_nvf``'s pyramid) decoded by the
    frozen ``vae`` against the exact field ``x_nvf`` (features :meth:`.NVFVAE.features`):
    ``mean_w(1 − cos(d̂, d)) + mean(1 − cos(d̂⊥, d⊥)) + mean|ŝ − s|``, weights ``w = 1 +
    near_weight`` where ``|t| ≤ 1.5`` voxels, ``⊥`` the part along the surface (normal:
    the SDF's finite-difference gradient) over voxels whose ``|t⊥| > 0.05`` voxels; plus
    ``root_weight · mean‖t̂ − t‖`` (``t = s² d``, voxels) over the voxels within 1.5 of a
    vertex: the targets there, where the watershed finds its roots."""
    pyr = nets.pyramid(x_nvf, vae.levels)
    if not torch.equal(pyr[-1][0].coords, z.coords):
        raise ValueError("the latent rows do not match the fine band's pyramid")
    sdf = x_nvf.feats[:, 4]
    d_hat, s_hat = vae.decode(z, pyr, sdf)
    d, s = x_nvf.feats[:, :3], x_nvf.feats[:, 3]
    n = gradient(sdf, pyr[0][1])
    n = n / n.norm(dim=1, keepdim=True).clamp_min(1e-6)
    near = (s ** 2 <= 1.5).to(d)                        # within 1.5 voxels of a vertex
    w = 1.0 + near_weight * near
    cos = (d_hat * d).sum(1)
    dt = d - (d * n).sum(1, keepdim=True) * n
    ht = d_hat - (d_hat * n).sum(1, keepdim=True) * n
    tl = dt.norm(dim=1)
    along = (tl * s ** 2 > 0.05).to(d)
    ct = (ht * dt).sum(1) / (ht.norm(dim=1).clamp_min(1e-4) * tl.clamp_min(1e-6))
    loss = ((w * (1 - cos)).sum() / w.sum() + ((1 - ct) * along).sum() / along.sum().clamp_min(1.0)
            + (s_hat - s).abs().mean())
    if root_weight > 0:
        miss = (d_hat * (s_hat ** 2)[:, None] - d * (s ** 2)[:, None]).norm(dim=1)
        loss = loss + root_weight * (miss * near).sum() / near.sum().clamp_min(1.0)
    return loss


def _load_init(model, state) -> list[str]:
    """Load the init weights ``state`` into ``model``; modules the init lacks (a decoder's
    new geometry path, ``geo``) keep their fresh weights. Returns those modules' names;
    a weight the model has no place for, or of another shape, is an error."""
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected:
        raise ValueError(f"the init holds weights this model lacks: {unexpected[:3]}")
    return sorted({k.split(".")[0] for k in missing})


def _latent_batch(cache, indices, device):
    zs, cs, coords = [], [], []
    for b, i in enumerate(indices):
        z, c = cache[i]
        co = z.coords.clone()
        co[:, 0] = b
        coords.append(co)
        zs.append(z.feats)
        cs.append(c)
    co = torch.cat(coords)
    order = torch.argsort(co[:, 0], stable=True)          # rows stay sorted by key
    z = SparseVoxels(co[order].to(device), torch.cat(zs)[order].to(device), cache[indices[0]][0].resolution)
    return z, torch.cat(cs)[order].to(device)


def latent_stats(cache, n: int = 32) -> tuple[list, list]:
    """Per-channel mean and std of the NVF VAE's posterior mean over the first ``n``
    encoded samples of ``cache`` (``[(z, c), …]`` from :func:`encode_latents`)."""
    z = torch.cat([zc[0].feats for zc in cache[:n]])
    return z.mean(0).tolist(), z.std(0).clamp_min(1e-3).tolist()


def _crop_set(cfg, name_cls: str, resolution: int):
    """The :class:`~.crops.CropSet` of ``cfg["crop"]`` (``{"size", "margin"}``) over the
    pack's ``split`` meshes, prepared in ``cfg["cache"]`` (by ``data prepare``)."""
    from .crops import CropSet
    if name_cls == "LatentFlow":
        raise ValueError("crops train the autoencoders; the flow trains on whole latent bands ('latents')")
    return CropSet(cfg["cache"], resolution, int(cfg["crop"]["size"]), int(cfg["crop"]["margin"]),
                   split_names(cfg["pack"], cfg.get("split", "train")))


def _latent_set(cfg):
    """The :class:`~.latents.LatentSet` of a flow config's ``latents`` directory, the
    pack's ``split`` meshes encoded by its ``sdf_model`` and ``nvf_model``
    (``python -m triflow.training.latents CONFIG``)."""
    from .latents import LatentSet, encoder_key
    if cfg["model"] != "LatentFlow":
        raise ValueError("latent files train the flow only")
    if cfg.get("augment", 0.0) or cfg.get("decoded", 0.0):
        raise ValueError("the flow on latent files is neither augmented nor decoded (both need the fine band)")
    out = LatentSet(cfg["latents"], split_names(cfg["pack"], cfg.get("split", "train")),
                    encoder_key(cfg["sdf_model"], cfg["nvf_model"]))
    if not len(out):
        raise ValueError(f"no latents of these encoders in {cfg['latents']}: "
                         f"run python -m triflow.training.latents on this config first")
    return out


def train(cfg: dict, rank: int = 0, world: int = 1) -> dict:
    """Train (or resume) one model from ``cfg``; returns ``{"losses", "step", "model"}``."""
    device = torch.device(cfg.get("device", "cpu"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                             rank=rank, world_size=world)
    cfg = {**cfg, **{k: os.path.expanduser(cfg[k]) for k in ("pack", "cache", "latents") if k in cfg}}
    resolution = int(cfg["resolution"])
    name_cls = cfg["model"]
    crops = _crop_set(cfg, name_cls, resolution) if cfg.get("crop") else None
    latents = _latent_set(cfg) if cfg.get("latents") else None
    if crops is not None:
        samples, report = None, {"kept": len(crops.files), "dropped": crops.dropped()}
    elif latents is not None:
        samples, report = None, {"kept": len(latents), "dropped": {}}
    else:
        samples, report = materialise(cfg["pack"], resolution, cfg["cache"], cfg.get("split", "train"),
                                      workers=cfg.get("workers", 1), limit=cfg.get("limit"))
    if not (samples or (crops is not None and crops.files) or (latents is not None and len(latents))):
        raise ValueError(f"no training samples in {cfg['pack']} ({report})")
    args = dict(cfg.get("args", {}))
    frozen = None
    out, name = cfg["out"], cfg["name"]
    ckpt = os.path.join(out, f"{name}.ckpt.pt")
    state = torch.load(ckpt, map_location=device, weights_only=True) if os.path.exists(ckpt) else None
    finished = state is not None and int(state["step"]) >= cfg["steps"]   # only the weights to write
    if name_cls == "LatentFlow":
        sdf_ae, _ = load(*cfg["sdf_model"], device=device)
        vae, _ = load(*cfg["nvf_model"], device=device)
        if sdf_ae.levels != vae.levels:
            raise ValueError("the SDF autoencoder and the NVF VAE must share their latent grid")
        for m in (sdf_ae, vae):
            m.requires_grad_(False)
        frozen = (sdf_ae, vae)
        # the un-augmented latents of every sample, once (unless read from the latent
        # files); augmented ones are encoded on the fly
        cache = []
        if finished and "latent_mean" not in args:
            args["latent_mean"] = state["model"]["latent_mean"].tolist()
            args["latent_std"] = state["model"]["latent_std"].tolist()
        for k in range(0 if finished or latents is not None else len(samples)):
            xs, xn, _ = batch(samples, [k], name_cls, resolution)
            z, c = encode_latents(sdf_ae, vae, _to(xs, device), _to(xn, device))
            cache.append((SparseVoxels(z.coords.cpu(), z.feats.cpu(), z.resolution), c.cpu()))
        if "latent_mean" not in args:
            args["latent_mean"], args["latent_std"] = latent_stats(
                cache if latents is None else latents.pairs(range(min(32, len(latents)))))
    torch.manual_seed(cfg.get("seed", 0))      # identical initial weights on every rank
    model = REGISTRY[name_cls](**args).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.get("lr", 1e-3))
    step, losses, seconds, origin = 0, [], 0.0, None
    if state is not None:
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step, losses = int(state["step"]), list(state["losses"])
        seconds = float(state.get("seconds", 0.0))
        origin = state.get("trained_from")
    else:
        init = cfg.get("init") or [out, name]       # continue from committed weights, if any
        if os.path.exists(os.path.join(init[0], f"{init[1]}.safetensors")):
            prev, meta = load(*init, device=device)
            state = prev.state_dict()
            if frozen is not None:      # the latents' statistics are those measured here
                state = {**state, "latent_mean": model.latent_mean, "latent_std": model.latent_std}
            new = _load_init(model, state)
            step, seconds = int(meta.get("steps", 0)), float(meta.get("train_seconds", 0.0))
            origin = f"{init[0]}/{init[1]} at {step} steps" + (f" ({meta['trained_from']})"
                                                              if meta.get("trained_from") else "")
            origin += f"; new: {', '.join(new)}" if new else ""
    for group in opt.param_groups:              # the config's rate, also after a resume
        group["lr"] = cfg.get("lr", 1e-3)
    decoded = float(cfg.get("decoded", 0.0)) if frozen is not None else 0.0
    root_weight = float(cfg.get("root_weight", 0.0))
    one_step = float(cfg.get("one_step", 0.0)) if frozen is not None else 0.0
    wrapped = _LossModule(model, frozen[1] if decoded else None, decoded, float(cfg.get("near_weight", 2.0)),
                          float(cfg.get("temperature", 1.0)), root_weight, one_step)
    if world > 1:
        wrapped = nn.parallel.DistributedDataParallel(wrapped)
    model.train()
    t0 = time.perf_counter()
    while step < cfg["steps"]:
        seed = (cfg.get("seed", 0) * 1_000_003 + step) * 4099 + rank
        g = torch.Generator().manual_seed(seed)
        rng = np.random.default_rng(seed)
        mask = None
        if crops is not None:
            drawn = [crops.draw(rng) for _ in range(cfg.get("batch", 1))]
            drawn = [augment(c, rng) if rng.random() < cfg.get("augment", 0.0) else c for c in drawn]
            x_sdf, x_nvf, mask = crop_batch(drawn, name_cls, resolution)
            x_sdf, x_nvf, mask, lat, labels = _to(x_sdf, device), _to(x_nvf, device), mask.to(device), None, {}
        elif frozen is None:
            idx = rng.integers(0, len(samples), cfg.get("batch", 1)).tolist()
            x_sdf, x_nvf, labels = batch(samples, idx, name_cls, resolution, rng, cfg.get("augment", 0.0))
            x_sdf, x_nvf = _to(x_sdf, device), _to(x_nvf, device)
            lat = None
        elif latents is not None:         # whole latent bands read from disk, not augmented
            idx = rng.integers(0, len(latents), cfg.get("batch", 1)).tolist()
            x_sdf = x_nvf = None
            labels = {"faces": torch.tensor([float(latents.labels[i]["faces"]) for i in idx]),
                      "quad": torch.tensor([float(latents.labels[i]["quad_ratio"]) for i in idx])}
            lat = _latent_batch(latents.pairs(idx), list(range(len(idx))), device)
        else:
            idx = rng.integers(0, len(samples), cfg.get("batch", 1)).tolist()
            x_sdf = x_nvf = None
            labels = {"faces": torch.tensor([float(samples[i]["faces"]) for i in idx]),
                      "quad": torch.tensor([float(samples[i]["quad_ratio"]) for i in idx])}
            use, drawn = [], []
            for i in idx:
                if rng.random() < cfg.get("augment", 0.0):
                    smp = augment(samples[i], rng)
                    xs, xn, _ = batch([smp], [0], name_cls, resolution)
                    z, c = encode_latents(*frozen, _to(xs, device), _to(xn, device))
                    use.append((SparseVoxels(z.coords.cpu(), z.feats.cpu(), z.resolution), c.cpu()))
                    drawn.append(smp)
                else:
                    use.append(cache[i])
                    drawn.append(samples[i])
            lat = _latent_batch(use, list(range(len(use))), device)
            if decoded:           # the fine band of the same (augmented) samples
                x_nvf = _to(batch(drawn, list(range(len(drawn))), name_cls, resolution)[1], device)
        if device.type != "cpu":
            g = torch.Generator(device).manual_seed(seed)
        loss = wrapped(x_sdf, x_nvf, labels, g, lat, mask)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        if rank == 0 and (step % cfg.get("ckpt_every", 100) == 0 or step == cfg["steps"]):
            os.makedirs(out, exist_ok=True)
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                        "losses": losses, "seconds": seconds + time.perf_counter() - t0,
                        **({"trained_from": origin} if origin else {})}, ckpt + ".tmp")
            os.replace(ckpt + ".tmp", ckpt)
    seconds += time.perf_counter() - t0
    if rank == 0:
        os.makedirs(out, exist_ok=True)
        if losses:
            loss_curve(losses, os.path.join(out, f"{name}.loss.png"))
        faces = np.array([float(s["faces"]) for s in samples] if samples is not None
                         else [float(crops.faces[p]) for p in crops.files] if crops is not None
                         else [float(lb["faces"]) for lb in latents.labels])
        save(model, out, name, args, resolution=resolution, steps=step, train_seconds=round(seconds, 1),
             data=f"{os.path.basename(cfg['pack'])} split={cfg.get('split', 'train')}",
             samples=len(samples) if samples is not None else report["kept"], filtered=report["dropped"],
             augment=cfg.get("augment", 0.0),
             **({"crop": cfg["crop"]} if crops is not None else {}),
             batch=cfg.get("batch", 1), world=world,
             **({"trained_from": origin} if origin else {}),
             **({"decoded": decoded, "near_weight": float(cfg.get("near_weight", 2.0))} if decoded else {}),
             **({"root_weight": root_weight} if decoded and root_weight else {}),
             **({"one_step": one_step} if one_step else {}),
             **({"temperature": float(cfg["temperature"])} if "temperature" in cfg else {}),
             **({"sampling_steps": int(cfg["sampling_steps"])} if "sampling_steps" in cfg else {}),
             **({"views": int(cfg["views"])} if "views" in cfg else {}),
             faces_range=[int(np.percentile(faces, 1)), int(np.percentile(faces, 99))],
             hardware=f"{world}× {device.type} ({platform.machine()}, {torch.get_num_threads()} threads)")
    return {"losses": losses, "step": step, "model": model}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.training.train", description=__doc__.splitlines()[0])
    p.add_argument("config")
    p.add_argument("--steps", type=int, help="override the config's total step count")
    p.add_argument("--device", help="override the config's device (cpu, cuda)")
    p.add_argument("--workers", type=int, help="processes preparing samples")
    a = p.parse_args(argv)
    with open(a.config) as fh:
        cfg = json.load(fh)
    for k in ("steps", "device", "workers"):
        if getattr(a, k):
            cfg[k] = getattr(a, k)
    if cfg.get("device") == "cuda":      # one process per GPU under torchrun
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", 0)))
        cfg["device"] = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    r = train(cfg, rank, world)
    if rank == 0:
        last = f"{r['losses'][-1]:.4f}" if r["losses"] else "-"
        print(f"{cfg['name']}: {r['step']} steps, last loss {last}")
    if world > 1:
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
