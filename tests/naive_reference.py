"""Slow, obviously-correct oracle of the ``"reference"`` semantics.

It follows docs/algorithm.md ("reference") literally, one pixel at a time, with
``np.pad(mode="reflect")`` for the borders, float32 numpy scalars for every
comparison, and exact fractions for the weights that decide whether a pixel is
kept. It imports nothing from gtcompile (the expected table is laid out by
naive_table).
"""
from __future__ import annotations

from fractions import Fraction

import numpy as np

from naive_table import ExpectedTable, expected_table

F32 = np.float32


def _valid(disparity, max_disp):
    d = np.asarray(disparity, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if max_disp is not None:
            ok &= d < max_disp
    return ok


def _grow(values, free, seed, eps, cap):
    """Members (bool mask over ``values``) of the cluster seeded at ``seed``.

    ``free`` marks the values not clustered yet; clustered and invalid values are
    0 in the reference code, and 0 never passes a lower bound, so they never join.
    """
    live = np.where(free, values, F32(0))
    members = (live > max(F32(seed - eps), F32(1e-6))) & (live < min(F32(seed + eps), cap))
    while True:
        if members.any():
            lo = live[members].min()
            hi = live[members].max()
            new = (live > max(F32(lo - eps), F32(0))) & (live < min(F32(hi + eps), cap))
        else:
            new = np.zeros_like(members)
        if new.sum() == members.sum():
            return members
        members = new


def reference_pixel(window_values, centre, *, eps, min_pts, max_disp, alpha=Fraction(4, 5)):
    """All clusters of one window, in seed order: list of (mean, size, members).

    ``window_values`` is the window in row-major order with invalid values 0.
    Returns ``(clusters, weights)``; ``clusters[0]`` is mode 1 (mean = centre) and
    ``weights`` the exact weights (Fractions) of every cluster, empty ones included.
    """
    values = np.asarray(window_values, dtype=np.float32).reshape(-1)
    eps = F32(eps)
    cap = F32(np.inf if max_disp is None else float(max_disp) - 1.0)
    free = np.ones(values.shape, bool)
    clusters = []
    for it in range(values.size):  # the reference code loops m*n times
        if it == 0:
            seed = F32(centre)
        else:
            seed = np.where(free, values, F32(0)).max()
            if seed <= 0:
                break  # nothing left to cluster: every remaining iteration is empty
        members = _grow(values, free, seed, eps, cap)
        free &= ~members
        size = int(members.sum())
        mean = float(np.sum(values[members].astype(np.float64))) / size if size else 0.0
        clusters.append((F32(centre) if it == 0 else F32(mean), size, members))
    sizes = [c if c >= min_pts else 0 for _, c, _ in clusters]
    total = sum(sizes)
    share = (1 - alpha) / max(total - 1, 1)
    weights = [share * c for c in sizes]
    weights[0] += alpha - share
    s = sum(weights)
    if s > 1:
        weights = [w / s for w in weights]
    clusters = [(mu, c, mem) for (mu, _, mem), c in zip(clusters, sizes)]
    return clusters, weights


def reference_oracle(disparity, *, window=(1, 9), eps=3.0, min_pts=1, max_disp=192.0):
    """``{(y, x): (mu_list, count_list)}`` of the kept pixels of one map.

    A pixel is kept when its target is not exactly the uni-modal Laplacian at its
    own disparity with weight 1, decided from the exact weights with ``alpha = 4/5``.
    """
    m, n = window
    d = np.asarray(disparity, dtype=np.float32)
    valid = _valid(d, max_disp)
    zeroed = np.where(valid, d, F32(0)).astype(np.float32)
    padded = np.pad(zeroed, ((m // 2, m // 2), (n // 2, n // 2)), mode="reflect")
    out = {}
    H, W = d.shape
    for y in range(H):
        for x in range(W):
            if not valid[y, x]:
                continue
            win = padded[y:y + m, x:x + n].reshape(-1)
            clusters, weights = reference_pixel(win, zeroed[y, x], eps=eps,
                                                min_pts=min_pts, max_disp=max_disp)
            # modes: mode 1 always; any other cluster with a non-zero weight
            others = [(mu, c) for (mu, c, _), w in zip(clusters[1:], weights[1:]) if w != 0]
            others.sort(key=lambda t: t[0])
            if not others and weights[0] == 1:
                continue  # plain uni-modal Laplacian at its own disparity
            mus = [float(clusters[0][0])] + [float(mu) for mu, _ in others]
            cnts = [clusters[0][1]] + [c for _, c in others]
            out[(y, x)] = (mus, cnts)
    return out


def reference_table(disparity, *, window=(1, 9), eps=3.0, min_pts=1,
                    max_disp=192.0) -> ExpectedTable:
    """The oracle's result as plain arrays (compare field by field with a table)."""
    d = np.asarray(disparity, dtype=np.float32)
    pix = reference_oracle(d, window=window, eps=eps, min_pts=min_pts, max_disp=max_disp)
    return expected_table(_valid(d, max_disp), pix)
