"""Headless, GPU-free pictures of meshes: flat-shaded triangles with a black wireframe.

Data form: world ``V (n,3) float64``, ``F (m,3) int64`` in; an RGB image
``(H,W,3) uint8`` out (numba z-buffer rasteriser, orthographic camera).
:class:`View` fixes the camera from a reference box so every method of one input is
seen the same way; :func:`sheet` tiles images with a caption strip; :func:`write_png`
writes PNG with numpy + zlib.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numba as nb
import numpy as np


def write_png(path: str, img: np.ndarray) -> None:
    """Write ``img (H,W,3) uint8`` as an RGB PNG."""
    img = np.ascontiguousarray(img, np.uint8)
    h, w, _ = img.shape
    raw = b"".join(b"\x00" + img[y].tobytes() for y in range(h))

    def chunk(tag, data):
        return (struct.pack(">I", len(data)) + tag + data
                + struct.pack(">I", zlib.crc32(tag + data) & 0xFFFFFFFF))

    with open(path, "wb") as fh:
        fh.write(b"\x89PNG\r\n\x1a\n")
        fh.write(chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)))
        fh.write(chunk(b"IDAT", zlib.compress(raw, 6)))
        fh.write(chunk(b"IEND", b""))


def read_png(path: str) -> np.ndarray:
    """Read an 8-bit RGB, non-interlaced PNG whose rows all use filter 0 (what
    :func:`write_png` writes) as ``(H,W,3) uint8``; anything else raises ``ValueError``."""
    with open(path, "rb") as fh:
        data = fh.read()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError(f"{path}: not a PNG file")
    pos, idat, head = 8, [], None
    while pos < len(data):
        n, tag = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + n]
        if tag == b"IHDR":
            head = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat.append(body)
        pos += 12 + n
    if head is None or head[2:] != (8, 2, 0, 0, 0):
        raise ValueError(f"{path}: only 8-bit RGB non-interlaced PNGs are read")
    w, h = head[0], head[1]
    raw = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8).reshape(h, 1 + 3 * w)
    if raw[:, 0].any():
        raise ValueError(f"{path}: only PNG filter 0 is read")
    return raw[:, 1:].reshape(h, w, 3).copy()


@dataclass(frozen=True)
class View:
    """Orthographic camera: rotation ``R (3,3)`` (rows: right, up, towards the viewer),
    ``centre (3,)`` and ``scale`` (world units per image height)."""

    R: np.ndarray
    centre: np.ndarray
    scale: float

    @classmethod
    def fit(cls, V, azimuth: float = 35.0, elevation: float = 25.0, margin: float = 1.15) -> "View":
        """A 3/4 view (degrees) framing the points ``V (n,3)``."""
        a, e = np.radians(azimuth), np.radians(elevation)
        towards = np.array([np.cos(e) * np.sin(a), -np.cos(e) * np.cos(a), np.sin(e)])   # z up
        right = np.cross([0.0, 0.0, 1.0], towards)
        right /= np.linalg.norm(right)
        up = np.cross(towards, right)
        R = np.stack([right, up, towards])
        V = np.asarray(V, np.float64)
        lo, hi = V.min(0), V.max(0)
        c = (lo + hi) / 2
        P = (V - c) @ R.T
        return cls(R, c, float(margin * 2 * np.abs(P[:, :2]).max() or 1.0))


def render(V, F, view: View, size: int = 256, wire: bool = True,
           color=(170, 190, 220)) -> np.ndarray:
    """``(size, size, 3) uint8`` picture of the mesh seen through ``view``."""
    V = np.asarray(V, np.float64)
    F = np.asarray(F, np.int64)
    P = (V - view.centre) @ view.R.T
    px = np.empty((len(V), 3))
    px[:, 0] = (P[:, 0] / view.scale + 0.5) * size
    px[:, 1] = (0.5 - P[:, 1] / view.scale) * size
    px[:, 2] = P[:, 2]
    n = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]]) if len(F) else np.zeros((0, 3))
    shade = np.abs(n[:, 2]) / np.maximum(np.linalg.norm(n, axis=1), 1e-300)
    img = np.full((size, size, 3), 255, np.uint8)
    if len(F):
        _raster(px, F, 0.25 + 0.75 * shade, np.array(color, np.float64), img, wire)
    return img


@nb.njit(cache=True)
def _raster(px, F, shade, color, img, wire):  # pragma: no cover - numba
    H, W = img.shape[0], img.shape[1]
    zbuf = np.full((H, W), -np.inf)
    for f in range(F.shape[0]):
        a, b, c = F[f, 0], F[f, 1], F[f, 2]
        x0, y0, z0 = px[a, 0], px[a, 1], px[a, 2]
        x1, y1, z1 = px[b, 0], px[b, 1], px[b, 2]
        x2, y2, z2 = px[c, 0], px[c, 1], px[c, 2]
        area = (x1 - x0) * (y2 - y0) - (x2 - x0) * (y1 - y0)
        if abs(area) < 1e-12:
            continue
        # each barycentric over the distance (pixels) to its opposite edge
        e0 = np.hypot(x2 - x1, y2 - y1)
        e1 = np.hypot(x0 - x2, y0 - y2)
        e2 = np.hypot(x1 - x0, y1 - y0)
        xmin = max(int(np.floor(min(x0, x1, x2))), 0)
        xmax = min(int(np.ceil(max(x0, x1, x2))), W - 1)
        ymin = max(int(np.floor(min(y0, y1, y2))), 0)
        ymax = min(int(np.ceil(max(y0, y1, y2))), H - 1)
        for y in range(ymin, ymax + 1):
            for x in range(xmin, xmax + 1):
                qx, qy = x + 0.5, y + 0.5
                w0 = ((x1 - qx) * (y2 - qy) - (x2 - qx) * (y1 - qy)) / area
                w1 = ((x2 - qx) * (y0 - qy) - (x0 - qx) * (y2 - qy)) / area
                w2 = 1.0 - w0 - w1
                if w0 < 0 or w1 < 0 or w2 < 0:
                    continue
                z = w0 * z0 + w1 * z1 + w2 * z2
                if z <= zbuf[y, x]:
                    continue
                zbuf[y, x] = z
                d = min(w0 * abs(area) / max(e0, 1e-12), w1 * abs(area) / max(e1, 1e-12),
                        w2 * abs(area) / max(e2, 1e-12))
                if wire and d < 0.6 and min(e0, e1, e2) >= 4.0:    # no wire on sub-4-pixel triangles
                    img[y, x, 0] = img[y, x, 1] = img[y, x, 2] = 0
                else:
                    for k in range(3):
                        img[y, x, k] = np.uint8(min(255.0, color[k] * shade[f]))


# a 3×5 bitmap font for captions: digits, upper-case letters and a few signs
_GLYPHS = {
    "0": "111101101101111", "1": "010110010010111", "2": "111001111100111", "3": "111001111001111",
    "4": "101101111001001", "5": "111100111001111", "6": "111100111101111", "7": "111001001001001",
    "8": "111101111101111", "9": "111101111001111", "A": "010101111101101", "B": "110101110101110",
    "C": "011100100100011", "D": "110101101101110", "E": "111100110100111", "F": "111100110100100",
    "G": "011100101101011", "H": "101101111101101", "I": "111010010010111", "J": "001001001101010",
    "K": "101101110101101", "L": "100100100100111", "M": "101111111101101", "N": "110101101101101",
    "O": "010101101101010", "P": "110101110100100", "Q": "010101101110011", "R": "110101110101101",
    "S": "011100010001110", "T": "111010010010010", "U": "101101101101111", "V": "101101101101010",
    "W": "101101111111101", "X": "101101010101101", "Y": "101101010010010", "Z": "111001010100111",
    "-": "000000111000000", ".": "000000000000010", "%": "101001010100101", "+": "000010111010000",
    "(": "010100100100010", ")": "010001001001010", ",": "000000000010100", "=": "000111000111000",
    " ": "000000000000000", "_": "000000000000111", ":": "000010000010000", "/": "001001010100100",
}


def caption(img: np.ndarray, text: str, x: int, y: int, scale: int = 2) -> None:
    """Draw ``text`` (upper-cased; unknown characters as blanks) at pixel ``(x, y)``."""
    for i, ch in enumerate(text.upper()):
        g = _GLYPHS.get(ch, _GLYPHS[" "])
        for k, bit in enumerate(g):
            if bit == "1":
                r, c = divmod(k, 3)
                y0, x0 = y + r * scale, x + (4 * i + c) * scale
                img[y0:y0 + scale, x0:x0 + scale] = 0


def sheet(images, captions, columns: int | None = None, strip: int = 30) -> np.ndarray:
    """Tile same-size ``images`` left to right (``columns`` per row), each with its
    caption (list of up to two lines) in a strip above it."""
    h, w, _ = images[0].shape
    cols = columns or len(images)
    rows = -(-len(images) // cols)
    out = np.full((rows * (h + strip), cols * w, 3), 255, np.uint8)
    for i, (im, cap) in enumerate(zip(images, captions)):
        r, c = divmod(i, cols)
        y, x = r * (h + strip), c * w
        out[y + strip:y + strip + h, x:x + w] = im
        for j, line in enumerate(cap if isinstance(cap, (list, tuple)) else [cap]):
            caption(out, str(line)[: (w - 8) // 8], x + 4, y + 3 + 13 * j)
    return out
