"""Crops at the extraction's grid (training/crops.py, issue 23): the autoencoders run on
windows give the whole band's output on the windows' cores, and training on crops runs,
checkpoints and resumes. A torus at 128³ (a 64³ core, a 32-voxel margin)."""

import json
import os

import numpy as np
import pytest
import torch
import trimesh

from triflow.model import nets
from triflow.training.crops import ALIGN, CropSet, crop, windows
from triflow.training.data import prepare_sample
from triflow.training.batches import crop_batch
from triflow.training.train import train


@pytest.fixture(scope="module")
def torus128():
    m = trimesh.creation.torus(1.0, 0.35)
    return prepare_sample(m.vertices, m.faces, 128)


def _outputs(net, name, s):
    xs, xn, mask = crop_batch([s], name, 128)
    x = xs if xn is None else xn
    x = x.with_feats(x.feats.double())      # float64: summation order differs by window size
    with torch.no_grad():
        if name == "SDFAutoencoder":
            y = net(x)[0].feats
        else:
            mean, _, h, pyr = net.encode(x)
            y = net.decode(h.with_feats(mean), pyr)[0]
    return x.coords[:, 1:].numpy(), y.numpy(), mask.numpy()


@pytest.mark.parametrize("name", ["SDFAutoencoder", "NVFVAE"])
def test_windows_give_the_whole_bands_output_on_their_cores(torus128, name):
    torch.manual_seed(0)
    net = nets.SDFAutoencoder() if name == "SDFAutoencoder" else nets.NVFVAE()
    net.double().eval()     # float32 sums in another order (another CPU, another conv algorithm) differ by ~1e-4
    s = torus128
    coords, whole, _ = _outputs(net, name, dict(s, core=np.ones(len(s["coords"]), bool)))
    row = {tuple(c): i for i, c in enumerate(coords.tolist())}
    seen = np.zeros(len(coords), int)
    origins = windows(s["coords"], 128, 128, 32)
    assert (origins % ALIGN == 0).all() and len(origins) > 1
    for o in origins:
        c, y, core = _outputs(net, name, crop(s, o, 128, 32))
        rows = np.array([row[tuple(x)] for x in c[core].tolist()])
        seen[rows] += 1
        assert np.abs(y[core] - whole[rows]).max() < 1e-9
    assert (seen == 1).all()                    # the cores tile the band, each voxel once


def test_crop_set_draws_aligned_windows_from_a_growing_cache(tmp_path, torus128):
    np.savez_compressed(tmp_path / "torus.r128.npz", **torus128)
    cs = CropSet(str(tmp_path), 128, 64, 16)
    assert len(cs.files) == 1
    rng = np.random.default_rng(0)
    c = cs.draw(rng)
    assert (c["origin"] % ALIGN == 0).all() and c["core"].sum() >= 256
    rel = c["coords"] - c["origin"]
    assert rel.min() >= 0 and rel.max() < 64
    np.savez_compressed(tmp_path / "torus2.r128.npz", **torus128)    # a preparation still running
    assert len(cs.rescan()) == 2
    with pytest.raises(ValueError, match="no core"):
        crop(torus128, (0, 0, 0), 32, 16)


@pytest.mark.parametrize("model,args", [("SDFAutoencoder", {"widths": [8, 8, 8], "latent_channels": 4}),
                                        ("NVFVAE", {"widths": [8, 8, 8], "latent_channels": 4})])
def test_training_on_crops_checkpoints_and_resumes(tmp_path, torus128, model, args):
    from triflow.training.data import pack_meshes
    data = tmp_path / "data"
    (data / "meshes").mkdir(parents=True)
    m = trimesh.creation.torus(1.0, 0.35)
    m.export(data / "meshes" / "torus.ply")
    (data / "index.csv").write_text("file\nmeshes/torus.ply\n")
    split = tmp_path / "split.csv"
    split.write_text("file,stem,split\nmeshes/torus.ply,torus,train\n")
    pack = str(tmp_path / "pack.npz")
    pack_meshes(str(data), pack, split_file=str(split))
    cache = tmp_path / "cache"
    cache.mkdir()
    np.savez_compressed(cache / "torus.r128.npz", **torus128)
    cfg = {"model": model, "args": args, "pack": pack, "cache": str(cache), "resolution": 128,
           "crop": {"size": 96, "margin": 16}, "steps": 2, "batch": 2, "lr": 1e-3, "seed": 0,
           "augment": 0.5, "out": str(tmp_path / "w"), "name": "m", "ckpt_every": 1}
    r = train(cfg)
    assert r["step"] == 2 and np.isfinite(r["losses"]).all()
    meta = json.loads((tmp_path / "w" / "m.json").read_text())
    assert meta["crop"] == {"size": 96, "margin": 16} and meta["resolution"] == 128
    assert os.path.exists(tmp_path / "w" / "m.ckpt.pt")
    r2 = train({**cfg, "steps": 3})
    assert r2["step"] == 3 and r2["losses"][:2] == r["losses"]
