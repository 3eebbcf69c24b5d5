"""The training loop: loss falls, resume continues, two gloo processes stay in sync (CPU)."""

import json
import os
import socket
import struct
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp

from test_data import tiny_data
from triflow.model import weights
from triflow.training import data
from triflow.model.nets import pyramid
from triflow.training.batches import batch, encode_latents
from triflow.training.train import decoded_loss, train

FILES = ["meshes/0ad__gaia_bamboo_1.ply", "meshes/0ad__gaia_banana.ply"]


def _pack(tmp_path):
    if not (tmp_path / "pack.npz").exists():
        data.pack_meshes(tiny_data(tmp_path, FILES), str(tmp_path / "pack.npz"))
    return str(tmp_path / "pack.npz")


def _cfg(tmp_path, pack, steps, name="ae", model="SDFAutoencoder", **kw):
    return {"model": model, "args": {"widths": [8, 16, 16], "latent_channels": 4}, "pack": pack,
            "resolution": 32, "cache": str(tmp_path / "cache"), "split": None,
            "steps": steps, "batch": 2, "lr": 3e-3, "seed": 0, "out": str(tmp_path / "out"),
            "name": name, "ckpt_every": 5, **kw}


def test_loss_falls_and_training_resumes(tmp_path):
    pack = _pack(tmp_path)
    r = train(_cfg(tmp_path, pack, 30))
    assert r["step"] == 30
    assert sum(r["losses"][-5:]) < 0.7 * sum(r["losses"][:5])
    r2 = train(_cfg(tmp_path, pack, 35))                    # resumes at step 30
    assert r2["step"] == 35 and len(r2["losses"]) == 35 and r2["losses"][:30] == r["losses"]
    png = (tmp_path / "out" / "ae.loss.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and struct.unpack(">II", png[16:24]) == (640, 240)
    model, cfg = weights.load(str(tmp_path / "out"), "ae")
    assert cfg["steps"] == 35 and cfg["resolution"] == 32
    vae = train(_cfg(tmp_path, pack, 30, name="vae", model="NVFVAE", augment=0.5))
    assert sum(vae["losses"][-5:]) < 0.8 * sum(vae["losses"][:5])
    # the flow model on the two frozen autoencoders' latents
    fl = train(_cfg(tmp_path, pack, 40, name="flow", model="LatentFlow", lr=2e-3,
                    args={"latent_channels": 4, "sdf_channels": 4, "width": 32, "depth": 2,
                          "heads": 2, "window": 4},
                    sdf_model=[str(tmp_path / "out"), "ae"], nvf_model=[str(tmp_path / "out"), "vae"]))
    assert sum(fl["losses"][-8:]) < 0.9 * sum(fl["losses"][:8])
    model, cfg = weights.load(str(tmp_path / "out"), "flow")
    assert len(cfg["args"]["latent_std"]) == 4 and cfg["faces_range"][0] >= 4
    # a finished checkpoint only writes its weights again (no latents to encode), unchanged
    again = train(_cfg(tmp_path, pack, 40, name="flow", model="LatentFlow", lr=2e-3,
                       args={k: cfg["args"][k] for k in ("latent_channels", "sdf_channels", "width", "depth",
                                                         "heads", "window")},
                       sdf_model=[str(tmp_path / "out"), "ae"], nvf_model=[str(tmp_path / "out"), "vae"]))
    assert again["step"] == 40 and again["losses"] == fl["losses"]
    model2, cfg2 = weights.load(str(tmp_path / "out"), "flow")
    assert cfg2["sha256"] == cfg["sha256"] and cfg2["args"] == cfg["args"]
    # ... and through the frozen decoder (decoded loss), continuing from those weights
    fd = train({**_cfg(tmp_path, pack, 46, name="flow", model="LatentFlow", lr=2e-3, args=cfg["args"],
                       sdf_model=[str(tmp_path / "out"), "ae"], nvf_model=[str(tmp_path / "out"), "vae"],
                       decoded=1.0, near_weight=2.0, root_weight=0.5, augment=0.5, views=4),
                "out": str(tmp_path / "dec"), "init": [str(tmp_path / "out"), "flow"]})
    assert fd["step"] == 46 and len(fd["losses"]) == 6 and all(v == v for v in fd["losses"])
    _, cfgd = weights.load(str(tmp_path / "dec"), "flow")
    assert cfgd["decoded"] == 1.0 and cfgd["near_weight"] == 2.0 and cfgd["root_weight"] == 0.5
    assert cfgd["views"] == 4 and "views" not in cfg              # the sampler's default, as given
    assert cfgd["trained_from"] == f"{tmp_path / 'out'}/flow at 40 steps"
    # a run without a checkpoint continues from the committed weights
    os.remove(tmp_path / "out" / "ae.ckpt.pt")
    r3 = train(_cfg(tmp_path, pack, 37))
    assert r3["step"] == 37 and len(r3["losses"]) == 2
    # ... or from `init` weights elsewhere, into a fresh folder, at the config's rate
    r4 = train({**_cfg(tmp_path, pack, 39, lr=1e-4), "out": str(tmp_path / "o4"),
                "init": [str(tmp_path / "out"), "ae"]})
    assert r4["step"] == 39 and len(r4["losses"]) == 2
    _, cfg4 = weights.load(str(tmp_path / "o4"), "ae")
    assert cfg4["steps"] == 39 and cfg4["trained_from"] == f"{tmp_path / 'out'}/ae at 37 steps ({tmp_path / 'out'}/ae at 35 steps)"


def test_a_geometry_decoder_continues_a_plain_vae_and_learns_without_its_latent(tmp_path):
    """A decoder that sees the SDF starts from a plain VAE's weights (its geometry path
    fresh, named in ``trained_from``); with ``latent_drop`` a dropped item's field comes
    from the geometry alone: its reconstruction does not reach the encoder."""
    from triflow.model.nets import NVFVAE
    pack = _pack(tmp_path)
    train(_cfg(tmp_path, pack, 10, name="vae", model="NVFVAE"))
    a = {"widths": [8, 16, 16], "latent_channels": 4, "geometry": True, "latent_drop": 0.5}
    r = train({**_cfg(tmp_path, pack, 16, name="vae", model="NVFVAE", args=a), "out": str(tmp_path / "geo"),
               "init": [str(tmp_path / "out"), "vae"]})
    assert r["step"] == 16 and len(r["losses"]) == 6 and all(v == v for v in r["losses"])
    model, cfg = weights.load(str(tmp_path / "geo"), "vae")
    assert cfg["trained_from"] == f"{tmp_path / 'out'}/vae at 10 steps; new: geo"
    assert model.geo is not None and model.latent_drop == 0.5
    plain, _ = weights.load(str(tmp_path / "out"), "vae")
    for k, v in plain.state_dict().items():                    # the init's weights, trained on
        assert model.state_dict()[k].shape == v.shape
    x_sdf, x_nvf, _ = batch(data.materialise(pack, 32, str(tmp_path / "cache"), None)[0], [0, 1], "NVFVAE", 32)
    for drop, reaches in ((1.0, False), (0.0, True)):
        m = NVFVAE(**{**a, "latent_drop": drop, "kl_weight": 0.0})
        rec = m.loss(x_nvf, torch.Generator().manual_seed(0))[1]
        rec.backward()
        g = sum(float(p.grad.abs().sum()) for p in m.enc.parameters() if p.grad is not None)
        assert (g > 0) == reaches, (drop, g)
    with pytest.raises(ValueError, match="latent_drop needs geometry=True"):
        NVFVAE(latent_drop=0.3)


def test_the_flow_trains_on_latent_files_encoded_once(tmp_path, capsys):
    """Latents encoded to disk once (as for 256³ bands) are the frozen encoders' own to
    float16, are kept by a second run and encoded again for other encoders, and the flow
    trains and resumes on them without the samples in memory."""
    import numpy as np
    from triflow.training import latents
    pack = _pack(tmp_path)
    train(_cfg(tmp_path, pack, 3))
    train(_cfg(tmp_path, pack, 3, name="vae", model="NVFVAE"))
    enc = [[str(tmp_path / "out"), "ae"], [str(tmp_path / "out"), "vae"]]
    flow = _cfg(tmp_path, pack, 30, name="lflow", model="LatentFlow", lr=2e-3, latents=str(tmp_path / "lat"),
                args={"latent_channels": 4, "sdf_channels": 4, "width": 32, "depth": 2, "heads": 2, "window": 4},
                sdf_model=enc[0], nvf_model=enc[1])
    with pytest.raises(ValueError, match="run python -m triflow.training.latents"):
        train(flow)
    counts = latents.encode_cache(flow["cache"], flow["latents"], 32, *enc)
    assert counts["encoded"] >= 2 and counts["kept"] == 0
    assert latents.encode_cache(flow["cache"], flow["latents"], 32, *enc)["kept"] == counts["encoded"]
    cfg_path = tmp_path / "flow.json"                       # the command a run is started with
    cfg_path.write_text(json.dumps(flow))
    assert latents.main([str(cfg_path)]) == 0
    assert f"'kept': {counts['encoded']}" in capsys.readouterr().out
    fresh = {**flow, "cache": str(tmp_path / "fresh"), "latents": str(tmp_path / "lat2")}   # a new machine: the pack
    (tmp_path / "fresh.json").write_text(json.dumps(fresh))
    assert latents.main([str(tmp_path / "fresh.json"), "--prepare", "--start", "1"]) == 0
    out = capsys.readouterr().out
    assert f"'encoded': {counts['encoded']}" in out
    order = latents._spread(os.listdir(fresh["cache"]))              # begun at the second
    assert out.splitlines()[0].split(":")[0] == order[1][: -len(".r32.npz")]
    assert sorted(os.listdir(fresh["latents"])) == sorted(os.listdir(flow["latents"]))
    for f in os.listdir(flow["latents"]):
        with np.load(os.path.join(flow["latents"], f)) as a, np.load(os.path.join(fresh["latents"], f)) as b:
            assert np.array_equal(a["z"], b["z"]) and np.array_equal(a["coords"], b["coords"])
    samples, _ = data.materialise(pack, 32, flow["cache"], None)
    ae, _ = weights.load(*enc[0])
    vae, _ = weights.load(*enc[1])
    z, c = encode_latents(ae, vae, *batch(samples, [0], "NVFVAE", 32)[:2])
    name = sorted(os.listdir(flow["cache"]))[0]
    files = latents.LatentSet(flow["latents"])
    (zf, cf), = files.pairs([files.files.index(latents.latent_path(flow["latents"], name))])
    assert torch.equal(zf.coords, z.coords)
    assert torch.allclose(zf.feats, z.feats, atol=2e-3, rtol=2e-3) and torch.allclose(cf, c, atol=2e-3, rtol=2e-3)
    fl = train(flow)
    assert fl["step"] == 30 and sum(fl["losses"][-8:]) < 0.9 * sum(fl["losses"][:8])
    again = train({**flow, "steps": 32})
    assert again["losses"][:30] == fl["losses"] and len(again["losses"]) == 32
    _, cfg = weights.load(str(tmp_path / "out"), "lflow")
    assert cfg["samples"] == len(files) and len(cfg["args"]["latent_std"]) == 4

    def one_step_error(name):       # the one-step sampler's latent from z = 0, against the clean one
        m, _ = weights.load(str(tmp_path / "out"), name)
        errs = []
        for i in range(len(files)):
            (z, c), = files.pairs([i])
            z0 = m.normalise(z.feats)
            lab = [torch.tensor([float(files.labels[i][k])]) for k in ("faces", "quad_ratio")]
            with torch.no_grad():
                x0 = -m(z.with_feats(torch.zeros_like(z0)), c, torch.ones(1), *lab)
            errs.append(float((x0 - z0).abs().mean()))
        return sum(errs) / len(errs)
    one = train({**flow, "name": "lflow1", "init": [str(tmp_path / "out"), "lflow"], "steps": 60,
                 "one_step": 1.0, "temperature": 0.0, "sampling_steps": 1})
    _, cfg1 = weights.load(str(tmp_path / "out"), "lflow1")
    assert one["step"] == 60 and cfg1["one_step"] == 1.0 and "lflow at 32 steps" in cfg1["trained_from"]
    assert cfg1["args"]["latent_mean"] == cfg["args"]["latent_mean"]
    assert one_step_error("lflow1") < 0.8 * one_step_error("lflow")
    train(_cfg(tmp_path, pack, 4, name="vae", model="NVFVAE"))      # new encoder weights: a new key
    assert latents.encode_cache(flow["cache"], flow["latents"], 32, *enc)["encoded"] == counts["encoded"]
    with pytest.raises(ValueError, match="neither augmented"):
        train({**flow, "augment": 0.5})


def test_decoded_loss_falls_as_the_latent_fits_and_checks_its_rows(tmp_path):
    pack = _pack(tmp_path)
    train(_cfg(tmp_path, pack, 1))
    train(_cfg(tmp_path, pack, 30, name="vae", model="NVFVAE"))
    ae, _ = weights.load(str(tmp_path / "out"), "ae")
    vae, _ = weights.load(str(tmp_path / "out"), "vae")
    vae.requires_grad_(False)
    samples, _ = data.materialise(pack, 32, str(tmp_path / "cache"), None)
    xs, xn, _ = batch(samples, [0, 1], "NVFVAE", 32)
    z, _ = encode_latents(ae, vae, xs, xn)

    def fit(root_weight):                                   # a latent fitted from zeros
        w = torch.zeros_like(z.feats, requires_grad=True)
        opt = torch.optim.Adam([w], lr=0.1)
        first = None
        for _ in range(80):
            loss = decoded_loss(vae, z.with_feats(w), xn, 2.0, root_weight)
            first = float(loss.detach()) if first is None else first
            opt.zero_grad()
            loss.backward()
            opt.step()
        return w.detach(), first

    def near_target_error(w):                               # ‖t̂ − t‖ within 1.5 of a vertex
        pyr = pyramid(xn, vae.levels)
        d_hat, s_hat = vae.decode(z.with_feats(w), pyr, xn.feats[:, 4])
        d, s = xn.feats[:, :3], xn.feats[:, 3]
        near = s ** 2 <= 1.5
        t_hat, t = d_hat * (s_hat ** 2)[:, None], d * (s ** 2)[:, None]
        return float((t_hat - t)[near].norm(dim=1).mean())

    w, first = fit(0.0)
    last = float(decoded_loss(vae, z.with_feats(w), xn))
    assert last < 0.85 * first          # measured: 1.90 → 1.46 (0.77×)
    assert float(decoded_loss(vae, z.with_feats(torch.zeros_like(w)), xn)) == pytest.approx(first)
    # the root term adds root_weight × the target error near vertices, and fitting with it
    # lowers that error further
    zero = torch.zeros_like(w)
    assert float(decoded_loss(vae, z.with_feats(zero), xn, 2.0, 3.0)) == pytest.approx(
        first + 3.0 * near_target_error(zero), rel=1e-5)
    w_root, _ = fit(10.0)
    assert near_target_error(w_root) < 0.95 * near_target_error(w)   # measured: 1.24 vs 1.39 (0.89×)
    with pytest.raises(ValueError, match="pyramid"):
        decoded_loss(vae, type(z)(z.coords[:-1], w[:-1], z.resolution), xn)
    assert len(pyramid(xn, vae.levels)[-1][0].coords) == len(z.coords)


def _worker(rank, world, cfg, port, outdir):
    os.environ["MASTER_ADDR"] = "127.0.0.1"
    os.environ["MASTER_PORT"] = str(port)
    torch.set_num_threads(1)
    r = train(cfg, rank, world)
    torch.save({k: v.detach() for k, v in r["model"].state_dict().items()},
               os.path.join(outdir, f"rank{rank}.pt"))
    torch.distributed.destroy_process_group()


def test_two_gloo_replicas_agree(tmp_path):
    pack = _pack(tmp_path)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = _cfg(tmp_path, pack, 4, name="ddp")
    mp.spawn(_worker, args=(2, cfg, port, str(tmp_path)), nprocs=2, join=True)
    a = torch.load(tmp_path / "rank0.pt", weights_only=True)
    b = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k])
    init = train({**_cfg(tmp_path, pack, 0, name="init"), "out": str(tmp_path / "o2")})["model"]
    assert any(not torch.allclose(a[k], v) for k, v in init.state_dict().items())  # it trained


def test_loss_curve_png_has_the_curve(tmp_path):
    import zlib
    import numpy as np
    from triflow.training.plot import loss_curve
    loss_curve(np.exp(-np.linspace(0, 3, 200)) + 0.01, str(tmp_path / "c.png"), 200, 100)
    raw = (tmp_path / "c.png").read_bytes()
    idat = raw[raw.index(b"IDAT") + 4: raw.index(b"IEND") - 8]
    px = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(100, 1 + 200 * 3)[:, 1:]
    px = px.reshape(100, 200, 3)
    blue = ~(px == 255).all(axis=2) & ~(px == 160).all(axis=2)  # curve or running mean
    assert blue.sum() > 150                                   # a line across the plot
    cols = np.flatnonzero(blue.any(axis=0))
    # decreasing curve: high on the left (small row index), low on the right
    assert np.flatnonzero(blue[:, cols[0]]).min() < np.flatnonzero(blue[:, cols[-1]]).min()
