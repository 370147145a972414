"""Slow, obviously-correct oracles of the ``"dbscan"`` semantics and of the paper's
weights. Independent of the numba kernel: clustering is done by
``sklearn.cluster.DBSCAN`` itself, one window at a time; the expected table is laid
out by naive_table (plain Python), not by ``ModeTable``."""
from __future__ import annotations

import numpy as np
from sklearn.cluster import DBSCAN

from naive_table import ExpectedTable, expected_table
from naive_weights import paper_weights, reference_weights  # noqa: F401 (test_table)


def is_valid(v, max_disp):
    return bool(np.isfinite(v) and v > 0 and (max_disp is None or v < max_disp))


def window_values(d, y, x, m, n, max_disp):
    """Valid values of the clipped window around (y, x) in row-major order, and the
    centre's position among them."""
    H, W = d.shape
    vals, ci = [], None
    for yy in range(max(0, y - m // 2), min(H, y + m // 2 + 1)):
        for xx in range(max(0, x - n // 2), min(W, x + n // 2 + 1)):
            if is_valid(d[yy, xx], max_disp):
                if (yy, xx) == (y, x):
                    ci = len(vals)
                vals.append(np.float32(d[yy, xx]))
    return np.array(vals, np.float32), ci


def pixel_modes(vals, ci, eps, min_pts):
    """Modes (mu list, count list) of one window: sklearn labels, mode 1 = the
    centre's cluster at the centre's value, then ascending mean."""
    labels = DBSCAN(eps=eps, min_samples=min_pts).fit(vals.reshape(-1, 1)).labels_
    own = labels[ci]
    mus = [np.float32(vals[ci])]
    counts = [int(np.sum(labels == own)) if own >= 0 else 1]
    others = []
    for lab in sorted(set(labels.tolist()) - {-1, int(own)}):
        members = vals[labels == lab].astype(np.float64)
        others.append((members.mean(), len(members)))
    for mean, size in sorted(others):
        mus.append(np.float32(mean))
        counts.append(size)
    return mus, counts


def oracle_pixels(d, window=(1, 9), eps=3.0, min_pts=1, max_disp=192.0, pixels=None):
    """{(y, x): (mu, count)} of the kept pixels (K >= 2) among ``pixels`` (default all)."""
    d = np.asarray(d, np.float32)
    m, n = window
    H, W = d.shape
    if pixels is None:
        pixels = [(y, x) for y in range(H) for x in range(W)]
    out = {}
    for y, x in pixels:
        if not is_valid(d[y, x], max_disp):
            continue
        vals, ci = window_values(d, y, x, m, n, max_disp)
        mus, counts = pixel_modes(vals, ci, eps, min_pts)
        if len(mus) >= 2:
            out[(y, x)] = (mus, counts)
    return out


def oracle_table(d, window=(1, 9), eps=3.0, min_pts=1, max_disp=192.0) -> ExpectedTable:
    """The expected table (plain arrays; compare field by field with the kernel's)."""
    d = np.asarray(d, np.float32)
    H, W = d.shape
    valid = np.array([[is_valid(d[y, x], max_disp) for x in range(W)] for y in range(H)],
                     dtype=bool).reshape(H, W)
    return expected_table(valid, oracle_pixels(d, window, eps, min_pts, max_disp))
