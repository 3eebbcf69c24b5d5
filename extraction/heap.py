"""The binary min-heap the watershed and the QEM share (numba).

Data form: three parallel arrays — costs ``hc (cap,) float64`` and two int64 payloads
``ha``, ``hb`` — and a ``size``; each call returns the (possibly grown) arrays and the
new size. Ties keep the heap's own order (a parent is never moved below an equal cost),
so a run is reproducible to the last collapse. Sifting moves a hole (one write per
level instead of a swap).

    >>> hc, ha, hb = new(2)
    >>> size = 0
    >>> for c, a in ((3.0, 30), (1.0, 10), (2.0, 20)):
    ...     hc, ha, hb, size = push(hc, ha, hb, size, c, a, 0)
    >>> [pop(hc, ha, hb, s)[1] for s in (3, 2, 1)]
    [10, 20, 30]
"""

from __future__ import annotations

import numba as nb
import numpy as np


def new(capacity: int = 1024):
    """Empty heap arrays of ``capacity`` (they grow as needed)."""
    return np.empty(capacity, np.float64), np.empty(capacity, np.int64), np.empty(capacity, np.int64)


@nb.njit(cache=True)
def push(hc, ha, hb, size, c, a, b):  # pragma: no cover - numba
    """Add ``c`` with payload ``(a, b)``; returns ``hc, ha, hb, size``."""
    if size == hc.shape[0]:
        hc2 = np.empty(2 * size, np.float64); hc2[:size] = hc; hc = hc2
        ha2 = np.empty(2 * size, np.int64); ha2[:size] = ha; ha = ha2
        hb2 = np.empty(2 * size, np.int64); hb2[:size] = hb; hb = hb2
    i = size
    while i > 0:
        p = (i - 1) >> 1
        if hc[p] <= c:
            break
        hc[i] = hc[p]; ha[i] = ha[p]; hb[i] = hb[p]
        i = p
    hc[i] = c; ha[i] = a; hb[i] = b
    return hc, ha, hb, size + 1


@nb.njit(cache=True)
def pop(hc, ha, hb, size):  # pragma: no cover - numba
    """Remove the least cost; returns ``c, a, b, size``."""
    c, a, b = hc[0], ha[0], hb[0]
    size -= 1
    lc, la, lb = hc[size], ha[size], hb[size]
    i = 0
    while True:
        l = 2 * i + 1
        if l >= size:
            break
        m = l
        if l + 1 < size and hc[l + 1] < hc[l]:
            m = l + 1
        if lc <= hc[m]:
            break
        hc[i] = hc[m]; ha[i] = ha[m]; hb[i] = hb[m]
        i = m
    if size > 0:
        hc[i] = lc; ha[i] = la; hb[i] = lb
    return c, a, b, size
