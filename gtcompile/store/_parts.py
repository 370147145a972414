"""Parts: immutable batches of encoded samples, shared by both backends.

A part is one 1-D uint8 array (the samples' segments back to back, chunked in
:data:`CHUNK_BYTES` and compressed per chunk) plus one JSON document describing
its samples column by column (see ``docs/format.md``, "Part").
"""
from __future__ import annotations

import base64
import bisect
import datetime as _dt
import json
import threading
from typing import Callable, NamedTuple, Sequence

from gtcompile.lazy import on_first_use
from gtcompile.errors import StoreCorruptError, StoreFormatError
from gtcompile.store._codec import (SampleMeta, band_directory, encode_rows, encode_table,
                                    segment_checksum)
from gtcompile.store._keys import validate_key
from gtcompile.table import FORMAT_VERSION, ModeTable, RowModes, TableParams

np = on_first_use("numpy", globals(), "np")

__all__ = ["STORE_FORMAT", "CHUNK_BYTES", "WRITE_CHUNK_BYTES", "MAX_CHUNK_BYTES", "ChunkCodec", "PartMissing", "PartMeta",
           "EncodedSample", "encode_sample", "check_provenance", "assemble_part",
           "read_ranges", "check_version", "now_iso"]

#: The ``format`` field of every store's manifest (both backends; never changes).
STORE_FORMAT = "gtcompile-mode-store"
#: Uncompressed chunk size of parts written by gtcompile 1.0 (readers take a part's
#: own ``chunk_bytes``; this is only the fallback of parts that do not say).
CHUNK_BYTES = 65536
#: Uncompressed size of one chunk of the parts this version writes (the unit of
#: partial reads: a crop decompresses the chunks holding its bands and its low mean
#: bytes, about one chunk more than it needs per range; 24 KiB read crops ~15%
#: faster than 32 KiB for +0.002 B/px, 16 KiB cost more frames than they save).
WRITE_CHUNK_BYTES = 24576
#: Largest chunk a reader decompresses (16x the largest any writer used, 65536): a
#: part whose metadata or array document claims bigger chunks is refused before
#: anything is allocated for it.
MAX_CHUNK_BYTES = 1 << 20
#: zstd level of both backends' structured chunks (level 3 stores them ~7% smaller
#: than level 1 and decodes them slightly faster, for ~0.15 ms more per map).
ZSTD_LEVEL = 3
#: Frame parameters that replace :data:`ZSTD_LEVEL`'s own for one chunk: its strategy
#: (double fast) and window, with match tables sized for a 24 KiB input instead of
#: the 2**16 + 2**15 entries level 3 picks for it (set up for every frame), and
#: 6-byte rather than 5-byte minimum matches. On ``sceneflow_like`` maps' segments
#: (100 maps, 540x960, all of a map's chunks; #12) compression took 1.12 instead of
#: 1.32 ms CPU per map (min of 40 interleaved batches) for 0.3% fewer bytes
#: (146.96 vs 147.38 KB per map); plain level 1 took 1.09 ms for 1.6% more bytes.
#: Any zstd decoder reads these frames (only the encoder's search changes).
ZSTD_TABLES = {"hash_log": 12, "chain_log": 10, "min_match": 6}
#: A chunk whose zstd frame at :data:`ZSTD_LEVEL` is larger than this share of the
#: chunk is written at :data:`FAST_LEVEL` instead: so fast a level that on the
#: noise-like low bytes of the means (about 3/4 of a store) it finds nothing and
#: zstd stores a raw block, which decodes at memory speed (plus the checksum) rather
#: than at ~1 GB/s, for the ~10% that entropy coding saved: the crop's low bytes
#: decode ~5x faster than Huffman-coded and ~2x faster than level -1 (raw literals
#: in compressed blocks) frames, for ~7% more bytes on disk than Huffman coding.
#: Any zstd decoder reads all of them.
RAW_SHARE = 0.85
FAST_LEVEL = -7
#: A chunk of the low mean bytes (see :meth:`ChunkCodec.encode`) whose
#: :data:`FAST_LEVEL` frame is larger than this share of the chunk is stored as that
#: frame without trying :data:`ZSTD_LEVEL`: zstd found no match in it, so the chunk
#: is noise-like and level 3 would only have spent ~0.1 ms to land above
#: :data:`RAW_SHARE` too (on ``sceneflow_like`` maps 2 of 337 chunks would have come
#: out of level 3 at or below it; those are stored ~15% larger). The last chunk of a
#: segment is zero-padded: its frame is measured against the bytes before the padding,
#: which the padding's one long match does not make any less noise-like (measured
#: against the whole chunk, it went on to level 3 in 99 of 100 maps: 0.07 ms per map,
#: 8% of compressing one, to Huffman-code ~9 KB of noise 0.8 KB smaller, 0.5% of a
#: store, and decode that chunk more slowly).
RAWISH_SHARE = 0.97


_LOCAL = threading.local()


def zstd_compressor(level: int, chunk: int = WRITE_CHUNK_BYTES):
    """This thread's ``zstandard`` compressor for ``level`` and inputs of ``chunk``
    bytes (frames with content size and checksum, as the Zarr ``zstd`` codec writes
    them; :data:`ZSTD_LEVEL` with :data:`ZSTD_TABLES`, never larger than the level's
    own). Contexts are reused: creating one per chunk (what numcodecs does) costs
    more than compressing a 24 KiB chunk."""
    cache = getattr(_LOCAL, "cctx", None)
    if cache is None:
        cache = _LOCAL.cctx = {}
    c = cache.get((level, chunk))
    if c is None:
        import zstandard

        if level == ZSTD_LEVEL:
            own = zstandard.ZstdCompressionParameters.from_level(level, source_size=chunk)
            tables = {"hash_log": min(ZSTD_TABLES["hash_log"], own.hash_log),
                      "chain_log": min(ZSTD_TABLES["chain_log"], own.chain_log),
                      "min_match": ZSTD_TABLES["min_match"]}
            params = zstandard.ZstdCompressionParameters.from_level(
                level, source_size=chunk, write_checksum=1, write_content_size=1, **tables)
            c = zstandard.ZstdCompressor(compression_params=params)
        else:
            c = zstandard.ZstdCompressor(level=level, write_checksum=True,
                                         write_content_size=True)
        cache[(level, chunk)] = c
    return c


def zstd_decompressor():
    """This thread's ``zstandard`` decompressor (a reused context, see
    :func:`zstd_compressor`)."""
    d = getattr(_LOCAL, "dctx", None)
    if d is None:
        import zstandard

        d = _LOCAL.dctx = zstandard.ZstdDecompressor()
    return d


class ChunkCodec:
    """How a backend compresses one chunk of a part (picklable, cheap to send).

    ``kind`` ``"zstd"``, the only one: a zstd frame with its content size and checksum,
    what the Zarr v3 ``zstd`` codec writes (the HDF5 backend stores the same frames);
    ``chunk`` uncompressed bytes per chunk. Every sample's segment
    starts on a chunk boundary, so its chunks can be compressed on their own (in a
    worker, before the part exists) and copied between parts without re-encoding.
    Thread-safe (each thread compresses with its own context).
    """

    __slots__ = ("kind", "level", "chunk")

    def __init__(self, kind: str, level: int, chunk: int = WRITE_CHUNK_BYTES):
        if kind != "zstd":
            raise ValueError(f"chunk codec kind must be 'zstd', got {kind!r}")
        if int(chunk) < 1:
            raise ValueError(f"chunk must be >= 1 bytes, got {chunk!r}")
        self.kind, self.level, self.chunk = kind, int(level), int(chunk)

    @property
    def tag(self) -> str:
        """Two codecs with the same tag write interchangeable chunks."""
        return f"{self.kind}/{self.chunk}"

    def __reduce__(self):
        return (ChunkCodec, (self.kind, self.level, self.chunk))

    def __repr__(self) -> str:
        return f"ChunkCodec({self.kind!r}, {self.level}, {self.chunk})"

    def n_chunks(self, nbytes: int) -> int:
        return -(-int(nbytes) // self.chunk)

    def encode(self, segment: np.ndarray, noise_from: int | None = None) -> tuple:
        """Compressed chunks of ``segment`` (uint8), the last one zero-padded to a full
        chunk (so that the next segment starts on a chunk boundary); see
        :data:`RAW_SHARE` for chunks that compress by only a few per cent.

        ``noise_from``: where the low mean bytes start (``meta.band_off[-1]``), if
        known. The chunks wholly after it are compressed at :data:`FAST_LEVEL` first,
        and at :data:`ZSTD_LEVEL` only when that frame shows something to gain
        (:data:`RAWISH_SHARE`); the others at :data:`ZSTD_LEVEL` first. Each chunk is
        compressed twice only where the first frame does not settle it (a
        compressible chunk of low bytes, or a band chunk above :data:`RAW_SHARE`)."""
        c = self.chunk
        n = segment.shape[0]
        full = n // c
        enc = zstd_compressor(self.level, c).compress
        fast = zstd_compressor(FAST_LEVEL, c).compress
        limit = RAW_SHARE * c
        first_noise = n if noise_from is None else -(-int(noise_from) // c)

        def one(data, i: int, used: int = c) -> bytes:
            if i >= first_noise:
                f = fast(data)
                if len(f) > RAWISH_SHARE * used:  # the last chunk: its bytes before the padding
                    return f
                g = enc(data)
                return g if len(g) <= limit else f
            f = enc(data)
            return f if len(f) <= limit else fast(data)

        mv = memoryview(np.ascontiguousarray(segment, np.uint8))
        out = [one(mv[i * c:(i + 1) * c], i) for i in range(full)]
        if n > full * c:
            last = np.zeros(c, np.uint8)
            last[:n - full * c] = segment[full * c:]
            out.append(one(memoryview(last), full, n - full * c))
        return tuple(out)

PART_FORMAT = "gtcompile-mode-part"


class PartMissing(Exception):
    """A part named by a manifest is not (or no longer) on disk."""


def now_iso() -> str:
    return _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="milliseconds")


#: Older majors this version still reads and writes to: 3.x (its SHA-256 source
#: hashes and BLAKE2b segment checksums are checked with those algorithms; the
#: first commit into a 3.0 store makes its manifest 4.0).
READABLE_OLDER_MAJORS = {3: 0}  # major: the newest minor of it this version knows


def check_version(version, what: str, *, for_writing: bool = False) -> None:
    """Refuse a newer major version (and, for writing, a newer minor one)."""
    try:
        major, minor = (int(v) for v in str(version).split("."))
    except ValueError:
        raise StoreFormatError(f"{what} has an unreadable format version {version!r}") from None
    my_major, my_minor = (int(v) for v in FORMAT_VERSION.split("."))
    if major > my_major:
        raise StoreFormatError(f"{what} has format {version}; this gtcompile reads "
                               f"{my_major}.x; upgrade gtcompile")
    if major < my_major and major not in READABLE_OLDER_MAJORS:
        raise StoreFormatError(f"{what} has format {version}, older than this gtcompile "
                               f"reads ({my_major}.x); rebuild it")
    known = my_minor if major == my_major else READABLE_OLDER_MAJORS[major]
    if for_writing and minor > known:
        raise StoreFormatError(f"{what} has format {version}; this gtcompile writes "
                               f"{FORMAT_VERSION} and would lose what {version} adds; "
                               f"upgrade gtcompile to write to it (reading works)")


class EncodedSample(NamedTuple):
    """One sample ready for a part: its segment (uint8 ``(nbytes,)``) and/or its
    compressed chunks (``chunks``, made by the codec tagged ``codec``)."""

    key: str
    segment: np.ndarray | None  # uint8 (nbytes,); None when only the chunks are kept
    meta: SampleMeta
    checksum: str
    provenance: dict
    chunks: tuple | None = None  # compressed chunks (bytes), segment zero-padded
    codec: str | None = None     # ChunkCodec.tag of the chunks

    def chunks_for(self, codec: ChunkCodec) -> tuple:
        """The compressed chunks for ``codec`` (compressed now unless already made)."""
        if self.chunks is not None and self.codec == codec.tag:
            return self.chunks
        if self.segment is None:
            raise ValueError(f"sample {self.key!r}: its chunks were made by {self.codec}, "
                             f"the store needs {codec.tag}, and its segment is gone")
        return codec.encode(self.segment, int(self.meta.band_off[-1]))


def check_provenance(key: str, provenance) -> dict:
    """A plain-JSON copy of ``provenance`` (``None`` -> ``{}``), else ``ValueError``."""
    if provenance is None:
        return {}
    if not isinstance(provenance, dict):
        raise ValueError(f"sample {key!r}: provenance must be a dict, got "
                         f"{type(provenance).__name__}")
    try:
        return json.loads(json.dumps(provenance, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueError(f"sample {key!r}: provenance must be plain JSON (str, int, "
                         f"finite float, bool, None, list, dict): {e}") from None


def encode_sample(key, table, provenance, params: TableParams, *,
                  codec: ChunkCodec | None = None, tally=None) -> EncodedSample:
    """Validate one ``(key, table, provenance)`` and encode it; with ``codec``, also
    compress its chunks and keep only those (what a build worker sends the writer).
    ``table``: a :class:`~gtcompile.ModeTable`, or a build's
    :class:`~gtcompile.table.RowModes` (the same segment, without compacting it
    first: :func:`~gtcompile.store._codec.encode_rows`). ``tally``: the table's own
    :class:`~gtcompile.table.TableTally`, if its producer made one (see
    :func:`~gtcompile.store._codec.encode_table`)."""
    key = validate_key(key)
    rows = isinstance(table, RowModes)
    if not rows and not isinstance(table, ModeTable):
        raise ValueError(f"sample {key!r}: expected a ModeTable, got {type(table).__name__}")
    if table.params != params:
        raise ValueError(f"sample {key!r}: table was built with {table.params.to_dict()}, "
                         f"but the store holds tables built with {params.to_dict()}")
    provenance = check_provenance(key, provenance)
    segment, meta = encode_rows(table) if rows else encode_table(table, tally=tally)
    checksum = segment_checksum(segment, meta)
    if codec is None:
        return EncodedSample(key, segment, meta, checksum, provenance)
    return EncodedSample(key, None, meta, checksum, provenance,
                         codec.encode(segment, int(meta.band_off[-1])), codec.tag)


def assemble_part(name: str, part_id: str, params: TableParams,
                  samples: Sequence[EncodedSample], codec: ChunkCodec) -> tuple[list, dict]:
    """The compressed chunks (``bytes``, in order) and JSON metadata of a part holding
    ``samples`` (in order). Every segment starts on a chunk boundary (``aligned``)."""
    chunks: list = []
    offsets = []
    for s in samples:
        offsets.append(len(chunks) * codec.chunk)
        got = s.chunks_for(codec)
        if len(got) != codec.n_chunks(s.meta.nbytes):
            raise ValueError(f"sample {s.key!r}: {len(got)} chunks for {s.meta.nbytes} bytes")
        chunks.extend(got)
    sizes = [s.meta.nbytes for s in samples]
    meta = {
        "format": PART_FORMAT,
        "format_version": FORMAT_VERSION,
        "name": name,
        "part_id": part_id,
        "params": params.to_dict(),
        "chunk_bytes": codec.chunk,
        "aligned": True,
        "nbytes": len(chunks) * codec.chunk,
        "created": now_iso(),
        "samples": {
            "key": [s.key for s in samples],
            "offset": offsets,
            "nbytes": sizes,
            "shape": [[s.meta.H, s.meta.W] for s in samples],
            "n_kept": [s.meta.P for s in samples],
            "n_modes": [s.meta.M for s in samples],
            "widths": [[s.meta.cs, s.meta.ks, s.meta.ns] for s in samples],
            "bands": [[s.meta.bh, _b64(s.meta.band_off), _b64(s.meta.band_rest)]
                      for s in samples],
            "checksum": [s.checksum for s in samples],
            "provenance": [s.provenance for s in samples],
        },
    }
    return chunks, meta


def _b64(values: np.ndarray) -> str:
    """A band directory array as JSON: base64 of little-endian uint64 (one string per
    sample parses ~10x faster than a list of numbers; 40,000 samples' lists took
    ~0.4 s, which every resume check pays)."""
    return base64.b64encode(np.ascontiguousarray(values, dtype="<u8").tobytes()).decode()


def _unb64(text) -> np.ndarray:
    """Inverse of :func:`_b64` (``ValueError`` on anything else)."""
    if not isinstance(text, str):
        raise ValueError(f"band directory must be a base64 string, got {type(text).__name__}")
    raw = base64.b64decode(text.encode("ascii"), validate=True)
    if len(raw) % 8:
        raise ValueError("band directory is not a whole number of uint64 values")
    out = np.frombuffer(raw, "<u8")
    if out.size and int(out.max()) >= 2 ** 62:
        raise ValueError("band directory value out of range")
    return out.astype(np.int64)


_COLUMNS = ("key", "offset", "nbytes", "shape", "n_kept", "n_modes", "widths", "bands",
            "checksum", "provenance")


def _int(v, field: str, lo: int = 0, hi: int | None = None) -> int:
    """A JSON integer of the part metadata in ``[lo, hi]`` (bool, float, str refused)."""
    if type(v) is not int or v < lo or (hi is not None and v > hi):
        rng = f">= {lo}" if hi is None else f"in [{lo}, {hi}]"
        raise ValueError(f"{field} is {v!r}, not an integer {rng}")
    return v


def max_pixels() -> int:
    """The pixel cap of the disparity readers (:data:`gtcompile.io.MAX_PIXELS`): no
    table of more pixels can have been built, so none is decoded."""
    from gtcompile import io

    return io.max_pixels()


class _SampleColumns:
    """``samples[slot] -> SampleMeta``, built on demand from the JSON columns, each
    value checked (types, ranges, the pixel cap, the band directory against the
    segment's size) before anything is allocated from it."""

    __slots__ = ("_cols", "_cache", "_where")

    def __init__(self, cols, where: str = "part"):
        self._cols = cols
        self._cache: dict = {}
        self._where = where

    def __len__(self) -> int:
        return len(self._cols["key"])

    def __getitem__(self, slot: int) -> SampleMeta:
        got = self._cache.get(slot)
        if got is not None:
            return got
        c = self._cols
        field = "shape"
        try:
            H, W = c["shape"][slot]
            H, W = _int(H, "H"), _int(W, "W")
            if H * W > max_pixels():
                raise ValueError(f"{H}x{W} is more pixels than any disparity map read "
                                 f"({max_pixels()}, gtcompile.io.MAX_PIXELS)")
            field = "widths"
            cs, ks, ns = c["widths"][slot]
            if cs not in (2, 4) or ks not in (0, 1, 2, 4) or ns not in (0, 1, 2, 4) \
                    or not all(type(v) is int for v in (cs, ks, ns)):
                raise ValueError(f"{[cs, ks, ns]} are not field widths")
            field = "n_kept"
            P = _int(c["n_kept"][slot], "n_kept", 0, H * W)
            field = "n_modes"
            M = _int(c["n_modes"][slot], "n_modes", P)
            field = "nbytes"
            nbytes = _int(c["nbytes"][slot], "nbytes")
            field = "bands"
            bh, off, rest = c["bands"][slot]
            got = SampleMeta(H, W, P, M, cs, ks, ns, nbytes, _int(bh, "band height", 1),
                             _unb64(off), _unb64(rest))
            band_directory(got)
        except (TypeError, ValueError, IndexError) as e:
            raise StoreCorruptError(f"{self._where}: part metadata field {field} of slot "
                                    f"{slot} is malformed ({e})") from None
        self._cache[slot] = got
        return got


class PartMeta:
    """Parsed, validated metadata of one part (immutable once written)."""

    __slots__ = ("name", "params", "nbytes", "chunk_bytes", "aligned", "keys", "offset",
                 "samples", "checksum", "provenance", "raw")

    def __init__(self, raw: dict, where: str):
        field = "format"
        try:
            if not isinstance(raw, dict) or raw.get("format") != PART_FORMAT:
                got = raw.get("format") if isinstance(raw, dict) else type(raw).__name__
                raise StoreFormatError(f"{where} is not a gtcompile part (format {got!r})")
            check_version(raw.get("format_version"), where)
            field = "samples"
            cols = raw["samples"]
            n = len(cols["key"])
            if any(type(cols[c]) is not list or len(cols[c]) != n for c in _COLUMNS):
                raise ValueError("sample columns are not lists of equal length")
            self.name = str(raw["name"])
            field = "params"
            self.params = TableParams.from_dict(raw["params"])
            field = "nbytes"
            self.nbytes = _int(raw["nbytes"], "nbytes")
            field = "chunk_bytes"
            self.chunk_bytes = _int(raw["chunk_bytes"], "chunk_bytes", 1, MAX_CHUNK_BYTES)
            self.aligned = raw.get("aligned") is True
            field = "samples.key"
            self.keys = cols["key"]
            for k in self.keys:
                validate_key(k)
            field = "samples.checksum"
            if not all(type(v) is str for v in cols["checksum"]):
                raise ValueError("a checksum is not a string")
            field = "samples.provenance"
            if not all(type(v) is dict for v in cols["provenance"]):
                raise ValueError("a provenance is not an object")
            self.checksum = cols["checksum"]
            self.provenance = cols["provenance"]
            field = "samples.offset"
            self.offset = [_int(v, "offset") for v in cols["offset"]]
            ends = [o + _int(nb, "nbytes") for o, nb in zip(self.offset, cols["nbytes"])]
            if n and max(ends) > self.nbytes:
                raise ValueError(f"sample bytes run past the part's {self.nbytes} bytes")
            self.samples = _SampleColumns(cols, where)
        except StoreFormatError:
            raise
        except (KeyError, TypeError, ValueError, IndexError, AttributeError) as e:
            raise StoreCorruptError(f"{where}: part metadata field {field} is malformed "
                                    f"({e})") from None
        self.raw = raw

    def __len__(self) -> int:
        return len(self.keys)


#: No zstd frame decompresses to more than this many times its size (an RLE block,
#: the densest zstd has, is 4 bytes for 128 KiB): what a reader checks the stored
#: bytes of a chunk span against before it allocates the span's output.
ZSTD_MAX_RATIO = 32768


def read_ranges(ranges: Sequence[tuple[int, int]], chunk: int, length: int,
                read_span: Callable, scratch: Callable[[int], np.ndarray] | None = None,
                check_span: Callable[[int, int], None] | None = None) -> list:
    """Serve byte ranges of a chunked array by reading whole chunk spans.

    The chunks the ranges touch are merged into maximal runs of consecutive chunks;
    ``read_span(c0, c1)`` must return bytes ``[c0*chunk, min(c1*chunk, length))``.
    Each chunk is thus read at most once per call. With ``scratch(n)`` (a reusable
    buffer of at least ``n`` bytes), the spans are decoded into it with
    ``read_span(c0, c1, out)`` and the results are views of it, valid until the
    buffer's next use. ``check_span(c0, c1)``, if given, is called for every span
    before anything is allocated for it (and raises if its stored bytes cannot hold
    it).
    """
    want = []
    for s, e in ranges:
        if not 0 <= s <= e <= length:
            raise ValueError(f"byte range {s}:{e} outside the part's {length} bytes")
        if e > s:
            want.append((s // chunk, (e - 1) // chunk + 1))
    spans: list[list[int]] = []
    for c0, c1 in sorted(want):
        if spans and c0 <= spans[-1][1]:
            spans[-1][1] = max(spans[-1][1], c1)
        else:
            spans.append([c0, c1])
    if check_span is not None:
        for c0, c1 in spans:
            check_span(c0, c1)
    if scratch is None:
        bufs = [read_span(c0, c1) for c0, c1 in spans]
    else:
        buf = scratch(sum(c1 - c0 for c0, c1 in spans) * chunk)
        bufs, pos = [], 0
        for c0, c1 in spans:
            n = (c1 - c0) * chunk
            bufs.append(read_span(c0, c1, buf[pos:pos + n]))
            pos += n
    starts = [c0 for c0, _ in spans]
    out = []
    empty = np.zeros(0, np.uint8)
    for s, e in ranges:
        if e <= s:
            out.append(empty)
            continue
        i = bisect.bisect_right(starts, s // chunk) - 1
        o = spans[i][0] * chunk
        out.append(bufs[i][s - o:e - o])
    return out
