"""Training data: real meshes → a compact mesh pack → prepared voxel samples.

Data forms.

* **Mesh pack** (one ``.npz``, tens of MB for the whole data set, what a GPU machine
  with only the repository trains from): every checked mesh as ``q (Σn,3) uint16``
  vertex positions quantised on its own bounding box (``lo (s,3)``, ``scale (s,)``:
  ``V = lo + q·scale / 65535``, an error below 1e-5 of the object), ``faces (Σm,3)
  uint32`` local indices, ``voff``/``foff (s+1,)`` offsets, ``names``, ``split``
  ("train"/"validation" from the committed split file) and labels ``faces`` (triangle
  count) and ``quad_ratio`` (the metrics module's definition).
* **Sample** (a dict of numpy arrays at the model grid ``R``³): ``coords (k,3) int16``
  band voxels, ``sdf (k,) float16`` and ``nvf (k,3) float16`` (vectors to the nearest
  vertex, both in voxels), ``vertex (k,) int32`` the vertex each voxel points at, the
  mesh in voxel units ``mesh_v (n,3) float32`` / ``mesh_f (m,3) int32`` (for
  augmentation), and labels ``faces``, ``quad_ratio``, ``resolution``, ``thickened``,
  ``short_edges`` (the fraction of edges shorter than the voxel diagonal). Samples are
  cached one ``.npz`` per mesh outside the repository (compressed from 128³ up).

Whole objects are the samples (their parts are mostly tiny). Filters (appendix, scaled
to this data): a sample is dropped when more than half of its edges are shorter than the
voxel diagonal (our proxy for "collapsing short edges removes > 50 % of the triangles")
or when its band has fewer than ``40 000·(R/512)²`` voxels (the appendix's 40k occupied
voxels at 512³, scaled with the surface). The appendix's quad-ratio ≥ 50 % filter is
*not* applied: these are artist meshes (many all-triangle), and the quad ratio is a
condition the user sets.

``python -m triflow.training.data pack DATA_DIR OUT.npz`` and
``python -m triflow.training.data prepare PACK.npz --resolution 64 --cache DIR``.
"""

from __future__ import annotations

import argparse
import csv
import os
import time

import numpy as np

from ..errors import TriflowError
from ..extraction import metrics
from ..extraction.meshfile import read_mesh
from ..extraction.meshin import Frame, check_mesh
from ..extraction.nvf import mesh_nvf, offset_to_shell
from ..extraction.sdf import voxel_sdf
from .split import SPLIT_FILE

SAMPLE_KEYS = ("coords", "sdf", "nvf", "vertex")


def prepare_sample(V, F, resolution: int = 64) -> dict:
    """Sample of mesh ``V (n,3)``, ``F (m,3)`` at ``resolution``³ (see the module doc)."""
    V, F = check_mesh(V, F)
    frame = Frame.fit(V[np.unique(F)], resolution)
    sdf = voxel_sdf(V, F, frame=frame)
    Vv = frame.to_voxel(V)
    P = sdf.centres()
    targets, vertex = mesh_nvf(Vv, F, P)
    if sdf.thickened:
        targets = offset_to_shell(targets, P, Vv, F, sdf.closest_face, sdf.sheet)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    elen = np.linalg.norm(Vv[e[:, 0]] - Vv[e[:, 1]], axis=1)
    return {
        "coords": sdf.coords.astype(np.int16),
        "sdf": sdf.values.astype(np.float16),
        "nvf": (targets - P).astype(np.float16),
        "vertex": vertex.astype(np.int32),
        "mesh_v": Vv.astype(np.float32),
        "mesh_f": F.astype(np.int32),
        "faces": np.int64(len(F)),
        "quad_ratio": np.float32(metrics.quad_ratio(V, F)),
        "resolution": np.int64(resolution),
        "thickened": np.int64(sdf.thickened),
        "short_edges": np.float32(np.mean(elen < np.sqrt(3.0))),
    }


def keep(sample: dict) -> str | None:
    """``None`` when the sample passes the filters (module doc), else the reason."""
    R = int(sample["resolution"])
    if float(sample["short_edges"]) > 0.5:
        return "short edges"
    if len(sample["coords"]) < 40000 * (R / 512) ** 2:
        return "small band"
    return None


# --------------------------------------------------------------------- mesh pack
def pack_meshes(data_dir: str, out: str, split_file: str = SPLIT_FILE, limit: int | None = None) -> dict:
    """Write the mesh pack of ``data_dir`` (its ``index.csv``) to ``out``; returns a summary."""
    split = {}
    with open(split_file, newline="") as fh:
        for r in csv.DictReader(fh):
            split[r["file"]] = r["split"]
    with open(os.path.join(data_dir, "index.csv"), newline="") as fh:
        files = [r["file"] for r in csv.DictReader(fh)]
    files = files[:limit] if limit else files
    qs, fs, los, scales, names, splits, nf, qr, skipped = [], [], [], [], [], [], [], [], []
    for f in files:
        try:
            V, F = check_mesh(*read_mesh(os.path.join(data_dir, f)))
        except TriflowError as exc:
            skipped.append((f, str(exc)))
            continue
        used = np.unique(F)
        remap = np.full(len(V), -1, np.int64)
        remap[used] = np.arange(len(used))
        V, F = V[used], remap[F]
        lo = V.min(0)
        scale = float(max((V.max(0) - lo).max(), 1e-12))
        qs.append(np.round((V - lo) / scale * 65535).astype(np.uint16))
        fs.append(F.astype(np.uint32))
        los.append(lo)
        scales.append(scale)
        names.append(os.path.splitext(os.path.basename(f))[0])
        splits.append(split.get(f, "train"))
        nf.append(len(F))
        qr.append(metrics.quad_ratio(V, F))
    voff = np.concatenate([[0], np.cumsum([len(q) for q in qs])]).astype(np.int64)
    foff = np.concatenate([[0], np.cumsum([len(x) for x in fs])]).astype(np.int64)
    np.savez_compressed(out, q=np.concatenate(qs), faces_idx=np.concatenate(fs), voff=voff, foff=foff,
                        lo=np.array(los), scale=np.array(scales), names=np.array(names),
                        split=np.array(splits), faces=np.array(nf, np.int64),
                        quad_ratio=np.array(qr, np.float32))
    return {"meshes": len(qs), "skipped": skipped, "bytes": os.path.getsize(out)}


def read_pack(path: str) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def split_names(pack_path: str, split: str | None = "train") -> list[str]:
    """The names of the pack's meshes in ``split`` (``None``: all), as the cache files
    are named."""
    with np.load(os.path.expanduser(pack_path)) as z:            # two members, not the meshes
        names, splits = z["names"], z["split"]
    return [str(n) for n, sp in zip(names, splits) if split is None or sp == split]


def pack_mesh(pack: dict, i: int):
    """Mesh ``i`` of a pack: ``V (n,3) float64``, ``F (m,3) int64``."""
    a, b = pack["voff"][i], pack["voff"][i + 1]
    V = pack["lo"][i] + pack["q"][a:b].astype(np.float64) * (pack["scale"][i] / 65535.0)
    a, b = pack["foff"][i], pack["foff"][i + 1]
    return V, pack["faces_idx"][a:b].astype(np.int64)


# ------------------------------------------------------------------ prepared samples
def prepare_file(path: str, cache_dir: str, resolution: int = 64) -> str:
    """Prepare mesh file ``path`` into ``cache_dir`` (skipped when there); returns the cache path."""
    name = os.path.splitext(os.path.basename(path))[0]
    return _cached(name, cache_dir, resolution, lambda: read_mesh(path))


def _cached(name, cache_dir, resolution, get_mesh):
    out = os.path.join(cache_dir, f"{name}.r{resolution}.npz")
    if not os.path.exists(out):
        s = prepare_sample(*get_mesh(), resolution)
        os.makedirs(cache_dir, exist_ok=True)
        tmp = out + f".{os.getpid()}.tmp.npz"
        # at 128³ and up a band holds 10⁵–10⁶ voxels: compressed, a 256³ sample is ~2.5 MiB (2.6× less)
        (np.savez_compressed if resolution >= 128 else np.savez)(tmp, **s)
        os.replace(tmp, out)
    return out


def load_sample(path: str) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


_PACKS: dict = {}


def _prepare_one(args):
    pack_path, name, i, cache_dir, resolution = args
    out = os.path.join(cache_dir, f"{name}.r{resolution}.npz")
    if os.path.exists(out):
        return out
    if isinstance(pack_path, str):                 # a worker process reads the pack once
        pk = _PACKS.get(pack_path) or _PACKS.setdefault(pack_path, read_pack(pack_path))
    else:
        pk = pack_path
    return prepare_packed(pk, i, cache_dir, resolution)


def prepare_packed(pack: dict, i: int, cache_dir: str, resolution: int) -> str:
    """Prepare mesh ``i`` of a read pack into ``cache_dir`` (skipped when there); returns
    the cache path."""
    return _cached(str(pack["names"][i]), cache_dir, resolution, lambda: pack_mesh(pack, i))


def prepare_cache(pack_path: str, resolution: int, cache_dir: str, split: str | None = "train",
                  workers: int = 1, limit: int | None = None) -> list[tuple[int, str, str]]:
    """Prepare the pack's ``split`` meshes (``None`` = all) into ``cache_dir``, each
    file once (a rerun resumes); returns ``[(pack index, name, cache path)]``."""
    pk = read_pack(pack_path)
    idx = [i for i in range(len(pk["names"])) if split is None or pk["split"][i] == split]
    idx = idx[:limit] if limit else idx
    names = [str(pk["names"][i]) for i in idx]
    missing = [k for k, n in enumerate(names)
               if not os.path.exists(os.path.join(cache_dir, f"{n}.r{resolution}.npz"))]
    if workers > 1 and len(missing) > 1:
        import multiprocessing as mp
        with mp.get_context("spawn").Pool(workers) as pool:
            pool.map(_prepare_one, [(pack_path, names[k], idx[k], cache_dir, resolution)
                                    for k in missing], chunksize=8)
    return [(i, n, _prepare_one((pk, n, i, cache_dir, resolution))) for n, i in zip(names, idx)]


def sample_labels(path: str) -> dict:
    """The labels of a cached sample and its band size, without reading its arrays
    (an ``.npz`` member is read only when asked for)."""
    with np.load(path) as z:
        out = {k: z[k] for k in ("faces", "quad_ratio", "resolution", "thickened", "short_edges")}
        out["coords"] = np.empty((_member_rows(z, "coords"), 3), np.int16)
    return out


def _member_rows(z, key: str) -> int:
    """Rows of ``.npz`` member ``key`` from its header alone."""
    with z.zip.open(key + ".npy") as fh:
        version = np.lib.format.read_magic(fh)
        shape, _, _ = np.lib.format._read_array_header(fh, version)
    return int(shape[0])


def materialise(pack_path: str, resolution: int, cache_dir: str, split: str | None = "train",
                workers: int = 1, limit: int | None = None) -> tuple[list[dict], dict]:
    """Prepared samples of the pack's ``split`` meshes (``None`` = all), filtered.

    Returns ``(samples, report)`` with ``report = {"kept", "dropped": {reason: n},
    "seconds"}``; samples each get ``name`` and ``split``."""
    t0 = time.perf_counter()
    pk = read_pack(pack_path)
    samples, dropped = [], {}
    for i, name, p in prepare_cache(pack_path, resolution, cache_dir, split, workers, limit):
        s = load_sample(p)
        why = keep(s)
        if why:
            dropped[why] = dropped.get(why, 0) + 1
            continue
        s["name"], s["split"] = name, str(pk["split"][i])
        samples.append(s)
    return samples, {"kept": len(samples), "dropped": dropped, "seconds": time.perf_counter() - t0}


# ------------------------------------------------------------------- augmentation
def wendland(r: np.ndarray) -> np.ndarray:
    """Wendland C2 weight ``(1 − r)⁴(4r + 1)`` for ``r < 1``, else 0."""
    r = np.asarray(r, np.float64)
    return np.where(r < 1.0, (1.0 - r) ** 4 * (4.0 * r + 1.0), 0.0)


def distortion(P, V, anchors, disp, r_anchor: float, r_static: float) -> np.ndarray:
    """Displacement ``δ(p) − p`` (appendix): ``[1 − exp(−|p − v_n|²/2r_s²)]·Σ w(|p − a_i|/r_a)·d_i``
    with ``v_n`` the mesh vertex closest to ``p``. ``P (k,3)``, ``V (n,3)``, ``anchors,
    disp (M,3)``; all in voxels. Zero at every vertex."""
    from scipy.spatial import cKDTree
    dn, _ = cKDTree(V).query(P)
    fall = 1.0 - np.exp(-dn ** 2 / (2.0 * r_static ** 2))
    w = wendland(np.linalg.norm(P[:, None, :] - anchors[None], axis=2) / r_anchor)
    return fall[:, None] * (w @ disp)


def augment(sample: dict, rng: np.random.Generator, anchors: int = 8, max_shift: float = 1.0) -> dict:
    """A randomly distorted copy of ``sample`` (appendix, Wendland C2 field).

    The field moves the surface *between* vertices (it is zero at the vertices), with
    displacements up to ``max_shift`` voxels (the appendix's 1/512 of the cube at 512³
    is 1 voxel), ``r_a`` between R/8 and R/4 and ``r_s`` 2 voxels. The distorted sample
    lives on the same band voxels ``c``: with ``p ≈ c − δ(c)`` (first-order inverse; δ
    varies over ≥ R/8 voxels) its SDF is the original surface's distance at ``p`` (sign
    by generalized winding number) and its vector is ``t_δ(c) = δ(v_n) − c = v_n − c``,
    ``v_n`` the nearest vertex (barycentric argmax) of ``p``. Voxels that leave the band
    are dropped. Thickened (open-sheet) samples are returned unchanged."""
    import igl
    if int(sample["thickened"]):
        return sample
    R = int(sample["resolution"])
    V, F = sample["mesh_v"].astype(np.float64), sample["mesh_f"].astype(np.int64)
    C = sample["coords"].astype(np.float64) + 0.5
    a = C[rng.choice(len(C), size=min(anchors, len(C)), replace=False)]
    d = rng.normal(size=a.shape)
    d *= (rng.uniform(0.5, 1.0, len(a)) * max_shift / np.linalg.norm(d, axis=1).clip(1e-9))[:, None]
    P = C - distortion(C, V, a, d, rng.uniform(R / 8, R / 4), 2.0)
    d2, _, _ = igl.point_mesh_squared_distance(P, V, F)
    w = igl.winding_number(V, F, P)
    sd = np.sqrt(d2) * np.where(np.abs(w) > 0.5, -1.0, 1.0)
    half = max(R / 128.0, np.sqrt(3.0) + 1e-3)
    ok = np.abs(sd) <= half
    tg, vid = mesh_nvf(V, F, P[ok])
    out = dict(sample)
    out["coords"] = sample["coords"][ok]
    out["sdf"] = sd[ok].astype(np.float16)
    out["nvf"] = (tg - C[ok]).astype(np.float16)
    out["vertex"] = vid.astype(np.int32)
    if "core" in sample:                          # a crop (crops.py): its core, on the kept voxels
        out["core"] = sample["core"][ok]
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.training.data", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("pack", help="mesh pack of a data directory (its index.csv)")
    a.add_argument("data_dir")
    a.add_argument("out")
    a.add_argument("--limit", type=int)
    b = sub.add_parser("prepare", help="prepared samples of a pack into a cache directory")
    b.add_argument("pack")
    b.add_argument("--resolution", type=int, default=64)
    b.add_argument("--cache", required=True)
    b.add_argument("--split", default=None, help="train, validation or all (default)")
    b.add_argument("--workers", type=int, default=1)
    ns = p.parse_args(argv)
    if ns.cmd == "pack":
        info = pack_meshes(ns.data_dir, ns.out, limit=ns.limit)
        print(f"{ns.out}: {info['meshes']} meshes, {info['bytes'] / 2**20:.1f} MiB, "
              f"{len(info['skipped'])} skipped")
        for f, why in info["skipped"]:
            print(f"  skipped {f}: {why}")
    else:
        t0 = time.perf_counter()
        done = prepare_cache(ns.pack, ns.resolution, ns.cache, None if ns.split in (None, "all") else ns.split,
                             ns.workers)
        dropped, size = {}, 0
        for _, _, path in done:          # the filters from each file's labels: no band in memory
            why = keep(sample_labels(path))
            dropped[why] = dropped.get(why, 0) + 1
            size += os.path.getsize(path)
        kept = dropped.pop(None, 0)
        print(f"{kept} samples kept, dropped {dropped}, {time.perf_counter() - t0:.0f} s; "
              f"cache {size / 2**20:.0f} MiB in {ns.cache}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
