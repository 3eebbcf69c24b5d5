"""A dependency-free PNG line plot (loss curves), written with numpy + zlib.

Data form: ``values (n,) float`` in; an RGB PNG file out (log-scaled y when all
values are positive, a grey frame, the curve in blue, a running mean in orange).
"""

from __future__ import annotations

import numpy as np

from ..evaluation.render import write_png as _png


def _line(img, x0, y0, x1, y1, color):
    n = int(max(abs(x1 - x0), abs(y1 - y0))) + 1
    xs = np.linspace(x0, x1, n).round().astype(int)
    ys = np.linspace(y0, y1, n).round().astype(int)
    ok = (xs >= 0) & (xs < img.shape[1]) & (ys >= 0) & (ys < img.shape[0])
    img[ys[ok], xs[ok]] = color


def loss_curve(values, path: str, width: int = 640, height: int = 240, smooth: int = 25) -> None:
    """Write the curve of ``values`` to ``path`` (PNG, ``width × height``)."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    img = np.full((height, width, 3), 255, np.uint8)
    m = 10
    img[m, m:width - m] = img[height - m, m:width - m] = 160
    img[m:height - m, m] = img[m:height - m, width - m] = 160
    if len(v) >= 2:
        y = np.log10(v) if (v > 0).all() else v
        lo, hi = float(y.min()), float(y.max())
        span = hi - lo or 1.0
        xs = m + (np.arange(len(y)) / (len(y) - 1)) * (width - 2 * m)

        def to_px(yy):
            return height - m - (yy - lo) / span * (height - 2 * m)

        for series, color in ((y, (40, 90, 200)),
                              (np.convolve(y, np.ones(smooth) / smooth, mode="valid")
                               if len(y) > smooth else None, (230, 120, 20))):
            if series is None:
                continue
            off = (len(y) - len(series)) // 2          # centre the running mean
            xx = xs[off:off + len(series)]
            py = to_px(series)
            for a in range(len(series) - 1):
                _line(img, xx[a], py[a], xx[a + 1], py[a + 1], color)
    _png(path, img)
