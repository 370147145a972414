"""HDF5 backend: one consolidated ``.h5`` file, plus a sidecar while a build runs.

Layout (see ``docs/format.md``)::

    store.h5                   consolidated file, never modified in place:
        attrs: gtcompile_format, format_version, generation
        /manifest              uint8 dataset: the state (JSON, UTF-8)
        /parts/<name>/data     uint8, contiguous: the part's zstd frames back to back
                               (attrs codec="zstd", chunk_bytes, length); parts of
                               early writers: chunked, deflate
        /parts/<name>/index    uint64 (n_chunks, 2): offset and size of each frame
        /parts/<name>/meta     uint8 dataset: the part metadata (JSON, UTF-8)
    store.h5.lock              the writer's flock (removed when the writer closes)
    store.h5.parts/            sidecar, only while a build runs (or after a crash):
        manifest.json          state newer than the .h5 ("base_generation" = the
                               generation of the .h5 it extends)
        <name>.h5              committed parts not yet consolidated (same /parts/<name>
                               layout as in the .h5)
        .tmp-*                 parts being written

A commit writes a part file into the sidecar and then atomically replaces the
sidecar manifest. Closing the writer consolidates: every live part (from the old
``.h5`` and from the sidecar) is copied chunk-for-chunk (``H5Ocopy``) into a new
file written under a temporary name, which then replaces the ``.h5``
(``os.replace``); the sidecar is removed afterwards. A killed writer leaves a
sidecar that readers and the next writer use as the newer state.
"""
from __future__ import annotations

import contextlib
import errno
import json
import os
import time
import uuid
from pathlib import Path

from gtcompile.lazy import on_first_use
from gtcompile.errors import StoreCorruptError, StoreError, StoreFormatError
from gtcompile.store import _fsutil, _safe
from gtcompile.store._codec import CorruptData
from gtcompile.store._lock import WriteLock
from gtcompile.store._parts import (STORE_FORMAT, CHUNK_BYTES, MAX_CHUNK_BYTES, ZSTD_MAX_RATIO,
                                    PartMissing, read_ranges)
from gtcompile.store._zarr import ZarrPartReader

np = on_first_use("numpy", globals(), "np")

__all__ = ["Hdf5Backend"]

#: Frames joined into one write when a part's data is written (~0.5-1.5 MB at a time).
_SLAB_CHUNKS = 64

HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"
#: No deflate stream expands more than this many times its size (~1032:1 at best; the
#: bound ``gtcompile.io`` checks PNG data against): what a chunked dataset's stored
#: bytes are checked against before it is read (:func:`_check_stored`).
DEFLATE_MAX_RATIO = 1100


def _h5py():
    import h5py

    return h5py


def _open_ro(path: Path):
    h5py = _h5py()
    try:
        return h5py.File(path, "r", locking=False)
    except FileNotFoundError:
        raise
    except OSError as e:
        if not path.exists():
            raise FileNotFoundError(str(path)) from None
        raise StoreFormatError(f"{path} is not a readable HDF5 file ({e})") from None


def _node(group, name: str, where: str, *, dataset: bool):
    """``group[name]`` if it is a hard link (never an external or soft link, which
    would lead out of the file) to a dataset (``dataset``) or a group; a dataset must
    keep its bytes in the file (no external storage, not virtual). ``KeyError`` if
    missing; :class:`CorruptData` naming ``where`` otherwise."""
    h5py = _h5py()
    link = group.get(name, getlink=True)
    if link is None:
        raise KeyError(name)
    if not isinstance(link, h5py.HardLink):
        kind = type(link).__name__
        target = getattr(link, "filename", None)
        to = f" to {target}:{link.path}" if target else f" to {getattr(link, 'path', '?')}"
        raise CorruptData(f"{where}/{name} is an HDF5 {kind}{to}; gtcompile follows no "
                          f"links out of a store")
    node = group[name]
    if dataset:
        if not isinstance(node, h5py.Dataset):
            raise CorruptData(f"{where}/{name} is not a dataset")
        if node.external is not None:
            raise CorruptData(f"{where}/{name} keeps its data in external files "
                              f"({', '.join(str(e[0]) for e in node.external)}); gtcompile "
                              f"reads only bytes inside the store")
        if node.is_virtual:
            raise CorruptData(f"{where}/{name} is a virtual dataset (data mapped from "
                              f"other files); gtcompile reads only bytes inside the store")
    elif not isinstance(node, h5py.Group):
        raise CorruptData(f"{where}/{name} is not a group")
    return node


def _json_dataset(group, name: str, payload: bytes):
    arr = np.frombuffer(payload, np.uint8)
    kw = {"compression": "gzip", "compression_opts": 4} if arr.shape[0] > 4096 else {}
    return group.create_dataset(name, data=arr, **kw)


def _check_stored(dset, where: str) -> int:
    """The bytes ``dset`` declares (its shape times its item size), if the bytes the
    file holds for it can be them: all of them for an unfiltered (contiguous or
    compact) dataset, at least ``1 /`` :data:`DEFLATE_MAX_RATIO` of them for a chunked
    one (plus a little: a tiny dataset's chunk costs some bytes of its own). A
    dataset whose chunks or contiguous block were never written reads as its fill
    value, as much of it as the shape says: it is refused here (:class:`CorruptData`
    naming ``where``), before anything is read or allocated for it."""
    n = int(dset.dtype.itemsize)
    for d in dset.shape:
        n *= int(d)
    stored = int(dset.id.get_storage_size())
    if n > (stored if dset.chunks is None else DEFLATE_MAX_RATIO * stored + 4096):
        raise CorruptData(f"{where} claims {n} bytes ({dset.dtype} of shape {dset.shape}), "
                          f"but only {stored} are stored"
                          + ("" if dset.chunks is None else
                             f" (deflate expands {DEFLATE_MAX_RATIO}:1 at most)"))
    return n


def _read_json_dataset(dset, where: str):
    """The JSON document in the 1-D uint8 dataset ``dset`` (``where`` in messages):
    its shape, type and stored size are checked (:func:`_check_stored`) before it is
    read. :class:`CorruptData` for a dataset that cannot hold one; ``ValueError``
    for bytes that are not JSON (:func:`gtcompile.store._safe.load_json`)."""
    if dset.ndim != 1 or dset.dtype != np.uint8:
        raise CorruptData(f"{where} is {dset.dtype} of shape {dset.shape}, not 1-D uint8 "
                          f"(a JSON document)")
    _check_stored(dset, where)
    return _safe.load_json(np.asarray(dset[()]).tobytes())


def _frame_index(group, where: str) -> tuple:
    """``(data, chunk_bytes, length, index)`` of a part stored as zstd frames (see
    :class:`Hdf5FramePartReader`), every number checked before the index is read:
    ``data`` a contiguous 1-D uint8 dataset whose bytes the file holds; ``length``
    (``data.attrs``) no more than its frames can decompress to
    (:data:`~gtcompile.store._parts.ZSTD_MAX_RATIO`); the index ``(n_chunks, 2)``
    integers, no more rows than the data has bytes (every frame takes some), and
    stored (:func:`_check_stored`); each row inside the data. :class:`CorruptData`
    naming the field otherwise."""
    field = "data"
    try:
        data = _node(group, "data", where, dataset=True)
        if data.ndim != 1 or data.dtype != np.uint8:
            raise ValueError(f"{data.dtype} of shape {data.shape}, not 1-D uint8")
        nbytes = int(data.shape[0])
        if data.chunks is not None or (nbytes and data.id.get_offset() is None):
            raise CorruptData(f"{where}: its data are not stored contiguously")
        _check_stored(data, f"{where}/data")
        if nbytes and data.id.get_offset() + nbytes > group.file.id.get_filesize():
            raise CorruptData(f"{where}: its data run past the end of the file")
        field = "data.attrs chunk_bytes"
        chunk = int(data.attrs["chunk_bytes"])
        if not 1 <= chunk <= MAX_CHUNK_BYTES:
            raise ValueError(f"{chunk} bytes (readers take 1 to {MAX_CHUNK_BYTES})")
        field = "data.attrs length"
        length = int(data.attrs["length"])
        if not 0 <= length <= ZSTD_MAX_RATIO * nbytes:
            raise ValueError(f"{length} bytes, but the part's {nbytes} bytes of zstd frames "
                             f"hold at most {ZSTD_MAX_RATIO * nbytes}")
        field = "index"
        idx = _node(group, "index", where, dataset=True)
        n_chunks = -(-length // chunk)
        if idx.shape != (n_chunks, 2) or idx.dtype.kind not in "iu" or idx.dtype.itemsize > 8:
            raise ValueError(f"shape {idx.shape} of {idx.dtype}, {length} bytes in chunks "
                             f"of {chunk} need ({n_chunks}, 2) integers")
        if n_chunks > nbytes:
            raise ValueError(f"{n_chunks} frames cannot fit in the part's {nbytes} bytes")
        _check_stored(idx, f"{where}/index")
        # read only now that its size is known to be what the file holds
        index = np.asarray(idx[()], dtype="<u8")
    except KeyError as e:
        raise CorruptData(f"{where}: field {field} is missing ({e})") from None
    except (ValueError, TypeError, OSError) as e:
        raise CorruptData(f"{where}: field {field} is malformed ({e})") from None
    if np.any(index >= 2 ** 62) or np.any(index[:, 0] + index[:, 1] > nbytes):
        raise CorruptData(f"{where}: field index points past the {nbytes} bytes of data")
    return data, chunk, length, index


@contextlib.contextmanager
def _closing_h5(f, path):
    """``with`` for an h5py file being written: if the writing raised (a disk or file
    size limit: ``OSError``), that error is what propagates, not the RuntimeError
    h5py's close then raises while flushing into the same full disk; a close that
    fails on its own is an ``OSError`` naming ``path`` (what callers report in one
    line), not h5py's RuntimeError."""
    try:
        yield f
    except BaseException:
        try:
            f.close()
        except Exception:  # noqa: BLE001 - the write's own error is the one to report
            pass
        raise
    try:
        f.close()
    except RuntimeError as e:
        raise OSError(errno.EIO, f"cannot write {path} ({e})") from None


def _close_owner(reader) -> None:
    """Close the sidecar file a part reader opened (if any), once."""
    owner, reader._owner = reader._owner, None
    if owner is not None:
        try:
            owner.close()
        except Exception:
            pass


class Hdf5PartReader:
    """Byte ranges of one part's ``data`` dataset."""

    def __init__(self, dset, where: str, owner=None):
        self.dset = dset
        self.where = where
        self._owner = owner  # a sidecar file this reader opened (closed with it)
        if dset.ndim != 1 or dset.dtype != np.uint8:
            raise CorruptData(f"{where}/data is {dset.dtype} of shape {dset.shape}, not "
                              f"1-D uint8")
        self.length = int(dset.shape[0])
        self.chunk = int(dset.chunks[0]) if dset.chunks else CHUNK_BYTES
        if not 1 <= self.chunk <= MAX_CHUNK_BYTES:
            raise CorruptData(f"{where}/data has chunks of {self.chunk} bytes (readers take "
                              f"1 to {MAX_CHUNK_BYTES})")
        stored = dset.id.get_storage_size()
        if self.length > DEFLATE_MAX_RATIO * stored + self.chunk:
            raise CorruptData(f"{where}/data claims {self.length} bytes, but only "
                              f"{stored} are stored")

    def _span(self, c0: int, c1: int) -> np.ndarray:
        try:
            return self.dset[c0 * self.chunk:min(c1 * self.chunk, self.length)]
        except OSError as e:  # filter (gzip/fletcher32) failures
            raise CorruptData(f"{self.where}: chunks {c0}:{c1} cannot be read ({e})") from None

    def read(self, ranges, scratch=None):  # (new arrays; h5py allocates them anyway)
        return read_ranges(ranges, self.chunk, self.length, self._span)

    def close(self) -> None:
        _close_owner(self)


class Hdf5FramePartReader(ZarrPartReader):
    """Byte ranges of a part stored as zstd frames: ``/parts/<name>/data`` (contiguous,
    unfiltered uint8) holds the frames back to back -- byte for byte the inner chunks a
    Zarr part holds -- and ``/parts/<name>/index`` their ``(offset, size)`` rows. Reads
    are one ``pread`` at the dataset's offset in the file plus zstd decoding (the Zarr
    reader's fast path), with none of HDF5's per-selection cost."""

    def __init__(self, group, where: str, owner=None):  # noqa: D107 (no super().__init__)
        data, self.chunk, self.length, index = _frame_index(group, where)
        self.n_chunks = index.shape[0]
        self._nbytes = int(data.shape[0])
        self._base = data.id.get_offset() if self._nbytes else 0
        self.fast = True
        self.path = Path(group.file.filename)
        self.shard_path = where
        # the file HDF5 has open (not a new open of the path, which a consolidation may
        # have replaced since): the dataset offset belongs to that file
        self._fd = os.dup(group.file.id.get_vfd_handle())
        self._index = index
        self._run_lists = None
        self._zarr = None
        self._owner = owner

    def _check_tree(self) -> None:
        pass

    def _open(self) -> int:
        if self._fd is None:
            raise PartMissing(f"{self.shard_path} (reader closed)")
        return self._fd

    def _size(self) -> int:
        return self._nbytes

    def _pread(self, n: int, offset: int) -> bytes:
        n = max(0, min(n, self._nbytes - offset))
        return os.pread(self._open(), n, self._base + offset)

    def _load_index(self) -> np.ndarray:
        return self._index

    def close(self) -> None:
        super().close()
        _close_owner(self)


class Hdf5Backend:
    """HDF5 file store (see module docstring)."""

    kind = "hdf5"

    def __init__(self, path):
        self.path = Path(path)
        self.side = self.path.with_name(self.path.name + ".parts")
        self.side_manifest = self.side / "manifest.json"
        self._main = None
        self._main_gen = 0
        self._from_side = False

    @staticmethod
    def detect(path: Path) -> bool:
        if path.is_file():
            try:
                with open(path, "rb") as f:
                    return f.read(8) == HDF5_SIGNATURE
            except OSError:
                return False
        return not path.exists() and (path.with_name(path.name + ".parts") /
                                      "manifest.json").is_file()

    def exists(self) -> bool:
        return self.path.is_file() or self.side_manifest.is_file()

    def is_empty_dir(self) -> bool:
        return False

    def prepare(self) -> None:
        """(Before taking the lock.) Create the folder the file goes into."""
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def lock(self) -> WriteLock:
        return WriteLock(self.path.with_name(self.path.name + ".lock"), self.path,
                         remove_on_release=True)

    def check_links(self) -> None:
        """Refuse a sidecar (or its manifest) that is a symbolic link, naming it."""
        _safe.check_no_link(self.side)
        _safe.check_no_link(self.side_manifest)

    def _side_part(self, name: str) -> Path:
        """``store.h5.parts/<name>.h5`` for a part name writers make, inside the
        sidecar."""
        _safe.part_name(name, f"store {self.path}", "a sidecar part")
        return _safe.child(self.side, self.side, f"{name}.h5")

    # -- state -----------------------------------------------------------------
    def _close_main(self) -> None:
        main, self._main = self._main, None
        if main is not None:
            try:
                main.close()
            except Exception:
                pass

    def load_state(self) -> dict:
        """The latest committed state: the sidecar manifest if it extends the ``.h5``
        we have open, else the ``.h5``'s own; retried if the ``.h5`` is replaced
        while we look."""
        for _attempt in range(100):
            self._close_main()
            main_state, ino, gen = None, None, 0
            try:
                main = _open_ro(self.path)
            except FileNotFoundError:
                main = None
            if main is not None:
                self._main = main
                ino = os.fstat(main.id.get_vfd_handle()).st_ino
                if main.attrs.get("gtcompile_format") != STORE_FORMAT:
                    raise StoreFormatError(f"{self.path} is an HDF5 file but not a "
                                           f"gtcompile store")
                try:
                    main_state = _read_json_dataset(
                        _node(main, "manifest", str(self.path), dataset=True),
                        f"{self.path}/manifest")
                except CorruptData as e:
                    raise StoreCorruptError(f"store {e}") from None
                except (KeyError, ValueError, OSError) as e:
                    raise StoreFormatError(f"{self.path}: its /manifest cannot be read "
                                           f"({e})") from None
                gen = main_state.get("generation", 0) if isinstance(main_state, dict) else None
                if type(gen) is not int:
                    raise StoreCorruptError(f"store {self.path}: field generation of its "
                                            f"/manifest is {gen!r}, not an integer")
            side_state = None
            self.check_links()
            try:
                side_state = _safe.load_json(_safe.read_in(self.side, ["manifest.json"]))
            except (FileNotFoundError, NotADirectoryError):
                pass
            except ValueError as e:
                raise StoreFormatError(f"{self.side_manifest} is not valid JSON ({e})") from None
            base = None
            if side_state is not None:
                base = side_state.get("base_generation", -1) \
                    if isinstance(side_state, dict) else None
                if type(base) is not int:
                    raise StoreCorruptError(f"store {self.path}: field base_generation of "
                                            f"{self.side_manifest} is {base!r}, not an integer")
            try:
                now = os.stat(self.path).st_ino
            except FileNotFoundError:
                now = None
            if now != ino:
                continue  # the .h5 was replaced after we opened it: look again
            if base is not None and base > gen:
                # the .h5 is still the one we opened, yet the sidecar extends a newer
                # one: not a consolidation under way (that replaces the .h5 before any
                # sidecar names its generation), so look once more, then say so
                if _attempt < 2:
                    time.sleep(0.05)
                    continue
                raise StoreCorruptError(
                    f"store {self.path}: its sidecar {self.side_manifest} extends generation "
                    f"{base}, but {self.path} is generation {gen} (the .h5 is older than the "
                    f"sidecar: restored from a backup, or copied without its newest "
                    f"version); to open the store as {self.path} has it, move {self.side} "
                    f"away (its newer commits are then lost), or put back the .h5 of "
                    f"generation {base}")
            if base == gen:
                self._from_side = True
                state = side_state
            else:
                self._from_side = False
                state = main_state
            if state is None:
                if self.path.exists():
                    raise StoreFormatError(f"{self.path} is not a gtcompile store")
                raise StoreError(f"{self.path}: no such store")
            self._main_gen = gen
            return state
        raise StoreError(f"{self.path}: the store keeps changing while being opened")

    def _write_main(self, manifest: dict, dumps, copy_parts: dict) -> None:
        """Write a new consolidated file holding ``copy_parts`` and replace the .h5."""
        h5py = _h5py()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = _fsutil.tmp_name(self.path)
        try:
            with _closing_h5(h5py.File(tmp, "x", locking=False), tmp) as out:
                out.attrs["gtcompile_format"] = STORE_FORMAT
                out.attrs["format_version"] = manifest["format_version"]
                out.attrs["generation"] = int(manifest["generation"])
                parts = out.create_group("parts")
                for name, entry in copy_parts.items():
                    src, f = self._open_group(name, entry)
                    try:
                        parts.copy(src, parts, name=name)
                    finally:
                        if f is not None:
                            f.close()
                _json_dataset(out, "manifest", dumps(manifest))
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            self._close_main()
            os.replace(tmp, self.path)
        except BaseException:
            _fsutil.remove_path(tmp)
            raise
        _fsutil.fsync_dir(self.path.parent)
        self._main = _open_ro(self.path)
        self._main_gen = int(manifest["generation"])
        self._from_side = False

    def _drop_sidecar(self, names) -> None:
        """Remove the sidecar manifest, then the given part files (then the directory
        if nothing else is left in it)."""
        self.check_links()
        _safe.remove_entry(self.side, self.side_manifest)
        for name in names:
            _safe.remove_entry(self.side, self._side_part(name))
        try:
            self.side.rmdir()
        except OSError:
            pass

    def create(self, manifest: dict, dumps) -> None:
        """(Under the lock.) Make ``manifest`` (no parts) the state of a new or emptied
        store."""
        self._write_main(manifest, dumps, {})
        self._drop_sidecar([])

    def ensure_layout(self, manifest: dict) -> None:
        pass

    def reopen(self) -> None:
        """Reopen the ``.h5`` (in a forked child: HDF5 handles must not cross a fork).
        If it was replaced meanwhile, parts missing from it make the store reload."""
        self._main = None  # the parent's handle: not closed here, not used any more
        try:
            self._main = _open_ro(self.path)
        except FileNotFoundError:
            pass

    def commit(self, manifest: dict, dumps) -> None:
        self.side.mkdir(exist_ok=True)
        self.check_links()
        side = dict(manifest, base_generation=self._main_gen)
        _fsutil.atomic_write_bytes(self.side_manifest, dumps(side))
        self._from_side = True

    @property
    def at_rest(self) -> bool:
        return not self._from_side

    def finalize(self, manifest: dict, dumps) -> dict:
        """Consolidate (if the sidecar holds newer state); returns the new state."""
        if not self._from_side:
            return manifest
        new = dict(manifest)
        new.pop("base_generation", None)
        new["generation"] = int(manifest["generation"]) + 1
        new["parts"] = {name: dict(entry, loc="main") for name, entry in manifest["parts"].items()}
        side_names = [n for n, e in manifest["parts"].items() if e.get("loc") == "side"]
        try:
            self._write_main(new, dumps, manifest["parts"])
        except OSError as e:
            if e.errno not in (errno.ENOSPC, errno.EFBIG, errno.EDQUOT):
                raise
            # everything is committed (the sidecar holds it); only the copy into one
            # file failed, and a rerun meets the same limit unless space is freed
            raise StoreError(
                f"store {self.path}: every sample is committed, but consolidating the "
                f"store into one file failed ({e.strerror or e}): it copies the store "
                f"once, so it needs about {self.bytes_on_disk()} bytes free "
                f"beside it. The store reads correctly as it is ({self.path.name} with "
                f"its {self.side.name} folder); free some space and rerun the build to "
                f"consolidate it (a build of an up-to-date store does that alone)") from None
        self._drop_sidecar(side_names)
        return new

    # -- parts -----------------------------------------------------------------
    def write_part(self, name: str, chunks, meta: dict, codec) -> dict:
        """Write an immutable part into the sidecar from its compressed chunks (zstd
        frames made by ``codec``, a zstd :class:`~gtcompile.store._parts.ChunkCodec`):
        the frames back to back in a contiguous dataset plus their index (see
        :class:`Hdf5FramePartReader`)."""
        h5py = _h5py()
        if codec.kind != "zstd":
            raise ValueError(f"an HDF5 part needs zstd chunks, got {codec!r}")
        self.side.mkdir(exist_ok=True)
        self.check_links()
        final = self._side_part(name)
        tmp = _safe.child(self.side, self.side, f".tmp-{name}-{uuid.uuid4().hex[:8]}.h5")
        sizes = np.array([len(c) for c in chunks], dtype="<u8")
        index = np.stack([np.cumsum(sizes) - sizes, sizes], axis=1).astype("<u8")
        try:
            with _closing_h5(h5py.File(tmp, "x", locking=False), tmp) as f:  # a new file
                g = f.create_group(f"parts/{name}")
                total = int(sizes.sum())
                d = g.create_dataset("data", shape=(total,), dtype=np.uint8)
                # in slabs of _SLAB_CHUNKS frames: joining a part's thousands of frames
                # at once copied the whole part into memory mapped afresh for each part
                pos = 0
                for i in range(0, len(chunks), _SLAB_CHUNKS):
                    slab = np.frombuffer(b"".join(chunks[i:i + _SLAB_CHUNKS]), np.uint8)
                    d[pos:pos + slab.shape[0]] = slab
                    pos += slab.shape[0]
                d.attrs["codec"] = "zstd"
                d.attrs["chunk_bytes"] = codec.chunk
                d.attrs["length"] = len(chunks) * codec.chunk
                g.create_dataset("index", data=index.reshape(-1, 2))
                _json_dataset(g, "meta", json.dumps(meta, separators=(",", ":")).encode())
            fd = os.open(tmp, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            if final.exists():
                raise StoreError(f"part {name} already exists in {self.side}")
            os.rename(tmp, final)
        except BaseException:
            _fsutil.remove_path(tmp)
            raise
        _fsutil.fsync_dir(self.side)
        return {"loc": "side", "disk": final.stat().st_size}

    def raw_chunks(self, name: str, entry: dict, codec, spans) -> list | None:
        """The stored (compressed) chunks ``c0:c1`` of each ``(c0, c1)`` in ``spans`` of a
        part, if they are interchangeable with what ``codec`` writes (zstd frames of
        the same chunk size), else None (the caller decodes and re-encodes)."""
        g, f = self._open_group(name, entry)
        try:
            where = f"{g.file.filename}:/parts/{name}"
            d = _node(g, "data", where, dataset=True)
            if "index" in g:  # zstd frames
                _node(g, "index", where, dataset=True)
                if codec.kind != "zstd" or int(d.attrs.get("chunk_bytes", -1)) != codec.chunk:
                    return None
                d, _chunk, _length, index = _frame_index(g, where)
                index = index.astype(np.int64)
                out = []
                for c0, c1 in spans:
                    if not 0 <= c0 <= c1 <= index.shape[0]:
                        raise CorruptData(f"{g.file.filename}:/parts/{name}: chunks "
                                          f"{c0}:{c1} are not in the part")
                    if c1 == c0:
                        out.append(())
                        continue
                    start = int(index[c0, 0])
                    blob = np.asarray(d[start:int(index[c1 - 1, 0] + index[c1 - 1, 1])])
                    out.append(tuple(bytes(blob[int(o) - start:int(o + n) - start])
                                     for o, n in index[c0:c1]))
                return out
            return None  # a chunked (deflate) part of an early writer: re-encode
        except KeyError:
            raise CorruptData(f"{g.file.filename}:/parts/{name} has no data") from None
        finally:
            if f is not None:
                f.close()

    def _open_group(self, name: str, entry: dict):
        """``(group /parts/<name>, file to close or None)`` of a part: hard links only
        (an HDF5 external link would read another file), a sidecar part file that is
        no symbolic link."""
        _safe.part_name(name, f"store {self.path}", "a part")
        if entry.get("loc", "main") == "main":
            if self._main is None:
                raise PartMissing(f"{self.path} (part {name})")
            try:
                parts = _node(self._main, "parts", f"{self.path}:", dataset=False)
                return _node(parts, name, f"{self.path}:/parts", dataset=False), None
            except KeyError:
                raise PartMissing(f"{self.path}:/parts/{name}") from None
        self.check_links()
        path = self._side_part(name)
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            raise PartMissing(str(path)) from None
        if not os.path.isfile(path) or os.path.islink(path):
            raise CorruptData(_safe._link_message(path) if os.path.islink(path)
                              else f"{path} is not a regular file")
        try:
            f = _open_ro(path)
        except FileNotFoundError:
            raise PartMissing(str(path)) from None
        try:
            fst = os.fstat(f.id.get_vfd_handle())
            if (fst.st_ino, fst.st_dev) != (st.st_ino, st.st_dev):
                raise CorruptData(f"{path} changed while being opened")
            parts = _node(f, "parts", f"{path}:", dataset=False)
            return _node(parts, name, f"{path}:/parts", dataset=False), f
        except KeyError:
            f.close()
            raise CorruptData(f"{path} has no /parts/{name}") from None
        except BaseException:
            f.close()
            raise

    def part_exists(self, name: str, entry: dict | None = None) -> bool:
        try:
            _g, f = self._open_group(name, entry or {"loc": "side"})
        except (PartMissing, CorruptData, StoreFormatError):
            return False
        if f is not None:
            f.close()
        return True

    def part_meta(self, name: str, entry: dict) -> dict:
        g, f = self._open_group(name, entry)
        try:
            where = f"{g.file.filename}:/parts/{name}"
            return _read_json_dataset(_node(g, "meta", where, dataset=True), f"{where}/meta")
        except (KeyError, ValueError, OSError) as e:
            raise CorruptData(f"{g.file.filename}:/parts/{name}: part metadata cannot be "
                              f"read ({e})") from None
        finally:
            if f is not None:
                f.close()

    def part_reader(self, name: str, entry: dict) -> Hdf5PartReader:
        g, f = self._open_group(name, entry)
        where = f"{g.file.filename}:/parts/{name}"
        try:
            dset = _node(g, "data", where, dataset=True)
            if "index" not in g:
                return Hdf5PartReader(dset, where, owner=f)
        except KeyError:
            if f is not None:
                f.close()
            raise CorruptData(f"{g.file.filename}:/parts/{name} has no data") from None
        except BaseException:
            if f is not None:
                f.close()
            raise
        if "index" in g:
            try:
                return Hdf5FramePartReader(g, where, owner=f)
            except BaseException:
                if f is not None:
                    f.close()
                raise
        return Hdf5PartReader(dset, where, owner=f)

    def remove_parts(self, entries: dict) -> None:
        self.check_links()
        for name, entry in entries.items():
            if entry.get("loc") == "side":
                _safe.remove_entry(self.side, self._side_part(name))

    def gc(self, manifest: dict) -> list[str]:
        """(Under the lock.) Remove temporary files, a stale sidecar manifest and sidecar
        parts no state refers to."""
        removed = []
        for p in self.path.parent.glob(f".{self.path.name}.tmp-*"):
            _safe.remove_entry(self.path.parent, p)
            removed.append(str(p))
        self.check_links()
        if not self.side.is_dir():
            return removed
        live = {n for n, e in manifest["parts"].items() if e.get("loc") == "side"}
        for p in self.side.iterdir():
            if p.name == "manifest.json":
                if self._from_side:
                    continue
            elif p.suffix == ".h5" and not p.name.startswith(".") and p.stem in live:
                continue
            _safe.remove_entry(self.side, p)
            removed.append(str(p))
        try:
            self.side.rmdir()
        except OSError:
            pass
        return removed

    def bytes_on_disk(self) -> int:
        return _fsutil.tree_size(self.path) + _fsutil.tree_size(self.side)

    def close(self) -> None:
        self._close_main()
