"""One :class:`~gtcompile.ModeTable` <-> one byte segment (the sample codec).

Both backends store a part as one chunked, compressed byte array holding the
segments of its samples one after the other; this module turns a table into its
segment and decodes any row/column crop of a segment while asking the backend only
for the byte ranges the crop needs. The layout is specified in ``docs/format.md``
(section "Sample segment"); in short, with ``Wb = ceil(W / 8)``, ``P`` kept pixels
and ``M`` mode entries, a segment is these fields back to back:

========  =========  =======  =====================================================
field     values     bytes    content
========  =========  =======  =====================================================
valid     ``H*Wb``   1        ``np.packbits(valid, axis=1)`` (row ``y`` at ``y*Wb``)
rows      ``H+1``    4        ``rp[y]``: kept pixels in rows ``< y``
mrows     ``H+1``    4        ``mp[y]``: mode entries of kept pixels in rows ``< y``
col       ``P``      cs       column ``x``; after the first kept pixel of a row, the
                              step from the previous kept pixel of that row
k         ``P``      ks       modes per kept pixel
count     ``M``      ns       cluster size of each mode
mun       ``M-P``    4        float32 bits of modes 2.. (pixel order), row-wise delta
                              (mod 2**32)
========  =========  =======  =====================================================

Every multi-byte field is stored *byte-plane split* (all low bytes, then all next
bytes, ...; little endian), which is what makes the deltas compress, and each plane
is addressable by value index, so rows ``y0:y1`` of any field are one byte range per
plane. ``cs`` is 2 (4 when ``W > 65536``); ``ks``/``ns`` are the smallest of 1/2/4 that
hold the sample's largest ``k``/``count``.

Mode 1's mean is not stored: in both semantics it is the pixel's own ground-truth
disparity, which every consumer of a table has (the loss needs it for the plain
pixels anyway), and it is half of what a lossless segment would otherwise cost. A
decoded table has NaN there until :func:`fill_mode1` (``Store.read(...,
disparity=d)``) puts the ground truth back.
"""
from __future__ import annotations

import hashlib
from typing import Callable, NamedTuple, Sequence

import numpy as np

from gtcompile.table import ModeTable, TableParams

__all__ = ["SampleMeta", "CorruptData", "encode_table", "decode_table", "decode_num_modes",
           "sample_checksum", "segment_checksum", "segment_layout", "fill_mode1"]


Fetch = Callable[[Sequence[tuple[int, int]]], list]


class CorruptData(Exception):
    """Stored bytes that cannot be what the encoder wrote (the store adds the context)."""


class SampleMeta(NamedTuple):
    """What a reader needs, besides the bytes, to decode one sample's segment.

    ``H, W`` image size in pixels; ``P`` kept pixels; ``M`` mode entries; ``cs, ks, ns``
    byte widths of the col / k / count fields; ``nbytes`` segment length.
    """

    H: int
    W: int
    P: int
    M: int
    cs: int
    ks: int
    ns: int
    nbytes: int


def segment_layout(H: int, W: int, P: int, M: int, cs: int, ks: int, ns: int):
    """``({field: (offset, itemsize, n_values)}, total_bytes)`` of a segment."""
    Wb = (W + 7) // 8
    fields = (("valid", 1, H * Wb), ("rows", 4, H + 1), ("mrows", 4, H + 1), ("col", cs, P),
              ("k", ks, P), ("count", ns, M), ("mun", 4, M - P))
    out, off = {}, 0
    for name, size, n in fields:
        out[name] = (off, size, n)
        off += size * n
    return out, off


def _width(maxval: int) -> int:
    return 1 if maxval <= 0xFF else 2 if maxval <= 0xFFFF else 4


def _row_undelta(d: np.ndarray, ptr: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_row_delta` (before masking) for rows ``ptr`` (local, from 0)."""
    cs = np.cumsum(d, dtype=np.uint64)
    if cs.shape[0] == 0:
        return cs
    base = np.concatenate((np.zeros(1, np.uint64), cs))[ptr[:-1]]
    return cs - np.repeat(base, np.diff(ptr))


def segment_checksum(segment) -> str:
    """Checksum of a sample's segment (what :meth:`Store.verify` compares): BLAKE2b,
    128 bit, hex, over ``b"gtcompile-segment-v2"`` and the segment's bytes."""
    h = hashlib.blake2b(b"gtcompile-segment-v2", digest_size=16)
    h.update(memoryview(np.ascontiguousarray(segment, np.uint8)))
    return h.hexdigest()


def sample_checksum(table: ModeTable) -> str:
    """Stable checksum of what the store keeps of a table: :func:`segment_checksum` of
    its segment. It covers ``valid``, ``index``, ``offsets``, ``count`` and the means
    of modes 2.. bit for bit (NaN payloads and -0.0 count); mode 1's mean is the
    ground truth, not stored, so not covered. Independent of the params, the
    disparity, the backend and the chunking.
    """
    return segment_checksum(encode_table(table)[0])


def encode_table(table: ModeTable) -> tuple[np.ndarray, SampleMeta]:
    """Encode ``table`` into its segment (uint8 ``(nbytes,)``) and decoding metadata.

    One pass of a numba kernel (:func:`gtcompile.store._kernels._encode_fields`) over
    the kept pixels; ``tests/test_store.py`` holds the vectorised numpy oracle.
    """
    from gtcompile.store._kernels import _encode_fields

    H, W = table.shape
    P, M = table.num_kept, table.num_mode_entries
    if P >= 2 ** 32 or M >= 2 ** 32:
        raise ValueError(f"table too large to store: {P} kept pixels, {M} modes (max 2**32-1)")
    offsets = table.offsets
    cs = 2 if W <= 0x10000 else 4
    ks = _width(int(np.max(offsets[1:] - offsets[:-1])) if P else 0)
    ns = _width(int(table.count.max()) if M else 0)
    layout, total = segment_layout(H, W, P, M, cs, ks, ns)
    seg = np.empty(total, np.uint8)
    Wb = (W + 7) // 8
    seg[:H * Wb] = np.packbits(table.valid, axis=1).reshape(-1)
    ok = _encode_fields(table.index, offsets, table.mu.view(np.uint32), table.count, H, W,
                        cs, ks, ns, seg, layout["rows"][0], layout["mrows"][0],
                        layout["col"][0], layout["k"][0], layout["count"][0],
                        layout["mun"][0])
    if not ok:
        raise ValueError("table index is not ascending within the image (not a valid table)")
    return seg, SampleMeta(H, W, P, M, cs, ks, ns, total)


def _gather(fetch: Fetch, base: int, layout: dict, requests) -> list[np.ndarray]:
    """Fetch ``[(field, a, b)]`` value ranges in one backend call.

    Returns one ``(itemsize, b - a)`` uint8 array of byte planes per request.
    """
    ranges, shape = [], []
    for field, a, b in requests:
        off, size, n = layout[field]
        if not 0 <= a <= b <= n:
            raise CorruptData(f"{field} range {a}:{b} outside 0:{n}")
        for j in range(size):
            start = base + off + j * n
            ranges.append((start + a, start + b))
        shape.append((b - a, size))
    got = fetch(ranges)
    out, i = [], 0
    for nval, size in shape:
        planes = got[i:i + size]
        i += size
        for p in planes:
            if p.shape[0] != nval:
                raise CorruptData(f"short read: expected {nval} bytes, got {p.shape[0]}")
        out.append(planes[0].reshape(1, nval) if size == 1 else np.stack(planes))
    return out


def _values(planes: np.ndarray) -> np.ndarray:
    """Little-endian values (int64) of a ``(itemsize, n)`` plane array."""
    size = planes.shape[0]
    return np.ascontiguousarray(planes.T).view(f"<u{size}").reshape(-1).astype(np.int64)


def _clip_crop(crop, H: int, W: int):
    if crop is None:
        return 0, H, 0, W
    try:
        y0, y1, x0, x1 = (int(v) for v in crop)
    except (TypeError, ValueError):
        raise ValueError(f"crop must be (y0, y1, x0, x1), got {crop!r}") from None
    y0, y1 = max(0, y0), min(H, y1)
    x0, x1 = max(0, x0), min(W, x1)
    if y1 < y0 or x1 < x0:
        raise ValueError(f"empty or inverted crop ({y0}, {y1}, {x0}, {x1})")
    return y0, y1, x0, x1


def _rows_and_cols(fetch: Fetch, base: int, meta: SampleMeta, y0: int, y1: int):
    H, W, P, M = meta.H, meta.W, meta.P, meta.M
    layout, total = segment_layout(H, W, P, M, meta.cs, meta.ks, meta.ns)
    if total != meta.nbytes:
        raise CorruptData(f"segment is {meta.nbytes} bytes but its sizes need {total}")
    Wb = (W + 7) // 8
    vbytes, rp, mp = _gather(fetch, base, layout, [("valid", y0 * Wb, y1 * Wb),
                                                  ("rows", y0, y1 + 1), ("mrows", y0, y1 + 1)])
    rp, mp = _values(rp), _values(mp)
    rq = mp - rp
    if (np.any(np.diff(rp) < 0) or np.any(np.diff(rq) < 0) or rp[-1] > P or rq[-1] > M - P
            or rq[0] < 0):
        raise CorruptData("row pointers are not ascending or run past the data")
    return layout, vbytes.reshape(-1), rp, rq


def _unpack_valid(vbytes: np.ndarray, nr: int, Wb: int, x0: int, x1: int) -> np.ndarray:
    """Bool ``(nr, x1 - x0)``: columns ``x0:x1`` of ``nr`` rows packed by ``np.packbits``."""
    rows = vbytes.reshape(nr, Wb)
    b0, b1 = x0 // 8, (x1 + 7) // 8
    bits = np.unpackbits(rows[:, b0:b1], axis=1)
    s = x0 - 8 * b0
    return np.ascontiguousarray(bits[:, s:s + (x1 - x0)]).view(np.bool_)


def fill_mode1(table: ModeTable, disparity: np.ndarray) -> None:
    """Set ``table``'s mode-1 means (in place) to ``disparity`` (float32-cast, the
    table's shape) at its kept pixels: the ground truth that the store does not keep."""
    if table.num_kept:
        d = np.asarray(disparity).reshape(-1)[table.index]
        table.mu[table.offsets[:-1]] = d.astype(np.float32, copy=False)


def decode_table(fetch: Fetch, base: int, meta: SampleMeta, params: TableParams,
                 crop=None, *, check: bool = False, disparity=None) -> ModeTable:
    """Decode the ``crop`` (``(y0, y1, x0, x1)`` clipped like :meth:`ModeTable.crop`;
    ``None`` = all) of the segment at byte ``base`` of a part.

    ``fetch(ranges)`` returns one uint8 array per ``(start, stop)`` byte range of the
    part. Two calls are made: row pointers + valid rows, then the crop rows' fields.
    Mode-1 means are NaN, or taken from ``disparity`` (the whole map, ``(H, W)``,
    already checked by the caller). The result equals ``full_table.crop(*crop)``
    with the same ground truth; inconsistent bytes raise :class:`CorruptData`.
    """
    from gtcompile.store._kernels import DECODE_ERRORS, _decode_rows

    H, W = meta.H, meta.W
    y0, y1, x0, x1 = _clip_crop(crop, H, W)
    layout, vbytes, rp, rq = _rows_and_cols(fetch, base, meta, y0, y1)
    a, b, qa, qb = int(rp[0]), int(rp[-1]), int(rq[0]), int(rq[-1])
    # the rows' byte planes of the four fields, back to back in one buffer
    ranges, starts, pos = [], [], 0
    for field, lo, hi in (("col", a, b), ("k", a, b), ("count", a + qa, b + qb),
                          ("mun", qa, qb)):
        off, size, n = layout[field]
        if not 0 <= lo <= hi <= n:
            raise CorruptData(f"{field} range {lo}:{hi} outside 0:{n}")
        starts.append(pos)
        ranges += [(base + off + j * n + lo, base + off + j * n + hi) for j in range(size)]
        pos += size * (hi - lo)
    pieces = fetch(ranges)
    if any(p.shape[0] != e - s for p, (s, e) in zip(pieces, ranges)):
        raise CorruptData(f"short read of the crop rows' fields ({len(ranges)} ranges)")
    buf = np.concatenate(pieces) if pieces else np.zeros(0, np.uint8)
    index, offsets, mu, count, code = _decode_rows(
        buf, starts[0], meta.cs, starts[1], meta.ks, starts[2], meta.ns, starts[3],
        rp - a, rq - qa, x0, x1, W)
    if code:
        raise CorruptData(DECODE_ERRORS.get(code, f"decode error {code}"))
    valid = _unpack_valid(vbytes, y1 - y0, (W + 7) // 8, x0, x1)
    table = ModeTable(valid, index, offsets, mu.view(np.float32), count, params, check=check)
    if disparity is not None:
        fill_mode1(table, disparity[y0:y1, x0:x1])
    return table


def decode_num_modes(fetch: Fetch, base: int, meta: SampleMeta) -> np.ndarray:
    """``(H, W)`` uint8 modes per pixel (as :meth:`ModeTable.num_modes`), reading only
    the valid mask, the row pointers, the columns and ``k``."""
    H, W = meta.H, meta.W
    layout, vbytes, rp, _rq = _rows_and_cols(fetch, base, meta, 0, H)
    a, b = int(rp[0]), int(rp[-1])
    col, kk = _gather(fetch, base, layout, [("col", a, b), ("k", a, b)])
    x = _row_undelta(_values(col).astype(np.uint64), rp - a).astype(np.int64)
    if x.shape[0] and int(x.max()) >= W:
        raise CorruptData(f"column index beyond the image width {W}")
    rows = np.repeat(np.arange(H, dtype=np.int64), np.diff(rp))
    Wb = (W + 7) // 8
    out = np.unpackbits(vbytes.reshape(H, Wb), axis=1, count=W)
    out.reshape(-1)[rows * W + x] = np.minimum(_values(kk), 255).astype(np.uint8)
    return out
