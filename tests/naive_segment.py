"""The sample segment of docs/format.md §5, field by field with plain numpy: the
oracle of the numba encoders (``encode_table``, ``encode_rows``)."""
import numpy as np


def oracle_segment(table, bh=16):  # docs/format.md §5: "writers use bh = 16"
    """The segment layout of docs/format.md (format 3: row bands, then the low two
    bytes of the stored means as pairs), field by field with plain numpy (the oracle
    of the numba encoder): ``(segment, (cs, ks, ns), band_off, band_rest)``."""
    H, W = table.shape
    P, M = table.num_kept, table.num_mode_entries
    index, offsets = table.index, table.offsets
    k = np.diff(offsets)

    def width(v):
        return 0 if v <= 15 else 1 if v <= 0xFF else 2 if v <= 0xFFFF else 4

    def planes(values, size):
        if size == 0:  # 4-bit values, two to a byte, low nibble first
            v = np.asarray(values, np.uint8)
            v = np.concatenate([v, np.zeros(v.shape[0] % 2, np.uint8)])
            return (v[0::2] | (v[1::2] << 4)).astype(np.uint8)
        a = np.ascontiguousarray(values, dtype=f"<u{size}")
        return a.view(np.uint8).reshape(-1, size).T.reshape(-1)

    def row_delta(v, ptr, op=np.subtract):  # first value of each row raw, then steps
        out = np.array(v, dtype=np.int64)
        for r in range(len(ptr) - 1):
            lo, hi = ptr[r], ptr[r + 1]
            w = np.asarray(v[lo:hi], np.int64)
            out[lo + 1:hi] = op(w[1:], w[:-1])
        return out & 0xFFFFFFFF

    cs, ks = (2 if W <= 0x10000 else 4), width(int(k.max()) if P else 0)
    ns = width(int(table.count.max()) if M else 0)
    rp = np.array([np.count_nonzero(index < y * W) for y in range(H + 1)], np.int64)
    mp = offsets[rp]
    rq = mp - rp
    bits = table.mu.view(np.uint32).astype(np.int64)
    first = np.zeros(M, bool)
    first[offsets[:-1]] = True
    dmu = row_delta(bits[~first], rq, np.bitwise_xor)
    dcol = row_delta(index % max(W, 1), rp)
    vbits = np.packbits(table.valid, axis=1).reshape(H, (W + 7) // 8)
    pieces, band_off, band_rest = [], [0], [0]
    for r0 in range(0, H, bh):
        r1 = min(H, r0 + bh)
        a, b, ma, mb, qa, qb = rp[r0], rp[r1], mp[r0], mp[r1], rq[r0], rq[r1]
        full = bool(table.valid[r0:r1].all())
        band = np.concatenate([
            np.array([1 if full else 0], np.uint8),
            np.zeros(0, np.uint8) if full else vbits[r0:r1].reshape(-1),
            planes(rp[r0:r1 + 1] - a, 4),
            planes(mp[r0:r1 + 1] - ma, 4), planes(dcol[a:b], cs), planes(k[a:b], ks),
            planes(table.count[ma:mb], ns), planes(dmu[qa:qb] >> 16, 2)]).astype(np.uint8)
        pieces.append(band)
        band_off.append(band_off[-1] + band.shape[0])
        band_rest.append(int(qb))
    pieces.append(np.ascontiguousarray(dmu & 0xFFFF, dtype="<u2").view(np.uint8))  # pairs
    seg = np.concatenate(pieces).astype(np.uint8) if pieces else np.zeros(0, np.uint8)
    return seg, (cs, ks, ns), band_off, band_rest
