"""One :class:`~gtcompile.ModeTable` <-> one byte segment (the sample codec).

Both backends store a part as one chunked, compressed byte array holding the
segments of its samples one after the other; this module turns a table into its
segment and decodes any row/column crop of a segment while asking the backend only
for the byte ranges the crop needs. The layout is specified in ``docs/format.md``
(section "Sample segment"); in short, the image rows are cut into *bands* of
``bh`` rows (16), and a segment is its bands one after the other followed by the low
two bytes of all stored means::

    band 0 | band 1 | ... | band B-1 | bytes 0 and 1 of every mode 2..'s stored mean

and each band, with ``nb`` rows, ``Pb`` kept pixels and ``Mb`` mode entries, holds
these fields back to back (``Wb = ceil(W / 8)``):

========  =========  =======  =====================================================
field     values     bytes    content
========  =========  =======  =====================================================
flags     1          1        bit 0: every pixel valid, ``valid`` omitted
valid     ``nb*Wb``  1        ``np.packbits(valid, axis=1)`` of the band's rows
rows      ``nb+1``   4        kept pixels of the band in its rows ``< r``
mrows     ``nb+1``   4        mode entries of those pixels
col       ``Pb``     cs       column ``x``; after the first kept pixel of a row, the
                              step from the previous kept pixel of that row
k         ``Pb``     ks       modes per kept pixel
count     ``Mb``     ns       cluster size of each mode
mhi       ``Mb-Pb``  2        bytes 2 and 3 of the row-wise XOR delta of the
                              float32 bits of modes 2..
========  =========  =======  =====================================================

Every multi-byte field is stored *byte-plane split* (all low bytes, then all next
bytes, ...; little endian), which is what makes the deltas compress; ``ks``/``ns`` 0
means 4-bit values, two to a byte. The low two bytes of the mean deltas are
noise-like: kept apart, at the end of the segment in mode order, they compress on
their own (or, where compression gains nothing, are stored in frames that decode at
memory speed) instead of slowing the decoding of the structured bands. A crop of
rows ``y0:y1`` reads one byte range of bands and one range of the low bytes (often
adjacent: one read). The band directory (each band's byte offset and the modes 2..
before it) is part metadata (the ``bands`` column), so no extra chunk is read to
find them.

Mode 1's mean is not stored: in both semantics it is the pixel's own ground-truth
disparity, which every consumer of a table has (the loss needs it for the plain
pixels anyway), and it is half of what a lossless segment would otherwise cost. A
decoded table has NaN there until :func:`fill_mode1` (``Store.read(...,
disparity=d)``) puts the ground truth back.
"""
from __future__ import annotations

import functools
import hashlib
import operator
from typing import Callable, NamedTuple, Sequence

from gtcompile.lazy import on_first_use
from gtcompile.table import ModeTable, RowModes, TableParams, TableTally, tally_table

np = on_first_use("numpy", globals(), "np")

__all__ = ["SampleMeta", "CorruptData", "BAND_ROWS", "encode_table", "encode_rows",
           "decode_table",
           "decode_num_modes", "sample_checksum", "segment_checksum", "checksum_algorithm",
           "CHECKSUM_ALGORITHM", "band_directory",
           "field_bytes", "fill_mode1"]

#: Rows per band of the segments this version writes (a crop decodes the bands its
#: rows touch; smaller bands cost compression and directory size).
BAND_ROWS = 16

Fetch = Callable[[Sequence[tuple[int, int]]], list]


class CorruptData(Exception):
    """Stored bytes that cannot be what the encoder wrote (the store adds the context)."""


class SampleMeta(NamedTuple):
    """What a reader needs, besides the bytes, to decode one sample's segment.

    ``H, W`` image size in pixels; ``P`` kept pixels; ``M`` mode entries; ``cs, ks, ns``
    byte widths of the col / k / count fields; ``nbytes`` segment length; ``bh`` rows
    per band; ``band_off`` (int64, ``B + 1``) byte offset of each band in the segment
    (the last one: where the low mean planes start); ``band_rest`` (int64, ``B + 1``)
    modes 2.. stored before each band (the last one: all of them, ``M - P``).
    """

    H: int
    W: int
    P: int
    M: int
    cs: int
    ks: int
    ns: int
    nbytes: int
    bh: int
    band_off: np.ndarray
    band_rest: np.ndarray


def band_directory(meta: SampleMeta) -> None:
    """Raise ``ValueError`` unless ``meta``'s band directory fits its sizes (plain
    Python on the ~10 entries: the first read of every sample pays for it)."""
    H, bh = meta.H, meta.bh
    if bh < 1:
        raise ValueError(f"band height {bh} < 1")
    B = -(-H // bh)
    R = meta.M - meta.P
    off, rest = meta.band_off, meta.band_rest
    if getattr(off, "ndim", 1) != 1 or getattr(rest, "ndim", 1) != 1 \
            or len(off) != B + 1 or len(rest) != B + 1:
        raise ValueError(f"band directory has {len(off) - 1} bands, {H} rows of {bh} "
                         f"need {B}")
    off, rest = off.tolist(), rest.tolist()
    if (off[0] != 0 or rest[0] != 0 or rest[-1] != R or R < 0
            or any(a > b for a, b in zip(off, off[1:]))
            or any(a > b for a, b in zip(rest, rest[1:])) or off[-1] + 2 * R != meta.nbytes):
        raise ValueError("band directory does not add up to the segment's sizes")


def _width(maxval: int) -> int:
    """Bytes per value of a field whose largest value is ``maxval`` (0: 4 bits)."""
    return 0 if maxval <= 15 else 1 if maxval <= 0xFF else 2 if maxval <= 0xFFFF else 4


#: Checksum this version writes: XXH3-128, recorded as ``"xxh3-128:<32 hex>"``.
CHECKSUM_ALGORITHM = "xxh3-128"


def checksum_algorithm(recorded: str) -> str:
    """The algorithm of a recorded checksum: ``"xxh3-128"`` for ``"xxh3-128:<hex>"``
    (format 4), ``"blake2b-128"`` for a bare 32-digit hex value (format 3.0)."""
    if isinstance(recorded, str):
        if recorded.startswith("xxh3-128:"):
            return "xxh3-128"
        if len(recorded) == 32 and all(c in "0123456789abcdef" for c in recorded):
            return "blake2b-128"
    raise CorruptData(f"unknown checksum {str(recorded)[:40]!r}")


def segment_checksum(segment, meta: SampleMeta, algorithm: str = CHECKSUM_ALGORITHM) -> str:
    """Checksum of a sample's segment (what :meth:`Store.verify` compares) over a
    domain tag, the band directory (``bh``, then ``band_off`` and ``band_rest`` as
    little-endian int64) and the segment's bytes: ``"xxh3-128:<hex>"`` (XXH3-128,
    tag ``b"gtcompile-segment-v4"``), or with ``algorithm="blake2b-128"`` the bare
    hex BLAKE2b-128 (tag ``b"gtcompile-segment-v3"``) that format 3.0 recorded."""
    parts = (np.asarray([meta.bh], "<i8").tobytes(), np.asarray(meta.band_off, "<i8").tobytes(),
             np.asarray(meta.band_rest, "<i8").tobytes(),
             memoryview(np.ascontiguousarray(segment, np.uint8)))
    if algorithm == "blake2b-128":
        h = hashlib.blake2b(b"gtcompile-segment-v3", digest_size=16)
        for b in parts:
            h.update(b)
        return h.hexdigest()
    if algorithm != CHECKSUM_ALGORITHM:
        raise ValueError(f"unknown checksum algorithm {algorithm!r}")
    import xxhash

    h = xxhash.xxh3_128(b"gtcompile-segment-v4")
    for b in parts:
        h.update(b)
    return "xxh3-128:" + h.hexdigest()


def sample_checksum(table: ModeTable) -> str:
    """Stable checksum of what the store keeps of a table: :func:`segment_checksum` of
    its segment. It covers ``valid``, ``index``, ``offsets``, ``count`` and the means
    of modes 2.. bit for bit (NaN payloads and -0.0 count); mode 1's mean is the
    ground truth, not stored, so not covered. Independent of the params, the
    disparity, the backend and the chunking.
    """
    return segment_checksum(*encode_table(table))


def encode_table(table: ModeTable, band_rows: int = BAND_ROWS, *,
                 tally: TableTally | None = None) -> tuple[np.ndarray, SampleMeta]:
    """Encode ``table`` into its segment (uint8 ``(nbytes,)``) and decoding metadata.

    The row pointers, field widths and band directory come from ``tally`` (the one
    :func:`gtcompile.cluster.window_modes_tallied` returned with this very table: the
    clustering kernel counted them as it wrote the table; only their shape is checked
    here), else from :func:`gtcompile.table.tally_table`, which also checks the table;
    one pass of a numba kernel (:func:`gtcompile.store._kernels._fill_bands`) over the
    kept pixels writes the bytes. ``tests/test_store.py`` holds the numpy oracle.
    """
    from gtcompile.store._kernels import _fill_bands

    H, W = table.shape
    P, M = table.num_kept, table.num_mode_entries
    if P >= 2 ** 32 or M >= 2 ** 32:
        raise ValueError(f"table too large to store: {P} kept pixels, {M} modes (max 2**32-1)")
    if int(band_rows) < 1:
        raise ValueError(f"band_rows must be >= 1, got {band_rows!r}")
    offsets = table.offsets
    if tally is None:
        tally = tally_table(table)
        rp = tally.row_ptr
    else:
        rp = np.ascontiguousarray(tally.row_ptr, dtype=np.int64)
        if (rp.shape != (H + 1,) or rp[0] != 0 or rp[-1] != P or not (rp[1:] >= rp[:-1]).all()
                or offsets.shape != (P + 1,) or table.count.shape != (M,)):
            raise ValueError("the tally given is not this table's")
    mp = offsets[rp]
    seg, lay = _layout(table.valid, rp, mp, tally, int(band_rows))
    m = lay.meta
    _fill_bands(seg, lay.vbits, lay.full, table.index, offsets, table.mu.view(np.uint32),
                table.count, rp, mp, m.band_off, W, m.bh, m.cs, m.ks, m.ns)
    return seg, m


def encode_rows(rows: RowModes, band_rows: int = BAND_ROWS) -> tuple[np.ndarray, SampleMeta]:
    """:func:`encode_table` of a map's modes as the clustering's row pass left them
    (a :class:`~gtcompile.table.RowModes`, from
    :func:`gtcompile.cluster.window_modes_rows`): the same segment and metadata as
    ``encode_table`` of the table they compact into, without the compaction. Their
    row and mode pointers, widths and counts come from ``rows.tally`` (counted by the
    clustering kernels); one pass of :func:`gtcompile.store._kernels._fill_rows`
    writes the bytes."""
    from gtcompile.store._kernels import _fill_rows

    H, W = rows.shape
    rp = np.ascontiguousarray(rows.tally.row_ptr, dtype=np.int64)
    mp = np.ascontiguousarray(rows.mode_ptr, dtype=np.int64)
    pb, mb = rows.row_pb, rows.row_mb
    # what the kernel indexes by, checked per row (O(H)); the kernel checks that each
    # row's modes per pixel add up to its modes
    if (rp.shape != (H + 1,) or mp.shape != (H + 1,) or pb.shape != (H,) or mb.shape != (H,)
            or pb.dtype != np.int64 or mb.dtype != np.int64 or rp[0] != 0 or mp[0] != 0
            or not (H == 0 or _rows_fit(rows, rp, mp, pb, mb))):
        raise ValueError("the rows' pointers are not those of their map and buffers")
    P, M = int(rp[-1]), int(mp[-1])
    if P >= 2 ** 32 or M >= 2 ** 32:
        raise ValueError(f"table too large to store: {P} kept pixels, {M} modes (max 2**32-1)")
    if int(band_rows) < 1:
        raise ValueError(f"band_rows must be >= 1, got {band_rows!r}")
    seg, lay = _layout(rows.valid, rp, mp, rows.tally, int(band_rows))
    m = lay.meta
    if _fill_rows(seg, lay.vbits, lay.full, rows.pix_x, rows.pix_k, rows.mu.view(np.uint32),
                  rows.count, pb, mb, rp, mp, m.band_off, m.bh, m.cs, m.ks, m.ns):
        raise ValueError("the rows' modes per pixel do not add up to their modes")
    return seg, m


def _rows_fit(rows: RowModes, rp, mp, pb, mb) -> bool:
    """Each row's pixels and modes (>= its pixels) lie inside the rows' buffers (the
    ufuncs' reductions called directly: ``ndarray.min`` goes through Python)."""
    dr, dm = rp[1:] - rp[:-1], mp[1:] - mp[:-1]
    lo, hi = np.minimum.reduce, np.maximum.reduce
    return bool(lo(dr) >= 0 and lo(dm - dr) >= 0 and lo(pb) >= 0 and lo(mb) >= 0
                and hi(pb + dr) <= min(rows.pix_x.shape[0], rows.pix_k.shape[0])
                and hi(mb + dm) <= min(rows.mu.shape[0], rows.count.shape[0]))


class _Layout(NamedTuple):
    """What an encoder kernel needs beyond the segment's metadata (which holds the
    band directory and the field widths)."""

    vbits: np.ndarray
    full: np.ndarray
    meta: SampleMeta


@functools.lru_cache(maxsize=64)
def _bands(H: int, bh: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(edges, rows, base)`` of ``H`` rows in bands of ``bh`` (read-only): each band's
    first row and, last, ``H`` (int64 ``(B + 1,)``); each band's rows; and the bytes
    of a band that do not depend on its data (flags, ``rows``, ``mrows``; §5)."""
    edges = np.minimum(np.arange(0, H + bh, bh, dtype=np.int64), H)
    nb = edges[1:] - edges[:-1]
    base = 1 + 8 * (nb + 1)
    for a in (edges, nb, base):
        a.flags.writeable = False
    return edges, nb, base


def _layout(valid, rp, mp, tally: TableTally, bh: int) -> tuple[np.ndarray, _Layout]:
    """The uninitialised segment of a map with ``valid`` (bool (H, W)), ``rp``/``mp``
    (kept pixels / mode entries before each row) and ``tally``, in bands of ``bh``
    rows, and what its encoder needs: the packed valid bits, which bands are all
    valid, the band directory (§5), the field widths and the segment's metadata.
    About 20 numpy calls on arrays of one value per band (twice as many took 0.10 ms
    of a 540x960 map, against 0.05 now), and one pass over ``valid`` where every pixel
    is valid."""
    H, W = valid.shape
    P, M = int(rp[-1]), int(mp[-1])
    Wb = (W + 7) // 8
    cs = 2 if W <= 0x10000 else 4
    ks = _width(tally.k_max)
    ns = _width(tally.count_max)
    edges, nb, base = _bands(H, bh)
    B = nb.shape[0]
    if valid.all():  # no band stores its valid bits (most SceneFlow maps): none packed
        full = np.ones(B, bool)
        vbits = np.zeros((0, Wb), np.uint8)  # never read: every band is full
        size = base
    else:
        full = np.logical_and.reduceat(valid.all(axis=1), edges[:-1])
        vbits = np.packbits(valid, axis=1).reshape(H, Wb)
        size = base + np.where(full, 0, nb * Wb)
    # kept pixels and mode entries before each band, then each band's size (§5)
    rpe, mpe = rp[edges], mp[edges]
    Pb, Mb = rpe[1:] - rpe[:-1], mpe[1:] - mpe[:-1]
    size = size + cs * Pb + _field_size(ks, Pb) + _field_size(ns, Mb) + 2 * (Mb - Pb)
    off = np.empty(B + 1, np.int64)
    off[0] = 0
    np.cumsum(size, out=off[1:])
    rest = mpe - rpe  # modes 2.. before each band; the last: all of them (M - P)
    seg = np.empty(int(off[-1]) + 2 * (M - P), np.uint8)
    meta = SampleMeta(H, W, P, M, cs, ks, ns, int(seg.shape[0]), bh, off, rest)
    return seg, _Layout(vbits, full, meta)


def _field_size(size: int, n):
    """Bytes of fields of ``n`` values of ``size`` bytes (0: 4 bits, two to a byte)."""
    return (n + 1) >> 1 if size == 0 else size * n


def field_bytes(segment: np.ndarray, meta: SampleMeta) -> dict:
    """``{field: uint8 bytes}`` of a segment, each field's bytes of all bands together
    (``flags, valid, rows, mrows, col, k, count, mhi``) plus ``lo`` (the low mean
    bytes): what ``benchmarks/bench_store.py`` compresses field by field to show where
    the bytes go."""
    from gtcompile.store._kernels import _nbytes as nbytes

    H, W, bh = meta.H, meta.W, meta.bh
    Wb = (W + 7) // 8
    sizes: dict = {f: [] for f in ("flags", "valid", "rows", "mrows", "col", "k", "count",
                                   "mhi")}
    for b in range(meta.band_off.shape[0] - 1):
        o = int(meta.band_off[b])
        nb = min(H, (b + 1) * bh) - b * bh
        nv = 0 if segment[o] & 1 else nb * Wb
        ob = o + 1 + nv
        ptr = segment[ob:ob + 8 * (nb + 1)].reshape(2, 4, nb + 1)
        Pb, Mb = (int(v) for v in (ptr[:, :, -1].astype(np.int64)
                                   << (8 * np.arange(4))).sum(axis=1))
        cuts = np.cumsum([o, 1, nv, 4 * (nb + 1), 4 * (nb + 1), meta.cs * Pb,
                          nbytes(meta.ks, Pb), nbytes(meta.ns, Mb), 2 * (Mb - Pb)])
        for name, a, e in zip(sizes, cuts[:-1], cuts[1:]):
            sizes[name].append(segment[a:e])
    out = {f: np.concatenate(v) if v else np.zeros(0, np.uint8) for f, v in sizes.items()}
    out["lo"] = segment[int(meta.band_off[-1]):meta.nbytes]
    return out


def _clip_crop(crop, H: int, W: int):
    if crop is None:
        return 0, H, 0, W
    try:  # integers only: a crop of 0.5 is a mistake, not a row
        y0, y1, x0, x1 = (operator.index(v) for v in crop)
    except (TypeError, ValueError):
        raise ValueError(f"crop must be (y0, y1, x0, x1) of integers, got {crop!r}") from None
    y0, y1 = max(0, y0), min(H, y1)
    x0, x1 = max(0, x0), min(W, x1)
    if y1 < y0 or x1 < x0:
        raise ValueError(f"empty or inverted crop ({y0}, {y1}, {x0}, {x1})")
    return y0, y1, x0, x1


def fill_mode1(table: ModeTable, disparity: np.ndarray) -> None:
    """Set ``table``'s mode-1 means (in place) to ``disparity`` (float32-cast, the
    table's shape) at its kept pixels: the ground truth that the store does not keep."""
    if table.num_kept:
        d = np.asarray(disparity).reshape(-1)[table.index]
        table.mu[table.offsets[:-1]] = d.astype(np.float32, copy=False)


def _check_directory(meta: SampleMeta) -> None:
    """The band directory's lengths, which the kernels index by (its values were
    checked by :func:`band_directory` where the metadata was read, and the kernels
    check every band's size against them)."""
    B = -(-meta.H // meta.bh) if meta.bh > 0 else -1
    if meta.band_off.shape != (B + 1,) or meta.band_rest.shape != (B + 1,):
        raise CorruptData(f"band directory has {meta.band_off.shape[0] - 1} bands, "
                          f"{meta.H} rows of {meta.bh} need {B}")


def _bands_of(meta: SampleMeta, y0: int, y1: int) -> tuple[int, int]:
    """The bands ``b0:b1`` holding rows ``y0:y1`` (none for no rows)."""
    if y1 <= y0:
        return 0, 0
    return y0 // meta.bh, -(-y1 // meta.bh)


def _fetch_bands(fetch: Fetch, base: int, meta: SampleMeta, b0: int, b1: int,
                 means: bool = True):
    """Segment bytes of bands ``b0:b1`` (and, with ``means``, the low mean pairs of their
    modes 2..) in one backend call."""
    off, rest = meta.band_off, meta.band_rest
    ranges = [(base + int(off[b0]), base + int(off[b1]))]
    if means:
        lo = base + int(off[-1])
        ranges.append((lo + 2 * int(rest[b0]), lo + 2 * int(rest[b1])))
    got = fetch(ranges)
    for g, (s, e) in zip(got, ranges):
        if g.shape[0] != e - s:
            raise CorruptData(f"short read: expected {e - s} bytes, got {g.shape[0]}")
    return got


def decode_table(fetch: Fetch, base: int, meta: SampleMeta, params: TableParams,
                 crop=None, *, check: bool = False, disparity=None) -> ModeTable:
    """Decode the ``crop`` (``(y0, y1, x0, x1)`` clipped like :meth:`ModeTable.crop`;
    ``None`` = all) of the segment at byte ``base`` of a part.

    ``fetch(ranges)`` returns one uint8 array per ``(start, stop)`` byte range of the
    part (views that need only live through this call). One call is made: the bands
    of the crop rows and the low mean pairs of their modes. Mode-1 means are
    NaN, or taken from ``disparity`` (the whole map, ``(H, W)``, already checked by
    the caller). The result equals ``full_table.crop(*crop)`` with the same ground
    truth; inconsistent bytes raise :class:`CorruptData`.
    """
    from gtcompile.store._kernels import DECODE_ERRORS, _decode_bands

    H, W = meta.H, meta.W
    y0, y1, x0, x1 = _clip_crop(crop, H, W)
    _check_directory(meta)
    b0, b1 = _bands_of(meta, y0, y1)
    st, lo = _fetch_bands(fetch, base, meta, b0, b1)
    valid, index, offsets, mu, count, code = _decode_bands(
        st, lo, meta.band_off, meta.band_rest, b0, b1, H, W, meta.bh, meta.cs,
        meta.ks, meta.ns, y0, y1, x0, x1)
    if code:
        raise CorruptData(DECODE_ERRORS.get(code, f"decode error {code}"))
    table = ModeTable(valid, index, offsets, mu.view(np.float32), count, params, check=check)
    if disparity is not None:
        fill_mode1(table, disparity[y0:y1, x0:x1])
    return table


def decode_num_modes(fetch: Fetch, base: int, meta: SampleMeta) -> np.ndarray:
    """``(H, W)`` uint8 modes per pixel (as :meth:`ModeTable.num_modes`), reading only
    the bands (not the low mean planes)."""
    from gtcompile.store._kernels import DECODE_ERRORS, _num_modes_bands

    _check_directory(meta)
    B = meta.band_off.shape[0] - 1
    (st,) = _fetch_bands(fetch, base, meta, 0, B, means=False)
    out, code = _num_modes_bands(st, meta.band_off, meta.H, meta.W, meta.bh, meta.cs,
                                 meta.ks, meta.ns)
    if code:
        raise CorruptData(DECODE_ERRORS.get(code, f"decode error {code}"))
    return out
