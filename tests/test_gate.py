"""The gate before the flow at 256³ (evaluation/gate.py, issue 23): the VAE's windowed
reconstruction of an exact field, and the gate's rows. A torus at 128³ (64³ windows with
a 32-voxel margin: a 0-voxel core would not tile; 128-voxel windows, 32 margin)."""

import json

import numpy as np
import torch
import trimesh

from triflow.evaluation import gate
from triflow.model import nets
from triflow.training.data import prepare_sample


def test_reconstruct_assembles_the_windows_and_follows_the_vae():
    torch.manual_seed(0)
    vae = nets.NVFVAE(widths=(8, 8, 8), latent_channels=4).eval()
    m = trimesh.creation.torus(1.0, 0.35)
    s = prepare_sample(m.vertices, m.faces, 128)
    t = gate.reconstruct(vae, s["coords"], s["sdf"].astype(np.float32), s["nvf"].astype(np.float32), 128, 128, 32)
    assert t.shape == (len(s["coords"]), 3) and np.isfinite(t).all()      # every voxel from one core
    whole = gate.reconstruct(vae, s["coords"], s["sdf"].astype(np.float32), s["nvf"].astype(np.float32), 128,
                             256, 64)                                        # one window holds it all
    assert np.abs(t - whole).max() < 1e-4


def test_gate_rows_from_a_checkpoint(tmp_path):
    torch.manual_seed(0)
    vae = nets.NVFVAE(widths=(8, 8, 8), latent_channels=4)
    cfg = {"model": "NVFVAE", "args": {"widths": [8, 8, 8], "latent_channels": 4}, "resolution": 128,
           "crop": {"size": 128, "margin": 32}, "out": str(tmp_path), "name": "v"}
    torch.save({"model": vae.state_dict(), "step": 3}, tmp_path / "v.ckpt.pt")
    (tmp_path / "v.json").write_text(json.dumps(cfg))
    loaded, step, cfg2 = gate.load_vae(str(tmp_path / "v.json"))
    assert step == 3
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    path = str(tmp_path / "box.ply")
    box.export(path)
    rows = gate.run([path], loaded, cfg2, 128)
    assert [r["field"] for r in rows] == ["networks", "exact", "vae"]
    assert all("chamfer" in r and r["faces"] <= len(box.faces) for r in rows)


def test_the_geometry_row_decodes_the_sdf_alone(tmp_path):
    torch.manual_seed(0)
    vae = nets.NVFVAE(widths=(8, 8, 8), latent_channels=4, geometry=True).eval()
    m = trimesh.creation.torus(1.0, 0.35)
    s = prepare_sample(m.vertices, m.faces, 128)
    args = (s["coords"], s["sdf"].astype(np.float32))
    nvf = s["nvf"].astype(np.float32)
    zero = gate.reconstruct(vae, *args, nvf, 128, 128, 32, zero=True)
    other = gate.reconstruct(vae, *args, -nvf[::-1].copy(), 128, 128, 32, zero=True)
    assert np.array_equal(zero, other)                                       # the field is not read
    assert np.abs(zero - gate.reconstruct(vae, *args, nvf, 128, 128, 32)).max() > 1e-3

    cfg = {"crop": {"size": 128, "margin": 32}}
    box = trimesh.creation.box((1.0, 0.6, 0.4))
    path = str(tmp_path / "box.ply")
    box.export(path)
    rows = gate.run([path], vae, cfg, 128, ("exact", "geometry"))
    assert [r["field"] for r in rows] == ["exact", "geometry"]
    plain = nets.NVFVAE(widths=(8, 8, 8), latent_channels=4).eval()           # no SDF in its decoder
    assert [r["field"] for r in gate.run([path], plain, cfg, 128, ("geometry",))] == []
    assert gate.main(["--fields", "exact,nope", path]) == 2
