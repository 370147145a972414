"""Numba kernels of the ``"dbscan"`` semantics (the paper's definition).

Three layers (stumpy style):

* ``_cluster_window`` — serial worker: cluster one window's valid values exactly as
  ``sklearn.cluster.DBSCAN(eps, min_samples=min_pts)`` labels them in row-major
  window order, and write the centre's modes.
* ``_rows_1d`` / ``_rows_steps`` / ``_rows_general`` — drivers over a block of
  rows, one per row kind (a build compiles only the one its parameters use). Each
  call is one thread's share: it takes chunks of rows from an atomic counter, with
  its own scratch, and each chunk appends its rows' results to its own region of
  the block buffers; ``_compact`` copies them into the flat arrays. Several threads
  are plain Python threads calling the same nogil driver (:func:`run_threads`), not
  ``parallel=True`` kernels: one compiled kernel serves 1 and N threads, there is no
  numba thread pool to start (or to break in a forked DataLoader worker), and a
  first run compiles a third of the code it used to.
* ``dbscan_modes`` — Python wrapper: blocks rows so the buffers stay small,
  concatenates the blocks into the ModeTable flat layout.

Fast path: a window whose valid values span at most ``eps`` (``max - min <= eps``)
is a single cluster whatever ``min_pts`` is (every value is within ``eps`` of every
other, so either all are core points of one cluster, or all are noise and the
centre forms mode 1 alone with ``N = 1``): its target is the plain uni-modal
Laplacian and nothing is written. The window min/max come from per-column
reductions over the window rows followed by a sliding reduction along the row, so
only the ~10% of windows that straddle a depth edge pay for sorting.

``min_pts = 1`` (the paper's setting) needs no sorting at all: a window is one
cluster when its values are connected by steps <= eps (the *step test*), and
otherwise its clusters are the interval merge of its *segments* (runs of values
with steps <= eps). 1-row windows do it in one pass per row: clean the row into a
per-thread buffer, flag its steps (vectorised), merge the centres whose window
holds a bad step into *edge spans*, and read each span window's segments from
per-run prefix/suffix tables (``_span_modes``). Cluster sums then add segment
sums, not the sorted values one by one; both are exact in float64 unless a cluster
mixes values below ~2e-6 with larger ones (then the float32 mean may differ from
sklearn's by an ulp, within the tests' ``rtol=2e-7``).

Distances are compared in float64 (``float64(a) - float64(b) <= eps``), which is
exact for float32 inputs: the same decision sklearn's float64 neighbour search
makes.
"""
from __future__ import annotations

import threading

import numpy as np
import numba
from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from gtcompile.table import TableTally

__all__ = ["dbscan_modes", "dbscan_rows"]

# Largest number of buffer slots (kept-pixel modes) one block of rows may use.
_BLOCK_SLOTS = 1 << 23
# Mode slots per pixel a row gets before it must retry with room for all (see
# dbscan_modes); tests lower it to exercise the retry.
_ROW_MODES = 4
# Rows per chunk of the row pass: threads take chunks from a shared counter.
_CHUNK_ROWS = 8
_pool = threading.local()


@intrinsic
def _fetch_add(typingctx, arr, i, v):
    """Atomically add ``v`` to ``arr[i]`` (int64) and return the old value."""
    if not (isinstance(arr, types.Array) and arr.dtype == types.int64):
        return None
    sig = types.int64(arr, types.intp, types.int64)

    def codegen(context, builder, signature, args):
        aryty = signature.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        ptr = cgutils.get_item_pointer(context, builder, aryty, ary, [args[1]])
        return builder.atomic_rmw("add", ptr, args[2], "seq_cst")

    return sig, codegen


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy", inline="always")
def _insertion_argsort(vals, order, n):
    """Set ``order[:n]`` to the indices 0..n-1 sorted by ``vals`` (stable: ties keep
    their original order)."""
    for i in range(n):
        order[i] = i
    for i in range(1, n):
        j = i
        oi = order[i]
        v = vals[oi]
        while j > 0 and vals[order[j - 1]] > v:
            order[j] = order[j - 1]
            j -= 1
        order[j] = oi


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _cluster_window(vals, nv, ci, eps, min_pts, order, comp, core, cfirst, csize,
                    csum, out_mu, out_cnt, out_at):
    """Cluster ``vals[:nv]`` (row-major window order, centre at ``ci``).

    Writes the modes (mode 1 first, then ascending mean) to ``out_mu/out_cnt`` from
    ``out_at`` and returns K. Scratch arrays are sized >= nv.
    """
    _insertion_argsort(vals, order, nv)
    # comp[s] = component id of sorted position s (-1 noise); components are
    # numbered in ascending value order
    ncomp = 0
    if min_pts <= 1:
        for s in range(nv):
            if s > 0 and np.float64(vals[order[s]]) - np.float64(vals[order[s - 1]]) > eps:
                ncomp += 1
            comp[s] = ncomp
        ncomp += 1
        for k in range(ncomp):
            csize[k] = 0
            csum[k] = 0.0
        for s in range(nv):
            k = comp[s]
            csize[k] += 1
            csum[k] += np.float64(vals[order[s]])
    else:
        # neighbour counts with two pointers over the sorted values (eps inclusive)
        lo = 0
        hi = 0
        for s in range(nv):
            v = np.float64(vals[order[s]])
            while v - np.float64(vals[order[lo]]) > eps:
                lo += 1
            if hi < s:
                hi = s
            while hi + 1 < nv and np.float64(vals[order[hi + 1]]) - v <= eps:
                hi += 1
            core[s] = (hi - lo + 1) >= min_pts
        # components of core points: consecutive cores with gap <= eps
        last_core = -1
        for s in range(nv):
            comp[s] = -1
            if core[s]:
                if last_core < 0 or (np.float64(vals[order[s]])
                                     - np.float64(vals[order[last_core]]) > eps):
                    cfirst[ncomp] = nv  # earliest core window position
                    ncomp += 1
                comp[s] = ncomp - 1
                if order[s] < cfirst[ncomp - 1]:
                    cfirst[ncomp - 1] = order[s]
                last_core = s
        # border points: the reachable component whose earliest core comes first
        prev = -1
        for s in range(nv):
            if core[s]:
                prev = s
                continue
            v = np.float64(vals[order[s]])
            best = -1
            if prev >= 0 and v - np.float64(vals[order[prev]]) <= eps:
                best = comp[prev]
            t = s + 1
            while t < nv and not core[t]:
                t += 1
            if t < nv and np.float64(vals[order[t]]) - v <= eps:
                kr = comp[t]
                if best < 0 or cfirst[kr] < cfirst[best]:
                    best = kr
            comp[s] = best
        for k in range(ncomp):
            csize[k] = 0
            csum[k] = 0.0
        for s in range(nv):
            k = comp[s]
            if k >= 0:
                csize[k] += 1
                csum[k] += np.float64(vals[order[s]])
    # the centre's component
    ccomp = -1
    for s in range(nv):
        if order[s] == ci:
            ccomp = comp[s]
            break
    K = 1
    out_mu[out_at] = vals[ci]
    out_cnt[out_at] = csize[ccomp] if ccomp >= 0 else 1
    for k in range(ncomp):
        if k == ccomp or csize[k] == 0:
            continue
        out_mu[out_at + K] = np.float32(csum[k] / csize[k])
        out_cnt[out_at + K] = csize[k]
        K += 1
    return K


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy", inline="always")
def _merge_segments(smin, smax, ssum, scnt, sord, nseg, cseg, cx, eps, out_mu, out_cnt,
                    out_at):
    """Clusters of ``nseg`` connected segments (value ranges ``[smin, smax]``, sums and
    counts; segment ``cseg`` holds the centre, of value ``cx``): the unions of
    segments whose ranges overlap or lie within eps, by an interval merge over the
    segments sorted by their min. Writes mode 1 (the centre's cluster, at the
    centre's value) and the other clusters in ascending order (disjoint ranges, so
    ascending mean) from ``out_at``; returns K."""
    # segments by ascending min (a handful of indices)
    _insertion_argsort(smin, sord, nseg)
    # interval merge; the centre's cluster is written first
    K = 1
    i = 0
    while i < nseg:
        hi = smax[sord[i]]
        tot = 0.0
        cnt = 0
        own = False
        j = i
        while j < nseg and smin[sord[j]] - hi <= eps:
            sj = sord[j]
            if smax[sj] > hi:
                hi = smax[sj]
            tot += ssum[sj]
            cnt += scnt[sj]
            if sj == cseg:
                own = True
            j += 1
        if own:
            out_mu[out_at] = cx
            out_cnt[out_at] = cnt
        else:
            out_mu[out_at + K] = np.float32(tot / cnt)
            out_cnt[out_at + K] = cnt
            K += 1
        i = j
    return K


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy", inline="always")
def _window_segments(clean, y, x, ya, yb, xa, xb, eps, smin, smax, ssum, scnt, sord,
                     out_mu, out_cnt, out_at):
    """Slow path for min_pts = 1, without sorting the values.

    Each window row splits into *segments*: runs of consecutive valid values whose
    steps are <= eps. A segment's values have no gap > eps, so it is connected and
    spans [min, max]. The clusters are the unions of segments whose ranges overlap
    or lie within eps (an interval merge over the segments sorted by their min),
    which is exactly the split of the sorted values at gaps > eps. Writes mode 1
    (the centre's cluster, at the centre's value) and the other clusters in
    ascending order (disjoint ranges, so ascending mean); returns K.
    """
    # the open segment lives in scalars; it is flushed to the tables when it ends
    nseg = 0
    cseg = 0
    cx = clean[y, x]
    for yy in range(ya, yb):
        have = False
        prev = 0.0
        lo = 0.0
        hi = 0.0
        tot = 0.0
        cnt = 0
        for xx in range(xa, xb):
            v = clean[yy, xx]
            if v != v:
                continue
            fv = np.float64(v)
            if have and abs(fv - prev) > eps:
                smin[nseg] = lo
                smax[nseg] = hi
                ssum[nseg] = tot
                scnt[nseg] = cnt
                nseg += 1
                have = False
            if not have:
                lo = fv
                hi = fv
                tot = 0.0
                cnt = 0
                have = True
            lo = min(lo, fv)
            hi = max(hi, fv)
            tot += fv
            cnt += 1
            if yy == y and xx == x:
                cseg = nseg
            prev = fv
        if have:
            smin[nseg] = lo
            smax[nseg] = hi
            ssum[nseg] = tot
            scnt[nseg] = cnt
            nseg += 1
    return _merge_segments(smin, smax, ssum, scnt, sord, nseg, cseg, cx, eps, out_mu,
                           out_cnt, out_at)


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _mark_row(clean, yy, c, eps, mark):
    """Step test of one row (min_pts = 1): ``mark[x] = 1`` where the row's part of
    the window centred at column ``x`` holds a step > eps between consecutive valid
    values. A bad step from valid column ``p`` to the next valid column ``j`` lies
    inside the windows of ``x`` in ``[j - c, p + c]``."""
    W = clean.shape[1]
    for x in range(W):
        mark[x] = 0
    p = -1
    pv = np.float64(0.0)
    for j in range(W):
        v = clean[yy, j]
        if v == v:
            fv = np.float64(v)
            if p >= 0 and abs(fv - pv) > eps:
                for x in range(max(0, j - c), min(W, p + c + 1)):
                    mark[x] = 1
            p = j
            pv = fv


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, no_cpython_wrapper=True, error_model="numpy")
def _span_modes(rowv, lo, hi, c, eps, slot, npix, nmode, agg, idx, smin, smax, ssum, scnt,
                sord, pix_x, pix_k, mu_buf, cnt_buf):
    """Slow path of a 1-row window row, min_pts = 1: cluster the valid centres
    ``lo..hi`` of the cleaned row ``rowv`` (NaN = invalid).

    The columns the span's windows read split into *runs*: maximal sequences of
    consecutive valid values whose steps are <= eps (the segments of
    :func:`_window_segments`). One pass forward and one backward store, at each
    valid column, the min, max, sum and count of its run up to it and from it on
    (``agg``, ``idx`` rows 0-1), the run's last column (``idx[4]``) and the nearest
    valid column at or before / after it (``idx[2]``, ``idx[3]``); all indexed
    relative to the span's first column. A window then has as segments the tail of
    its first run, the whole runs in between and the head of its last run, each
    read in O(1), and :func:`_merge_segments` gives its clusters. Returns
    ``(npix, nmode)``, or ``(-1, nmode)`` when the row's slots could overflow."""
    W = rowv.shape[0]
    n = 2 * c + 1
    pb = slot[0]
    base = slot[1]
    A = max(0, lo - c)
    B = min(W - 1, hi + c)
    fmin, fmax, fsum, bmin, bmax, bsum = agg[0], agg[1], agg[2], agg[3], agg[4], agg[5]
    fcnt, bcnt, prev, nxt, rend = idx[0], idx[1], idx[2], idx[3], idx[4]
    last = -1
    pv = 0.0
    mn = 0.0
    mx = 0.0
    tot = 0.0
    cnt = 0
    for t in range(B - A + 1):
        v = rowv[A + t]
        if v != v:
            prev[t] = last
            continue
        fv = np.float64(v)
        if last < 0 or abs(fv - pv) > eps:  # a run starts
            mn = fv
            mx = fv
            tot = 0.0
            cnt = 0
        mn = min(mn, fv)
        mx = max(mx, fv)
        tot += fv
        cnt += 1
        fmin[t] = mn
        fmax[t] = mx
        fsum[t] = tot
        fcnt[t] = cnt
        prev[t] = t
        last = t
        pv = fv
    last = -1
    end = 0
    for t in range(B - A, -1, -1):
        v = rowv[A + t]
        if v != v:
            nxt[t] = last
            continue
        fv = np.float64(v)
        if last < 0 or abs(fv - pv) > eps:  # a run ends (seen backwards: starts)
            mn = fv
            mx = fv
            tot = 0.0
            cnt = 0
            end = t
        mn = min(mn, fv)
        mx = max(mx, fv)
        tot += fv
        cnt += 1
        bmin[t] = mn
        bmax[t] = mx
        bsum[t] = tot
        bcnt[t] = cnt
        rend[t] = end
        nxt[t] = t
        last = t
        pv = fv
    for x in range(lo, hi + 1):
        cx = rowv[x]
        if cx != cx:
            continue
        if base + nmode + n > slot[2]:
            return -1, nmode
        xt = x - A
        r = nxt[max(0, x - c) - A]  # first and last valid column of the window
        lb = prev[min(W - 1, x + c) - A]
        e = rend[r]
        if e >= lb:
            continue  # one run: one cluster
        r2 = nxt[e + 1]
        if rend[r2] >= lb:
            # two segments (most edge windows): the tail of r's run and the head of
            # r2's; they are one cluster iff their ranges overlap or lie within eps
            if max(bmin[r], fmin[lb]) - min(bmax[r], fmax[lb]) <= eps:
                continue
            at = base + nmode
            mu_buf[at] = cx
            if xt <= e:
                cnt_buf[at] = bcnt[r]
                mu_buf[at + 1] = np.float32(fsum[lb] / fcnt[lb])
                cnt_buf[at + 1] = fcnt[lb]
            else:
                cnt_buf[at] = fcnt[lb]
                mu_buf[at + 1] = np.float32(bsum[r] / bcnt[r])
                cnt_buf[at + 1] = bcnt[r]
            pix_x[pb + npix] = x
            pix_k[pb + npix] = 2
            npix += 1
            nmode += 2
            continue
        nseg = 0
        cseg = 0
        while rend[r] < lb:  # the tail of the first run, then whole runs
            smin[nseg] = bmin[r]
            smax[nseg] = bmax[r]
            ssum[nseg] = bsum[r]
            scnt[nseg] = bcnt[r]
            if r <= xt:
                cseg = nseg
            nseg += 1
            r = nxt[rend[r] + 1]
        smin[nseg] = fmin[lb]  # the head of the last run (it starts at r)
        smax[nseg] = fmax[lb]
        ssum[nseg] = fsum[lb]
        scnt[nseg] = fcnt[lb]
        if r <= xt:
            cseg = nseg
        nseg += 1
        K = _merge_segments(smin, smax, ssum, scnt, sord, nseg, cseg, cx, eps, mu_buf,
                            cnt_buf, base + nmode)
        if K >= 2:
            pix_x[pb + npix] = x
            pix_k[pb + npix] = K
            npix += 1
            nmode += K
    return npix, nmode


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy", inline="always")
def _add_step(spans, ns, a, b):
    """Add the centres ``a..b`` (ascending ``a``) to the merged intervals; returns ns."""
    if ns > 0 and a <= spans[1, ns - 1] + 1:
        if b > spans[1, ns - 1]:
            spans[1, ns - 1] = b
        return ns
    spans[0, ns] = a
    spans[1, ns] = b
    return ns + 1


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, no_cpython_wrapper=True, error_model="numpy")
def _row_spans(d, max_disp, valid, y, c, eps, rowv, flags, words, spans):
    """Clean row ``y`` into ``rowv`` (NaN at invalid pixels) and the valid mask, and
    return the number of *edge spans*: merged intervals ``spans[:, s]`` of the
    centres whose window holds a step > eps between consecutive valid values. A bad
    step from valid column ``p`` to the next valid column ``j`` lies inside the
    windows of the centres ``j - c .. p + c``. ``words`` is ``flags`` seen as uint64
    (made by the caller: a ``.view`` in the kernel is a compiled function of its
    own)."""
    W = d.shape[1]
    nan = np.float32(np.nan)
    ninv = 0
    for j in range(W):  # branch-free: vectorised
        v = d[y, j]
        ok = (v > 0) & (v < max_disp)  # False for NaN; inf fails the bound
        valid[y, j] = ok
        rowv[j] = v if ok else nan
        ninv += 0 if ok else 1
    ns = 0
    if ninv == 0:
        # no holes: consecutive valid values are neighbours, so the steps are
        # flagged in a vectorised pass and the flags read eight at a time
        flags[0] = 0
        for j in range(1, W):
            flags[j] = abs(np.float64(rowv[j]) - np.float64(rowv[j - 1])) > eps
        nw = (W + 7) // 8
        for j in range(W, nw * 8):
            flags[j] = 0
        for k in range(nw):
            if words[k] != 0:
                for j in range(8 * k, 8 * k + 8):
                    if flags[j] != 0:
                        ns = _add_step(spans, ns, max(0, j - c), min(W - 1, j - 1 + c))
        return ns
    p = -1
    pv = np.float64(0.0)
    for j in range(W):
        v = rowv[j]
        if v != v:
            continue
        fv = np.float64(v)
        if p >= 0 and abs(fv - pv) > eps:
            ns = _add_step(spans, ns, max(0, j - c), min(W - 1, p + c))
        p = j
        pv = fv
    return ns


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _row_steps(clean, marks, links, y, ry, m, n, eps, slot, smin, smax, ssum, scnt, sord,
               pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm):
    """One row, min_pts = 1.

    Step test: a window is one cluster when its values are connected by steps
    <= eps along a path through all of them (a gap > eps in the sorted values would
    have to be crossed by one such step). The path runs along each window row
    (``marks``, from :func:`_mark_row`); consecutive window rows are linked where
    some column of the window holds valid values within eps in both (``links``, a
    prefix count from :func:`_link_row`). Any other window takes the slow path,
    which is exact in every case.
    """
    H, W = clean.shape
    c = n // 2
    ya = max(0, y - m // 2)
    yb = min(H, y + m // 2 + 1)
    pb = slot[0]
    base = slot[1]
    npix = 0
    nmode = 0
    for x in range(W):
        cv = clean[y, x]
        if cv != cv:
            continue
        ok = True
        for yy in range(ya, yb):
            if marks[yy, x] != 0:
                ok = False
                break
        if ok and yb - ya > 1:
            xa = max(0, x - c)
            xb = min(W, x + c + 1)
            for yy in range(ya, yb - 1):
                if links[yy, xb] - links[yy, xa] <= 0:
                    ok = False
                    break
        if ok:
            continue
        if base + nmode + m * n > slot[2]:  # the slots could overflow: caller retries
            row_np[ry] = -1
            return
        K = _window_segments(clean, y, x, ya, yb, max(0, x - c), min(W, x + c + 1), eps,
                             smin, smax, ssum, scnt, sord, mu_buf, cnt_buf, base + nmode)
        if K >= 2:
            pix_x[pb + npix] = x
            pix_k[pb + npix] = K
            npix += 1
            nmode += K
    row_np[ry] = npix
    row_nm[ry] = nmode


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _row_general(clean, y, ry, m, n, eps, min_pts, slot, colmin, colmax, vals, order,
                 comp, core, cfirst, csize, csum, pix_x, pix_k, mu_buf, cnt_buf, row_np,
                 row_nm):
    """One row, any min_pts.

    Range test: values spanning <= eps are one cluster (or all noise) for any
    min_pts. Column reductions over the window rows, then along the row; the other
    windows run the full DBSCAN of :func:`_cluster_window`.
    """
    H, W = clean.shape
    c = n // 2
    ya = max(0, y - m // 2)
    yb = min(H, y + m // 2 + 1)
    inf = np.float32(np.inf)
    for x in range(W):
        lo = inf
        hi = -inf
        for yy in range(ya, yb):
            v = clean[yy, x]
            if v == v:
                if v < lo:
                    lo = v
                if v > hi:
                    hi = v
        colmin[x] = lo
        colmax[x] = hi
    pb = slot[0]
    base = slot[1]
    npix = 0
    nmode = 0
    for x in range(W):
        cv = clean[y, x]
        if cv != cv:
            continue
        xa = max(0, x - c)
        xb = min(W, x + c + 1)
        lo = inf
        hi = -inf
        for xx in range(xa, xb):
            a = colmin[xx]
            b = colmax[xx]
            if a < lo:
                lo = a
            if b > hi:
                hi = b
        if np.float64(hi) - np.float64(lo) <= eps:
            continue
        # slow path: the valid values in row-major window order
        nv = np.int64(0)  # not literals: each would be a specialisation of its own
        ci = np.int64(0)
        for yy in range(ya, yb):
            for xx in range(xa, xb):
                v = clean[yy, xx]
                if v == v:
                    if yy == y and xx == x:
                        ci = nv
                    vals[nv] = v
                    nv += 1
        if base + nmode + m * n > slot[2]:  # the slots could overflow: caller retries
            row_np[ry] = -1
            return
        K = _cluster_window(vals, nv, ci, eps, min_pts, order, comp, core, cfirst, csize,
                            csum, mu_buf, cnt_buf, base + nmode)
        if K >= 2:
            pix_x[pb + npix] = x
            pix_k[pb + npix] = K
            npix += 1
            nmode += K
    row_np[ry] = npix
    row_nm[ry] = nmode


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _link_row(d, y, max_disp, eps, link):
    """``link[x + 1] - link[x]`` = 1 where rows ``y`` and ``y + 1`` both hold valid
    values at column ``x`` that lie within eps (prefix count over columns). Reads
    the raw map, so rows can be prepared in any order."""
    W = d.shape[1]
    link[0] = 0
    for x in range(W):
        a = d[y, x]
        b = d[y + 1, x]
        ok = (a > 0 and a < max_disp and b > 0 and b < max_disp
              and abs(np.float64(a) - np.float64(b)) <= eps)
        link[x + 1] = link[x] + (1 if ok else 0)


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _prep_row(d, y, max_disp, clean, valid, c, eps, marks, links, with_marks):
    """Row ``y``: NaN at invalid pixels (finite, > 0, < max_disp are valid), the
    valid mask, and (min_pts = 1) the step marks and the links to row ``y + 1``."""
    _clean_rows(d, max_disp, clean, valid, y, y + 1)
    if with_marks:
        _mark_row(clean, y, c, eps, marks[y])
        if links.shape[0] > 0 and y + 1 < d.shape[0]:
            _link_row(d, y, max_disp, eps, links[y])


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy", inline="always")
def _claim(counter, nchunks, chunk, R, W, rowcap, slot):
    """Take the next chunk of rows from the shared ``counter``: ``(r0, r1)``, or
    ``(-1, -1)`` when none is left. Sets the chunk's slot cursors."""
    k = _fetch_add(counter, 0, 1)
    if k >= nchunks:
        return -1, -1
    r0 = k * chunk
    r1 = min(R, r0 + chunk)
    slot[0] = r0 * W
    slot[1] = r0 * rowcap
    slot[2] = r1 * rowcap
    return r0, r1


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy", inline="always")
def _row_done(counter, nchunks, ry, slot, row_np, row_nm):
    """After a row: advance the chunk's cursors; False (and no more chunks for any
    thread) when the row could overflow its region."""
    if row_np[ry] < 0:
        _fetch_add(counter, 0, nchunks)
        return False
    slot[0] += row_np[ry]
    slot[1] += row_nm[ry]
    return True


# The row-pass drivers, one per row kind, so that a build compiles only the kind its
# parameters use (numba compiles every function a kernel can reach, taken branch or
# not). Each is one thread's share of a block of rows, with its own scratch (a few
# hundred bytes, and a few row buffers of W values that stay in L1): the thread
# takes chunks of ``chunk`` rows from the shared ``counter`` until none is left, so a
# thread that the OS holds back (another process on its core) leaves its share to
# the others. Chunk ``k`` appends its rows' kept pixels and modes to its own region
# of the block buffers (``rowcap`` mode slots per row of the chunk, shared by its
# rows), so what it writes is contiguous; ``row_pb``/``row_mb`` say where each row's
# part starts. A row that could overflow the region sets ``row_np = -1`` and ends
# the pass for every thread: the caller redoes the block with more room. Serial and
# threaded runs call the same compiled driver (threads: one call per thread, nogil).
@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _rows_1d(d, max_disp, valid, y0, y1, n, eps, rowcap, pix_x, pix_k, mu_buf, cnt_buf,
             row_np, row_nm, row_pb, row_mb, chunk, counter, slot, rowv, flags, words, spans,
             agg, idx, smin, smax, ssum, scnt, sord):
    """1-row windows, min_pts = 1 (the paper's SceneFlow setting). Per row: clean it
    into the thread's row buffer ``rowv`` and find its edge spans
    (:func:`_row_spans`: the step test of :func:`_row_steps`, as intervals of
    centres); only those centres are clustered (:func:`_span_modes`). The scratch
    (``slot`` .. ``sord``) is the calling thread's, allocated by the caller: an
    ``np.empty`` here would compile an allocator per array type, and the row step
    is written out here, not called, because every jitted function a kernel calls
    costs a compile of its own plus its code optimised again inside the caller."""
    W = d.shape[1]
    c = n // 2
    R = y1 - y0
    nchunks = (R + chunk - 1) // chunk
    while True:
        r0, r1 = _claim(counter, nchunks, chunk, R, W, rowcap, slot)
        if r0 < 0:
            return
        for ry in range(r0, r1):
            row_pb[ry] = slot[0]
            row_mb[ry] = slot[1]
            ns = _row_spans(d, max_disp, valid, y0 + ry, c, eps, rowv, flags, words, spans)
            npix = np.int64(0)  # not the literal 0: that would compile _span_modes twice
            nmode = np.int64(0)
            for s in range(ns):
                npix, nmode = _span_modes(rowv, spans[0, s], spans[1, s], c, eps, slot, npix,
                                          nmode, agg, idx, smin, smax, ssum, scnt, sord,
                                          pix_x, pix_k, mu_buf, cnt_buf)
                if npix < 0:
                    break
            row_np[ry] = npix  # -1: the row could overflow its region
            if npix >= 0:
                row_nm[ry] = nmode
            if not _row_done(counter, nchunks, ry, slot, row_np, row_nm):
                return


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _rows_steps(clean, marks, links, y0, y1, m, n, eps, rowcap, pix_x, pix_k, mu_buf,
                cnt_buf, row_np, row_nm, row_pb, row_mb, chunk, counter, slot, f8, i8):
    """Taller windows, min_pts = 1 (rows prepared first): :func:`_row_steps`. The
    scratch (``slot``; ``f8`` (3, m*n), ``i8`` (2, m*n)) is the calling thread's,
    allocated by the caller (an ``np.empty`` here compiles an allocator per type)."""
    W = clean.shape[1]
    R = y1 - y0
    nchunks = (R + chunk - 1) // chunk
    while True:
        r0, r1 = _claim(counter, nchunks, chunk, R, W, rowcap, slot)
        if r0 < 0:
            return
        for ry in range(r0, r1):
            row_pb[ry] = slot[0]
            row_mb[ry] = slot[1]
            _row_steps(clean, marks, links, y0 + ry, ry, m, n, eps, slot, f8[0], f8[1],
                       f8[2], i8[0], i8[1], pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm)
            if not _row_done(counter, nchunks, ry, slot, row_np, row_nm):
                return


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _rows_general(d, max_disp, clean, valid, marks, links, prep, with_marks, y0, y1, m, n,
                  eps, min_pts, rowcap, pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb,
                  row_mb, chunk, counter):
    """Any window, min_pts > 1: :func:`_row_general`. ``prep``: 1-row windows read
    only their own row, which is prepared here (``with_marks`` is False: an argument,
    not a constant, so that ``_prep_row`` keeps the one specialisation the prepare
    pass uses)."""
    W = d.shape[1]
    cap = m * n
    R = y1 - y0
    nchunks = (R + chunk - 1) // chunk
    slot = np.empty(3, np.int64)
    f8 = np.empty(cap, np.float64)
    i8 = np.empty((4, cap), np.int64)
    f4 = np.empty((2, W), np.float32)
    vals = np.empty(cap, np.float32)
    core = np.empty(cap, np.bool_)
    while True:
        r0, r1 = _claim(counter, nchunks, chunk, R, W, rowcap, slot)
        if r0 < 0:
            return
        for ry in range(r0, r1):
            row_pb[ry] = slot[0]
            row_mb[ry] = slot[1]
            y = y0 + ry
            if prep:
                _prep_row(d, y, max_disp, clean, valid, n // 2, eps, marks, links, with_marks)
            _row_general(clean, y, ry, m, n, eps, min_pts, slot, f4[0], f4[1], vals, i8[0],
                         i8[1], core, i8[2], i8[3], f8, pix_x, pix_k, mu_buf, cnt_buf, row_np,
                         row_nm)
            if not _row_done(counter, nchunks, ry, slot, row_np, row_nm):
                return


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _prep_rows(d, max_disp, clean, valid, c, eps, marks, links, with_marks, y0, y1):
    for y in range(y0, y1):
        _prep_row(d, y, max_disp, clean, valid, c, eps, marks, links, with_marks)


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _compact(y0, W, pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb, index,
             offsets, mu, cnt, tally):
    """The block buffers' rows copied into the flat arrays ``index`` (P,), ``offsets``
    (P + 1,), ``mu`` and ``cnt`` (M,), allocated by the caller (P, M: the sums of
    ``row_np``, ``row_nm``). One pass; it moves a few hundred KiB, which one thread
    does faster than a pool starts. It counts what it copies into ``tally`` (int64
    (5,)): the largest modes per kept pixel, the kept pixels with >= 2, >= 3 and
    >= 4 modes, and the largest cluster size (what :class:`gtcompile.table.TableTally`
    holds, without a pass of its own)."""
    R = row_np.shape[0]
    p = np.int64(0)
    q = np.int64(0)
    kmax = np.int64(0)
    g2 = np.int64(0)
    g3 = np.int64(0)
    g4 = np.int64(0)
    cmax = np.int64(0)
    for ry in range(R):
        yw = (y0 + ry) * W
        pb = row_pb[ry]
        qr = q
        for i in range(row_np[ry]):
            index[p] = yw + pix_x[pb + i]
            offsets[p] = q
            k = np.int64(pix_k[pb + i])
            q += k
            if k >= 2:  # plain branches: no min/max/bool-sum overloads to compile
                g2 += 1
                if k >= 3:
                    g3 += 1
                    if k >= 4:
                        g4 += 1
                        if k > kmax:
                            kmax = k
            p += 1
        base = row_mb[ry]
        for j in range(row_nm[ry]):  # a loop, not a slice copy: no shape-check code
            mu[qr + j] = mu_buf[base + j]
            c = np.int64(cnt_buf[base + j])
            cnt[qr + j] = c
            if c > cmax:
                cmax = c
        q = qr + row_nm[ry]
    offsets[p] = q
    if kmax == 0:  # no pixel has 4 modes or more: the most is 3, 2, 1 or none
        kmax = 3 if g3 else 2 if g2 else 1 if p else 0
    tally[0] = kmax
    tally[1] = g2
    tally[2] = g3
    tally[3] = g4
    tally[4] = cmax


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _row_tally(pix_k, cnt_buf, row_np, row_nm, row_pb, row_mb, tally):
    """What :func:`_compact` counts (``tally``, int64 (5,)), read from the block
    buffers without copying them: for an encoder that reads the rows where they are
    (:func:`dbscan_rows`)."""
    kmax = np.int64(0)
    g2 = np.int64(0)
    g3 = np.int64(0)
    g4 = np.int64(0)
    cmax = np.int64(0)
    p = np.int64(0)
    for ry in range(row_np.shape[0]):
        pb = row_pb[ry]
        for i in range(row_np[ry]):
            k = np.int64(pix_k[pb + i])
            if k >= 2:  # plain branches: no min/max/bool-sum overloads to compile
                g2 += 1
                if k >= 3:
                    g3 += 1
                    if k >= 4:
                        g4 += 1
                        if k > kmax:
                            kmax = k
        p += row_np[ry]
        base = row_mb[ry]
        for j in range(row_nm[ry]):
            c = np.int64(cnt_buf[base + j])
            if c > cmax:
                cmax = c
    if kmax == 0:  # no pixel has 4 modes or more: the most is 3, 2, 1 or none
        kmax = 3 if g3 else 2 if g2 else 1 if p else 0
    tally[0] = kmax
    tally[1] = g2
    tally[2] = g3
    tally[3] = g4
    tally[4] = cmax


def _compacted(y0, W, pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb):
    """``(index, offsets, mu, count, tally)`` of one block (:func:`_compact`)."""
    P = int(row_np.sum())
    M = int(row_nm.sum())
    index = np.empty(P, np.int64)
    offsets = np.empty(P + 1, np.int64)
    mu = np.empty(M, np.float32)
    cnt = np.empty(M, np.uint16)
    tally = np.zeros(5, np.int64)
    _compact(y0, W, pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb, index,
             offsets, mu, cnt, tally)
    return index, offsets, mu, cnt, tally


def _scratch_1d(W: int, n: int) -> tuple:
    """The calling thread's scratch of :func:`_rows_1d` (``slot`` .. ``sord``)."""
    f8 = _scratch("1d_f8", 6 * W + 3 * n, np.float64)
    i8 = _scratch("1d_i8", 3 + 7 * W + 2 * n, np.int64)
    nf = (W + 7) // 8 * 8
    flags = _scratch("1d_flags", nf, np.uint8)
    return (i8[:3], _scratch("1d_row", W, np.float32), flags, flags.view(np.uint64),
            i8[3:3 + 2 * W].reshape(2, W), f8[:6 * W].reshape(6, W),
            i8[3 + 2 * W:3 + 7 * W].reshape(5, W), f8[6 * W:6 * W + n],
            f8[6 * W + n:6 * W + 2 * n], f8[6 * W + 2 * n:], i8[3 + 7 * W:3 + 7 * W + n],
            i8[3 + 7 * W + n:])


def _scratch_steps(cap: int) -> tuple:
    """The calling thread's scratch of :func:`_rows_steps` (``slot``, ``f8``, ``i8``)."""
    i8 = _scratch("steps_i8", 3 + 2 * cap, np.int64)
    return (i8[:3], _scratch("steps_f8", 3 * cap, np.float64).reshape(3, cap),
            i8[3:].reshape(2, cap))


def run_threads(threads: int, fn, args_of) -> None:
    """``fn(*args_of(t))`` for ``t = 0..threads-1``: on the calling thread alone for 1,
    else on ``threads - 1`` new threads plus the calling one (the kernels release the
    GIL). Plain threads, started per call and joined before it returns: no pool that a
    fork could leave dead, no numba threading layer, and the same compiled kernel
    as the serial path. The first error is re-raised."""
    if threads <= 1:
        fn(*args_of(0))
        return
    errors: list = []

    def run(t):
        try:
            fn(*args_of(t))
        except BaseException as e:  # noqa: BLE001 - re-raised below
            errors.append(e)

    helpers = [threading.Thread(target=run, args=(t,), daemon=True) for t in range(1, threads)]
    for h in helpers:
        h.start()
    run(0)
    for h in helpers:
        h.join()
    if errors:
        raise errors[0]


#: Below this many pixels a map is clustered on one thread whatever was asked:
#: starting threads would cost more than they save.
MIN_PIXELS_PER_THREAD = 1 << 16


def default_threads() -> int:
    """Threads a call with ``num_threads=None`` uses: numba's thread count
    (``numba.set_num_threads`` once numba's pool is up, else ``NUMBA_NUM_THREADS``),
    read without starting numba's pool."""
    from numba.np.ufunc import parallel

    if getattr(parallel, "_is_initialized", False):
        return max(1, numba.get_num_threads())
    return max(1, int(numba.config.NUMBA_NUM_THREADS))


def _scratch(name: str, size: int, dtype) -> np.ndarray:
    """A per-thread reusable buffer of at least ``size`` elements (no page faults
    and no zeroing on every call; contents are garbage)."""
    pool = getattr(_pool, "bufs", None)
    if pool is None:
        pool = _pool.bufs = {}
    buf = pool.get(name)
    if buf is None or buf.size < size or buf.dtype != dtype:
        buf = pool[name] = np.empty(max(size, 1), dtype)
    return buf[:size]


def _row_ranges(H: int, parts: int) -> list[tuple[int, int]]:
    step = max(1, -(-H // max(1, parts)))
    return [(a, min(H, a + step)) for a in range(0, H, step)] or [(0, 0)]


def dbscan_modes(d: np.ndarray, max_disp: float, m: int, n: int, eps: float,
                 min_pts: int, threads: int = 1):
    """Valid mask and flat mode arrays of the ``"dbscan"`` semantics.

    Parameters
    ----------
    d : float32 (H, W), C-contiguous ground truth (any values).
    max_disp : valid disparities are finite, > 0 and < max_disp (``inf``: no bound).
    m, n : odd window height and width.
    eps, min_pts : DBSCAN parameters.
    threads : threads to run the row pass on (1: the calling thread only).

    Returns
    -------
    valid bool (H, W), index int64 (P,), offsets int64 (P+1,), mu float32 (M,),
    count uint16 (M,), and the :class:`~gtcompile.table.TableTally` of those arrays
    (counted by :func:`_compact` as it wrote them)
    """
    H, W = d.shape
    valid, run_block = _row_pass(d, max_disp, m, n, eps, min_pts, threads)
    parts = []
    rows_np = []  # each block's kept pixels per row
    y0 = 0
    while y0 < H:
        y1, block = run_block(y0)
        parts.append(_compacted(y0, W, *block))
        rows_np.append(block[4])
        y0 = y1
    if not parts:  # H == 0
        index, offsets = np.zeros(0, np.int64), np.zeros(1, np.int64)
        mu, count = np.zeros(0, np.float32), np.zeros(0, np.uint16)
    elif len(parts) == 1:
        index, offsets, mu, count = parts[0][:4]
    else:
        index, mu, count = (np.concatenate([p[i] for p in parts]) for i in (0, 2, 3))
        first = np.cumsum([0] + [p[2].shape[0] for p in parts])
        offsets = np.concatenate([p[1][:-1] + f for p, f in zip(parts, first)]
                                 + [first[-1:]])
    row_ptr = np.zeros(H + 1, np.int64)
    if rows_np:
        np.cumsum(np.concatenate(rows_np), out=row_ptr[1:])
    t = [p[4] for p in parts]
    tally = TableTally(row_ptr, max((int(a[0]) for a in t), default=0),
                       tuple(sum(int(a[j]) for a in t) for j in (1, 2, 3)),
                       max((int(a[4]) for a in t), default=0))
    return valid, index, offsets, mu, count, tally


def dbscan_rows(d: np.ndarray, max_disp: float, m: int, n: int, eps: float,
                min_pts: int, threads: int = 1):
    """The row pass of :func:`dbscan_modes` without the compaction: ``(valid, pix_x,
    pix_k, mu_buf, cnt_buf, row_pb, row_mb, mode_ptr, tally)`` (what
    :class:`~gtcompile.table.RowModes` holds), or None where the map's rows do not
    fit one block of buffers (maps of about 2,000 rows or more: ``dbscan_modes``
    handles those). The buffers are this thread's scratch."""
    H, W = d.shape
    if H == 0 or H > _BLOCK_SLOTS // _first_rowcap(W, m * n):
        return None
    valid, run_block = _row_pass(d, max_disp, m, n, eps, min_pts, threads)
    y1, (pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb) = run_block(0)
    if y1 < H:  # a row needed room for every mode and the block shrank (rare)
        return None
    t = np.zeros(5, np.int64)
    _row_tally(pix_k, cnt_buf, row_np, row_nm, row_pb, row_mb, t)
    row_ptr = np.zeros(H + 1, np.int64)
    np.cumsum(row_np, out=row_ptr[1:])
    mode_ptr = np.zeros(H + 1, np.int64)
    np.cumsum(row_nm, out=mode_ptr[1:])
    tally = TableTally(row_ptr, int(t[0]), (int(t[1]), int(t[2]), int(t[3])), int(t[4]))
    return valid, pix_x, pix_k, mu_buf, cnt_buf, row_pb, row_mb, mode_ptr, tally


def _first_rowcap(W: int, cap: int) -> int:
    """Mode slots per row of a block's first try (:func:`_row_pass`): a few modes per
    pixel, plus one window's worth."""
    return W * min(cap, _ROW_MODES) + cap


def _row_pass(d: np.ndarray, max_disp: float, m: int, n: int, eps: float, min_pts: int,
              threads: int):
    """Set up the row pass of the ``"dbscan"`` semantics over ``d`` (arguments as
    :func:`dbscan_modes`): returns ``(valid, run_block)``. ``valid`` (bool (H, W)) is
    filled as the rows are run; ``run_block(y0)`` runs the rows from ``y0`` in one
    block and returns ``(y1, block)``: the block's rows are ``y0:y1``, and ``block`` is
    ``(pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb)``, where the
    buffers are views of this thread's scratch: valid until the next block or
    clustering call on this thread."""
    H, W = d.shape
    cap = m * n
    md = np.float32(max_disp)
    eps = float(eps)
    min_pts = int(min_pts)
    S = max(1, min(int(threads), H * W // MIN_PIXELS_PER_THREAD))
    one_d = m == 1 and min_pts <= 1
    with_marks = min_pts <= 1 and m > 1  # 1-row windows find their spans in the row pass
    valid = np.empty((H, W), np.bool_)
    # 1-row windows with min_pts = 1 clean each row into a per-thread row buffer
    clean = _scratch("clean", 0 if one_d else H * W, np.float32).reshape(
        (0, 0) if one_d else (H, W))
    marks = _scratch("marks", H * W if with_marks else 0, np.uint8).reshape(
        (H, W) if with_marks else (0, 0))
    # 1-row windows prepare each row inside the row pass; taller windows read their
    # neighbours' rows, so those are prepared first
    prep = m == 1
    nl = H if with_marks else 0
    links = _scratch("links", nl * (W + 1), np.int32).reshape(nl, W + 1)
    if not prep and H:
        ranges = _row_ranges(H, S)
        run_threads(len(ranges), _prep_rows,
                    lambda t: (d, md, clean, valid, n // 2, eps, marks, links, with_marks)
                    + ranges[t])
    # Each row brings `rowcap` mode slots to its chunk's region: a few modes per pixel
    # on average is far more than real maps need; a row that could overflow the region
    # flags itself and its block is redone with room for every pixel to have `cap`
    # modes.
    small = _first_rowcap(W, cap)

    def run_block(y0: int):
        for rowcap in (small, W * cap + cap):
            R = max(1, min(H - y0, _BLOCK_SLOTS // rowcap))
            y1 = y0 + R
            pix_x = _scratch("pix_x", R * W, np.int32)
            pix_k = _scratch("pix_k", R * W, np.int32)
            mu_buf = _scratch("mu", R * rowcap, np.float32)
            cnt_buf = _scratch("cnt", R * rowcap, np.uint16)
            row_np = np.zeros(R, np.int64)
            row_nm = np.zeros(R, np.int64)
            row_pb = np.empty(R, np.int64)
            row_mb = np.empty(R, np.int64)
            counter = np.zeros(1, np.int64)
            out = (pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb,
                   _CHUNK_ROWS, counter)
            if one_d:  # + each thread's scratch
                fn, args = _rows_1d, (d, md, valid, y0, y1, n, eps, rowcap) + out
            elif min_pts <= 1:
                fn, args = _rows_steps, (clean, marks, links, y0, y1, m, n, eps, rowcap) + out
            else:
                fn, args = _rows_general, (d, md, clean, valid, marks, links, prep,
                                           with_marks, y0, y1, m, n, eps, min_pts,
                                           rowcap) + out
            if one_d:  # each thread's scratch, allocated in that thread
                args_of = lambda t: args + _scratch_1d(W, n)  # noqa: E731
            elif min_pts <= 1:
                args_of = lambda t: args + _scratch_steps(cap)  # noqa: E731
            else:
                args_of = lambda t: args  # noqa: E731
            run_threads(min(S, -(-R // _CHUNK_ROWS)), fn, args_of)
            if row_np.min() >= 0:
                break
        return y1, (pix_x, pix_k, mu_buf, cnt_buf, row_np, row_nm, row_pb, row_mb)

    return valid, run_block


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, error_model="numpy")
def _clean_rows(d, max_disp, clean, valid, y0, y1):
    W = d.shape[1]
    nan = np.float32(np.nan)
    for y in range(y0, y1):
        for x in range(W):
            v = d[y, x]
            ok = v > 0 and v < max_disp  # False for NaN; inf fails the bound
            valid[y, x] = ok
            clean[y, x] = v if ok else nan


def clean_map(d: np.ndarray, max_disp: float, threads: int = 1):
    """``(clean, valid)``: float32 map with NaN at invalid pixels, and the mask of
    valid ones (finite, > 0, < max_disp; ``max_disp = inf`` keeps all finite)."""
    H, W = d.shape
    clean = np.empty((H, W), np.float32)
    valid = np.empty((H, W), np.bool_)
    md = np.float32(max_disp)
    ranges = _row_ranges(H, max(1, min(int(threads), H * W // MIN_PIXELS_PER_THREAD)))
    run_threads(len(ranges), _clean_rows, lambda t: (d, md, clean, valid) + ranges[t])
    return clean, valid
