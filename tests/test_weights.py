"""Checkpoint files: safetensors + JSON with sha256; corrupted or truncated files are refused."""

import json

import pytest
import torch

from triflow import TriflowError
from triflow.model import weights


@weights.register
class TinyNet(torch.nn.Module):
    def __init__(self, width: int = 4):
        super().__init__()
        self.lin = torch.nn.Linear(3, width)

    def forward(self, x):
        return self.lin(x)


def test_round_trip_and_refusals(tmp_path):
    torch.manual_seed(0)
    net = TinyNet(width=6)
    digest = weights.save(net, str(tmp_path), "tiny", {"width": 6}, resolution=64, steps=0)
    cfg = json.loads((tmp_path / "tiny.json").read_text())
    assert cfg["sha256"] == digest and cfg["class"] == "TinyNet" and cfg["resolution"] == 64
    back, cfg2 = weights.load(str(tmp_path), "tiny")
    x = torch.randn(2, 3)
    torch.testing.assert_close(back(x), net(x))

    st = tmp_path / "tiny.safetensors"
    raw = st.read_bytes()
    st.write_bytes(raw[:-7])                                  # truncated
    with pytest.raises(TriflowError, match="sha256"):
        weights.load(str(tmp_path), "tiny")
    flipped = bytearray(raw)
    flipped[-1] ^= 0xFF                                       # one corrupted byte
    st.write_bytes(bytes(flipped))
    with pytest.raises(TriflowError, match="sha256"):
        weights.load(str(tmp_path), "tiny")
    # a matching checksum on a file that is not safetensors is still refused
    st.write_bytes(b"not a safetensors file")
    cfg["sha256"] = weights.sha256_file(str(st))
    (tmp_path / "tiny.json").write_text(json.dumps(cfg))
    with pytest.raises(TriflowError, match="cannot read"):
        weights.load(str(tmp_path), "tiny")
    with pytest.raises(TriflowError, match="not found"):
        weights.load(str(tmp_path), "other")


def test_wrong_architecture_is_refused(tmp_path):
    weights.save(TinyNet(width=6), str(tmp_path), "tiny", {"width": 6})
    cfg = json.loads((tmp_path / "tiny.json").read_text())
    cfg["args"] = {"width": 5}
    (tmp_path / "tiny.json").write_text(json.dumps(cfg))
    with pytest.raises(TriflowError, match="do not fit"):
        weights.load(str(tmp_path), "tiny")
    cfg["class"] = "Nope"
    (tmp_path / "tiny.json").write_text(json.dumps(cfg))
    with pytest.raises(TriflowError, match="unknown model class"):
        weights.load(str(tmp_path), "tiny")
