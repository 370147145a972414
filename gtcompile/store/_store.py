"""The store API: :func:`open_store`, :class:`Store`, :class:`StoreWriter`,
:func:`write_part` / :class:`PartInfo` (distributed builds).

State model (both backends, details in ``docs/format.md``):

* The data live in immutable *parts*; the *manifest* (one JSON document) maps every
  sample key to ``(part, slot)`` and holds the params, failures and timestamps.
* A commit writes new parts first and then atomically replaces the manifest, so a
  writer killed at any moment leaves the previous or the next committed state,
  never a mix; unreferenced parts and temporary files are garbage collected by the
  next writer.
* A reader loads the manifest once (``refresh()`` reloads it) and never writes or
  locks. Parts the writer stops referencing (replaced samples, compaction) are
  deleted right after the commit that drops them; a reader that already opened such
  a part keeps reading it (POSIX unlink semantics), and one that had not opens the
  newer manifest and retries, so it sees the newer committed state.
"""
from __future__ import annotations

import collections
import dataclasses
import json
import os
import re
import uuid
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator

from gtcompile.lazy import on_first_use
from gtcompile.errors import StoreCorruptError, StoreError, StoreFormatError
from gtcompile.cluster import valid_mask
from gtcompile.store._codec import (CorruptData, _clip_crop, decode_num_modes, decode_table,
                                    fill_mode1, segment_checksum, checksum_algorithm)
from gtcompile.store._keys import validate_key, validate_part_id
from gtcompile.store._parts import (STORE_FORMAT, ZSTD_LEVEL, ChunkCodec, EncodedSample,
                                    PartMeta, PartMissing, assemble_part, check_provenance,
                                    check_version, encode_sample, now_iso)
from gtcompile.store._safe import part_name
from gtcompile.store._zarr import ZarrBackend
from gtcompile.locations import STORE_BACKENDS, is_url, names_hdf5, store_format
from gtcompile.params import params_text
from gtcompile.table import FORMAT_VERSION, ModeTable, TableParams, as_disparity

np = on_first_use("numpy", globals(), "np")

__all__ = ["open_store", "Store", "StoreWriter", "write_part", "PartInfo", "chunk_codec",
           "store_exists", "bytes_on_disk"]

#: Default part size limits of a writer (a part is flushed when either is reached).
PART_SAMPLES = 256
PART_BYTES = 256 << 20
#: A flush compacts once this many parts are "small" (under half of both limits).
COMPACT_SMALL_PARTS = 16
_READERS = 256  # part readers (open files) a store keeps


def chunk_codec(kind: str) -> ChunkCodec:
    """The chunk codec a writer of a ``"zarr"`` / ``"hdf5"`` store compresses with (what
    a build worker passes to ``encode_sample(..., codec=)``)."""
    if kind == "zarr":
        return ChunkCodec("zstd", ZSTD_LEVEL)
    if kind == "hdf5":
        return ChunkCodec("zstd", ZSTD_LEVEL)
    raise ValueError(f"backend must be 'zarr' or 'hdf5', got {kind!r}")


def _version() -> str:
    from gtcompile.version import __version__

    return __version__


def _dumps(manifest: dict) -> bytes:
    return json.dumps(manifest, separators=(",", ":"), allow_nan=False).encode()


def _new_manifest(params: TableParams, generation: int) -> dict:
    now = now_iso()
    return {"format": STORE_FORMAT, "format_version": FORMAT_VERSION,
            "generation": int(generation), "params": params.to_dict(), "created": now,
            "updated": now, "created_with": _version(), "gtcompile_version": _version(),
            "parts": {}, "samples": {}, "failures": {}}


_KEY_OK = re.compile(r"[^/\\\x00]+(?:/[^/\\\x00]+)*\Z")
_KEY_DOTS = re.compile(r"(?:\A|/)\.\.?(?:/|\Z)")


def _check_key(key, where, field: str) -> None:
    """A key read from a store: the rules of :func:`validate_key` (a fast regular
    expression for the common case, the function itself for the message)."""
    if type(key) is str and _KEY_OK.match(key) and not _KEY_DOTS.search(key):
        return
    try:
        validate_key(key)
    except ValueError as e:
        raise StoreCorruptError(f"store {where}: manifest field {field} holds an invalid "
                                f"key ({e})") from None
    raise StoreCorruptError(f"store {where}: manifest field {field} holds an invalid key "
                            f"{key!r}")  # pragma: no cover (the two rules agree)


def _check_manifest(state: dict, where) -> None:
    """Everything of a manifest read from disk that names something: part names (they
    become paths), keys (sources are looked up by them), ``[part, slot]`` entries
    (indices), part entry sizes. A store may come from anywhere; nothing in it is
    used before it passed these checks."""
    parts = state["parts"]
    for name, entry in parts.items():
        part_name(name, f"store {where}", "manifest field parts")
        if not isinstance(entry, dict):
            raise StoreCorruptError(f"store {where}: manifest field parts[{name!r}] is not "
                                    f"an object")
        for f in ("n", "nbytes", "disk"):
            v = entry.get(f, 0)
            if type(v) is not int or v < 0:
                raise StoreCorruptError(f"store {where}: manifest field parts[{name!r}].{f} "
                                        f"is {v!r}, not a non-negative integer")
        loc = entry.get("loc", "main")
        if loc not in ("main", "side"):
            raise StoreCorruptError(f"store {where}: manifest field parts[{name!r}].loc is "
                                    f"{loc!r}, not 'main' or 'side'")
    samples = state["samples"]
    if not _samples_ok(samples, parts):  # the slow loop only to name what is wrong
        for key, v in samples.items():
            _check_key(key, where, "samples")
            if (type(v) is not list or len(v) != 2 or type(v[0]) is not str
                    or type(v[1]) is not int or v[1] < 0):
                raise StoreCorruptError(f"store {where}: manifest field samples[{key!r}] is "
                                        f"{v!r}, not [part name, slot >= 0]")
            if v[0] not in parts:
                raise StoreCorruptError(f"store {where}: manifest field samples[{key!r}] "
                                        f"names part {v[0]!r}, which manifest field parts "
                                        f"does not list")
    if not _keys_ok(state["failures"]):
        for key in state["failures"]:
            _check_key(key, where, "failures")


_NUL_TO_SLASH = bytes.maketrans(b"\x00", b"/")
_DOT_COMPONENT = re.compile(rb"/\.\.?/")


def _keys_ok(keys) -> bool:
    """Whether every key passes :func:`validate_key`, decided by a few byte scans of
    all keys joined (NUL, which no valid key holds, between them, then turned into
    ``/``: a bad key is then a ``//``, a backslash or a ``/./`` or ``/../`` of the
    whole) instead of a Python loop over the keys."""
    keys = list(keys)
    if not keys:
        return True
    if not all(type(k) is str for k in keys):
        return False
    try:
        b = "\x00".join(keys).encode("utf-8")
    except UnicodeEncodeError:  # lone surrogates: let validate_key name the key
        return False
    if b.count(b"\x00") != len(keys) - 1:
        return False
    j = b"/" + b.translate(_NUL_TO_SLASH) + b"/"
    return (b"//" not in j and b"\\" not in j
            and (b"/." not in j or _DOT_COMPONENT.search(j) is None))


def _samples_ok(samples: dict, parts: dict) -> bool:
    """Whether every key is valid and every entry is ``[listed part, int slot >= 0]``
    (whole-column checks; see :func:`_keys_ok`)."""
    if not samples:
        return True
    vals = list(samples.values())
    if set(map(type, vals)) != {list} or set(map(len, vals)) != {2}:
        return False
    names = {v[0] for v in vals}
    slots = [v[1] for v in vals]
    return (set(map(type, names)) == {str} and names <= parts.keys()
            and set(map(type, slots)) == {int} and min(slots) >= 0 and _keys_ok(samples))


def _validate_state(state: Any, where, *, for_writing: bool = False,
                    check: bool = True) -> TableParams:
    if not isinstance(state, dict) or state.get("format") != STORE_FORMAT:
        got = state.get("format") if isinstance(state, dict) else type(state).__name__
        raise StoreFormatError(f"{where} is not a gtcompile store (format {got!r})")
    check_version(state.get("format_version"), f"store {where}", for_writing=for_writing)
    try:
        params = TableParams.from_dict(state["params"])
        for field in ("parts", "samples", "failures"):
            if not isinstance(state[field], dict):
                raise TypeError(f"{field} is not an object")
        if type(state["generation"]) is not int:
            raise TypeError(f"generation is {state['generation']!r}, not an integer")
    except (KeyError, TypeError, ValueError) as e:
        raise StoreCorruptError(f"store {where}: its manifest is malformed ({e})") from None
    if check:
        _check_manifest(state, where)
    return params


def _params_text(p: TableParams) -> str:
    return params_text(p, "compact")


_ATOMS = frozenset((str, int, float, bool, type(None)))


def _json_copy(v):
    """A fresh copy of a JSON value (much faster than ``copy.deepcopy``); one nested
    too deeply for Python's recursion (as a store's JSON can be, up to what the
    parser takes) is copied without recursing (:func:`_json_copy_flat`)."""
    try:
        return _json_copy_fast(v)
    except RecursionError:
        return _json_copy_flat(v)


def _json_copy_fast(v):
    t = type(v)
    if t is dict:
        return {k: x if type(x) in _ATOMS else _json_copy_fast(x) for k, x in v.items()}
    if t is list:
        return [x if type(x) in _ATOMS else _json_copy_fast(x) for x in v]
    return v


def _json_copy_flat(v):
    """:func:`_json_copy` with a stack of its own instead of recursion."""
    def empty(x):
        return {} if type(x) is dict else [] if type(x) is list else x

    top = empty(v)
    todo = [(v, top)] if top is not v else []
    while todo:
        src, dst = todo.pop()
        items = src.items() if type(src) is dict else enumerate(src)
        for k, x in items:
            c = empty(x)
            if type(dst) is dict:
                dst[k] = c
            else:
                dst.append(c)
            if c is not x:
                todo.append((x, c))
    return top


def _select_backend(path, format: str | None):
    if format is not None and format not in STORE_BACKENDS:
        raise ValueError(f"format must be 'zarr', 'hdf5' or None, got {format!r}")
    if is_url(path):  # the fsspec side is imported for a URL only
        from gtcompile.store._remote import HDF5_URL_MESSAGE, RemoteZarrBackend, parse_location

        remote, where = parse_location(path)
        if remote:  # an fsspec URL (file:// URLs come back as local paths)
            if format == "hdf5" or names_hdf5(where):
                raise StoreError(HDF5_URL_MESSAGE.format(url=where))
            return RemoteZarrBackend(where)
    else:  # what parse_location gives a path
        where = path if isinstance(path, (str, os.PathLike)) else str(path)
    path = Path(where)
    if ZarrBackend.detect(path):
        on_disk = "zarr"
    elif _hdf5_backend().detect(path):
        on_disk = "hdf5"
    elif path.exists():
        raise StoreFormatError(f"{path} is not a gtcompile store (neither a Zarr store "
                               f"directory nor an HDF5 file)")
    else:
        on_disk = None
    if on_disk and format and on_disk != format:
        raise StoreError(f"{path} holds a {on_disk} store, but format={format!r} was asked")
    # a new store: the name's rule, the one the build applies (locations.store_format;
    # given the name as passed, so "x.h5/" is a Zarr folder and ".h5" an HDF5 file)
    kind = on_disk or store_format(os.fspath(where), format)
    return (ZarrBackend if kind == "zarr" else _hdf5_backend())(path)


def _remote():
    """The fsspec side of the store (:mod:`gtcompile.store._remote`), imported for a
    URL only: a local store never loads it (nor fsspec)."""
    from gtcompile.store import _remote as remote

    return remote


def _hdf5_backend():
    """The HDF5 backend class, imported when a location is not a Zarr store (a Zarr
    store's reader and writer, an up-to-date rebuild's among them, never load it)."""
    from gtcompile.store._hdf5 import Hdf5Backend

    return Hdf5Backend


def store_exists(location) -> bool:
    """Whether anything is at the store location ``location`` (a local path: a file
    or folder of that name; an fsspec URL: an object or prefix), as a build asks
    before it plans. A location as :func:`parse_location` returns it.

    A local folder holding nothing, or only what a writer killed while creating the
    store left (its lock, staging area, temporary files), holds no store yet: False,
    as the writer sees it (it creates the store there, under the lock)."""
    if not is_url(location):
        if not os.path.exists(location):
            return False
        path = Path(location)
        return not (ZarrBackend.detect(path) and ZarrBackend(path).is_empty_dir())
    b = _remote().RemoteZarrBackend(location)
    return b.fs.exists(b.root)


def bytes_on_disk(location) -> int:
    """Bytes the store at ``location`` takes: a local file's size, or the sizes of a
    local folder's regular files summed (no link followed or counted, unreadable
    entries skipped); for an fsspec URL, its objects summed (0 if there is none)."""
    if is_url(location):
        return _remote().RemoteZarrBackend(location).bytes_on_disk()
    path = os.fspath(location)
    if os.path.isfile(path):
        return os.path.getsize(path)
    total = 0
    stack = [path]
    while stack:
        try:
            it = os.scandir(stack.pop())
        except OSError:
            continue
        with it:
            for e in it:
                try:
                    if e.is_dir(follow_symlinks=False):
                        stack.append(e.path)
                    elif e.is_file(follow_symlinks=False):
                        total += e.stat(follow_symlinks=False).st_size
                except OSError:
                    pass
    return total


def open_store(path, mode: str = "r", *, params: TableParams | None = None,
               format: str | None = None, overwrite: bool = False,
               part_samples: int = PART_SAMPLES, part_bytes: int = PART_BYTES):
    """Open a mode store.

    Parameters
    ----------
    path : str or path-like
        A Zarr v3 directory (``*.zarr``) or an HDF5 file (``*.h5``/``*.hdf5``); or the
        fsspec URL of a Zarr store on object storage (``s3://bucket/x.zarr``,
        ``gs://...``, ``memory://...``; see ``docs/scale.md``: the writer lock is then
        a lease object, and HDF5 URLs are refused). ``file://`` URLs are local paths.
    mode : {"r", "a", "w"}
        ``"r"``: read only (no lock, never writes). ``"a"``: write, creating the store
        if missing. ``"w"``: like ``"a"`` with ``overwrite=True``.
    params : TableParams, optional
        Required to create a store. For an existing one, must equal the params it was
        built with (else :class:`StoreError`, unless ``overwrite``). In mode ``"r"``
        it is an expectation that is checked.
    format : {"zarr", "hdf5"}, optional
        Backend of a new store (default: from the suffix, ``.h5``/``.hdf5`` -> HDF5,
        else Zarr). An existing store is opened as what is on disk.
    overwrite : bool
        Empty an existing store (under the lock) and rebuild it with ``params``.
    part_samples, part_bytes : int
        A writer writes its buffer as a new part when it holds this many samples or
        this many encoded bytes.

    Returns
    -------
    Store or StoreWriter

    Raises
    ------
    StoreError
        No store at ``path`` (mode ``"r"``), params mismatch, wrong ``format``.
    StoreFormatError
        Not a gtcompile store, or a newer major format (or, for writing, a newer minor).
    StoreLockedError
        Another live process writes the store (or, for a URL, holds an unexpired
        lease on it).
    """
    if mode == "r":
        if overwrite:
            raise ValueError("overwrite=True needs mode 'a' or 'w', got mode 'r'")
        store = Store(_select_backend(path, format))
        if params is not None and params != store.params:
            store.close()
            raise StoreError(f"store {path} was built with {_params_text(store.params)}; "
                             f"you asked for {_params_text(params)}")
        return store
    if mode not in ("a", "w"):
        raise ValueError(f"mode must be 'r', 'a' or 'w', got {mode!r}")
    if params is not None and not isinstance(params, TableParams):
        raise ValueError(f"params must be a TableParams, got {type(params).__name__}")
    if int(part_samples) < 1 or int(part_bytes) < 1:
        raise ValueError(f"part_samples and part_bytes must be >= 1, got {part_samples!r} "
                         f"and {part_bytes!r}")
    return StoreWriter._open(_select_backend(path, format), params,
                             overwrite=overwrite or mode == "w",
                             part_samples=int(part_samples), part_bytes=int(part_bytes))


class Store:
    """Read access to a mode store (what :func:`open_store` returns in mode ``"r"``).

    A snapshot of the last committed state at open (or :meth:`refresh`) time. Keys are
    the disparity files' paths relative to the dataset root, POSIX separators.

    Cheap to open; not thread-safe (open one per thread). Usable after ``fork``
    (the child reopens its files) and picklable (unpickling reopens the path), so
    DataLoader workers of either start method can share one.

    Examples
    --------
    >>> with gtcompile.open_store("sceneflow.zarr") as store:          # doctest: +SKIP
    ...     table = store.read("TRAIN/A/0000/left/0006.pfm", crop=(0, 288, 100, 676))
    """

    _writable = False

    def __init__(self, backend, state: dict | None = None):
        self._backend = backend
        self._closed = False
        self._pid = os.getpid()
        self._metas: dict[str, PartMeta] = {}
        self._readers: collections.OrderedDict = collections.OrderedDict()
        self._scratch_buf: np.ndarray | None = None
        try:
            self._set_state(backend.load_state() if state is None else state)
        except BaseException:
            backend.close()
            raise

    # -------------------------------------------------------------- state
    def _set_state(self, state: dict, *, check: bool = True) -> None:
        """``check=False`` only for a state this writer made itself (its commits): one
        read from disk is always checked (:func:`_check_manifest`)."""
        self._params = _validate_state(state, self._backend.path, check=check)
        self._state = state
        self._sorted: list[str] | None = None
        self._live_of: dict | None = None  # the state _live_counts counts

    def _live(self) -> "collections.Counter":
        """Samples per part of the current state, counted once per state (a writer's
        commit hands the next state's on: recounting 40,000 samples at every flush
        cost ~20 ms each time). Do not modify it."""
        if self._live_of is not self._state:
            self._live_counts = collections.Counter(
                v[0] for v in self._state["samples"].values())
            self._live_of = self._state
        return self._live_counts

    def _reset_handles(self) -> None:
        for reader in self._readers.values():
            try:
                reader.close()
            except Exception:
                pass
        self._readers.clear()
        self._pid = os.getpid()

    def refresh(self) -> None:
        """Reload the last committed state (a reader sees newer commits after this)."""
        self._check_open()
        if self._writable:
            return
        self._reset_handles()
        self._set_state(self._backend.load_state())

    def _scratch(self, n: int) -> np.ndarray:
        """``n`` bytes of the buffer reads decompress into (reused: one large allocation
        per store instead of one, and its page faults, per read; the decoders copy
        what they keep, and a store is used by one thread)."""
        buf = self._scratch_buf
        if buf is None or buf.shape[0] < n:
            buf = self._scratch_buf = np.empty(max(n, 1 << 20), np.uint8)
        return buf[:n]

    def _check_open(self) -> None:
        if self._closed:
            raise StoreError(f"store {self._backend.path} is closed")
        if os.getpid() != self._pid:  # forked (e.g. a DataLoader worker): own files
            self._reset_handles()
            self._backend.reopen()

    @property
    def path(self) -> "Path | str":
        """The store's local path (a :class:`~pathlib.Path`), or its URL (a ``str``) for
        a store on object storage."""
        return self._backend.path

    @property
    def backend(self) -> str:
        """``"zarr"`` or ``"hdf5"``."""
        return self._backend.kind

    @property
    def at_rest(self) -> bool:
        """False while an HDF5 store's newest state is in its sidecar, not yet
        consolidated into the ``.h5`` (it reads the same either way; closing a writer
        consolidates it)."""
        return bool(self._backend.at_rest)

    @property
    def params(self) -> TableParams:
        """The :class:`TableParams` every table in the store was built with."""
        return self._params

    @property
    def format_version(self) -> str:
        return str(self._state["format_version"])

    # -------------------------------------------------------------- keys
    def keys(self) -> list[str]:
        """Sorted list of the sample keys."""
        if self._sorted is None:
            self._sorted = sorted(self._state["samples"])
        return list(self._sorted)

    def __len__(self) -> int:
        return len(self._state["samples"])

    def __contains__(self, key) -> bool:
        return key in self._state["samples"]

    def __iter__(self) -> Iterator[str]:
        return iter(self.keys())

    # -------------------------------------------------------------- parts
    def _entry(self, name: str) -> dict:
        try:
            return self._state["parts"][name]
        except KeyError:
            raise StoreCorruptError(f"store {self.path}: the manifest maps a sample to part "
                                    f"{name!r} but lists no such part") from None

    def _meta(self, name: str) -> PartMeta:
        """The metadata of part ``name``, checked (:class:`PartMeta`) and built with the
        store's params: the manifest's params are what every table of the store is
        decoded and compared with, so a part whose own differ (a part copied in from
        another store, or edited) is refused like any other part that does not match
        its manifest."""
        meta = self._metas.get(name)
        if meta is None:
            raw = self._backend.part_meta(name, self._entry(name))
            meta = PartMeta(raw, f"store {self.path}, part {name}")
            if meta.params != self._params:
                raise StoreCorruptError(
                    f"store {self.path}, part {name}: part metadata field params is "
                    f"{_params_text(meta.params)}, but the manifest's params are "
                    f"{_params_text(self._params)} (the part was not built for this store)")
            self._metas[name] = meta
        return meta

    def _reader(self, name: str):
        reader = self._readers.get(name)
        if reader is None:
            reader = self._backend.part_reader(name, self._entry(name))
            self._readers[name] = reader
            while len(self._readers) > _READERS:
                self._readers.popitem(last=False)[1].close()
        else:
            self._readers.move_to_end(name)
        return reader

    def _drop_part(self, name: str) -> None:
        self._metas.pop(name, None)
        reader = self._readers.pop(name, None)
        if reader is not None:
            reader.close()

    def _locate(self, key) -> tuple[str, int]:
        try:
            name, slot = self._state["samples"][key]
        except KeyError:
            raise KeyError(f"{key!r} is not in store {self.path}") from None
        except (TypeError, ValueError):
            raise StoreCorruptError(f"store {self.path}: malformed manifest entry for "
                                    f"{key!r}") from None
        return str(name), int(slot)

    def _run(self, key, fn):
        """``fn(meta, slot, reader)`` for ``key``'s part, with the error context and the
        retry on a part a writer removed since our snapshot."""
        self._check_open()
        for attempt in range(3):
            name, slot = self._locate(key)
            try:
                meta = self._meta(name)
                if not 0 <= slot < len(meta) or meta.keys[slot] != key:
                    raise CorruptData(f"slot {slot} of the part does not hold this key")
                return fn(meta, slot, self._reader(name))
            except PartMissing as e:
                self._drop_part(name)
                if self._writable or attempt == 2:
                    raise StoreCorruptError(f"store {self.path}: part {name} holding {key!r} "
                                            f"is missing ({e})") from None
                self.refresh()
            except CorruptData as e:
                raise StoreCorruptError(f"store {self.path}: sample {key!r} (part {name}) is "
                                        f"corrupt: {e}") from None

    # -------------------------------------------------------------- reads
    def read(self, key: str, *, crop=None, disparity=None) -> ModeTable:
        """The table of ``key``, or of its ``crop = (y0, y1, x0, x1)`` (half-open, clipped
        to the image like :meth:`ModeTable.crop`, whose result it equals).

        Only the chunks holding rows ``y0:y1`` of the sample are read and decompressed.
        The table has ``valid`` (so ``num_modes()`` works) but, without ``disparity``,
        no disparity.

        The store does not repeat the ground truth: mode 1's mean of a kept pixel is
        its own disparity. Pass ``disparity``, the sample's whole map ``(H, W)`` as
        :func:`gtcompile.io.read_disparity` returns it (not cropped), to get those
        means filled in; it must be valid exactly where the table is (else
        :class:`StoreError`); the table then carries it (the crop of it), as one of
        :func:`gtcompile.window_modes` does, so ``modes(y, x)`` of a plain pixel gives
        its disparity. Without it those means are NaN (``ModeTable.with_disparity``
        fills them later).
        """
        if disparity is not None:
            disparity = as_disparity(disparity)

        def fn(meta, slot, reader):
            sm = meta.samples[slot]
            box = _clip_crop(crop, sm.H, sm.W)  # bad crops are the caller's ValueError
            if disparity is not None and disparity.shape != (sm.H, sm.W):
                raise ValueError(f"disparity for {key!r} must be the whole map of shape "
                                 f"{(sm.H, sm.W)}, got {disparity.shape}")
            try:
                table = decode_table(lambda r: reader.read(r, self._scratch),
                                     meta.offset[slot], sm, self._params, box,
                                     check=crop is None)
            except ValueError as e:
                raise CorruptData(f"decoded table breaks an invariant ({e})") from None
            if disparity is not None:
                y0, y1, x0, x1 = box
                d = disparity[y0:y1, x0:x1]
                if not np.array_equal(valid_mask(d, self._params.max_disp), table.valid):
                    raise StoreError(f"store {self.path}: the disparity given for {key!r} is "
                                     f"not the one its table was built from (valid pixels "
                                     f"differ); rebuild the store if the file changed")
                fill_mode1(table, d)
                table = table.with_disparity(d)  # plain pixels' modes() give ([d], [0])
            return table
        return self._run(key, fn)

    def __getitem__(self, key: str) -> ModeTable:
        return self.read(key)

    def num_modes(self, key: str) -> np.ndarray:
        """``(H, W)`` uint8 modes per pixel of ``key`` (0 invalid, 1 uni-modal, K, clipped
        at 255), reading neither the means nor the counts."""
        def fn(meta, slot, reader):
            try:
                return decode_num_modes(lambda r: reader.read(r, self._scratch),
                                        meta.offset[slot], meta.samples[slot])
            except (ValueError, IndexError) as e:
                raise CorruptData(str(e)) from None
        return self._run(key, fn)

    def shape(self, key: str) -> tuple[int, int]:
        """``(H, W)`` of ``key``'s disparity map (from metadata; reads no data)."""
        return self._run(key, lambda meta, slot, reader: (meta.samples[slot].H,
                                                          meta.samples[slot].W))

    def provenance(self, key: str) -> dict:
        """The provenance dict stored with ``key`` (a copy)."""
        return self._run(key, lambda meta, slot, reader: _json_copy(meta.provenance[slot]))

    def provenance_all(self, *, copy: bool = True) -> dict[str, dict]:
        """``{key: provenance}`` of every sample, sorted by key (one metadata read per
        part; the build's resume check). ``copy=False``: the store's own dicts, for a
        caller that only reads them (the build's plan; copying was a third of an
        up-to-date rebuild's planning)."""
        self._check_open()
        for attempt in range(3):
            try:
                out = {}
                samples = self._state["samples"]
                for key in self.keys():
                    name, slot = samples[key]
                    meta = self._meta(name)
                    if not slot < len(meta) or meta.keys[slot] != key:
                        raise StoreCorruptError(
                            f"store {self.path}: manifest field samples[{key!r}] is "
                            f"[{name!r}, {slot}], but slot {slot} of part {name} "
                            f"{'does not exist' if slot >= len(meta) else 'holds another key'}"
                            f" (the part has {len(meta)} samples)")
                    prov = meta.provenance[slot]
                    out[key] = _json_copy(prov) if copy else prov
                return out
            except PartMissing as e:
                if self._writable or attempt == 2:
                    raise StoreCorruptError(f"store {self.path}: a part is missing ({e})") from None
                self.refresh()
            except CorruptData as e:
                raise StoreCorruptError(f"store {self.path}: {e}") from None

    def failures(self) -> dict[str, str]:
        """``{key: message}`` of the samples whose build failed (``--keep-going``)."""
        return {k: str(v.get("message", "")) if isinstance(v, dict) else str(v)
                for k, v in sorted(self._state["failures"].items())}

    def info(self) -> dict[str, Any]:
        """Summary: format version, backend, params, counts, bytes on disk, times."""
        s = self._state
        live = self._live()
        return {
            "path": str(self.path),
            "backend": self.backend,
            "format_version": s["format_version"],
            "params": dict(s["params"]),
            "samples": len(s["samples"]),
            "failures": len(s["failures"]),
            "parts": len(s["parts"]),
            "stored_bytes": int(sum(e.get("nbytes", 0) * live[n] / max(e.get("n", 1), 1)
                                    for n, e in s["parts"].items())),
            "bytes_on_disk": self._backend.bytes_on_disk(),
            "created": s.get("created"),
            "updated": s.get("updated"),
            "gtcompile_version": s.get("gtcompile_version"),
            "created_with": s.get("created_with"),
            "generation": int(s["generation"]),
        }

    def verify(self, key: str) -> None:
        """Decode ``key`` completely and raise :class:`StoreCorruptError` unless its
        checksum (written at commit time) and the table invariants hold."""
        def fn(meta, slot, reader):
            sm = meta.samples[slot]
            off = meta.offset[slot]
            seg = reader.read([(off, off + sm.nbytes)], self._scratch)[0]
            want = meta.checksum[slot]  # checked with the algorithm it was made with
            got = segment_checksum(seg, sm, checksum_algorithm(want))
            if got != want:
                raise CorruptData(f"checksum mismatch: stored {meta.checksum[slot]}, the "
                                  f"data give {got}")
            try:
                decode_table(lambda ranges: [seg[a:b] for a, b in ranges], 0, sm,
                             self._params, None, check=True)
            except (ValueError, IndexError) as e:
                raise CorruptData(f"decoded table breaks an invariant ({e})") from None
        self._run(key, fn)

    def verify_all(self, keys: Iterable[str] | None = None) -> dict[str, str]:
        """:meth:`verify` every key (or ``keys``); ``{key: problem}`` of the bad ones."""
        bad = {}
        for key in (self.keys() if keys is None else keys):
            try:
                self.verify(key)
            except (StoreCorruptError, KeyError) as e:
                bad[key] = str(e)
        return bad

    # -------------------------------------------------------------- lifetime
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._reset_handles()
        self._metas.clear()
        self._scratch_buf = None
        self._backend.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def __reduce__(self):
        # a reader pickles as "open this path again" (DataLoader workers, dask)
        return (open_store, (str(self.path), "r"))

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"{len(self)} samples"
        kind = "writer" if self._writable else "read-only"
        return f"<{type(self).__name__} {self.path} ({self.backend}, {state}, {kind})>"


def _split(samples: list[EncodedSample], max_samples: int, max_bytes: int):
    group, nbytes = [], 0
    for s in samples:
        if _starts_part(len(group), nbytes, s, max_samples, max_bytes):
            yield group
            group, nbytes = [], 0
        group.append(s)
        nbytes += s.meta.nbytes
    if group:
        yield group


def _starts_part(n: int, nbytes: int, s: EncodedSample, max_samples: int,
                 max_bytes: int) -> bool:
    """Whether ``s`` goes into a new part after one holding ``n`` samples of ``nbytes``
    (how :func:`_split` groups a flush's samples, and :class:`_Stage` follows it)."""
    return n > 0 and (n >= max_samples or nbytes + s.meta.nbytes > max_bytes)


class _Stage:
    """The shard of one part that a flush will write, staged ahead (the backend's
    ``stage_part``): the keys whose chunks it holds, in order, where each one's
    chunks start in it, and their bytes (uncompressed, as :func:`_split` counts
    them)."""

    __slots__ = ("file", "keys", "starts", "nbytes")

    def __init__(self, file):
        self.file, self.keys, self.starts, self.nbytes = file, [], [], 0


class _Staged:
    """What a buffered sample keeps of a compressed chunk once the chunk is in a staged
    shard: its size (all that a staged part's index needs; :meth:`StoreWriter._restore`
    reads the bytes back where a flush writes its parts whole). Not bytes-like: no
    path can write it as data."""

    __slots__ = ("n",)

    def __init__(self, n: int):
        self.n = n

    def __len__(self) -> int:
        return self.n


def _is_staged(enc: EncodedSample) -> bool:
    return bool(enc.chunks) and isinstance(enc.chunks[0], _Staged)


class StoreWriter(Store):
    """Write access (the single writer); what :func:`open_store` returns in mode
    ``"a"``/``"w"``. Holds the store's write lock until :meth:`close`.

    ``put``/``delete``/``record_failure`` are buffered; :meth:`flush` commits them
    atomically (after it returns, all of it survives ``kill -9``). The read methods
    inherited from :class:`Store` see the committed state, not the buffer.

    Where the backend can (a local Zarr store: ``stage_part``), each new sample's
    chunks are written to the shard of the part the next flush writes as the sample
    is buffered (the buffer keeps only their sizes), and that shard is made durable
    as it grows: the flush then only completes it, instead of writing and syncing the
    whole part at once (what a build's end waited for), and the buffer holds no part's
    bytes. A flush whose parts are not the staged ones (a buffered sample replaced or
    deleted, a staging write failed) reads the staged chunks back and writes its
    parts whole, as without staging; so does a flush retried after one that raised.
    What is stored is the same either way.
    """

    _writable = True

    def __init__(self, backend, lock, state: dict, *, part_samples: int = PART_SAMPLES,
                 part_bytes: int = PART_BYTES, compact_small_parts: int = COMPACT_SMALL_PARTS):
        super().__init__(backend, state)
        self._lock = lock
        self.codec = chunk_codec(backend.kind)
        self.part_samples = part_samples
        self.part_bytes = part_bytes
        self.compact_small_parts = compact_small_parts
        self._buf: dict[str, EncodedSample] = {}
        self._buf_bytes = 0
        self._deletes: set[str] = set()
        self._fails: dict[str, str] = {}
        self._can_stage = callable(getattr(backend, "stage_part", None))
        #: the parts of the next flush staged so far, in order (see the class
        #: docstring); None: not staging until that flush
        self._stages: list[_Stage] | None = None
        self._restage()

    @classmethod
    def _open(cls, backend, params, *, overwrite: bool, **kw) -> "StoreWriter":
        path = backend.path
        backend.prepare()  # a directory that is not a store is refused, never touched
        lock = backend.lock()
        lock.acquire()
        try:
            if backend.exists():
                state = backend.load_state()
                # the manifest's names are checked when the writer takes the state
                # (Store.__init__); one being replaced is never used
                stored = _validate_state(state, path, for_writing=True, check=False)
                if overwrite:
                    state = _new_manifest(params or stored, int(state["generation"]) + 1)
                    backend.create(state, _dumps)
                elif params is not None and params != stored:
                    raise StoreError(
                        f"store {path} was built with {_params_text(stored)}; you asked for "
                        f"{_params_text(params)}; use overwrite=True to rebuild")
            else:
                if params is None:
                    raise StoreError(f"{path}: no store there yet; pass params=TableParams(...) "
                                     f"to create one")
                state = _new_manifest(params, 1)
                backend.create(state, _dumps)
            backend.ensure_layout(state)
            writer = cls(backend, lock, state, **kw)
            backend.gc(state)  # leftovers of killed writers and uncommitted parts
        except BaseException:
            backend.close()
            lock.release()
            raise
        return writer

    def __reduce__(self):
        raise TypeError(f"a StoreWriter cannot be pickled (it holds the write lock of "
                        f"{self.path}); send workers the path and use write_part()")

    # -------------------------------------------------------------- buffer
    def put(self, key: str, table: ModeTable, provenance: dict | None = None) -> None:
        """Buffer ``table`` (params must equal the store's) and its JSON ``provenance``
        under ``key``; replaces any earlier version of ``key`` and clears its failure
        record at the next flush."""
        self._check_open()
        self._buffer(encode_sample(key, table, provenance, self._params, codec=self.codec))

    def put_encoded(self, sample: EncodedSample) -> None:
        """Buffer a sample encoded elsewhere by ``encode_sample(key, table, provenance,
        store.params, codec=store.codec)`` (a build worker): like :meth:`put`, without
        encoding or compressing anything in this thread."""
        self._check_open()
        if not isinstance(sample, EncodedSample):
            raise ValueError(f"put_encoded takes an EncodedSample, got {type(sample).__name__}")
        validate_key(sample.key)
        if sample.segment is None and sample.codec != self.codec.tag:
            raise ValueError(f"sample {sample.key!r} was compressed for {sample.codec}; store "
                             f"{self.path} writes {self.codec.tag}")
        self._buffer(sample)

    def _buffer(self, enc: EncodedSample) -> None:
        key = enc.key
        if key in self._buf:
            self._unstage()  # the flush's parts are no longer the staged ones
            self._buf_bytes -= self._buf.pop(key).meta.nbytes
        else:
            enc = self._stage(enc)
        self._buf[key] = enc
        self._buf_bytes += enc.meta.nbytes
        self._deletes.discard(key)
        self._fails.pop(key, None)
        if len(self._buf) >= self.part_samples or self._buf_bytes >= self.part_bytes:
            self.flush()

    def delete(self, key: str) -> None:
        """Buffer the removal of ``key`` (its sample and its failure record)."""
        self._check_open()
        validate_key(key)
        if key in self._buf:
            self._unstage()
            self._buf_bytes -= self._buf.pop(key).meta.nbytes
        self._fails.pop(key, None)
        self._deletes.add(key)

    def set_provenance(self, key: str, provenance: dict) -> None:
        """Buffer a new provenance for the stored (or buffered) sample ``key`` without
        re-encoding its table (its bytes are copied into the next part)."""
        self._check_open()
        if key in self._deletes:
            raise KeyError(f"{key!r} is deleted (pending flush) in store {self.path}")
        if key in self._buf:
            old = self._buf[key]
            self._buf[key] = old._replace(provenance=check_provenance(key, provenance))
            return
        prov = check_provenance(key, provenance)

        def fn(meta, slot, reader):
            name = self._state["samples"][key][0]
            return self._stored_samples(name, meta, reader, [(slot, key)], [prov])[0]
        enc = self._stage(self._run(key, fn))
        self._buf[key] = enc
        self._buf_bytes += enc.meta.nbytes
        self._deletes.discard(key)
        self._fails.pop(key, None)
        if len(self._buf) >= self.part_samples or self._buf_bytes >= self.part_bytes:
            self.flush()

    def record_failure(self, key: str, message: str) -> None:
        """Buffer a failure record for ``key`` (JSON; does not remove an existing
        sample of that key — :meth:`delete` does)."""
        self._check_open()
        validate_key(key)
        self._fails[key] = str(message)

    @property
    def pending(self) -> int:
        """Number of buffered puts."""
        return len(self._buf)

    # -------------------------------------------------------------- staging
    def _stage(self, enc: EncodedSample) -> EncodedSample:
        """Append the chunks of ``enc`` (a key new to the buffer, buffered last) to the
        staged shard of the part :func:`_split` will put it in; returns what to buffer:
        ``enc`` with only its chunks' sizes once they are staged (compressed here if it
        came as a segment only). A failed staging write only ends staging until the
        next flush, which then writes its parts whole (and meets the same error
        there, if it persists)."""
        stages = self._stages
        if stages is None:
            return enc
        chunks = enc.chunks_for(self.codec)
        if enc.chunks is not chunks:
            enc = enc._replace(chunks=chunks, codec=self.codec.tag)
        st = stages[-1] if stages else None
        try:
            if st is None or _starts_part(len(st.keys), st.nbytes, enc, self.part_samples,
                                          self.part_bytes):
                file = self._backend.stage_part()
                if file is None:
                    self._unstage()
                    return enc
                st = _Stage(file)
                stages.append(st)
            start = st.file.nbytes
            st.file.append(list(chunks))
        except (OSError, StoreError):  # the flush meets it again, if it persists
            self._unstage()
            return enc
        st.keys.append(enc.key)
        st.starts.append(start)
        st.nbytes += enc.meta.nbytes
        return enc._replace(segment=None, chunks=tuple(_Staged(len(c)) for c in chunks))

    def _restore(self, stages) -> None:
        """Read the chunks of every buffered sample staged in ``stages`` back into the
        buffer (before the staged shards go)."""
        for st in stages:
            for key, start in zip(st.keys, st.starts):
                enc = self._buf.get(key)
                if enc is None or not _is_staged(enc):
                    continue  # replaced or deleted since
                sizes = [len(c) for c in enc.chunks]
                raw = memoryview(st.file.read(start, sum(sizes)))
                ends = np.cumsum([0] + sizes).tolist()
                self._buf[key] = enc._replace(
                    chunks=tuple(bytes(raw[a:b]) for a, b in zip(ends[:-1], ends[1:])))

    def _restage(self) -> None:
        """Stage the samples buffered from now on (where the backend can)."""
        self._stages = [] if self._can_stage else None

    def _unstage(self, *, restore: bool = True) -> None:
        """Remove the staged shards (having read their buffered samples' chunks back,
        unless ``restore`` is false); stage nothing more until the next flush."""
        stages, self._stages = self._stages, None
        try:
            if restore and stages:
                self._restore(stages)
        finally:
            for st in stages or ():
                st.file.abort()

    def _staged_for(self, groups: list) -> list | None:
        """The staged shards of a flush's ``groups`` (the flush's to close or abort), if
        they are exactly the staged parts (same keys, same order); else None, having
        read the staged chunks back into the buffer and removed the shards."""
        stages = self._stages or []
        if stages and len(stages) == len(groups) and all(
                st.keys == [s.key for s in g] for st, g in zip(stages, groups)):
            self._stages = None
            return stages
        self._unstage()
        return None

    # -------------------------------------------------------------- commits
    def _stored_samples(self, name: str, meta: PartMeta, reader, slots, provs=None):
        """``EncodedSample``\\ s of the ``(slot, key)``\\ s of a committed part, as stored:
        its compressed chunks when they fit this writer's codec (segments start on chunk
        boundaries: nothing is decompressed or re-encoded), else the segments' bytes."""
        provs = provs or [meta.provenance[slot] for slot, _ in slots]
        sms = [meta.samples[slot] for slot, _ in slots]
        raw = None
        if meta.aligned and meta.chunk_bytes == self.codec.chunk:
            c = self.codec.chunk
            spans = [(meta.offset[slot] // c, -(-(meta.offset[slot] + sm.nbytes) // c))
                     for (slot, _), sm in zip(slots, sms)]
            try:
                raw = self._backend.raw_chunks(name, self._entry(name), self.codec, spans)
            except CorruptData as e:
                raise StoreCorruptError(f"store {self.path}: part {name} is corrupt: {e}") from None
        if raw is not None:
            return [EncodedSample(key, None, sm, meta.checksum[slot], prov, tuple(ch),
                                  self.codec.tag)
                    for (slot, key), sm, prov, ch in zip(slots, sms, provs, raw)]
        try:
            segs = reader.read([(meta.offset[slot], meta.offset[slot] + sm.nbytes)
                                for (slot, _), sm in zip(slots, sms)])
        except CorruptData as e:
            raise StoreCorruptError(f"store {self.path}: part {name} is corrupt: {e}") from None
        return [EncodedSample(key, np.array(seg), sm, meta.checksum[slot], prov)
                for (slot, key), sm, prov, seg in zip(slots, sms, provs, segs)]

    def _write_group(self, group: list[EncodedSample], staged=None) -> tuple[str, dict]:
        name = uuid.uuid4().hex[:16]
        chunks, meta = assemble_part(name, name, self._params, group, self.codec)
        if staged is None:
            extra = self._backend.write_part(name, chunks, meta, self.codec)
        else:  # the staged shard holds the chunks; they are only sizes here
            extra = self._backend.write_part(name, chunks, meta, self.codec, staged=staged)
        return name, {"n": len(group), "nbytes": int(meta["nbytes"]), **extra}

    def _commit(self, new_parts: dict, drop_parts: Iterable[str] = (),
                deletes: Iterable[str] = (), fails: dict | None = None) -> None:
        """Make one new state: ``new_parts`` ``{name: (entry, keys)}`` added (their keys
        remapped, failures cleared), ``drop_parts`` and now-empty parts removed."""
        old = self._state
        state = dict(old, parts=dict(old["parts"]), samples=dict(old["samples"]),
                     failures=dict(old["failures"]))
        samples, failures, parts = state["samples"], state["failures"], state["parts"]
        live = collections.Counter(self._live())  # kept up to date below, not recounted
        for key in deletes:
            was = samples.pop(key, None)
            if was is not None:
                live[was[0]] -= 1
            failures.pop(key, None)
        for name, (entry, keys) in new_parts.items():
            parts[name] = entry
            for slot, key in enumerate(keys):
                was = samples.get(key)
                if was is not None:
                    live[was[0]] -= 1
                samples[key] = [name, slot]
                live[name] += 1
                failures.pop(key, None)
        now = now_iso()
        for key, msg in (fails or {}).items():
            failures[key] = {"message": msg, "time": now}
        dead = {n: parts.pop(n) for n in list(parts) if live[n] == 0 or n in drop_parts}
        if any(live[n] for n in dead):
            raise AssertionError("dropping a part that still holds samples")
        for n in dead:
            live.pop(n, None)
        state["generation"] = int(old["generation"]) + 1
        state["updated"] = now
        state["gtcompile_version"] = _version()
        state["format_version"] = FORMAT_VERSION  # a 3.0 store becomes 4.0 (its 3.0
        # parts stay readable: they record their own version and checksum algorithm)
        self._backend.commit(state, _dumps)
        self._set_state(state, check=False)
        self._live_counts, self._live_of = live, state
        for name in dead:
            self._drop_part(name)
        self._backend.remove_parts(dead)

    def flush(self) -> None:
        """Commit everything buffered atomically (new part(s), then the manifest)."""
        self._check_open()
        if not (self._buf or self._deletes or self._fails):
            return
        groups = list(_split(list(self._buf.values()), self.part_samples, self.part_bytes))
        stages = self._staged_for(groups)
        if stages is None:  # written whole; the buffer holds every chunk again
            groups = list(_split(list(self._buf.values()), self.part_samples,
                                 self.part_bytes))
        new_parts = {}
        try:
            for i, group in enumerate(groups):
                name, entry = self._write_group(group, stages[i].file if stages else None)
                new_parts[name] = (entry, [s.key for s in group])
            self._commit(new_parts, deletes=self._deletes, fails=self._fails)
        except BaseException:
            if stages:  # keep the buffer for a retry: its chunks back from the shards
                # (still open, published or not), which then go
                self._stages = stages
                self._unstage()
            raise
        for st in stages or ():
            st.file.close()
        self._buf, self._buf_bytes = {}, 0
        self._deletes, self._fails = set(), {}
        self._restage()
        if self.compact_small_parts:
            try:
                self._compact(min_small=self.compact_small_parts)
            except StoreCorruptError as e:
                warnings.warn(f"compaction skipped: {e}", RuntimeWarning, stacklevel=2)

    def over_file_budget(self) -> bool:
        """Whether the committed state needs more files than the budget ``N/50 + 40``
        (Zarr: 2 files per part + 4; an HDF5 store is one file at rest)."""
        s = self._state
        if self._backend.kind != "zarr":
            return False
        return 2 * len(s["parts"]) + 4 > len(s["samples"]) / 50 + 40

    def _compact(self, *, min_small: int | None) -> int:
        """Merge mostly-dead parts, and the small ones once ``min_small`` are small
        (``None``: only when the store is over its file budget)."""
        s = self._state
        live = self._live()

        def small(n, e):
            lb = e.get("nbytes", 0) * live[n] / max(e.get("n", 1), 1)
            return live[n] < self.part_samples / 2 and lb < self.part_bytes / 2

        smalls = {n for n, e in s["parts"].items() if small(n, e)}
        victims = {n for n, e in s["parts"].items() if live[n] < 0.5 * e.get("n", 0)}
        if (len(smalls) >= 2 and self.over_file_budget()) if min_small is None \
                else len(smalls) >= min_small:
            victims |= smalls
        if not victims:
            return 0
        by_part = collections.defaultdict(list)
        for key, (name, slot) in s["samples"].items():
            if name in victims:
                by_part[name].append((slot, key))
        new_parts, group, nbytes = {}, [], 0

        def emit():
            name, entry = self._write_group(group)
            new_parts[name] = (entry, [g.key for g in group])

        for name in sorted(victims):
            slots = sorted(by_part[name])
            try:
                meta = self._meta(name)
                stored = self._stored_samples(name, meta, self._reader(name), slots)
            except CorruptData as e:
                raise StoreCorruptError(f"store {self.path}: part {name} is corrupt: {e}") from None
            except PartMissing as e:
                raise StoreCorruptError(f"store {self.path}: part {name} is missing ({e})") from None
            for enc in stored:
                if group and (len(group) >= self.part_samples
                              or nbytes + enc.meta.nbytes > self.part_bytes):
                    emit()
                    group, nbytes = [], 0
                group.append(enc)
                nbytes += enc.meta.nbytes
        if group:
            emit()
        self._commit(new_parts, drop_parts=victims)
        return len(victims)

    def compact(self) -> int:
        """Flush, then rewrite every part that is under half full or more than half dead
        into full parts (raw segment copies; nothing is re-encoded). Returns the number
        of parts replaced. :meth:`close` does this too."""
        self.flush()
        return self._compact(min_small=2)

    def commit_part(self, info: "PartInfo | dict") -> None:
        """Commit a part written by :func:`write_part` (flushes the buffer first, so the
        later of a ``put`` and a part holding the same key wins)."""
        self._check_open()
        if isinstance(info, dict):
            info = PartInfo.from_dict(info)
        if info.backend != self.backend:
            raise StoreError(f"part {info.name} was written for a {info.backend} store; "
                             f"{self.path} is {self.backend}")
        self.flush()
        if info.name in self._state["parts"]:
            raise StoreError(f"part {info.name} is already committed to {self.path}")
        entry = {"n": len(info.keys), "nbytes": int(info.nbytes), **info.entry}
        try:
            meta = PartMeta(self._backend.part_meta(info.name, entry),
                            f"store {self.path}, part {info.name}")
        except PartMissing:
            raise StoreError(f"part {info.name} is not in {self.path} (never written, or "
                             f"garbage-collected because it was written before this writer "
                             f"opened the store)") from None
        except CorruptData as e:
            raise StoreCorruptError(f"store {self.path}, part {info.name}: {e}") from None
        if meta.keys != list(info.keys) or meta.params != self._params:
            raise StoreError(f"part {info.name} on disk does not match its PartInfo "
                             f"(keys or params differ)")
        self._commit({info.name: (entry, meta.keys)})
        if self.compact_small_parts:
            try:
                self._compact(min_small=self.compact_small_parts)
            except StoreCorruptError as e:
                warnings.warn(f"compaction skipped: {e}", RuntimeWarning, stacklevel=2)

    def discard_orphans(self) -> list[str]:
        """Remove temporary files and parts no committed state refers to (what a writer
        does when it opens). Only call it while no :func:`write_part` is in flight:
        their parts are not committed yet and would be removed."""
        self._check_open()
        self._unstage()  # staged shards are leftovers to the collection below
        self._restage()
        return self._backend.gc(self._state)

    def close(self, *, compact: bool | str = True) -> None:
        """Flush, compact, consolidate (HDF5) and release the lock. Also what
        ``__exit__`` does, exception or not.

        ``compact``: ``True`` merges parts under half full or more than half dead
        (like :meth:`compact`); ``"auto"`` merges the mostly dead ones, and the small
        ones only if the store is over its file budget (:meth:`over_file_budget`:
        what a build does, so that its samples are not copied once more for nothing);
        ``False`` merges nothing.
        """
        if compact not in (True, False, "auto"):
            raise ValueError(f"compact must be True, False or 'auto', got {compact!r}")
        if self._closed:
            return
        try:
            self.flush()
            if compact:
                self._compact(min_small=None if compact == "auto" else 2)
            new = self._backend.finalize(self._state, _dumps)
            if new is not self._state:
                self._reset_handles()
                self._set_state(new, check=False)
        finally:
            try:
                self._unstage(restore=False)  # a close after a failed flush
                super().close()
            finally:
                self._lock.release()

    def __exit__(self, *exc):
        self.close()


@dataclasses.dataclass(frozen=True)
class PartInfo:
    """What :func:`write_part` returns and :meth:`StoreWriter.commit_part` takes
    (small, JSON-serialisable via :meth:`to_dict`)."""

    part_id: str
    name: str
    backend: str
    store: str
    keys: tuple[str, ...]
    nbytes: int
    entry: dict
    format_version: str = FORMAT_VERSION

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["keys"] = list(self.keys)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PartInfo":
        try:
            return cls(part_id=str(d["part_id"]), name=str(d["name"]), backend=str(d["backend"]),
                       store=str(d["store"]), keys=tuple(d["keys"]), nbytes=int(d["nbytes"]),
                       entry=dict(d["entry"]),
                       format_version=str(d.get("format_version", FORMAT_VERSION)))
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"not a PartInfo dict ({e}): {d!r}") from None


def write_part(store_path, part_id: str, samples, params: TableParams, *,
               format: str | None = None) -> PartInfo:
    """Write ``samples`` (``[(key, ModeTable, provenance)]``, or :class:`EncodedSample`\\ s
    made by ``encode_sample(key, table, provenance, params,
    codec=chunk_codec(backend))``, e.g. by ``process_sample(codec=...)`` as soon as
    each table is computed) as one immutable part of the existing store at
    ``store_path``, without the lock, from any process.

    Nothing becomes visible until a writer :meth:`~StoreWriter.commit_part`\\ s the
    returned :class:`PartInfo`. A part never committed is garbage collected by the next
    writer that opens the store (so open the writer before starting the tasks).
    ``part_id`` (1-64 of ``[A-Za-z0-9_-]``, e.g. a uuid4 hex) names the part; a random
    suffix keeps retried tasks from colliding.
    """
    validate_part_id(part_id)
    if not isinstance(params, TableParams):
        raise ValueError(f"params must be a TableParams, got {type(params).__name__}")
    backend = _select_backend(store_path, format)
    try:
        if not backend.exists():
            raise StoreError(f"{store_path}: no store there; open the writer first (it "
                             f"creates the store)")
        state = backend.load_state()
        stored = _validate_state(state, backend.path, for_writing=True)
        if params != stored:
            raise StoreError(f"store {store_path} was built with {_params_text(stored)}; the "
                             f"part was asked for {_params_text(params)}")
        codec = chunk_codec(backend.kind)
        encoded, seen = [], set()
        for item in samples:
            if isinstance(item, EncodedSample):
                key = validate_key(item.key)
                if item.segment is None and item.codec != codec.tag:
                    raise ValueError(f"sample {key!r} was compressed for {item.codec}; store "
                                     f"{store_path} writes {codec.tag}")
                enc = item
            else:
                try:
                    key, table, prov = item
                except (TypeError, ValueError):
                    raise ValueError("samples must be (key, ModeTable, provenance) triples "
                                     "or EncodedSamples") from None
                enc = None
            if key in seen:
                raise ValueError(f"sample key {key!r} appears twice in part {part_id}")
            seen.add(key)
            encoded.append(enc if enc is not None
                           else encode_sample(key, table, prov, stored, codec=codec))
        name = f"{part_id}-{uuid.uuid4().hex[:8]}"
        chunks, meta = assemble_part(name, part_id, stored, encoded, codec)
        extra = backend.write_part(name, chunks, meta, codec)
    finally:
        backend.close()
    return PartInfo(part_id=part_id, name=name, backend=backend.kind, store=str(store_path),
                    keys=tuple(s.key for s in encoded), nbytes=int(meta["nbytes"]), entry=extra)
