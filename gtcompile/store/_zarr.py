"""Zarr v3 backend: a directory store, one sharded array per part.

Layout (see ``docs/format.md``)::

    store.zarr/
        zarr.json              root group; attributes["gtcompile"] names the format
        manifest.json          the committed state (atomically replaced per commit)
        .lock                  the writer's flock (holder pid/host/time inside)
        .staging/              parts being written (renamed into parts/ when complete)
        parts/
            zarr.json          group
            <name>/            one part: a 1-D uint8 array, ONE shard file,
                zarr.json      inner chunks of chunk_bytes, zstd + checksum; the
                c/0            part metadata is in its attributes["gtcompile_part"]

Parts are written directly (the two files zarr-python would write), from chunks
compressed beforehand (see ``ChunkCodec``), in chunk order. Reads go through a small reader of the sharding codec's on-disk layout (shard index
at the end, ``(offset, nbytes)`` uint64 pairs + crc32c) that caches the index per
part and decompresses only the chunks a crop touches; parts whose codecs are not the
ones this module writes are read through zarr-python instead.
"""
from __future__ import annotations

import json
import os
from pathlib import Path

from gtcompile.lazy import on_first_use
from gtcompile.errors import StoreError, StoreFormatError
from gtcompile.store import _safe
from gtcompile.store._codec import CorruptData
from gtcompile.store._files import STAGING, LocalFiles
from gtcompile.store._parts import (STORE_FORMAT, CHUNK_BYTES, MAX_CHUNK_BYTES, ZSTD_MAX_RATIO,
                                    PartMissing, read_ranges, zstd_decompressor)

np = on_first_use("numpy", globals(), "np")

__all__ = ["ZarrBackend"]

_MAX_U64 = 2 ** 64 - 1  # a Python int: numpy compares and fills uint64 with it exactly
_MAX_INT = 2 ** 64 - 1


def _array_json(n: int, shard: int, codec, attributes: dict) -> bytes:
    """The ``zarr.json`` of a part: a 1-D uint8 array of ``n`` bytes in one shard."""
    return json.dumps({
        "shape": [n], "data_type": "uint8",
        "chunk_grid": {"name": "regular", "configuration": {"chunk_shape": [shard]}},
        "chunk_key_encoding": {"name": "default", "configuration": {"separator": "/"}},
        "fill_value": 0,
        "codecs": [{"name": "sharding_indexed", "configuration": {
            "chunk_shape": [codec.chunk],
            "codecs": [{"name": "bytes"},
                       {"name": "zstd", "configuration": {"level": codec.level,
                                                          "checksum": True}}],
            "index_codecs": [{"name": "bytes", "configuration": {"endian": "little"}},
                             {"name": "crc32c"}],
            "index_location": "end"}}],
        "attributes": attributes, "zarr_format": 3, "node_type": "array",
        "storage_transformers": []}, separators=(",", ":"), allow_nan=False).encode()


def part_files(chunks, meta: dict, codec) -> tuple[bytes, list, dict]:
    """``(zarr.json, shard c/0, zarr.json without attributes as a dict)`` of a part
    holding the compressed ``chunks`` (in order) and the part metadata ``meta``; the
    shard as the list of its pieces (the chunks, then the index), which the byte
    layer writes without joining them."""
    import google_crc32c

    n_chunks = max(1, len(chunks))
    n = len(chunks) * codec.chunk
    index = np.full((n_chunks, 2), _MAX_U64, np.uint64)
    sizes = np.fromiter(map(len, chunks), np.uint64, len(chunks))
    if len(chunks):
        index[:len(chunks), 1] = sizes
        index[:len(chunks), 0] = np.cumsum(sizes) - sizes
    raw_index = index.astype("<u8").tobytes()
    tail = raw_index + google_crc32c.value(raw_index).to_bytes(4, "little")
    doc = _array_json(n, n_chunks * codec.chunk, codec, {"gtcompile_part": meta})
    bare = json.loads(_array_json(n, n_chunks * codec.chunk, codec, {}))
    return doc, list(chunks) + [tail], bare


def _group_json(attributes: dict) -> bytes:
    return json.dumps({"zarr_format": 3, "node_type": "group", "attributes": attributes},
                      indent=2).encode()


class ZarrPartReader:
    """Byte ranges of one part's array; see :func:`read_ranges`."""

    def __init__(self, path: Path, meta_json: dict):
        self.path = path
        try:
            self.length = int(meta_json["shape"][0])
            if self.length < 0:
                raise ValueError(self.length)
        except (KeyError, IndexError, TypeError, ValueError):
            raise CorruptData(f"{path}/zarr.json: field shape is "
                              f"{meta_json.get('shape')!r}, not [bytes]") from None
        codecs = meta_json.get("codecs", [])
        self.fast = False
        try:
            sh = codecs[0]
            conf = sh["configuration"]
            inner = [c["name"] for c in conf["codecs"]]
            index = [c["name"] for c in conf["index_codecs"]]
            endian = conf["index_codecs"][0].get("configuration", {}).get("endian", "little")
            shard = int(meta_json["chunk_grid"]["configuration"]["chunk_shape"][0])
            self.chunk = int(conf["chunk_shape"][0])
            self.fast = (len(codecs) == 1 and sh["name"] == "sharding_indexed"
                         and meta_json.get("data_type") == "uint8"
                         and inner == ["bytes", "zstd"] and index == ["bytes", "crc32c"]
                         and endian == "little" and conf.get("index_location") == "end"
                         and shard >= self.length and shard % self.chunk == 0
                         and meta_json.get("chunk_key_encoding", {}).get("name") == "default")
            self.n_chunks = shard // self.chunk
        except (KeyError, IndexError, TypeError, ValueError, ZeroDivisionError):
            try:  # not sharded: zarr-python reads it, chunk by chunk
                self.chunk = int(meta_json["chunk_grid"]["configuration"]["chunk_shape"][0])
            except (KeyError, IndexError, TypeError, ValueError):
                self.chunk = CHUNK_BYTES
        if not 1 <= self.chunk <= MAX_CHUNK_BYTES:
            raise CorruptData(f"{path}/zarr.json: field chunk_shape is {self.chunk} bytes "
                              f"(readers take 1 to {MAX_CHUNK_BYTES})")
        try:
            grid = int(meta_json["chunk_grid"]["configuration"]["chunk_shape"][0])
        except (KeyError, IndexError, TypeError, ValueError):
            raise CorruptData(f"{path}/zarr.json: field chunk_grid is malformed") from None
        # a shard (or chunk) larger than the array holds nothing but would size every
        # index and buffer a reader makes for it
        if not 1 <= grid <= -(-max(self.length, 1) // self.chunk) * self.chunk:
            raise CorruptData(f"{path}/zarr.json: field chunk_grid.chunk_shape is {grid} "
                              f"bytes, larger than the array's {self.length}")
        sep = meta_json.get("chunk_key_encoding", {}).get("configuration", {}).get("separator", "/")
        self.shard_path = path / ("c" + sep + "0" if sep == "/" else "c.0")
        self._fd: int | None = None
        self._index: np.ndarray | None = None
        self._run_lists: tuple | None = None
        self._zarr = None

    @classmethod
    def for_part(cls, files, rel: str, meta_json: dict) -> "ZarrPartReader":
        """The reader of the part folder ``rel`` of a store's byte layer ``files``
        (a :class:`~gtcompile.store._files.LocalFiles`)."""
        return cls(files.path(rel), meta_json)

    # -- file access (a remote reader overrides these three) ---------------------
    def _open(self) -> int:
        if self._fd is None:  # no link followed from parts/ on (see _safe)
            rel = self.shard_path.relative_to(self.path.parent).parts
            try:
                self._fd = _safe.open_in(self.path.parent, rel)
            except (FileNotFoundError, NotADirectoryError):
                raise PartMissing(str(self.shard_path)) from None
            except _safe.LinkError as e:
                raise CorruptData(str(e)) from None
            except StoreError as e:
                raise CorruptData(str(e)) from None
        return self._fd

    def _size(self) -> int:
        """Bytes of the shard file."""
        return os.fstat(self._open()).st_size

    def _pread(self, n: int, offset: int) -> bytes:
        """``n`` bytes of the shard file from ``offset`` (fewer at its end)."""
        return os.pread(self._open(), n, offset)

    # -- fast path -----------------------------------------------------------
    def _load_index(self) -> np.ndarray:
        if self._index is None:
            import google_crc32c

            size = 16 * self.n_chunks + 4
            end = self._size()
            if end < size:
                raise CorruptData(f"shard {self.shard_path} is {end} bytes, shorter than "
                                  f"its index ({size} bytes)")
            raw = self._pread(size, end - size)
            crc = int.from_bytes(raw[-4:], "little")
            if google_crc32c.value(raw[:-4]) != crc:
                raise CorruptData(f"shard index of {self.shard_path} fails its crc32c")
            index = np.frombuffer(raw[:-4], "<u8").reshape(self.n_chunks, 2)
            ok = index[:, 0] != _MAX_U64
            data_end = np.uint64(end - size)
            # (each term on its own first: uint64 sums of hostile values wrap around)
            if (np.any(index[ok, 0] > data_end) or np.any(index[ok, 1] > data_end)
                    or np.any(index[ok, 0] + index[ok, 1] > data_end)):
                raise CorruptData(f"shard index of {self.shard_path} points past the data")
            self._index = index
        return self._index

    def _decode_into(self, i: int, raw, out: np.ndarray, n: int = 1) -> None:
        """Decode the ``n`` frames in ``raw`` (chunks ``i:i+n``, back to back) into
        ``out`` (``n`` chunks)."""
        what = f"chunk {i}" if n == 1 else f"chunks {i}:{i + n}"
        try:
            with zstd_decompressor().stream_reader(raw, read_across_frames=True) as r:
                got = r.readinto(memoryview(out))
        except Exception as e:  # zstandard.ZstdError on bad frames and checksums
            raise CorruptData(f"{what} of {self.shard_path} does not decompress "
                              f"({e})") from None
        if got != out.shape[0]:
            raise CorruptData(f"{what} of {self.shard_path} decompress to {got} bytes, "
                              f"expected {out.shape[0]}")

    def _check_frames(self, c0: int, raw, offs: np.ndarray) -> None:
        """Every frame must say it holds exactly one chunk (decoding into a buffer of
        the expected size would not tell a short one)."""
        from gtcompile.store._kernels import _bad_frame

        j, size = _bad_frame(np.frombuffer(raw, np.uint8), offs, self.chunk)
        if j >= 0:
            raise CorruptData(f"chunk {c0 + j} of {self.shard_path} does not decompress "
                              f"to {self.chunk} bytes (its frame says {size})")

    def _runs(self) -> tuple[list, list, list]:
        """The shard index as Python lists (offsets, sizes, and ``breaks[c]`` = number
        of chunks before ``c`` that are absent or not followed back to back by the
        next), so that a span's one-read check costs no numpy calls."""
        runs = self._run_lists
        if runs is None:
            index = self._load_index()
            offs, sizes = index[:, 0], index[:, 1]
            bad = offs == _MAX_U64
            bad[:-1] |= offs[1:] != offs[:-1] + sizes[:-1]
            breaks = np.concatenate(([0], np.cumsum(bad)))
            runs = self._run_lists = (offs.tolist(), sizes.tolist(), breaks.tolist())
        return runs

    def _span_fast(self, c0: int, c1: int, out: np.ndarray | None = None) -> np.ndarray:
        """Chunks ``c0:c1`` decompressed (into ``out`` when given): one ``pread`` of their
        stored bytes when they lie back to back in the shard (as gtcompile writes them)
        and one zstd call over the frames."""
        offs, sizes, breaks = self._runs()
        ch = self.chunk
        if out is None:
            out = np.empty((c1 - c0) * ch, np.uint8)
        last = c1 - 1
        if breaks[last] == breaks[c0] and offs[last] != _MAX_INT:
            # one read, one decode call: zstd decodes concatenated frames
            start = offs[c0]
            total = offs[last] + sizes[last] - start
            raw = self._pread(total, start)
            if len(raw) != total:
                raise CorruptData(f"{self.shard_path} is shorter than its index says")
            self._check_frames(c0, raw, self._index[c0:c1, 0])
            self._decode_into(c0, raw, out, c1 - c0)
        else:
            for j in range(c1 - c0):
                view = out[j * ch:(j + 1) * ch]
                if offs[c0 + j] == _MAX_INT:
                    view[:] = 0
                    continue
                nb = sizes[c0 + j]
                raw = self._pread(nb, offs[c0 + j])
                if len(raw) != nb:
                    raise CorruptData(f"{self.shard_path} is shorter than its index says")
                self._check_frames(c0 + j, raw, self._index[c0 + j:c0 + j + 1, 0])
                self._decode_into(c0 + j, raw, view)
        return out[:min(c1 * ch, self.length) - c0 * ch]

    # -- generic path (zarr-python) -------------------------------------------
    def _span_zarr(self, c0: int, c1: int, out=None) -> np.ndarray:
        if self._zarr is None:
            import zarr

            try:
                self._zarr = zarr.open_array(str(self.path), mode="r", zarr_format=3)
            except FileNotFoundError:
                raise PartMissing(str(self.path)) from None
        try:
            return np.asarray(self._zarr[c0 * self.chunk:min(c1 * self.chunk, self.length)])
        except FileNotFoundError:
            raise PartMissing(str(self.path)) from None
        except Exception as e:
            raise CorruptData(f"{self.path}: {e}") from None

    def _check_span(self, c0: int, c1: int) -> None:
        """Before chunks ``c0:c1`` are allocated: each is in the shard index, present,
        and their stored bytes can hold them (:data:`ZSTD_MAX_RATIO`)."""
        offs, sizes, _breaks = self._runs()
        if c1 > len(offs):
            raise CorruptData(f"chunks {c0}:{c1} of {self.shard_path} are not in its index "
                              f"of {len(offs)} chunks")
        stored = 0
        for i in range(c0, c1):
            if offs[i] == _MAX_INT:
                raise CorruptData(f"chunk {i} of {self.shard_path} is missing from its "
                                  f"index (gtcompile writes every chunk)")
            stored += sizes[i]
        if (c1 - c0) * self.chunk > ZSTD_MAX_RATIO * stored:
            raise CorruptData(f"chunks {c0}:{c1} of {self.shard_path}: {stored} stored bytes "
                              f"cannot decompress to {(c1 - c0) * self.chunk}")

    def read(self, ranges, scratch=None):
        """One uint8 array per ``(start, stop)`` byte range of the part array: new
        arrays, or with ``scratch`` (see :func:`read_ranges`) views of its buffer.
        Nothing is allocated before the shard index says the bytes are there."""
        if self.fast:
            return read_ranges(ranges, self.chunk, self.length, self._span_fast, scratch,
                               self._check_span)
        self._check_tree()
        return read_ranges(ranges, self.chunk, self.length, self._span_zarr, scratch)

    def _check_tree(self) -> None:
        """(Before zarr-python reads a part.) No link anywhere in the part's folder, and
        nothing in it but folders and regular files: zarr-python opens its files itself
        (blocking, following links), so a FIFO there would hang the read, a device
        never end it."""
        if self._zarr is not None:
            return
        from gtcompile.sources import not_regular_reason

        _safe.check_no_link(self.path)
        for root, dirs, files in os.walk(self.path):
            for n in dirs + files:
                p = Path(root) / n
                if os.path.islink(p):
                    raise CorruptData(_safe._link_message(p))
                reason = None if n in dirs else not_regular_reason(p)
                if reason is not None:
                    raise CorruptData(f"{p} {reason}")

    def close(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)
        self._zarr = None


class ZarrBackend:
    """Zarr v3 store (see module docstring): one code path for a local folder and for
    an fsspec URL. Every byte goes through ``files``, its byte layer
    (:class:`~gtcompile.store._files.LocalFiles` by default, or
    :class:`~gtcompile.store._remote.FsspecFiles`), and parts are read by ``reader``'s
    ``for_part`` (:class:`ZarrPartReader`, or its fsspec twin)."""

    kind = "zarr"
    remote = False
    #: what load_state says of a store location that is a file
    _not_a_folder = "not a directory nor an HDF5 file"

    def __init__(self, path, files=None, reader=None):
        self.files = LocalFiles(path) if files is None else files
        self.path = self.files.location  # a Path, or the URL: what messages name
        self.manifest_path = self.files.path("manifest.json")
        self.parts_dir = self.files.path("parts")
        self.staging = self.files.path(STAGING) if self.files.folders else None
        self._reader = ZarrPartReader if reader is None else reader
        self._array_docs: dict[str, dict] = {}  # part name -> its zarr.json minus attributes
        self._lock = None

    @staticmethod
    def detect(path: Path) -> bool:
        return path.is_dir()

    def exists(self) -> bool:
        return self.files.isfile("manifest.json")

    def is_empty_dir(self) -> bool:
        """True for a directory holding nothing, or only what a writer killed while
        creating the store leaves (its lock, staging area, temporary files)."""
        if not self.files.isdir(""):
            return False
        return all(n == ".lock" or self.files.is_scratch(n) for n in self.files.listdir(""))

    def lock(self):
        self._lock = self.files.lock(".lock", self.path)
        return self._lock

    def check_links(self) -> None:
        """Refuse a store whose own files or folders are symbolic links (naming the
        link): nothing inside a store is followed (``docs/format.md``, trust model)."""
        self.files.check_no_links(["manifest.json", "zarr.json", "parts", "parts/zarr.json",
                                   STAGING, ".lock"])

    def _part_rel(self, name: str) -> str:
        """``parts/<name>``: a part name writers make, inside the store."""
        _safe.part_name(name, f"store {self.path}", "a part")
        return self.files.entry("parts", name)

    def _part_dir(self, name: str):
        return self.files.path(self._part_rel(name))

    def prepare(self) -> None:
        """(Before taking the lock.) Refuse a directory that is not a store (it is never
        touched) and create the store directory."""
        if not self.exists() and self.files.exists("") and not self.is_empty_dir():
            self.load_state()  # raises: what is there is not a store, and is left alone
        self.files.make_root()
        self.check_links()

    # -- state -----------------------------------------------------------------
    def load_state(self) -> dict:
        if self.files.folders and self.files.isdir(""):
            self.check_links()
        try:
            raw = self.files.read("manifest.json")
        except FileNotFoundError:
            not_a_store = StoreFormatError(f"{self.path} is not a gtcompile store "
                                           f"({self._not_a_folder})")
            if self.files.isfile(""):
                raise not_a_store from None
            if not self.files.exists("") or (not self.files.folders
                                             and not self.files.listdir("")):
                raise StoreError(f"{self.path}: no such store") from None
            if not self.files.isdir(""):
                raise not_a_store from None
            if self.is_empty_dir():
                raise StoreError(f"{self.path}: no store there yet (its creation was "
                                 f"interrupted before the first commit, or is under way)")
            what = ("a Zarr hierarchy but not a gtcompile store"
                    if self.files.exists("zarr.json") else "not a gtcompile store")
            raise StoreFormatError(f"{self.path} is {what} (no manifest.json)") from None
        try:
            state = _safe.load_json(raw)
        except ValueError as e:
            raise StoreFormatError(f"{self.files.name('manifest.json')} is not valid JSON "
                                   f"({e})") from None
        return state

    def create(self, manifest: dict, dumps) -> None:
        """(Under the lock.) Make ``manifest`` the state of a new or emptied store."""
        self.files.mkdir("", parents=True)
        self.commit(manifest, dumps)
        self.ensure_layout(manifest, force=True)

    def ensure_layout(self, manifest: dict, *, force: bool = False) -> None:
        """(Under the lock.) Create ``parts/`` and the group ``zarr.json`` files if they
        are missing (a writer killed right after the first manifest leaves none)."""
        self.check_links()
        self.files.mkdir("parts")
        if force or not self.files.isfile("zarr.json"):
            self.files.replace("zarr.json", _group_json({"gtcompile": {
                "format": STORE_FORMAT, "format_version": manifest["format_version"],
                "state": "manifest.json"}}))
        if force or not self.files.isfile("parts/zarr.json"):
            self.files.replace("parts/zarr.json", _group_json({}))

    def commit(self, manifest: dict, dumps) -> None:
        if self._lock is not None:
            self._lock.check()  # a writer that lost its lease writes no manifest
        self.files.replace("manifest.json", dumps(manifest))

    # -- parts -----------------------------------------------------------------
    def _check_part_layout(self) -> None:
        if self.files.folders and not self.files.isdir("parts"):
            raise StoreError(f"{self.path}: not a gtcompile Zarr store (no parts/ directory)")
        if not self.files.folders and not self.files.isfile("parts/zarr.json"):
            raise StoreError(f"{self.path}: not a gtcompile Zarr store (no parts/zarr.json)")
        self.check_links()

    def stage_part(self):
        """The shard ``c/0`` of a part not written yet, as a
        :class:`~gtcompile.store._files.StagedFile` that the store writer appends each
        buffered sample's chunks to (see :meth:`write_part`'s ``staged``); None where
        the byte layer writes whole files only (object storage)."""
        stage = getattr(self.files, "stage", None)
        if stage is None:
            return None
        self._check_part_layout()
        return stage("c/0")

    def write_part(self, name: str, chunks, meta: dict, codec, staged=None) -> dict:
        """Write an immutable part (lock-free) from its compressed chunks (made by
        ``codec``, a zstd :class:`~gtcompile.store._parts.ChunkCodec`); returns the
        backend's manifest entry fields for it.

        The files are exactly what zarr-python writes for a 1-D ``uint8`` array with one
        shard (``sharding_indexed``: inner chunks ``codec.chunk``, ``bytes`` + ``zstd``,
        index ``bytes`` + ``crc32c`` at the end), written directly: the chunks are
        compressed already and nothing is re-encoded here. The shard ``c/0`` is
        written before the array's ``zarr.json``, which completes the part where
        the byte layer writes in place.

        ``staged``: a shard from :meth:`stage_part` that already holds exactly
        ``chunks``, back to back (only their sizes are used then: only the index is
        appended, and the folder published). Its piece and byte counts are checked.
        It stays the caller's to close or abort, whether this returns or raises.
        """
        self._check_part_layout()
        if codec.kind != "zstd":
            raise ValueError(f"a Zarr part needs zstd chunks, got {codec!r}")
        rel = self._part_rel(name)
        doc, shard, bare = part_files(chunks, meta, codec)
        if staged is None:
            self.files.publish(rel, [("c/0", shard), ("zarr.json", doc)])
        else:
            body = shard[:-1]
            if staged.pieces != len(body) or staged.nbytes != sum(map(len, body)):
                raise ValueError(f"part {name}: the staged shard holds {staged.pieces} "
                                 f"chunks ({staged.nbytes} bytes), not this part's "
                                 f"{len(body)}")
            self.files.publish_staged(rel, staged, shard[-1:], [("zarr.json", doc)])
        self._array_docs[name] = bare
        return {"disk": len(doc) + sum(map(len, shard))}

    def raw_chunks(self, name: str, entry: dict, codec, spans) -> list | None:
        """The compressed chunks ``c0:c1`` of each ``(c0, c1)`` in ``spans`` of a part, as
        stored, if they are interchangeable with what ``codec`` writes (else None: the
        caller decodes and re-encodes)."""
        reader = self.part_reader(name, entry)
        try:
            if not reader.fast or reader.chunk != codec.chunk or codec.kind != "zstd":
                return None
            index = reader._load_index()
            out = []
            for c0, c1 in spans:
                if not 0 <= c0 <= c1 <= index.shape[0]:
                    raise CorruptData(f"chunks {c0}:{c1} outside the shard of {reader.shard_path}")
                got = []
                for i in range(c0, c1):
                    off, nb = index[i]
                    if off == _MAX_U64:
                        return None
                    raw = reader._pread(int(nb), int(off))
                    if len(raw) != int(nb):
                        raise CorruptData(f"{reader.shard_path} is shorter than its index says")
                    got.append(raw)
                out.append(tuple(got))
            return out
        finally:
            reader.close()

    def part_exists(self, name: str, entry: dict | None = None) -> bool:
        try:
            return self.files.isfile(f"{self._part_rel(name)}/zarr.json")
        except (OSError, StoreError):
            return False

    def _part_json_path(self, name: str) -> str:
        return str(self.files.path(f"{self._part_rel(name)}/zarr.json"))

    def _part_json(self, name: str) -> dict:
        rel = f"{self._part_rel(name)}/zarr.json"
        path = str(self.files.path(rel))
        try:
            doc = _safe.load_json(self.files.read(rel))
        except FileNotFoundError:
            raise PartMissing(path) from None
        except StoreError as e:  # a link, or not a regular file
            raise CorruptData(str(e)) from None
        except ValueError as e:
            raise CorruptData(f"{path} is not valid JSON ({e})") from None
        if not isinstance(doc, dict):
            raise CorruptData(f"{path} is not a JSON object")
        # parts are immutable: keep what a reader needs (not the big attributes)
        self._array_docs[name] = {k: v for k, v in doc.items() if k != "attributes"}
        return doc

    def part_meta(self, name: str, entry: dict) -> dict:
        """The part metadata JSON of a committed (or just written) part."""
        doc = self._part_json(name)
        try:
            return doc["attributes"]["gtcompile_part"]
        except (KeyError, TypeError):
            raise CorruptData(f"{self._part_json_path(name)} has no "
                              f"attributes.gtcompile_part") from None

    def part_reader(self, name: str, entry: dict):
        doc = self._array_docs.get(name) or self._part_json(name)
        return self._reader.for_part(self.files, self._part_rel(name), doc)

    def remove_parts(self, entries: dict) -> None:
        self.check_links()
        for name in entries:
            self.files.remove(self._part_rel(name))

    def gc(self, manifest: dict) -> list[str]:
        """(Under the lock.) Remove staging leftovers and parts no state refers to
        (entries of the store's own folders, found by listing them, never by a name
        from the manifest; a link is removed itself, never followed)."""
        self.check_links()
        removed = []
        for rel in self.files.scratch():
            self.files.remove(rel)
            removed.append(self.files.name(rel))
        live = manifest["parts"]
        for name in self.files.listdir("parts"):
            rel = f"parts/{name}"
            if name != "zarr.json" and name not in live and "/" not in name \
                    and name not in ("", ".", "..") and self.files.removable(rel):
                self.files.remove(rel)
                removed.append(self.files.name(rel))
        for folder in ("", "parts"):
            for rel in self.files.temporaries(folder):
                self.files.remove(rel)
                removed.append(self.files.name(rel))
        return removed

    @property
    def at_rest(self) -> bool:
        return True  # nothing to consolidate

    def finalize(self, manifest: dict, dumps) -> dict:
        return manifest

    def reopen(self) -> None:
        pass

    def bytes_on_disk(self) -> int:
        return self.files.size()

    def close(self) -> None:
        pass
