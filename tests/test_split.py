"""The committed train/validation split is the one the code makes, by asset stem."""

import doctest
from pathlib import Path

from triflow.training import split

ROOT = Path(__file__).resolve().parents[1]
INDEX = ROOT.parent / "shared" / "data" / "train" / "index.csv"


def test_committed_split_is_reproducible_and_by_stem():
    rows = split.make_split(str(INDEX), seed=0, val_fraction=0.12)
    committed = split.read_split(str(ROOT / "training" / "split.csv"))
    assert {f: s for f, _, s in rows} == committed
    val = [r for r in rows if r[2] == "validation"]
    assert len(val) >= 0.10 * len(rows)
    sides = {}
    for _, stem, s in rows:
        assert sides.setdefault(stem, s) == s          # no stem on both sides
    by_file = {f: s for f, _, s in rows}
    assert by_file["meshes/0ad__gaia_bamboo_1.ply"] == by_file["meshes/0ad__gaia_bamboo_2.ply"]


def test_stem_examples():
    assert doctest.testmod(split).failed == 0
    assert split.asset_stem("meshes/x_house_b.ply") == "x_house"
    assert split.asset_stem("meshes/x_shields1.ply") == "x_shields"
    assert split.asset_stem("meshes/x_rome_hc.ply") == "x_rome_hc"
