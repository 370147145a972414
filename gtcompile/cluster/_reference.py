"""Numba kernels of the ``"reference"`` semantics (the authors' public training code).

The rules reproduced here are written out in ``docs/algorithm.md``; in short, per
valid centre of an ``m x n`` window read with numpy ``"reflect"`` padding (the edge
is not repeated), with invalid values set to 0 and every comparison made in
float32:

1. mode 1 is seeded at the centre value ``s``: its members start as the values
   ``v`` with ``max(s - eps, 1e-6) < v < min(s + eps, cap)``, ``cap = max_disp - 1``;
2. a cluster grows to the values ``v`` with ``max(lo - eps, 0) < v < min(hi + eps,
   cap)`` (``lo``/``hi`` = min/max of its members) until its size stops changing;
3. each later cluster is seeded at the largest value not yet clustered, at most
   ``m * n`` clusters in all; a seed that captures nothing ends the window (every
   later seed would be the same value and capture nothing too);
4. cluster sizes below ``min_pts`` become 0; a zero-size cluster is not a mode,
   except mode 1 (its mean is always the centre value, its count may be 0);
5. other modes are sorted by ascending mean (float64 sum of the float32 members
   divided by the size, rounded to float32).

A pixel is *kept* unless its only mode is mode 1 with a count >= 2: with ``M =
sum_k c_k`` the weight rule gives ``w_1 = (1-a) c_1/max(M-1, 1) + a - (1-a)/max(M-1,
1)``, which is exactly 1 for ``K = 1, c_1 = M >= 2`` and ``a < 1`` otherwise
(``a`` for ``c_1 = 1``, ``2a - 1`` for ``c_1 = 0``).

Three layers (stumpy style):

* ``_cluster_window`` — serial worker: cluster one gathered window, write its
  modes and return K (0 when the pixel is plain);
* ``_row`` — one image row: gathers each valid pixel's window, recognises a window
  whose values all lie inside the centre's starting and growth intervals from its
  min/max without calling the worker (the proof is in ``_row``), and writes K of
  every pixel plus the kept pixels' modes to the row's own buffer slots;
* ``_block_rows`` — driver over a range of rows of a block; several threads run
  disjoint ranges (plain threads, :func:`gtcompile.cluster._dbscan.run_threads`).
  Every row writes only its own slots, so any thread count gives bit-identical
  output;
* ``reference_modes`` — Python wrapper: checks, reflect index maps, blocks of
  rows sized so the buffers stay small, compaction into the flat layout.

No fastmath: the strict float32 comparisons and the mean's division must round
exactly as written.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from gtcompile.cluster import _dbscan

__all__ = ["reference_modes", "reflect_index"]

#: Largest window (``m * n``) whose cluster sizes fit the table's uint16 counts.
MAX_WINDOW_SIZE = int(np.iinfo(np.uint16).max)
# Mode slots (float32 + uint16 each) of the per-block row buffers: ~24 MiB.
_BLOCK_SLOTS = 1 << 22


def reflect_index(length: int, pad: int) -> np.ndarray:
    """Source index of every position of a numpy ``"reflect"``-padded axis.

    Parameters
    ----------
    length : int
        Size ``L >= 1`` of the axis.
    pad : int
        Padding added on each side (may exceed ``L``: numpy reflects repeatedly).

    Returns
    -------
    int64 array ``(L + 2 * pad,)``
        ``np.pad(a, pad, mode="reflect") == a[reflect_index(len(a), pad)]``.
    """
    pos = np.arange(-pad, length + pad, dtype=np.int64)
    if length == 1:
        return np.zeros_like(pos)
    period = 2 * (length - 1)
    j = np.mod(pos, period)
    return np.where(j >= length, period - j, j)


@njit(cache=True, nogil=True, error_model="numpy")
def _cluster_window(vals, N, centre, eps, cap, min_pts, label, inside, csize, csum,
                    out_mu, out_cnt, at):
    """Cluster one window's values ``vals[:N]`` with the reference rules;
    ``centre`` is the centre value, all in float32.

    ``vals`` may hold the invalid values (0) or leave them out: they change nothing.
    The reference code loops ``m * n`` times; ``N`` iterations suffice here, as at
    most ``N - 1`` later clusters can be non-empty (with an empty mode 1 the
    centre's value cannot form a cluster of its own either: its own start interval
    excludes it). Scratch arrays hold ``N`` entries each. Writes the modes (mode 1 first, then
    ascending mean) to ``out_mu``/``out_cnt`` from ``at`` on and returns K, or 0
    when the pixel is plain (only mode 1, with a count >= 2; what was written is
    then to be ignored).
    """
    zero = np.float32(0.0)
    tiny = np.float32(1e-6)
    for j in range(N):
        label[j] = -1
    ncl = 0
    nxt = zero  # largest value not clustered yet, once a cluster is final
    for it in range(N):
        if it == 0:
            seed = centre
        else:
            seed = nxt
            if not seed > zero:
                break  # only invalid values (0) are left: every later cluster is empty
        # starting members
        lo_b = max(seed - eps, tiny)
        hi_b = min(seed + eps, cap)
        cnt = 0
        lo = zero
        hi = zero
        s = 0.0
        for j in range(N):
            v = vals[j]
            if label[j] < 0 and v > lo_b and v < hi_b:
                label[j] = it
                if cnt == 0 or v < lo:
                    lo = v
                if cnt == 0 or v > hi:
                    hi = v
                cnt += 1
                s += np.float64(v)
        if cnt == 0 and it > 0:
            break  # nothing changed, so every later seed is this one again
        # Grow until the size stops changing. A growing cluster gains a value per
        # step, so N + 1 steps always suffice; the bound only guards eps below the
        # float32 spacing of the values, where the interval may drop members.
        final = cnt == 0
        for _ in range(N + 1):
            if final:
                break
            lo_b = max(lo - eps, zero)
            hi_b = min(hi + eps, cap)
            new = 0
            nxt = zero
            for j in range(N):
                v = vals[j]
                lab = label[j]
                ins = (lab < 0 or lab == it) and v > lo_b and v < hi_b
                inside[j] = ins
                if ins:
                    new += 1
                if lab < 0 and v > nxt:
                    nxt = v  # the next seed, should this be the last step
            if new == cnt:
                final = True
                break
            cnt = 0
            s = 0.0
            for j in range(N):
                if inside[j]:
                    v = vals[j]
                    label[j] = it
                    if cnt == 0 or v < lo:
                        lo = v
                    if cnt == 0 or v > hi:
                        hi = v
                    cnt += 1
                    s += np.float64(v)
                elif label[j] == it:
                    label[j] = -1
        if cnt == 0 or not final:
            # mode 1 caught nothing, or the step bound was hit: find the next seed
            nxt = zero
            for j in range(N):
                if label[j] < 0 and vals[j] > nxt:
                    nxt = vals[j]
        csize[ncl] = cnt
        csum[ncl] = s
        ncl += 1
    # sizes below min_pts count as 0; zero-size clusters other than mode 1 are dropped
    c1 = csize[0] if csize[0] >= min_pts else 0
    out_mu[at] = centre
    out_cnt[at] = c1
    K = 1
    for c in range(1, ncl):
        size = csize[c]
        if size < min_pts or size == 0:
            continue
        mu = np.float32(csum[c] / size)
        # insertion into modes 2..K, ascending mean (ties keep seed order)
        p = K
        while p > 1 and out_mu[at + p - 1] > mu:
            out_mu[at + p] = out_mu[at + p - 1]
            out_cnt[at + p] = out_cnt[at + p - 1]
            p -= 1
        out_mu[at + p] = mu
        out_cnt[at + p] = size
        K += 1
    if K == 1 and c1 >= 2:
        return 0
    return K


@njit(cache=True, nogil=True, error_model="numpy")
def _row(zeroed, valid, rmap, cmap, y, m, n, eps, cap, min_pts, kk_row, mu_row, cnt_row):
    """One image row: K of every pixel to ``kk_row`` (0 = plain or invalid) and the
    modes of its kept pixels, in column order, to ``mu_row``/``cnt_row`` (``W * m *
    n`` slots). Returns the number of mode entries written."""
    N = m * n
    vals = np.empty(N, np.float32)
    label = np.empty(N, np.int64)
    inside = np.empty(N, np.bool_)
    csize = np.empty(N, np.int64)
    csum = np.empty(N, np.float64)
    zero = np.float32(0.0)
    tiny = np.float32(1e-6)
    at = 0
    for x in range(zeroed.shape[1]):
        if not valid[y, x]:
            kk_row[x] = 0
            continue
        # gather the window's valid values in row-major order (padded row y + i is
        # image row rmap[y + i], padded column x + k is image column cmap[x + k]).
        # Invalid values (0) are left out: they never join a cluster, and a seed is
        # the largest unclustered value, which is 0 only once no valid value is left.
        centre = zeroed[y, x]
        wmin = centre
        wmax = centre
        nz = 0
        for i in range(m):
            r = rmap[y + i]
            for k in range(n):
                v = zeroed[r, cmap[x + k]]
                if v > zero:
                    vals[nz] = v
                    nz += 1
                    if v < wmin:
                        wmin = v
                    if v > wmax:
                        wmax = v
        # Cheap path, identical to _cluster_window. If every valid value lies inside
        # the centre's starting interval, mode 1 starts with all nz of them, lo =
        # wmin and hi = wmax. They
        # also lie inside its growth interval: wmax < cap is given, and the start
        # test fl(c - eps) < wmin <= c implies fl(wmin - eps) < wmin (rounding is
        # monotone: fl(wmin - eps) = wmin would need wmin - eps, hence c - eps, at or
        # above the midpoint between wmin and its predecessor, and so fl(c - eps) >=
        # wmin); likewise fl(c + eps) > wmax >= c gives fl(wmax + eps) > wmax. So
        # the size stays nz and no valid value is left: the next seed is 0 and the
        # window ends with K = 1, c_1 = nz, a plain pixel when nz >= max(2, min_pts).
        K = -1
        if nz >= 2 and nz >= min_pts:
            if wmin > max(centre - eps, tiny) and wmax < min(centre + eps, cap):
                K = 0
        if K < 0:
            K = _cluster_window(vals, nz, centre, eps, cap, min_pts, label, inside,
                                csize, csum, mu_row, cnt_row, at)
        kk_row[x] = K
        at += K
    return at


@njit(cache=True, nogil=True, error_model="numpy")
def _block_rows(zeroed, valid, rmap, cmap, y0, m, n, eps, cap, min_pts, kk, buf_mu,
                buf_cnt, row_tot, r0, r1):
    """Rows ``y0 + r0 .. y0 + r1`` of a block (every row writes only its own slots, so
    threads may run disjoint ranges of one block at once)."""
    for r in range(r0, r1):
        y = y0 + r
        row_tot[r] = _row(zeroed, valid, rmap, cmap, y, m, n, eps, cap, min_pts, kk[y],
                          buf_mu[r], buf_cnt[r])


def reference_modes(zeroed, valid, m, n, eps, min_pts, max_disp, threads=1):
    """Mode table (flat layout) of one map under the ``"reference"`` semantics.

    Parameters
    ----------
    zeroed : float32 array (H, W)
        Disparity in pixels with every invalid pixel set to 0.
    valid : bool array (H, W)
        Valid ground truth (finite, ``> 0``, ``< max_disp``); only valid centres
        produce modes.
    m, n : int
        Odd window height and width; ``m * n <= 65535`` (counts are uint16). Maps
        smaller than half the window are reflected repeatedly, as ``np.pad`` does.
    eps : float
        Distance threshold in pixels (strict; compared in float32).
    min_pts : int
        Cluster sizes below it count as 0.
    max_disp : float
        Upper bound of valid disparity (``np.inf`` for none); values ``>= max_disp -
        1`` never join a cluster.
    threads : int
        Threads to run each block of rows on (1: the calling thread only; more: plain
        threads calling the same nogil kernel, never numba's thread pool). Any
        count gives bit-identical output.

    Returns
    -------
    index : int64 (P,)
        Flat pixel index ``y * W + x`` of the kept pixels, ascending.
    offsets : int64 (P+1,)
    mu : float32 (M,)
        Mode means in pixels; mode 1 of each pixel is its own disparity.
    count : uint16 (M,)
        Cluster sizes after the ``min_pts`` rule (mode 1 may be 0).
    """
    zeroed = np.ascontiguousarray(zeroed, dtype=np.float32)
    valid = np.ascontiguousarray(valid, dtype=bool)
    if zeroed.ndim != 2:
        raise ValueError(f"zeroed must be 2-D (H, W), got shape {zeroed.shape}")
    if valid.shape != zeroed.shape:
        raise ValueError(f"valid must have the disparity's shape {zeroed.shape}, "
                         f"got {valid.shape}")
    m, n = int(m), int(n)
    if m < 1 or n < 1 or m % 2 == 0 or n % 2 == 0:
        raise ValueError(f"window sizes must be odd and positive, got {m}x{n}")
    if m * n > MAX_WINDOW_SIZE:
        raise ValueError(f"window {m}x{n} holds {m * n} values; the reference semantics "
                         f"stores cluster sizes as uint16, so m * n must be <= "
                         f"{MAX_WINDOW_SIZE}")
    eps = float(eps)
    if not np.isfinite(eps) or eps < 0:
        raise ValueError(f"eps must be a finite number >= 0, got {eps!r}")
    min_pts = int(min_pts)
    if min_pts < 1:
        raise ValueError(f"min_pts must be >= 1, got {min_pts!r}")
    max_disp = float(max_disp)
    if not max_disp > 0:
        raise ValueError(f"max_disp must be > 0 (np.inf for no bound), got {max_disp!r}")
    H, W = zeroed.shape
    if H == 0 or W == 0:
        return (np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.float32),
                np.zeros(0, np.uint16))
    rmap = reflect_index(H, m // 2)
    cmap = reflect_index(W, n // 2)
    eps32 = np.float32(eps)
    cap = np.float32(max_disp - 1.0)  # as the reference code's clamp(max=maxdisp-1)
    kk = np.empty((H, W), np.int32)
    S = max(1, min(int(threads), H * W // _dbscan.MIN_PIXELS_PER_THREAD))
    slots = W * m * n  # a row's worst case: every pixel kept with m * n modes
    rows_per_block = max(1, min(H, _BLOCK_SLOTS // slots))
    buf_mu = np.empty((rows_per_block, slots), np.float32)
    buf_cnt = np.empty((rows_per_block, slots), np.uint16)
    mus, cnts = [], []
    for y0 in range(0, H, rows_per_block):
        nr = min(rows_per_block, H - y0)
        row_tot = np.zeros(nr, np.int64)
        step = -(-nr // S)
        _dbscan.run_threads(-(-nr // step), _block_rows,
                    lambda t: (zeroed, valid, rmap, cmap, y0, m, n, eps32, cap, min_pts, kk,
                               buf_mu, buf_cnt, row_tot, t * step, min(nr, (t + 1) * step)))
        used = np.arange(slots)[None, :] < row_tot[:, None]  # row-major = row order
        mus.append(buf_mu[:nr][used])
        cnts.append(buf_cnt[:nr][used])
    mu = np.concatenate(mus)
    count = np.concatenate(cnts)
    flat_k = kk.reshape(-1)
    index = np.flatnonzero(flat_k).astype(np.int64)
    offsets = np.zeros(index.shape[0] + 1, np.int64)
    np.cumsum(flat_k[index], out=offsets[1:])
    return index, offsets, mu, count
