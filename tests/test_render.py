"""The headless renderer: real pictures of the expected size with shading and wireframe."""

import struct
import zlib

import numpy as np

import meshes
from triflow.evaluation.render import View, render, sheet, write_png


def _read_png(path):
    raw = open(path, "rb").read()
    w, h = struct.unpack(">II", raw[16:24])
    idat = raw[raw.index(b"IDAT") + 4: raw.index(b"IEND") - 8]
    px = np.frombuffer(zlib.decompress(idat), np.uint8).reshape(h, 1 + 3 * w)[:, 1:]
    return px.reshape(h, w, 3)


def test_render_and_sheet_have_content(tmp_path):
    V, F = meshes.tetrahedron() if hasattr(meshes, "tetrahedron") else (
        np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float),
        np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]))
    view = View.fit(V)
    img = render(V, F, view, size=128)
    assert img.shape == (128, 128, 3) and img.dtype == np.uint8
    white = (img == 255).all(axis=2)
    black = (img == 0).all(axis=2)
    shaded = ~white & ~black
    assert 0.1 < shaded.mean() < 0.9 and black.sum() > 50       # faces and their edges
    # the same view of a shifted mesh is shifted: the camera is fixed by the view
    moved = render(V + [0.3, 0.0, 0.0], F, view, size=128)
    assert not np.array_equal(moved, img)
    s = sheet([img, moved, img], [["ref", "4 tris"], "moved", "again"], columns=2, strip=30)
    assert s.shape == (2 * (128 + 30), 256, 3)
    assert (s[:30] == 0).any()                                 # the captions are drawn
    write_png(str(tmp_path / "s.png"), s)
    assert np.array_equal(_read_png(str(tmp_path / "s.png")), s)


def test_read_png_reads_what_write_png_writes_and_refuses_others(tmp_path):
    import pytest
    from triflow.evaluation.render import read_png
    img = np.random.default_rng(0).integers(0, 256, (7, 5, 3), dtype=np.uint8)
    write_png(str(tmp_path / "a.png"), img)
    assert np.array_equal(read_png(str(tmp_path / "a.png")), img)
    (tmp_path / "b.png").write_bytes(b"GIF89a")
    with pytest.raises(ValueError, match="not a PNG file"):
        read_png(str(tmp_path / "b.png"))
