"""Training loop for the sparse autoencoders, single-process or data-parallel.

Data form: a JSON config (``model``: a registered class name, ``args``, ``pack``: a
tensor pack from :func:`~.data.pack`, ``steps``, ``batch`` samples per step and
process, ``lr``, ``seed``, ``out``/``name``, ``ckpt_every``) in; ``out/name.safetensors``
+ ``name.json`` (the bundled-weights format), ``name.loss.png`` and a resumable ``out/name.ckpt.pt``
(model, optimiser, step and loss history; loaded with ``weights_only=True``) out.

Data parallelism: run under ``torchrun --nproc_per_node N`` (or call :func:`train`
with ``rank``/``world``); gradients are averaged by ``DistributedDataParallel`` over
gloo (CPU) or NCCL (CUDA), each process drawing its own samples from
``seed, step, rank``. ``python -m triflow.model.train CONFIG.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform

import numpy as np
import torch
from torch import nn

from . import nets  # noqa: F401  (registers the model classes)
from .plot import loss_curve
from .sparse import SparseVoxels
from .weights import REGISTRY, save


class _LossModule(nn.Module):
    """DDP needs the loss inside ``forward``; this wraps a model's ``loss``."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x, generator):
        if isinstance(self.model, nets.NVFVAE):
            return self.model.loss(x, generator)[0]
        return self.model.loss(x)


def batch_from_pack(pack: dict, indices, model_name: str, resolution: int) -> SparseVoxels:
    """One sparse batch of the pack's samples ``indices`` with the model's input features."""
    coords, feats = [], []
    for b, i in enumerate(indices):
        a, e = int(pack["offsets"][i]), int(pack["offsets"][i + 1])
        c = torch.from_numpy(pack["coords"][a:e].astype(np.int64))
        coords.append(torch.cat([torch.full((len(c), 1), b, dtype=torch.long), c], 1))
        sdf = torch.from_numpy(pack["sdf"][a:e].astype(np.float32))
        if model_name == "NVFVAE":
            nvf = torch.from_numpy(pack["nvf"][a:e].astype(np.float32))
            feats.append(nets.NVFVAE.features(nvf, sdf))
        else:
            feats.append(sdf[:, None] / 1.75)
    return SparseVoxels.create(torch.cat(coords), torch.cat(feats), resolution)


def train(cfg: dict, rank: int = 0, world: int = 1) -> dict:
    """Train (or resume) one model from ``cfg``; returns ``{"losses": [...], "step": n}``."""
    device = torch.device(cfg.get("device", "cpu"))
    if world > 1 and not torch.distributed.is_initialized():
        torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo",
                                             rank=rank, world_size=world)
    with np.load(cfg["pack"]) as z:
        pack = {k: z[k] for k in z.files}
    resolution = int(pack["resolution"][0])
    n_samples = len(pack["offsets"]) - 1
    torch.manual_seed(cfg.get("seed", 0))      # identical initial weights on every rank
    model = REGISTRY[cfg["model"]](**cfg.get("args", {})).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.get("lr", 1e-3))
    out, name = cfg["out"], cfg["name"]
    ckpt = os.path.join(out, f"{name}.ckpt.pt")
    step, losses = 0, []
    if os.path.exists(ckpt):
        state = torch.load(ckpt, map_location=device, weights_only=True)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        step, losses = int(state["step"]), list(state["losses"])
    wrapped = _LossModule(model)
    if world > 1:
        wrapped = nn.parallel.DistributedDataParallel(wrapped)
    while step < cfg["steps"]:
        g = torch.Generator().manual_seed(hash((cfg.get("seed", 0), step, rank)) % 2 ** 63)
        idx = torch.randint(0, n_samples, (cfg.get("batch", 1),), generator=g).tolist()
        x = batch_from_pack(pack, idx, cfg["model"], resolution)
        x = SparseVoxels(x.coords.to(device), x.feats.to(device), x.resolution)
        loss = wrapped(x, g)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        step += 1
        if rank == 0 and (step % cfg.get("ckpt_every", 100) == 0 or step == cfg["steps"]):
            os.makedirs(out, exist_ok=True)
            torch.save({"model": model.state_dict(), "opt": opt.state_dict(), "step": step,
                        "losses": losses}, ckpt + ".tmp")
            os.replace(ckpt + ".tmp", ckpt)
    if rank == 0:
        os.makedirs(out, exist_ok=True)
        loss_curve(losses, os.path.join(out, f"{name}.loss.png"))
        save(model, out, name, cfg.get("args", {}), resolution=resolution, steps=step,
             data=os.path.basename(cfg["pack"]), samples=n_samples,
             hardware=f"{world}× {device.type} ({platform.machine()})")
    return {"losses": losses, "step": step, "model": model}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.model.train", description=__doc__.splitlines()[0])
    p.add_argument("config")
    a = p.parse_args(argv)
    with open(a.config) as fh:
        cfg = json.load(fh)
    rank, world = int(os.environ.get("RANK", 0)), int(os.environ.get("WORLD_SIZE", 1))
    r = train(cfg, rank, world)
    if rank == 0:
        print(f"{cfg['name']}: {r['step']} steps, last loss {r['losses'][-1]:.4f}")
    if world > 1:
        torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
