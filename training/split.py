"""The one train/validation split of the training meshes, by asset stem.

Data form: the data set's ``index.csv`` (columns ``file, group, …``) in; rows
``(file, stem, split)`` out, ``split`` ∈ {"train", "validation"}. Variants of one asset
(``house_01``, ``house_02``, ``bamboo_dragon_1``) share a stem — the file name without
its trailing numbers (``_01``, ``3``, ``_01b``) and single-letter variants (``_b``) — and so always fall on the same side.
A stem goes to validation when the first 8 bytes of ``sha256(f"{seed}:{stem}")``,
read as a fraction, are below ``val_fraction``: stable under adding or removing other
files, and the same on every machine.

``python -m triflow.training.split INDEX.csv OUT.csv [--seed 0] [--val-fraction 0.12]``
writes the file every evaluation reads (committed as ``training/split.csv``).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import os
import re

import numpy as np

_SUFFIX = re.compile(r"(?:[_\-]?\d+[a-z]?|_[a-z])+$")


#: The committed split; the training data beside the repository (``../shared/data/train``).
SPLIT_FILE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "split.csv")
DEFAULT_DATA = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "data", "train")


def asset_stem(file: str) -> str:
    """``meshes/0ad__gaia_bamboo_2.ply`` → ``0ad__gaia_bamboo``.

    >>> asset_stem("meshes/0ad__structures_house_01b.ply")
    '0ad__structures_house'
    >>> asset_stem("meshes/0ad__gaia_bamboo_dragon_1.ply")
    '0ad__gaia_bamboo_dragon'
    """
    name = os.path.splitext(os.path.basename(file))[0]
    stem = _SUFFIX.sub("", name)
    return stem or name


def make_split(index_csv: str, seed: int = 0, val_fraction: float = 0.12) -> list[tuple[str, str, str]]:
    """Rows ``(file, stem, split)`` for every file of ``index_csv``, in its order."""
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must lie in (0, 1), got {val_fraction}")
    rows = []
    with open(index_csv, newline="") as fh:
        for rec in csv.DictReader(fh):
            stem = asset_stem(rec["file"])
            h = hashlib.sha256(f"{seed}:{stem}".encode()).digest()
            u = int.from_bytes(h[:8], "big") / 2.0 ** 64
            rows.append((rec["file"], stem, "validation" if u < val_fraction else "train"))
    return rows


def write_split(rows, path: str) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["file", "stem", "split"])
        w.writerows(rows)


def read_split(path: str) -> dict[str, str]:
    """``{file: split}`` from a split file."""
    with open(path, newline="") as fh:
        return {r["file"]: r["split"] for r in csv.DictReader(fh)}



def validation_files(data_dir: str, limit: int | None = None, seed: int = 0) -> list[str]:
    """Paths of the committed split's validation meshes (a seeded subset of ``limit``)."""
    files = sorted(f for f, s in read_split(SPLIT_FILE).items() if s == "validation")
    if limit and limit < len(files):
        rng = np.random.default_rng(seed)
        files = sorted(rng.choice(files, size=limit, replace=False).tolist())
    return [os.path.join(data_dir, f) for f in files]

def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m triflow.training.split", description=__doc__.splitlines()[0])
    p.add_argument("index")
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-fraction", type=float, default=0.12)
    a = p.parse_args(argv)
    rows = make_split(a.index, a.seed, a.val_fraction)
    write_split(rows, a.out)
    nval = sum(r[2] == "validation" for r in rows)
    print(f"wrote {a.out}: {len(rows)} files, {nval} validation ({100 * nval / len(rows):.1f} %), "
          f"{len({r[1] for r in rows})} stems")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
