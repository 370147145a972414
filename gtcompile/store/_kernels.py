"""Numba kernels of the sample codec's read path (one pass over the crop's rows).

``_decode_rows`` reads values from their byte planes, undoes the per-row
deltas of the columns and of the mean bit patterns, puts a NaN placeholder for each
pixel's mode 1 (its mean is the ground truth, which the store does not repeat; the
wrapper fills it when given the disparity) before its modes 2.., and keeps the kept pixels whose column lies in ``[x0, x1)``, checking the
stream for consistency as it goes (a non-zero return code names what is wrong).
The Python wrapper is :func:`gtcompile.store._codec.decode_table`. Serial on
purpose: readers run in DataLoader workers.
"""
from __future__ import annotations

import numpy as np
from numba import njit

#: Messages of the error codes ``_decode_rows`` returns.
DECODE_ERRORS = {
    1: "the modes 2.. of a row do not start where its row pointer says",
    2: "kept-pixel columns are not strictly ascending within a row",
    3: "a kept-pixel column lies beyond the image width",
    4: "modes per pixel run past the stored mode entries",
    5: "modes per pixel do not add up to the row pointers",
}


#: Bit pattern of the float32 quiet NaN that stands for a mode-1 mean not stored.
_NAN_BITS = np.uint32(0x7FC00000)


@njit(cache=True, nogil=True, inline="always")
def _rd(buf, off, n, i, size):
    """Value ``i`` (uint32) of a byte-plane-split field of ``n`` values of ``size``
    (1, 2 or 4) bytes that starts at ``buf[off]``: the inverse of :func:`_put`."""
    p = off + i
    if size == 1:
        return np.uint32(buf[p])
    if size == 2:
        return np.uint32(buf[p]) | (np.uint32(buf[p + n]) << np.uint32(8))
    return (np.uint32(buf[p]) | (np.uint32(buf[p + n]) << np.uint32(8))
            | (np.uint32(buf[p + 2 * n]) << np.uint32(16))
            | (np.uint32(buf[p + 3 * n]) << np.uint32(24)))


@njit(cache=True, nogil=True)
def _decode_rows(buf, o_col, cs, o_k, ks, o_cnt, ns, o_mun, rpl, rql, x0, x1, W):
    """Decode rows ``0..nr-1`` of a crop, straight from the bytes of their fields.

    ``buf`` (uint8) holds, from byte ``o_col``/``o_k``/``o_cnt``/``o_mun``, the byte
    planes of the rows' ``n`` kept pixels' columns (``cs`` bytes each) and mode
    counts (``ks``), their ``m`` mode entries' cluster sizes (``ns``) and their
    ``m - n`` modes 2.. (4 bytes); ``rpl``/``rql`` ``(nr + 1,)`` are local row
    pointers into the kept pixels / modes 2.. (so ``n = rpl[nr]``). Returns
    ``(index, offsets, mu_bits, count, code)`` of the kept pixels with
    ``x0 <= x < x1`` (index local to the crop, ``code`` 0 when consistent). Mode 1's
    mean is not stored (it is the pixel's ground truth): its bits are a quiet NaN.
    """
    nr = rpl.shape[0] - 1
    n = rpl[nr]
    nrest = rql[nr]
    m = n + nrest
    index = np.empty(n, np.int64)
    offsets = np.empty(n + 1, np.int64)
    mu = np.empty(m, np.uint32)
    count = np.empty(m, np.uint16)
    offsets[0] = 0
    cw = x1 - x0
    p = 0
    q = 0
    mpos = 0
    rpos = 0
    code = 0
    for r in range(nr):
        if rpos != rql[r]:
            code = 1
            break
        x = np.int64(0)
        vn = np.uint32(0)
        first_rest = True
        for i in range(rpl[r], rpl[r + 1]):
            dx = np.int64(_rd(buf, o_col, n, i, cs))
            if i == rpl[r]:
                x = dx
            else:
                if dx < 1:
                    code = 2
                    break
                x += dx
            if x >= W:
                code = 3
                break
            k = np.int64(_rd(buf, o_k, n, i, ks))
            if k < 1 or mpos + k > m or rpos + k - 1 > nrest:
                code = 4
                break
            sel = x >= x0 and x < x1
            if sel:
                index[p] = r * cw + (x - x0)
                mu[q] = _NAN_BITS
                count[q] = np.uint16(_rd(buf, o_cnt, m, mpos, ns))
                q += 1
            mpos += 1
            for _j in range(k - 1):
                d = _rd(buf, o_mun, nrest, rpos, 4)
                if first_rest:
                    vn = d
                    first_rest = False
                else:
                    vn = vn + d
                rpos += 1
                if sel:
                    mu[q] = vn
                    count[q] = np.uint16(_rd(buf, o_cnt, m, mpos, ns))
                    q += 1
                mpos += 1
            if sel:
                p += 1
                offsets[p] = q
        if code:
            break
        if rpos != rql[r + 1]:
            code = 5
            break
    if code == 0 and (mpos != m or rpos != nrest):
        code = 5
    return index[:p].copy(), offsets[:p + 1].copy(), mu[:q].copy(), count[:q].copy(), code


@njit(cache=True, nogil=True, inline="always")
def _put(out, off, n, i, v, size):
    """Byte-plane store: byte ``j`` (little endian) of value ``v`` at ``off + j*n + i``,
    ``j < size`` (``size`` 1, 2 or 4)."""
    p = off + i
    out[p] = np.uint8(v & np.uint64(0xFF))
    if size > 1:
        out[p + n] = np.uint8((v >> np.uint64(8)) & np.uint64(0xFF))
        if size > 2:
            out[p + 2 * n] = np.uint8((v >> np.uint64(16)) & np.uint64(0xFF))
            out[p + 3 * n] = np.uint8((v >> np.uint64(24)) & np.uint64(0xFF))


@njit(cache=True, nogil=True)
def _encode_fields(index, offsets, bits, count, H, W, cs, ks, ns, out, o_rows, o_mrows,
                   o_col, o_k, o_count, o_mun):
    """Write the ``rows`` .. ``mun`` fields of a segment into ``out`` (uint8), one pass.

    ``index``/``offsets`` int64, ``bits`` uint32 (the means' bit patterns), ``count``
    uint16 of a table of shape ``(H, W)``; ``o_*`` are the fields' byte offsets in
    ``out``. Mode 1's mean (the pixel's own ground truth) is not written. Layout and deltas as in ``docs/format.md`` (section "Sample segment");
    :func:`gtcompile.store._codec.encode_table` is the wrapper.
    """
    P = index.shape[0]
    M = bits.shape[0]
    R = M - P
    H1 = H + 1
    i = 0   # kept pixel
    r = 0   # mode 2.. entry
    for y in range(H):
        _put(out, o_rows, H1, y, np.uint64(i), 4)
        _put(out, o_mrows, H1, y, np.uint64(offsets[i]), 4)
        end = (y + 1) * W
        first = True
        first_rest = True
        px = np.int64(0)
        pn = np.uint32(0)
        while i < P and index[i] < end:
            x = index[i] - y * W
            a = offsets[i]
            b = offsets[i + 1]
            if first:
                _put(out, o_col, P, i, np.uint64(x), cs)
                first = False
            else:
                _put(out, o_col, P, i, np.uint64(x - px), cs)
            px = x
            _put(out, o_k, P, i, np.uint64(b - a), ks)
            for q in range(a, b):
                _put(out, o_count, M, q, np.uint64(count[q]), ns)
            for q in range(a + 1, b):
                w = bits[q]
                if first_rest:
                    _put(out, o_mun, R, r, np.uint64(w), 4)
                    first_rest = False
                else:
                    _put(out, o_mun, R, r, np.uint64(np.uint32(w - pn)), 4)
                pn = w
                r += 1
            i += 1
    _put(out, o_rows, H1, H, np.uint64(i), 4)
    _put(out, o_mrows, H1, H, np.uint64(offsets[i]), 4)
    return i == P and r == R
