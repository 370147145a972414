"""Numba kernels of the sample codec (format 3: row bands, see ``docs/format.md`` §5).

``_fill_bands`` writes a table's segment (its row pointers and band
directory come from its caller, ``encode_table``), ``_fill_rows`` the same segment
from the clustering's row buffers (``encode_rows``: a build); ``_decode_bands`` decodes the
rows and columns of a crop straight from the bytes of the bands it touches and of
the low bytes of its means, checking the stream for consistency as it goes (a
non-zero return code names what is wrong);
``_num_modes_bands`` reads only the valid bits, columns and mode counts. The Python
wrappers are in :mod:`gtcompile.store._codec`. Serial on purpose: readers run in
DataLoader workers.
"""
from __future__ import annotations

import numpy as np
from numba import njit

#: Messages of the error codes the decoders return.
DECODE_ERRORS = {
    1: "a band's sizes do not match the band directory",
    2: "kept-pixel columns are not strictly ascending within a row",
    3: "a kept-pixel column lies beyond the image width",
    4: "modes per pixel run past the row's stored mode entries",
    5: "modes per pixel do not add up to the row pointers",
    6: "row pointers are not ascending or run past the band's data",
}

#: Bit pattern of the float32 quiet NaN that stands for a mode-1 mean not stored.
_NAN_BITS = np.uint32(0x7FC00000)


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, no_cpython_wrapper=True)
def _rd(buf, off, n, i, size):
    """Value ``i`` (as int64) of a byte-plane-split field of ``n`` values of ``size``
    (1, 2 or 4) bytes, or of 4-bit values two to a byte (``size`` 0, low nibble
    first), that starts at ``buf[off]``: the inverse of :func:`_put`. Indices are
    cast to unsigned: numba then skips the negative-index wraparound it otherwise
    computes on every access (~40% of the decoder's time); the callers check that
    every offset lies inside the buffers."""
    if size == 0:
        return np.int64((buf[np.uint64(off + (i >> 1))] >> ((i & 1) << 2)) & 15)
    p = off + i
    if size == 1:
        return np.int64(buf[np.uint64(p)])
    if size == 2:
        return np.int64(buf[np.uint64(p)]) | (np.int64(buf[np.uint64(p + n)]) << 8)
    return (np.int64(buf[np.uint64(p)]) | (np.int64(buf[np.uint64(p + n)]) << 8)
            | (np.int64(buf[np.uint64(p + 2 * n)]) << 16)
            | (np.int64(buf[np.uint64(p + 3 * n)]) << 24))


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, no_cpython_wrapper=True)  # not inline="always": 8 call sites, each typed anew
def _put(out, off, n, i, v, size):
    """Byte-plane store: byte ``j`` (little endian) of value ``v`` (int64, >= 0, below
    ``2**(8*size)``) at ``off + j*n + i``, ``j < size`` (``size`` 1, 2 or 4); ``size``
    0: the nibble ``i`` (values stored in order: an even ``i`` sets its byte)."""
    if size == 0:
        if i & 1:
            out[np.uint64(off + (i >> 1))] |= np.uint8(v << 4)
        else:
            out[np.uint64(off + (i >> 1))] = np.uint8(v)
        return
    p = off + i
    out[np.uint64(p)] = np.uint8(v & 0xFF)
    if size > 1:
        out[np.uint64(p + n)] = np.uint8((v >> 8) & 0xFF)
        if size > 2:
            out[np.uint64(p + 2 * n)] = np.uint8((v >> 16) & 0xFF)
            out[np.uint64(p + 3 * n)] = np.uint8((v >> 24) & 0xFF)


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, inline="always")
def _nbytes(size, n):
    """Bytes of a field of ``n`` values of ``size`` bytes (0: 4 bits)."""
    return (n + 1) >> 1 if size == 0 else size * n


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, inline="always")
def _band_size(nb, Wb, full, cs, ks, ns, Pb, Mb):
    """Bytes of a band of ``nb`` rows holding ``Pb`` kept pixels and ``Mb`` modes
    (``full``: its valid bits are omitted, all set)."""
    return (1 + (0 if full else nb * Wb) + 8 * (nb + 1) + cs * Pb + _nbytes(ks, Pb)
            + _nbytes(ns, Mb) + 2 * (Mb - Pb))


@njit(cache=True, nogil=True, no_cfunc_wrapper=True)
def _fill_bands(seg, vbits, full, index, offsets, bits, count, rp, mp, band_off, W, bh,
                cs, ks, ns):
    """Write the segment of a table into ``seg`` (allocated by the caller, of the
    length the band directory gives): ``vbits`` = ``np.packbits(valid, axis=1)``;
    ``full[b]``: band ``b`` is all valid; ``index``, ``offsets`` int64, ``bits``
    uint32 means, ``count`` uint16; ``rp``/``mp`` (H + 1): kept pixels / mode entries
    before each row; ``band_off`` (B + 1): each band's first byte, the last one where
    the low mean bytes start. Layout: ``docs/format.md`` §5. The row pointers and the
    band directory come from :func:`gtcompile.store._codec.encode_table`: the
    kernel holds only the per-pixel pass, and no allocation (each ``np.empty`` type is
    a compiled function of its own). Every read index is cast to unsigned (numba then
    skips the negative-index wraparound, ~30% of the kernel's time): all lie in
    range for the row pointers of a table whose offsets run from 0 to M."""
    H = rp.shape[0] - 1
    Wb = vbits.shape[1]
    B = band_off.shape[0] - 1
    lo = band_off[B]  # the low two bytes of the means follow the bands, as pairs
    for b in range(B):
        r0 = b * bh
        r1 = min(H, r0 + bh)
        nb = r1 - r0
        p0 = rp[np.uint64(r0)]
        m0 = mp[np.uint64(r0)]
        q0 = m0 - p0
        Pb = rp[np.uint64(r1)] - p0
        Mb = mp[np.uint64(r1)] - m0
        Rb = Mb - Pb
        o = band_off[b]
        seg[o] = np.uint8(1 if full[b] else 0)  # flags: bit 0 = valid bits omitted
        o += 1
        if not full[b]:
            for r in range(nb):
                for j in range(Wb):
                    seg[o + r * Wb + j] = vbits[r0 + r, j]
        n1 = nb + 1
        o_rows = o + (0 if full[b] else nb * Wb)
        o_mrows = o_rows + 4 * n1
        o_col = o_mrows + 4 * n1
        o_k = o_col + cs * Pb
        o_cnt = o_k + _nbytes(ks, Pb)
        o_hi = o_cnt + _nbytes(ns, Mb)
        w4 = np.int64(4)  # not the literal 4: that would be a second _put
        for r in range(n1):
            _put(seg, o_rows, n1, r, rp[np.uint64(r0 + r)] - p0, w4)
            _put(seg, o_mrows, n1, r, mp[np.uint64(r0 + r)] - m0, w4)
        # each field in a loop of its own over the band's values, in order (a 4-bit
        # field two values to a byte, without reading back what it wrote)
        for r in range(nb):
            y = r0 + r
            px = np.int64(0)
            for i in range(rp[np.uint64(y)], rp[np.uint64(y + 1)]):
                x = index[np.uint64(i)] - y * W
                _put(seg, o_col, Pb, i - p0, x if i == rp[np.uint64(y)] else x - px, cs)
                px = x
        if ks == 0:
            for j in range(Pb >> 1):
                i = np.uint64(p0 + 2 * j)
                k0 = offsets[i + np.uint64(1)] - offsets[i]
                k1 = offsets[i + np.uint64(2)] - offsets[i + np.uint64(1)]
                seg[np.uint64(o_k + j)] = np.uint8(k0 | (k1 << 4))
            if Pb & 1:
                i = np.uint64(p0 + Pb - 1)
                seg[np.uint64(o_k + (Pb >> 1))] = np.uint8(offsets[i + np.uint64(1)] - offsets[i])
        else:
            for j in range(Pb):
                i = np.uint64(p0 + j)
                _put(seg, o_k, Pb, j, offsets[i + np.uint64(1)] - offsets[i], ks)
        if ns == 0:
            for j in range(Mb >> 1):
                q = np.uint64(m0 + 2 * j)
                seg[np.uint64(o_cnt + j)] = np.uint8(count[q] | (count[q + np.uint64(1)] << 4))
            if Mb & 1:
                seg[np.uint64(o_cnt + (Mb >> 1))] = np.uint8(count[np.uint64(m0 + Mb - 1)])
        else:
            for j in range(Mb):
                _put(seg, o_cnt, Mb, j, np.int64(count[np.uint64(m0 + j)]), ns)
        m8 = np.uint32(0xFF)
        for r in range(nb):  # means of modes 2..: XOR with the row's previous one
            y = r0 + r
            pn = np.uint32(0)
            first_rest = True
            for i in range(rp[np.uint64(y)], rp[np.uint64(y + 1)]):
                for q in range(offsets[np.uint64(i)] + 1, offsets[np.uint64(i + 1)]):
                    w = bits[np.uint64(q)]
                    d = w if first_rest else w ^ pn
                    first_rest = False
                    pn = w
                    g = q - i - 1  # this mode's index among all modes 2..
                    seg[np.uint64(lo + 2 * g)] = np.uint8(d & m8)
                    seg[np.uint64(lo + 2 * g + 1)] = np.uint8((d >> np.uint32(8)) & m8)
                    seg[np.uint64(o_hi + g - q0)] = np.uint8((d >> np.uint32(16)) & m8)
                    seg[np.uint64(o_hi + Rb + g - q0)] = np.uint8(d >> np.uint32(24))


@njit(cache=True, nogil=True, no_cfunc_wrapper=True)
def _fill_rows(seg, vbits, full, pix_x, pix_k, bits, count, row_pb, row_mb, rp, mp, band_off,
               bh, cs, ks, ns):
    """:func:`_fill_bands` of a map's modes as the clustering's row pass left them
    (:class:`gtcompile.table.RowModes`): row ``y``'s kept pixels are ``rp[y+1] -
    rp[y]`` entries of ``pix_x`` (int32 columns) and ``pix_k`` (int32 modes) from
    ``row_pb[y]``, and its ``mp[y+1] - mp[y]`` modes are in ``bits`` (uint32 means)
    and ``count`` (uint16) from ``row_mb[y]``. Writes the same bytes as
    :func:`_fill_bands` of the compacted table, each row's fields in one pass over its
    pixels. Every read index is cast to unsigned (see :func:`_fill_bands`); the caller
    checks the pointers against the buffers, and this kernel, before each row's pass,
    that the row's modes per pixel are >= 1 and add up to its modes (1 where they do
    not: nothing past them is read or written)."""
    H = rp.shape[0] - 1
    Wb = vbits.shape[1]
    B = band_off.shape[0] - 1
    lo = band_off[B]  # the low two bytes of the means follow the bands, as pairs
    m8 = np.uint32(0xFF)
    for b in range(B):
        r0 = b * bh
        r1 = min(H, r0 + bh)
        nb = r1 - r0
        p0 = rp[np.uint64(r0)]
        m0 = mp[np.uint64(r0)]
        q0 = m0 - p0
        Pb = rp[np.uint64(r1)] - p0
        Mb = mp[np.uint64(r1)] - m0
        Rb = Mb - Pb
        o = band_off[b]
        seg[o] = np.uint8(1 if full[b] else 0)  # flags: bit 0 = valid bits omitted
        o += 1
        if not full[b]:
            for r in range(nb):
                for j in range(Wb):
                    seg[o + r * Wb + j] = vbits[r0 + r, j]
        n1 = nb + 1
        o_rows = o + (0 if full[b] else nb * Wb)
        o_mrows = o_rows + 4 * n1
        o_col = o_mrows + 4 * n1
        o_k = o_col + cs * Pb
        o_cnt = o_k + _nbytes(ks, Pb)
        o_hi = o_cnt + _nbytes(ns, Mb)
        w4 = np.int64(4)  # not the literal 4: that would be a second _put
        for r in range(n1):
            _put(seg, o_rows, n1, r, rp[np.uint64(r0 + r)] - p0, w4)
            _put(seg, o_mrows, n1, r, mp[np.uint64(r0 + r)] - m0, w4)
        j = np.int64(0)   # the band's kept pixel
        jm = np.int64(0)  # the band's mode entry
        # where the band's next mode 2.. goes: its low bytes (a pair) and its high ones;
        # cursors, not offsets from a mode counter: LLVM's loop strength reduction took
        # 0.53 s of this kernel's ~1.7 s compile over the four offsets, 0.17 s over these
        ol = lo + 2 * q0
        oh = o_hi
        for r in range(nb):
            y = r0 + r
            pb = row_pb[np.uint64(y)]
            q = row_mb[np.uint64(y)]
            n = rp[np.uint64(y + 1)] - rp[np.uint64(y)]
            # the row's modes per pixel, each >= 1, add up to its modes: then no pixel
            # reads or writes past the row's (a reduction of its own, before the pass)
            tot = np.int64(0)
            neg = np.int64(0)  # the sign bit of any kk - 1 < 0 (an OR: no branch)
            for i in range(n):
                kk = np.int64(pix_k[np.uint64(pb + i)])
                tot += kk
                neg |= kk - 1
            if neg < 0 or tot != mp[np.uint64(y + 1)] - mp[np.uint64(y)]:
                return 1
            px = np.int64(0)
            pn = np.uint32(0)  # the row's previous mode 2.. (its means are XOR deltas)
            first_rest = True
            for i in range(n):
                x = np.int64(pix_x[np.uint64(pb + i)])
                _put(seg, o_col, Pb, j, x if i == 0 else x - px, cs)
                px = x
                kk = np.int64(pix_k[np.uint64(pb + i)])
                if ks == 0:  # two values to a byte, low nibble first
                    if j & 1:
                        seg[np.uint64(o_k + (j >> 1))] |= np.uint8(kk << 4)
                    else:
                        seg[np.uint64(o_k + (j >> 1))] = np.uint8(kk)
                else:
                    _put(seg, o_k, Pb, j, kk, ks)
                j += 1
                for t in range(kk):
                    c = np.int64(count[np.uint64(q + t)])
                    if ns == 0:
                        if jm & 1:
                            seg[np.uint64(o_cnt + (jm >> 1))] |= np.uint8(c << 4)
                        else:
                            seg[np.uint64(o_cnt + (jm >> 1))] = np.uint8(c)
                    else:
                        _put(seg, o_cnt, Mb, jm, c, ns)
                    jm += 1
                    if t:  # a mode 2..: its mean
                        w = bits[np.uint64(q + t)]
                        d = w if first_rest else w ^ pn
                        first_rest = False
                        pn = w
                        seg[np.uint64(ol)] = np.uint8(d & m8)
                        seg[np.uint64(ol + 1)] = np.uint8((d >> np.uint32(8)) & m8)
                        seg[np.uint64(oh)] = np.uint8((d >> np.uint32(16)) & m8)
                        seg[np.uint64(oh + Rb)] = np.uint8(d >> np.uint32(24))
                        ol += 2
                        oh += 1
                q += kk
    return 0


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, no_cpython_wrapper=True)
def _unpack_row(st, vo, x0, x1, out):
    """``out[:] = `` bits ``x0:x1`` of the packed row at ``st[vo]`` (MSB first)."""
    c = np.uint64(0)
    x = x0
    while x < x1 and x & 7:
        out[c] = (st[np.uint64(vo + (x >> 3))] >> (7 - (x & 7))) & 1
        x += 1
        c += np.uint64(1)
    while x + 8 <= x1:
        v = st[np.uint64(vo + (x >> 3))]
        for j in range(8):
            out[c + np.uint64(j)] = (v >> (7 - j)) & 1
        x += 8
        c += np.uint64(8)
    while x < x1:
        out[c] = (st[np.uint64(vo + (x >> 3))] >> (7 - (x & 7))) & 1
        x += 1
        c += np.uint64(1)


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, no_cpython_wrapper=True)
def _dmu(lo, st, o_hi, Rb, g, r):
    """The stored delta of a mode 2..: bytes 0-1 from the low pairs (entry ``g``),
    2-3 from the band's ``mhi`` planes at ``st[o_hi]`` (entry ``r`` of ``Rb``)."""
    return (np.uint32(lo[np.uint64(2 * g)])
            | (np.uint32(lo[np.uint64(2 * g + 1)]) << np.uint32(8))
            | (np.uint32(st[np.uint64(o_hi + r)]) << np.uint32(16))
            | (np.uint32(st[np.uint64(o_hi + Rb + r)]) << np.uint32(24)))


@njit(cache=True, nogil=True, no_cfunc_wrapper=True, inline="always")
def _band_rows(st, lo, o, ob, nb, W, Wb, cs, ks, ns, Pb, Mb, r_a, r_b, yb, y0, x0,
               x1, g0, valid, index, offsets, mu, count, p, q):
    """Decode rows ``r_a:r_b`` of one band (``o``: its first byte in ``st``; ``ob``:
    ``o`` + valid bytes; ``g0``: its first mode 2.. in ``lo``; ``yb``: its
    first image row) into the outputs from kept pixel ``p`` / mode ``q`` on.
    Returns ``(p, q, code)``."""
    n1 = nb + 1
    Rb = Mb - Pb
    o_mrows = ob + 4 * n1
    o_col = o_mrows + 4 * n1
    o_k = o_col + cs * Pb
    o_cnt = o_k + _nbytes(ks, Pb)
    o_hi = o_cnt + _nbytes(ns, Mb)
    cw = x1 - x0
    full = st[o] & 1
    i = _rd(st, ob, n1, r_a, 4)
    mpos = _rd(st, o_mrows, n1, r_a, 4)
    if mpos < i:
        return p, q, 6
    for r in range(r_a, r_b):
        rr = yb + r - y0  # row in the crop
        vrow = valid[rr]
        if full:
            vrow[:] = True
        else:
            _unpack_row(st, o + 1 + r * Wb, x0, x1, vrow)
        ie = _rd(st, ob, n1, r + 1, 4)
        me = _rd(st, o_mrows, n1, r + 1, 4)
        if ie < i or ie > Pb or me > Mb or me - mpos < ie - i or me - ie > Rb:
            return p, q, 6
        rpos = mpos - i          # local mode 2.. entry
        rend = me - ie
        x = np.int64(0)
        vn = np.uint32(0)  # (the first stored value of a row is the mean itself)
        j = i
        # pixels left of the crop: their columns, mode counts and the mean chain
        while j < ie:
            dx = _rd(st, o_col, Pb, j, cs)
            if j == i:
                x = dx
            else:
                if dx < 1:
                    return p, q, 2
                x += dx
            if x >= W:
                return p, q, 3
            if x >= x0:
                break
            k = _rd(st, o_k, Pb, j, ks)
            if k < 1 or rpos + k - 1 > rend:
                return p, q, 4
            mpos += k
            if k == 2:  # (most kept pixels have two modes: no loop for them)
                vn ^= _dmu(lo, st, o_hi, Rb, g0 + rpos, rpos)
                rpos += 1
            else:
                for _t in range(k - 1):
                    vn ^= _dmu(lo, st, o_hi, Rb, g0 + rpos, rpos)
                    rpos += 1
            j += 1
        # pixels inside: decoded; x is the column of pixel j (if j < ie)
        q_a = q
        m_a = mpos
        while j < ie:
            if x >= x1:  # the rest of the row lies right of the crop
                break
            k = _rd(st, o_k, Pb, j, ks)
            if k < 1 or rpos + k - 1 > rend:
                return p, q, 4
            index[np.uint64(p)] = rr * cw + (x - x0)
            mu[np.uint64(q)] = _NAN_BITS
            if k == 2:
                vn ^= _dmu(lo, st, o_hi, Rb, g0 + rpos, rpos)
                rpos += 1
                mu[np.uint64(q + 1)] = vn
            else:
                for t in range(1, k):
                    vn ^= _dmu(lo, st, o_hi, Rb, g0 + rpos, rpos)
                    rpos += 1
                    mu[np.uint64(q + t)] = vn
            q += k
            p += 1
            offsets[np.uint64(p)] = q
            j += 1
            if j < ie:
                dx = _rd(st, o_col, Pb, j, cs)
                if dx < 1:
                    return p, q, 2
                x += dx
                if x >= W:
                    return p, q, 3
        mpos += q - q_a
        if rpos > rend or mpos > me:
            return p, q, 5
        # the inside pixels' modes are contiguous: their counts in one run
        if ns == 0:
            for t in range(q - q_a):
                m = m_a + t
                v = st[np.uint64(o_cnt + (m >> 1))] >> ((m & 1) << 2)
                count[np.uint64(q_a + t)] = np.uint16(v & 15)
        else:
            for t in range(q - q_a):
                count[q_a + t] = np.uint16(_rd(st, o_cnt, Mb, m_a + t, ns))
        mpos = me
        i = ie
    return p, q, 0


@njit(cache=True, nogil=True, no_cfunc_wrapper=True)
def _decode_bands(st, lo, band_off, band_rest, b0, b1, H, W, bh, cs, ks, ns,
                  y0, y1, x0, x1):
    """Decode crop ``(y0, y1, x0, x1)`` (inside the image) of a segment from ``st``
    (segment bytes ``band_off[b0]:band_off[b1]``, the bands holding rows ``y0:y1``)
    and ``lo`` (the low two bytes of the stored means of modes 2..
    ``band_rest[b0]:band_rest[b1]``, as pairs). Returns ``(valid, index, offsets, mu_bits,
    count, code)``: valid ``(y1-y0, x1-x0)`` bool, the crop's kept pixels (index
    local to the crop), mode-1 means as quiet NaN; ``code`` 0 when consistent."""
    Wb = (W + 7) // 8
    nr = y1 - y0
    cw = x1 - x0
    base = band_off[b0]
    n = 0
    m = 0
    code = 0
    for b in range(b0, b1):
        r0 = b * bh
        nb = min(H, r0 + bh) - r0
        o = band_off[b] - base
        if (band_off[b] < base or band_off[b + 1] <= band_off[b]
                or band_off[b + 1] - base > st.shape[0]):
            code = 1
            break
        full = st[o] & 1
        ob = o + 1 + (0 if full else nb * Wb)
        if ob + 8 * (nb + 1) > st.shape[0]:
            code = 1
            break
        Pb = _rd(st, ob, nb + 1, nb, 4)
        Mb = _rd(st, ob + 4 * (nb + 1), nb + 1, nb, 4)
        if (Mb < Pb or Mb - Pb != band_rest[b + 1] - band_rest[b]
                or _band_size(nb, Wb, full, cs, ks, ns, Pb, Mb)
                != band_off[b + 1] - band_off[b]):
            code = 1
            break
        n += Pb
        m += Mb
    # One allocation for all outputs (views of it): per read, a few large arrays
    # freed and allocated again make glibc return and re-fault their pages (about a
    # fifth of a crop's time on a VM); one block of the same size is reused.
    o_mu = 16 * n + 8
    o_cnt = o_mu + 4 * m
    o_val = o_cnt + 2 * m
    blk = np.empty(o_val + nr * cw, np.uint8)
    index = blk[0:8 * n].view(np.int64)
    offsets = blk[8 * n:o_mu].view(np.int64)
    mu = blk[o_mu:o_cnt].view(np.uint32)
    count = blk[o_cnt:o_val].view(np.uint16)
    valid = blk[o_val:].view(np.bool_).reshape((nr, cw))
    offsets[0] = 0
    p = 0
    q = 0
    if code == 0:
        for b in range(b0, b1):
            r0 = b * bh
            nb = min(H, r0 + bh) - r0
            o = band_off[b] - base
            ob = o + 1 + (0 if st[o] & 1 else nb * Wb)
            Pb = _rd(st, ob, nb + 1, nb, 4)
            Mb = _rd(st, ob + 4 * (nb + 1), nb + 1, nb, 4)
            r_a = max(y0, r0) - r0
            r_b = min(y1, r0 + nb) - r0
            g0 = band_rest[b] - band_rest[b0]
            if cs == 2 and ks == 0 and ns == 0:  # the usual widths: constants folded
                p, q, code = _band_rows(st, lo, o, ob, nb, W, Wb, 2, 0, 0, Pb, Mb, r_a,
                                        r_b, r0, y0, x0, x1, g0, valid, index, offsets,
                                        mu, count, p, q)
            else:
                p, q, code = _band_rows(st, lo, o, ob, nb, W, Wb, cs, ks, ns, Pb, Mb,
                                        r_a, r_b, r0, y0, x0, x1, g0, valid, index,
                                        offsets, mu, count, p, q)
            if code:
                break
    if code:
        p = 0
        q = 0
    return valid, index[:p], offsets[:p + 1], mu[:q], count[:q], code


@njit(cache=True, nogil=True, no_cfunc_wrapper=True)
def _num_modes_bands(st, band_off, H, W, bh, cs, ks, ns):
    """``((H, W) uint8 modes per pixel, code)`` of a whole segment's bands ``st``:
    0 invalid, 1 plain, ``k`` (clipped at 255) kept."""
    Wb = (W + 7) // 8
    out = np.zeros((H, W), np.uint8)
    B = band_off.shape[0] - 1
    for b in range(B):
        r0 = b * bh
        nb = min(H, r0 + bh) - r0
        o = band_off[b]
        n1 = nb + 1
        if o < 0 or band_off[b + 1] <= o or band_off[b + 1] > st.shape[0]:
            return out, 1
        full = st[o] & 1
        ob = o + 1 + (0 if full else nb * Wb)
        if ob + 8 * n1 > st.shape[0]:
            return out, 1
        Pb = _rd(st, ob, n1, nb, 4)
        Mb = _rd(st, ob + 4 * n1, n1, nb, 4)
        if Mb < Pb or _band_size(nb, Wb, full, cs, ks, ns, Pb, Mb) != band_off[b + 1] - o:
            return out, 1
        o_col = ob + 8 * n1
        o_k = o_col + cs * Pb
        for r in range(nb):
            y = r0 + r
            for x in range(W):
                out[y, x] = 1 if full else (st[o + 1 + r * Wb + (x >> 3)] >> (7 - (x & 7))) & 1
            i = _rd(st, ob, n1, r, 4)
            ie = _rd(st, ob, n1, r + 1, 4)
            if ie < i or ie > Pb:
                return out, 6
            x = np.int64(0)
            for j in range(i, ie):
                dx = _rd(st, o_col, Pb, j, cs)
                if j == i:
                    x = dx
                elif dx < 1:
                    return out, 2
                else:
                    x += dx
                if x >= W:
                    return out, 3
                out[y, x] = np.uint8(min(_rd(st, o_k, Pb, j, ks), 255))
    return out, 0


@njit(cache=True, nogil=True, no_cfunc_wrapper=True)
def _bad_frame(raw, offs, expected):
    """Index of the first zstd frame in ``raw`` (uint8; frame ``f`` starts at
    ``offs[f] - offs[0]``) whose Frame_Content_Size is not ``expected``, or -1; the
    size it declares (-1: none, or not a zstd frame). What a reader checks before it
    decodes frames into a buffer of the expected size."""
    n = raw.shape[0]
    for f in range(offs.shape[0]):
        p = np.int64(offs[f] - offs[0])
        v = np.int64(-1)
        if (0 <= p and p + 6 <= n and raw[p] == 0x28 and raw[p + 1] == 0xB5
                and raw[p + 2] == 0x2F and raw[p + 3] == 0xFD):
            fhd = raw[p + 4]
            fcs_flag = fhd >> 6
            single = (fhd >> 5) & 1
            did = fhd & 3
            q = p + 5 + (0 if single else 1) + (0, 1, 2, 4)[did]
            size = (1 if single else 0) if fcs_flag == 0 else (0, 2, 4, 8)[fcs_flag]
            if size and q + size <= n:
                v = 0
                for j in range(size):
                    v |= np.int64(raw[q + j]) << (8 * j)
                if size == 2:
                    v += 256
        if v != expected:
            return f, v
    return -1, -1
