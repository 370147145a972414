"""Zarr stores behind fsspec URLs (``s3://``, ``gs://``, ``az://``, ``memory://``, ...).

The layout and every byte are those of a local Zarr store (``docs/format.md``); only
the primitives differ, because object storage has neither rename nor ``flock``:

* **parts** are written in place (no staging directory, no rename): the shard file
  ``parts/<name>/c/0`` first, the array's ``parts/<name>/zarr.json`` (which holds
  the part metadata) last, each with one PUT. A part is complete once its
  ``zarr.json`` exists, and becomes visible only when a manifest names it; a writer
  killed half way leaves an unreferenced prefix that the next writer removes.
* the **manifest** is replaced with one PUT of the whole document: object stores
  with strong read-after-write consistency (S3, GCS, Azure Blob) show a reader the
  old or the new manifest, never a mix.
* the **writer lock** is a lease (:class:`LeaseLock`) instead of an ``flock``.

``file://`` URLs are not handled here: they name local paths and get the local
backends with their stronger guarantees (``fsync``, atomic rename, ``flock``).
Credentials and options come from the file system's usual configuration
(environment variables, ``~/.aws``, application default credentials, fsspec's
``FSSPEC_<PROTOCOL>_<OPTION>`` variables).
"""
from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
import weakref
from pathlib import PurePosixPath

from gtcompile.errors import StoreError, StoreLockedError
from gtcompile.locations import LOCAL_PROTOCOLS, split_location
from gtcompile.store import _safe
from gtcompile.store._codec import CorruptData
from gtcompile.store._parts import PartMissing
from gtcompile.store._zarr import ZarrBackend, ZarrPartReader

__all__ = ["parse_location", "RemoteZarrBackend", "RemotePartReader", "FsspecFiles", "LeaseLock",
           "LEASE_SECONDS", "HDF5_URL_MESSAGE"]

logger = logging.getLogger("gtcompile.store")

#: A writer's lease on a remote store's lock: another writer may take the lock over
#: once the holder has not renewed it for this many seconds.
LEASE_SECONDS = 120.0
#: The holder renews its lease this often (a thread of the writer process).
RENEW_SECONDS = 20.0
#: After creating the lock object, wait this long and read it back: a writer whose
#: lock was overwritten by a concurrent one (file systems without an atomic
#: exclusive create) backs off instead of writing.
SETTLE_SECONDS = 0.5
HDF5_URL_MESSAGE = ("HDF5 stores are local files; use a .zarr store for {url} (or write "
                    "the .h5 file locally and copy it)")


def _fsspec():
    try:
        import fsspec
    except ImportError:
        raise StoreError("stores at URLs need fsspec: pip install 'gtcompile[dask]' (and "
                         "s3fs / gcsfs for s3:// / gs://)") from None
    return fsspec


def parse_location(path) -> tuple[bool, object]:
    """``(True, url)`` for a URL of a non-local fsspec file system, else
    ``(False, local path)`` (``file://`` URLs become their path).

    The parts come from :func:`gtcompile.locations.split_location`; the store's rule
    on them: the protocol is compared as written (``FILE://`` is not local), a
    ``::`` chain is never local, and a missing fsspec is a :class:`StoreError`.
    """
    if not isinstance(path, str):
        if isinstance(path, os.PathLike):
            return False, path
        path = str(path)
    parts = split_location(path)
    if not parts.url:
        return False, path
    fsspec = _fsspec()
    if parts.protocol in LOCAL_PROTOCOLS and not parts.chained:
        _fs, local = fsspec.core.url_to_fs(path)
        return False, local
    return True, path.rstrip("/")


def url_to_fs(url: str):
    fsspec = _fsspec()
    try:
        return fsspec.core.url_to_fs(url)
    except ImportError as e:  # s3fs / gcsfs / adlfs not installed
        raise StoreError(f"{url}: the file system for this URL is not installed ({e}); "
                         f"pip install 'gtcompile[s3]' or 'gtcompile[gcs]'") from None
    except ValueError as e:
        raise StoreError(f"{url}: not a URL fsspec understands ({e})") from None


# ----------------------------------------------------------------------- the lock
_HELD: "weakref.WeakSet[LeaseLock]" = weakref.WeakSet()


def _after_fork_in_child() -> None:
    # a forked child neither renews nor releases its parent's lease
    for lock in list(_HELD):
        lock._owner = None
        lock._thread = None
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


class LeaseLock:
    """The single-writer lock of a remote store: a small JSON object ``.lock``
    ``{"owner", "pid", "host", "since", "renewed"}`` (times in Unix seconds).

    * **acquire**: create the object with fsspec's exclusive mode (``"xb"``), wait
      :data:`SETTLE_SECONDS` and read it back; it must still name this writer. An
      existing lock renewed within :data:`LEASE_SECONDS` means a live writer:
      :class:`StoreLockedError`. An older one is stale (its writer died): it is
      deleted and the acquisition retried.
    * while held, a daemon thread renews the lease every :data:`RENEW_SECONDS`.
    * :meth:`check` (before every commit) reads the object and raises
      :class:`StoreLockedError` if another writer took it over, so a writer that lost
      its lease (stalled longer than the lease) stops before writing a manifest.
    * **release** deletes the object if it still names this writer.

    What this guarantees is weaker than ``flock``: the check before a commit and the
    commit are two requests, and whether ``"xb"`` is atomic depends on the file
    system. It reliably refuses a second build while one is running; it is not a
    consensus protocol. Expiry compares the lock's ``renewed`` time with the local
    clock: keep the hosts' clocks synchronised (NTP).
    """

    def __init__(self, fs, path: str, store: str, *, lease: float | None = None,
                 renew: float | None = None, clock=time.time):
        self.fs = fs
        self.path = path
        self.store = store
        self.lease = float(LEASE_SECONDS if lease is None else lease)
        self.renew_every = float(RENEW_SECONDS if renew is None else renew)
        self.clock = clock
        self._owner: str | None = None
        self._since = 0.0
        self._lost: str | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._mutex = threading.Lock()

    @property
    def held(self) -> bool:
        return self._owner is not None

    # -- object I/O ------------------------------------------------------------
    def _doc(self, renewed: float) -> bytes:
        return json.dumps({"owner": self._owner, "pid": os.getpid(),
                           "host": socket.gethostname(), "since": self._since,
                           "renewed": renewed, "lease": self.lease}).encode()

    def _read(self) -> dict | None:
        try:
            raw = self.fs.cat_file(self.path)
        except FileNotFoundError:
            return None
        try:
            doc = _safe.load_json(raw)
        except ValueError:
            return {}
        return doc if isinstance(doc, dict) else {}

    def _create(self, data: bytes) -> None:
        """Create the lock object, or raise FileExistsError."""
        try:
            with self.fs.open(self.path, "xb") as f:
                f.write(data)
        except FileExistsError:
            raise
        except (ValueError, NotImplementedError, TypeError):
            # no exclusive mode: check, then write (the read-back catches most races)
            if self.fs.exists(self.path):
                raise FileExistsError(self.path) from None
            self.fs.pipe_file(self.path, data)

    def _describe(self, doc: dict) -> str:
        now = self.clock()
        age = now - float(doc.get("renewed", now))
        since = doc.get("since")
        since = (time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(float(since)))
                 if isinstance(since, (int, float)) else "?")
        return (f"pid {doc.get('pid', '?')} on host {doc.get('host', '?')}, since {since}, "
                f"lease renewed {age:.0f} s ago")

    # -- protocol --------------------------------------------------------------
    def acquire(self) -> "LeaseLock":
        if self._owner is not None:
            return self
        for _attempt in range(5):
            self._owner = uuid.uuid4().hex
            self._since = self.clock()
            try:
                self._create(self._doc(self._since))
            except FileExistsError:
                self._owner = None
                doc = self._read()
                if doc is None:
                    continue  # released meanwhile: try again
                age = self.clock() - float(doc.get("renewed", 0) or 0)
                if doc and age <= float(doc.get("lease", self.lease)):
                    left = float(doc.get("lease", self.lease)) - age
                    raise StoreLockedError(
                        f"store {self.store} is being written by another live writer "
                        f"({self._describe(doc)}; lock object {self.path}); wait for that "
                        f"build to finish, or, if it is dead, for its lease to expire "
                        f"(in {left:.0f} s)") from None
                logger.warning("store %s: taking over the stale write lock of %s", self.store,
                               self._describe(doc) if doc else "an unreadable lock object")
                try:
                    self.fs.rm_file(self.path)
                except FileNotFoundError:
                    pass
                continue
            except BaseException:
                self._owner = None
                raise
            if SETTLE_SECONDS > 0:
                time.sleep(SETTLE_SECONDS)
            doc = self._read()
            if not doc or doc.get("owner") != self._owner:
                self._owner = None
                raise StoreLockedError(
                    f"store {self.store}: another writer took the write lock at the same "
                    f"time ({self._describe(doc) if doc else 'lock object gone'}); only one "
                    f"build may write a store")
            self._lost = None
            self._stop.clear()
            _HELD.add(self)
            if self.renew_every > 0:
                self._thread = threading.Thread(target=self._renew_loop, daemon=True,
                                                name="gtcompile-lease")
                self._thread.start()
            return self
        raise StoreLockedError(f"store {self.store}: could not take the write lock "
                               f"{self.path} (it keeps changing)")

    def renew(self) -> None:
        """Extend the lease (the renewal thread calls this); marks the lock lost if
        another writer owns the object now."""
        with self._mutex:
            if self._owner is None or self._lost:
                return
            doc = self._read()
            if not doc or doc.get("owner") != self._owner:
                self._lost = self._describe(doc) if doc else "the lock object was deleted"
                return
            self.fs.pipe_file(self.path, self._doc(self.clock()))

    def _renew_loop(self) -> None:
        while not self._stop.wait(self.renew_every):
            try:
                self.renew()
            except Exception as e:  # noqa: BLE001 - transient errors: retry next round
                logger.warning("store %s: could not renew the write lease (%s)", self.store, e)

    def check(self) -> None:
        """Raise :class:`StoreLockedError` unless this writer still owns the lock."""
        if self._owner is None:
            raise StoreLockedError(f"store {self.store}: this writer does not hold the "
                                   f"write lock")
        if not self._lost:
            doc = self._read()
            if not doc or doc.get("owner") != self._owner:
                self._lost = self._describe(doc) if doc else "the lock object was deleted"
        if self._lost:
            raise StoreLockedError(
                f"store {self.store}: this writer lost its write lock ({self._lost}); "
                f"nothing more is committed by it. Another writer took the lease over after "
                f"it was not renewed for {self.lease:.0f} s (this process was stalled?)")

    def release(self) -> None:
        self._stop.set()
        t, self._thread = self._thread, None
        if t is not None and t is not threading.current_thread():
            t.join(timeout=5)
        _HELD.discard(self)
        with self._mutex:
            owner, self._owner = self._owner, None
            if owner is None:
                return
            try:
                doc = self._read()
                if doc and doc.get("owner") == owner:
                    self.fs.rm_file(self.path)
            except FileNotFoundError:
                pass

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


# --------------------------------------------------------------------- the bytes
class FsspecFiles:
    """The objects of a store at an fsspec URL: :class:`gtcompile.store._backend.Files`
    with PUTs and a lease (see the module docstring); the local twin is
    :class:`gtcompile.store._files.LocalFiles`. Names are relative to the store
    (``"parts/<name>/zarr.json"``); :meth:`path` is the file system's path of one,
    :meth:`name` its URL (what messages say)."""

    remote = True
    #: object storage has no folders of its own: a prefix exists through the objects
    #: under it, so an empty one is nothing, and a group's ``zarr.json`` marks it
    folders = False

    def __init__(self, url: str):
        self.url = str(url).rstrip("/")
        self.fs, root = url_to_fs(self.url)
        self.root = root.rstrip("/")
        self.location = self.url

    # -- names -----------------------------------------------------------------
    def path(self, rel: str) -> str:
        # fsspec paths are strings (a Path would fold "proto://" into "proto:/")
        return f"{self.root}/{rel}" if rel else self.root

    def name(self, rel: str) -> str:
        return f"{self.url}/{rel}" if rel else self.url

    def entry(self, folder: str, name: str) -> str:
        return f"{folder}/{name}" if folder else name

    # -- looking ---------------------------------------------------------------
    def exists(self, rel: str) -> bool:
        return self.fs.exists(self.path(rel))

    def isfile(self, rel: str) -> bool:
        return self.fs.isfile(self.path(rel))

    def isdir(self, rel: str) -> bool:
        return self.fs.isdir(self.path(rel))

    def listdir(self, rel: str) -> list[str]:
        try:
            return [PurePosixPath(p.rstrip("/")).name
                    for p in self.fs.ls(self.path(rel), detail=False)]
        except (FileNotFoundError, NotADirectoryError):
            return []

    def check_no_links(self, rels) -> None:  # object stores have no links
        pass

    def is_scratch(self, name: str) -> bool:  # nothing is staged: parts are PUT in place
        return False

    def removable(self, rel: str) -> bool:
        return True

    def scratch(self) -> list[str]:
        return []

    def temporaries(self, folder: str) -> list[str]:
        return []

    # -- reading ---------------------------------------------------------------
    def read(self, rel: str) -> bytes:
        return self.fs.cat_file(self.path(rel))

    # -- writing ---------------------------------------------------------------
    def make_root(self) -> None:
        try:
            self.fs.makedirs(self.root, exist_ok=True)
        except (OSError, NotImplementedError):
            pass  # object stores have no directories

    def mkdir(self, rel: str, *, parents: bool = False) -> None:
        pass  # (see folders)

    def replace(self, rel: str, data: bytes) -> None:
        self.fs.pipe_file(self.path(rel), data)

    def publish(self, rel: str, files) -> None:
        base = self.path(rel)
        try:
            for sub, data in files:
                self.fs.pipe_file(f"{base}/{sub}",
                                  data if isinstance(data, bytes) else b"".join(data))
        except BaseException:
            try:
                self.fs.rm(base, recursive=True)
            except Exception:  # noqa: BLE001 - the next writer's gc removes it anyway
                pass
            raise

    def remove(self, rel: str) -> None:
        try:
            self.fs.rm(self.path(rel), recursive=True)
        except FileNotFoundError:
            pass

    def lock(self, rel: str, store) -> "LeaseLock":
        return LeaseLock(self.fs, self.path(rel), store)

    def size(self) -> int:
        try:
            return int(self.fs.du(self.root))
        except (FileNotFoundError, NotImplementedError):
            return 0


# ------------------------------------------------------------------------ reading
class RemotePartReader(ZarrPartReader):
    """A part's shard read with ranged GETs (``fs.cat_file(path, start, end)``)."""

    def __init__(self, fs, path: str, meta_json: dict, url: str):
        base = PurePosixPath("part")
        super().__init__(base, meta_json)
        # fsspec paths are strings (a Path would fold "proto://" into "proto:/")
        self.shard_path = f"{path}/{self.shard_path.relative_to(base).as_posix()}"
        self.path = path
        self.fs = fs
        self.url = url
        self._nbytes: int | None = None

    @classmethod
    def for_part(cls, files: "FsspecFiles", rel: str, meta_json: dict) -> "RemotePartReader":
        """The reader of the part ``rel`` of the store behind ``files``."""
        return cls(files.fs, files.path(rel), meta_json, files.name(rel))

    def _open(self) -> int:
        return 0

    def _check_tree(self) -> None:  # object stores have no links
        pass

    def _size(self) -> int:
        if self._nbytes is None:
            try:
                self._nbytes = int(self.fs.size(self.shard_path))
            except FileNotFoundError:
                raise PartMissing(self.shard_path) from None
        return self._nbytes

    def _pread(self, n: int, offset: int) -> bytes:
        try:
            return self.fs.cat_file(self.shard_path, start=int(offset),
                                    end=int(offset) + int(n))
        except FileNotFoundError:
            raise PartMissing(self.shard_path) from None

    def _span_zarr(self, c0: int, c1: int):
        import numpy as np

        if self._zarr is None:
            import zarr
            from zarr.storage import FsspecStore

            try:
                self._zarr = zarr.open_array(FsspecStore.from_url(self.url, read_only=True),
                                             mode="r")
            except FileNotFoundError:
                raise PartMissing(self.url) from None
        try:
            return np.asarray(self._zarr[c0 * self.chunk:min(c1 * self.chunk, self.length)])
        except FileNotFoundError:
            raise PartMissing(self.url) from None
        except Exception as e:
            raise CorruptData(f"{self.url}: {e}") from None

    def close(self) -> None:
        self._nbytes = None
        self._zarr = None


# ------------------------------------------------------------------------ backend
class RemoteZarrBackend(ZarrBackend):
    """A Zarr store at an fsspec URL (see the module docstring): the Zarr backend on
    the fsspec byte layer (:class:`FsspecFiles`) with its part reader; nothing else
    differs."""

    remote = True
    _not_a_folder = "a file, not a Zarr store"

    def __init__(self, url: str):
        files = FsspecFiles(url)
        super().__init__(files.url, files=files, reader=RemotePartReader)
        self.url = files.url
        self.fs = files.fs
        self.root = files.root
