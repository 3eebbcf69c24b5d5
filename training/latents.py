"""Latents of prepared samples, encoded once and kept on disk, for the flow at 256³ (issue 23).

Data form: a prepared sample (:mod:`.data`: ``coords (k,3) int16`` band voxels at ``R``³,
``sdf``, ``nvf``, labels) in; a *latent file* ``<name>.r{R}.lat.npz`` out, beside nothing in
the repository (a cache directory such as ``~/.cache/triflow/latents256``):

* ``coords (n,3) int16``: the latent cells (the band's parents ``levels`` stride-2 steps
  down: 64³ at 256³), global coordinates, sorted as :class:`~..model.sparse.SparseVoxels`;
* ``z (n,C) float16``: the NVF VAE's posterior mean there, ``c (n,Cs) float16``: the SDF
  autoencoder's latent on the same rows;
* ``faces``, ``quad_ratio``: the artist mesh's labels; ``key``: the two encoders' sha256s.

The flow at 256³ needs no crops: its latent level is the size of a whole 64³ band today,
so it trains on whole latent bands, and the autoencoders trained on crops give the whole
band's latents (the windows agree with the whole band on their cores:
``tests/test_crops.py``). Encoding costs ~30 µs a band voxel on one thread (a median
256³ band ~10 s), so it is done once per pair of encoders, resumable, and a flow run
that resumes reads the files instead of encoding again (:class:`LatentSet`). A file whose
``key`` names other encoders is encoded again.

``python -m triflow.training.latents CONFIG.json``: encode every kept sample of the flow
config's ``cache`` and ``split`` into its ``latents`` directory with its ``sdf_model`` and
``nvf_model``.
"""

from __future__ import annotations

import argparse
import glob
import hashlib
import json
import os
import sys
from collections import OrderedDict

import numpy as np

from .data import keep, load_sample, prepare_packed, read_pack, sample_labels

#: latent files held in memory by a :class:`LatentSet` (one is ~0.5 MB)
KEEP = 512


def encoder_key(sdf_model, nvf_model) -> str:
    """The key a latent file records: the sha256s of the two encoders' weights
    (``[directory, name]`` each), as their JSON records them."""
    from ..model.weights import checked_files
    return "+".join(checked_files(d, n)[0]["sha256"][:16] for d, n in (sdf_model, nvf_model))


def latent_path(latent_dir: str, sample_path: str) -> str:
    name = os.path.basename(sample_path)[: -len(".npz")]
    return os.path.join(latent_dir, f"{name}.lat.npz")


def encode_sample(sample: dict, sdf_ae, vae, resolution: int, device="cpu") -> dict:
    """The latent file's arrays (module doc, without ``key``) of one prepared sample,
    encoded on the whole band by the torch ``sdf_ae`` and ``vae`` (frozen, same levels)."""
    import torch
    from .batches import batch, encode_latents, to_device
    with torch.no_grad():
        x_sdf, x_nvf, _ = batch([sample], [0], "NVFVAE", resolution)
        z, c = encode_latents(sdf_ae, vae, to_device(x_sdf, device), to_device(x_nvf, device))
    return {"coords": z.coords[:, 1:].cpu().numpy().astype(np.int16),
            "z": z.feats.cpu().numpy().astype(np.float16), "c": c.cpu().numpy().astype(np.float16),
            "faces": int(sample["faces"]), "quad_ratio": float(sample["quad_ratio"]),
            "resolution": int(z.resolution)}


def encode_cache(cache_dir: str, latent_dir: str, resolution: int, sdf_model, nvf_model, names=None,
                 device="cpu", progress=None, pack: str | None = None, start: int = 0) -> dict:
    """Encode the kept samples ``cache_dir/*.r{resolution}.npz`` (those named ``names``,
    ``None``: all) into ``latent_dir`` with the encoders ``sdf_model``, ``nvf_model``
    (``[directory, name]``); files already there with the same key are left. Written
    atomically, so an interrupted run resumes. With ``pack`` (a mesh pack holding
    ``names``), a sample not yet prepared is prepared first, one mesh at a time in the
    same order, so one job on one core turns a fresh machine's pack into latents.
    ``start``: begin that order at its ``start``-th sample (and wrap round), so a machine
    whose cache did not survive encodes the samples the last one did not reach first.
    Returns ``{"encoded", "kept", "skipped"}``."""
    from ..model import nets  # noqa: F401  (registers the encoders' classes for load)
    from ..model.weights import load
    cache_dir, latent_dir = os.path.expanduser(cache_dir), os.path.expanduser(latent_dir)
    os.makedirs(latent_dir, exist_ok=True)
    key = encoder_key(sdf_model, nvf_model)
    sdf_ae, _ = load(*sdf_model, device=device)
    vae, _ = load(*nvf_model, device=device)
    if sdf_ae.levels != vae.levels:
        raise ValueError("the SDF autoencoder and the NVF VAE must share their latent grid")
    counts = {"encoded": 0, "kept": 0, "skipped": 0}
    if pack is not None:
        if names is None:
            raise ValueError("encode_cache(pack=...) needs the names to prepare")
        pack = read_pack(pack)
        pack_index = {str(n): i for i, n in enumerate(pack["names"])}
    order = _spread(_sample_paths(cache_dir, resolution, names, pack))
    start = start % len(order) if order else 0
    for path in order[start:] + order[:start]:
        name = os.path.basename(path)[: -len(f".r{resolution}.npz")]
        if pack is not None:
            path = prepare_packed(pack, pack_index[name], cache_dir, resolution)
        try:
            labels = sample_labels(path)
        except (OSError, ValueError, KeyError):              # a file still being written
            continue
        if keep(labels) is not None:
            counts["skipped"] += 1
            continue
        out = latent_path(latent_dir, path)
        if os.path.exists(out) and _key(out) == key:
            counts["kept"] += 1
            continue
        arrays = encode_sample(load_sample(path), sdf_ae, vae, resolution, device)
        tmp = out[: -len(".npz")] + ".tmp.npz"
        np.savez(tmp, key=np.array(key), **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, out)
        counts["encoded"] += 1
        if progress:
            progress(f"{name}: {len(arrays['coords'])} latent rows")
    return counts


def _sample_paths(cache_dir, resolution, names, pack) -> list:
    """The sample files to encode: with a pack, one per name (prepared or not); else the
    prepared ones, those named ``names`` (``None``: all)."""
    if pack is not None:
        return [os.path.join(cache_dir, f"{n}.r{resolution}.npz") for n in names]
    wanted = None if names is None else set(names)
    paths = glob.glob(os.path.join(cache_dir, f"*.r{resolution}.npz"))
    return [p for p in paths if wanted is None
            or os.path.basename(p)[: -len(f".r{resolution}.npz")] in wanted]


def _spread(paths) -> list:
    """``paths`` in a fixed order that mixes the sources (by a hash of the name, not the
    name itself, whose prefix is the game): a run stopped part way leaves a sample of the
    whole split encoded, which a flow may already train on."""
    return sorted(paths, key=lambda p: hashlib.sha1(os.path.basename(p).encode()).hexdigest())


def _key(path: str) -> str | None:
    try:
        with np.load(path) as z:
            return str(z["key"])
    except (OSError, ValueError, KeyError):
        return None


class LatentSet:
    """The latent files in ``latent_dir`` whose samples are ``names`` (``None``: all)
    and whose key is ``key`` (``None``: any), read lazily (the last :data:`KEEP` in memory);
    ``labels[i]``, file ``i``'s ``{"faces", "quad_ratio"}``, read once with its key."""

    def __init__(self, latent_dir: str, names=None, key: str | None = None):
        self.latent_dir = os.path.expanduser(latent_dir)
        wanted = None if names is None else set(names)
        self.files, self.labels = [], []
        for p in sorted(glob.glob(os.path.join(self.latent_dir, "*.lat.npz"))):
            name = os.path.basename(p)[: -len(".lat.npz")].rsplit(".r", 1)[0]
            if wanted is not None and name not in wanted:
                continue
            try:
                with np.load(p) as z:
                    if key is not None and str(z["key"]) != key:
                        continue
                    labels = {"faces": int(z["faces"]), "quad_ratio": float(z["quad_ratio"])}
            except (OSError, ValueError, KeyError):             # a file being written
                continue
            self.files.append(p)
            self.labels.append(labels)
        self._loaded: OrderedDict = OrderedDict()

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> dict:
        p = self.files[i]
        s = self._loaded.pop(p, None)
        if s is None:
            with np.load(p) as z:
                s = {k: z[k] for k in z.files}
        self._loaded[p] = s
        while len(self._loaded) > KEEP:
            self._loaded.popitem(last=False)
        return s

    def pairs(self, indices):
        """``[(z, c), …]`` of the files ``indices`` as :func:`~.batches.encode_latents` gives
        them (``z`` SparseVoxels with a batch column 0, ``c (n,Cs)``; float32 tensors)."""
        import torch
        from ..model.sparse import SparseVoxels
        out = []
        for i in indices:
            s = self[i]
            co = torch.from_numpy(s["coords"].astype(np.int64))
            co = torch.cat([torch.zeros((len(co), 1), dtype=torch.long), co], 1)
            z = SparseVoxels(co, torch.from_numpy(s["z"].astype(np.float32)), int(s["resolution"]))
            out.append((z, torch.from_numpy(s["c"].astype(np.float32))))
        return out


def main(argv=None) -> int:
    from .data import split_names
    p = argparse.ArgumentParser(prog="python -m triflow.training.latents", description=__doc__.splitlines()[0])
    p.add_argument("config", help="a flow config with cache, latents, sdf_model and nvf_model")
    p.add_argument("--device", default="cpu")
    p.add_argument("--prepare", action="store_true",
                   help="prepare the samples not yet in the cache from the config's pack first")
    p.add_argument("--start", type=int, default=0,
                   help="begin the hashed order at this sample (the ones an earlier machine did not reach)")
    a = p.parse_args(argv)
    with open(a.config) as fh:
        cfg = json.load(fh)
    counts = encode_cache(cfg["cache"], cfg["latents"], int(cfg["resolution"]), cfg["sdf_model"],
                          cfg["nvf_model"], split_names(cfg["pack"], cfg.get("split", "train")), a.device,
                          progress=lambda m: print(m, flush=True),
                          pack=cfg["pack"] if a.prepare else None, start=a.start)
    print(f"latents in {cfg['latents']}: {counts}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
