"""Slow, obviously-correct loop versions of the training-side definitions.

Each works on plain Python floats / 1-D numpy vectors, one pixel at a time, and follows
the written definition step by step (docs/training.md), so the vectorised code in
``gtcompile.torch`` and ``gtcompile.targets`` can be checked against it. The
estimators' oracles are in naive_estimators.py.
"""
from __future__ import annotations

import math

import numpy as np

from naive_weights import weights as mode_weights


# ------------------------------------------------------------------- targets
def laplacian(mu: float, D: int, b: float) -> list[float]:
    """``exp(-|d - mu| / b) / sum_d' exp(-|d' - mu| / b)`` for d = 0..D-1."""
    num = [math.exp(-abs(d - mu) / b) for d in range(D)]
    z = sum(num)
    return [v / z for v in num]


def pixel_modes(table, y: int, x: int, gt: float, alpha: float):
    """``[(mu, w), ...]`` of one valid pixel: the table's modes with their weights, or
    the single mode ``(gt, 1)`` when the table does not keep the pixel. Only the
    table's data arrays are read (index, offsets, mu, count, its semantics)."""
    if table is None:
        return [(gt, 1.0)]
    W = table.shape[1]
    flat = y * W + x
    hits = np.nonzero(table.index == flat)[0]
    if hits.size == 0:
        return [(gt, 1.0)]
    i = int(hits[0])
    a, b = int(table.offsets[i]), int(table.offsets[i + 1])
    # the weights from the counts by the equations (naive_weights), not table.weights;
    # rounded to float32, the documented dtype of ModeTable.weights that targets use
    w = mode_weights([int(c) for c in table.count[a:b]], table.params.semantics, alpha)
    return [(float(table.mu[j]), float(np.float32(w[j - a]))) for j in range(a, b)]


def target(gt: np.ndarray, tables, D: int, alpha: float, b: float, mask=None) -> np.ndarray:
    """Dense target (B, D, H, W) by loops over pixels, modes and candidates."""
    B, H, W = gt.shape
    out = np.zeros((B, D, H, W))
    for bi in range(B):
        table = None if tables is None else tables[bi]
        for y in range(H):
            for x in range(W):
                g = float(gt[bi, y, x])
                if not (math.isfinite(g) and 0 < g < D):
                    continue
                if mask is not None and not mask[bi, y, x]:
                    continue
                for mu, w in pixel_modes(table, y, x, g, alpha):
                    lap = laplacian(mu, D, b)
                    for d in range(D):
                        out[bi, d, y, x] += w * lap[d]
    return out


def cross_entropy(target_bdhw: np.ndarray, logp_bdhw: np.ndarray) -> np.ndarray:
    """Per-pixel ``-sum_d target(d) * logp(d)`` by loops, (B, H, W)."""
    B, D, H, W = target_bdhw.shape
    out = np.zeros((B, H, W))
    for bi in range(B):
        for y in range(H):
            for x in range(W):
                out[bi, y, x] = -sum(target_bdhw[bi, d, y, x] * logp_bdhw[bi, d, y, x]
                                     for d in range(D))
    return out


def log_softmax(v) -> list[float]:
    m = max(v)
    z = math.log(sum(math.exp(a - m) for a in v)) + m
    return [a - z for a in v]


# ------------------------------------------------------------------- metrics
def count_modes(p, min_peak: float) -> int:
    """Local maxima (plateaus counted once) with peak >= min_peak."""
    D = len(p)
    n = 0
    d = 0
    while d < D:
        e = d
        while e + 1 < D and p[e + 1] == p[d]:
            e += 1            # [d, e] is a run of equal values
        left_ok = d == 0 or p[d - 1] < p[d]
        right_ok = e == D - 1 or p[e + 1] < p[e]
        if left_ok and right_ok and p[d] >= min_peak:
            n += 1
        d = e + 1
    return n


def errors(pred, gt, max_disp, mask=None):
    """(|pred - gt|, gt) pairs of the valid pixels."""
    out = []
    for i in range(len(gt)):
        g = float(gt[i])
        if not (math.isfinite(g) and g > 0 and (max_disp is None or g < max_disp)):
            continue
        if mask is not None and not mask[i]:
            continue
        out.append((abs(float(pred[i]) - g), g))
    return out
