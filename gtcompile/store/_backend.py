"""The written interface of the store's backends and of their byte layer.

:class:`~gtcompile.store.Store` and :class:`~gtcompile.store.StoreWriter` (``_store.py``)
hold a *backend* and use nothing of it but :class:`Backend`. Three classes implement
it: :class:`~gtcompile.store._zarr.ZarrBackend` (a Zarr v3 folder),
:class:`~gtcompile.store._remote.RemoteZarrBackend` (the same backend on an fsspec URL)
and :class:`~gtcompile.store._hdf5.Hdf5Backend` (one HDF5 file plus a sidecar while a
build runs). ``tests/test_store_interface.py`` checks that each provides every member
below with a compatible signature, and runs one contract against all of them.

The Zarr backend reaches its bytes only through a :class:`Files` (its byte layer):
:class:`~gtcompile.store._files.LocalFiles` (rename, ``fsync``, ``flock``, opens that
follow no link) or :class:`~gtcompile.store._remote.FsspecFiles` (PUTs and a lease).

What every backend guarantees (``docs/format.md`` is the format these bytes follow):

* **Atomic commits.** A state (the *manifest*) is replaced in one step: a reader, or
  a writer killed at any moment, sees the previous committed state or the next one,
  never a mix. Everything a manifest names exists before the manifest is written.
* **Durability.** When :meth:`Backend.commit` returns on a local file system, the
  state survives a power cut (``fsync`` of the file and its folder). On object
  storage it is what the store's consistency gives (a completed PUT is read back).
* **One writer.** :meth:`Backend.lock` gives the only lock; a writer holds it from
  :meth:`~Backend.prepare` to its close, and calls ``check`` before each commit.
  Parts (:meth:`~Backend.write_part`) are written without it, from any process.
* **Untrusted bytes.** Everything read from a store may be hostile: a backend follows
  no link inside the store, turns no name it reads into a path outside it, and
  reports bad bytes as :class:`~gtcompile.store._codec.CorruptData` (a part) or a
  :class:`~gtcompile.errors.StoreError` subclass (the store), naming the file.
"""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Callable, Iterable, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np

__all__ = ["Backend", "PartReader", "Lock", "Files"]

#: ``dumps(manifest) -> bytes``: how a store serialises its manifest.
Dumps = Callable[[dict], bytes]


@runtime_checkable
class Lock(Protocol):
    """The single-writer lock of a store."""

    @property
    def held(self) -> bool:
        """Whether this object holds the lock now."""

    def acquire(self) -> "Lock":
        """Take the lock without waiting; returns ``self`` (already held: a no-op).

        Raises :class:`~gtcompile.errors.StoreLockedError` naming the live holder
        (pid, host, since when) if another writer holds it; a holder that died does
        not block (``flock`` is released by the kernel, a lease expires)."""

    def check(self) -> None:
        """(Before every commit.) Raise :class:`~gtcompile.errors.StoreLockedError`
        unless this writer still holds the lock (a lease can be taken over from a
        writer that stalled past its expiry; an ``flock`` cannot)."""

    def release(self) -> None:
        """Give the lock up (not held: a no-op). Never raises for a lock already lost."""

    def __enter__(self) -> "Lock":
        """:meth:`acquire`."""

    def __exit__(self, *exc) -> None:
        """:meth:`release`."""


@runtime_checkable
class PartReader(Protocol):
    """Byte ranges of one part's array (what :meth:`Backend.part_reader` returns)."""

    #: bytes of the part's array
    length: int
    #: bytes per chunk: the unit a read decompresses
    chunk: int

    def read(self, ranges: Iterable[tuple[int, int]], scratch=None) -> "list[np.ndarray]":
        """One ``uint8`` array per ``(start, stop)`` byte range (``0 <= start <= stop
        <= length``), decompressing only the chunks the ranges touch; with
        ``scratch`` (``scratch(n)`` gives an ``n``-byte buffer) they may be views of it,
        valid until the next read. Nothing is allocated before the stored bytes are
        known to hold what the ranges claim. Bad bytes raise
        :class:`~gtcompile.store._codec.CorruptData`; a part removed under the reader
        raises :class:`~gtcompile.store._parts.PartMissing`."""

    def close(self) -> None:
        """Release the reader's files (it may be used again: it reopens them)."""


@runtime_checkable
class Backend(Protocol):
    """One store's container: its committed state (the manifest), its immutable parts,
    its lock. Manifests and part metadata are JSON objects the caller validates
    (``_store._validate_state``, ``_parts.PartMeta``); the backend stores and
    returns them."""

    #: ``"zarr"`` or ``"hdf5"``: what :attr:`Store.backend` says and which chunk codec
    #: a writer uses (``chunk_codec(kind)``)
    kind: str
    #: the store's location as messages and :attr:`Store.path` name it: a local
    #: :class:`~pathlib.Path`, or the URL (a ``str``) of a store on object storage
    path: "Path | str"

    @staticmethod
    def detect(path: Path) -> bool:
        """Whether the existing local ``path`` is a store of this backend (what
        ``open_store`` asks to open an existing store as what it is). Reads at most
        a few bytes; never raises for a path that is something else."""

    def exists(self) -> bool:
        """Whether a committed state is there (a manifest; HDF5: the file or its
        sidecar manifest). Cheap; no validation."""

    def is_empty_dir(self) -> bool:
        """Whether the location holds nothing but what a writer killed before its
        first commit leaves (its lock, staging area, temporary files): a writer may
        create the store there."""

    def prepare(self) -> None:
        """(Before the lock is taken.) Refuse a location that holds something other
        than a store (:class:`~gtcompile.errors.StoreFormatError`; it is left
        untouched) and create the folder the store goes into."""

    def lock(self) -> Lock:
        """The store's writer lock (not yet acquired). A backend whose lock can be lost
        (a lease) checks it before every :meth:`commit`."""

    def load_state(self) -> dict:
        """The last committed manifest, as stored (the caller validates it).

        Raises :class:`~gtcompile.errors.StoreError` (no store there, naming the
        location; or a creation interrupted before its first commit),
        :class:`~gtcompile.errors.StoreFormatError` (something else is there; a
        manifest that is not JSON) or :class:`~gtcompile.errors.StoreCorruptError`.
        A reader may call it again (``refresh``) and sees the newer commit."""

    def create(self, manifest: dict, dumps: Dumps) -> None:
        """(Under the lock.) Make ``manifest`` (no parts) the state of a new or
        emptied store, atomically: the old state until it returns, the new one after."""

    def ensure_layout(self, manifest: dict) -> None:
        """(Under the lock.) Create whatever the container needs besides the manifest
        (Zarr: ``parts/`` and the group ``zarr.json`` files) if a killed writer left
        it missing. Idempotent."""

    def commit(self, manifest: dict, dumps: Dumps) -> None:
        """(Under the lock.) Replace the committed state by ``manifest``, atomically
        and durably (see the module docstring). Every part it names was written by
        :meth:`write_part` and is complete. A writer that lost its lock raises
        :class:`~gtcompile.errors.StoreLockedError` and writes nothing."""

    def write_part(self, name: str, chunks, meta: dict, codec) -> dict:
        """Write the immutable part ``name`` (a part name writers make) holding the
        compressed ``chunks`` (in order, made by ``codec``) and its metadata ``meta``,
        without the lock and from any process. Complete or absent: a writer killed
        half way leaves nothing a manifest names (the next writer's :meth:`gc`
        removes it). Returns the backend's fields of the part's manifest entry
        (at least ``"disk"``: its bytes on disk). Nothing is visible until a
        :meth:`commit` names the part.

        Optional, not part of this protocol: a backend that can write a part's big
        file ahead has ``stage_part()`` (:meth:`ZarrBackend.stage_part
        <gtcompile.store._zarr.ZarrBackend.stage_part>` on local files) and takes
        what it returned as ``write_part(..., staged=...)``; the store writer uses it
        where it is there."""

    def raw_chunks(self, name: str, entry: dict, codec, spans) -> "list | None":
        """The stored (compressed) chunks ``c0:c1`` of each ``(c0, c1)`` of ``spans`` of
        a committed part, as tuples of bytes, if they are interchangeable with what
        ``codec`` writes; else None (the caller decodes and re-encodes). Bad bytes
        raise :class:`~gtcompile.store._codec.CorruptData`."""

    def part_exists(self, name: str, entry: "dict | None" = None) -> bool:
        """Whether the part ``name`` is there and complete. Never raises for a bad
        or missing part: False."""

    def part_meta(self, name: str, entry: dict) -> dict:
        """The part metadata JSON of a committed (or just written) part ``name``
        (``entry``: its manifest entry). Raises
        :class:`~gtcompile.store._parts.PartMissing` if it is not there and
        :class:`~gtcompile.store._codec.CorruptData` if it is unreadable."""

    def part_reader(self, name: str, entry: dict) -> PartReader:
        """A reader of the part ``name``'s bytes (errors as :meth:`part_meta`). The
        caller closes it."""

    def remove_parts(self, entries: dict) -> None:
        """(Under the lock, after the commit that stopped naming them.) Remove the
        parts ``{name: entry}``; missing ones are fine. Readers that opened one keep
        reading it where the medium allows (POSIX unlink)."""

    def gc(self, manifest: dict) -> list[str]:
        """(Under the lock.) Remove what no committed state refers to (temporary
        files, staging leftovers, parts ``manifest`` does not list), found by listing
        the store's own folders, never by a name read from it; a link is removed
        itself, never followed. Returns what it removed, as messages name it."""

    def finalize(self, manifest: dict, dumps: Dumps) -> dict:
        """(Under the lock, when the writer closes.) Bring the container to its state
        at rest and return the resulting manifest (HDF5: consolidate the sidecar into
        a new file, a new generation; Zarr: ``manifest`` itself)."""

    def reopen(self) -> None:
        """(In a forked child.) Reopen the handles a parent process made."""

    @property
    def at_rest(self) -> bool:
        """Whether the container is in the state :meth:`finalize` brings it to (HDF5:
        False while a sidecar holds newer state than the ``.h5``; Zarr: always)."""

    def bytes_on_disk(self) -> int:
        """Bytes the store takes on its medium (0 for nothing there)."""

    def close(self) -> None:
        """Release the handles; the backend is not used after."""


@runtime_checkable
class Files(Protocol):
    """The byte layer of a Zarr store: its files by names relative to the store's
    folder, ``/``-separated (``"manifest.json"``, ``"parts/<name>/zarr.json"``; ``""``
    is the folder itself). Names are made by the backend from fixed names and part
    names it checked; an implementation still keeps every name inside the store."""

    #: the store's location (a local :class:`~pathlib.Path`, or the URL)
    location: "Path | str"
    #: whether the bytes are behind fsspec (object storage) rather than local files
    remote: bool
    #: whether a folder exists by itself (local) or only through the files under it
    #: (object storage: an empty prefix is nothing, a group's ``zarr.json`` marks it)
    folders: bool

    def path(self, rel: str) -> "Path | str":
        """The medium's path of ``rel`` (a local Path; the file system's path)."""

    def name(self, rel: str) -> str:
        """``rel`` as messages name it (a local path; a URL)."""

    def entry(self, folder: str, name: str) -> str:
        """``folder/name`` for one entry ``name`` of a folder of the store, after
        checking that it stays inside the store (else
        :class:`~gtcompile.errors.StoreError`)."""

    def exists(self, rel: str) -> bool:
        """Whether something is at ``rel``."""

    def isfile(self, rel: str) -> bool:
        """Whether a file is at ``rel``."""

    def isdir(self, rel: str) -> bool:
        """Whether a folder (a prefix) is at ``rel``."""

    def listdir(self, rel: str) -> list[str]:
        """The entry names of the folder ``rel`` (missing: none)."""

    def check_no_links(self, rels) -> None:
        """Raise :class:`~gtcompile.store._safe.LinkError`, naming it, for the first of
        ``rels`` that is a symbolic link (object storage has none)."""

    def is_scratch(self, name: str) -> bool:
        """Whether ``name``, an entry of the store's folder, is scratch this layer's
        writes leave behind when killed (staging, temporary files)."""

    def removable(self, rel: str) -> bool:
        """Whether :meth:`Backend.gc` may remove the entry ``rel`` of ``parts/`` no
        manifest names (local: a folder or a link, never a stray file)."""

    def scratch(self) -> list[str]:
        """The staged entries a killed writer left (removed by ``gc``)."""

    def temporaries(self, folder: str) -> list[str]:
        """The temporary files of :meth:`replace` left in ``folder`` by a killed writer."""

    def read(self, rel: str) -> bytes:
        """The whole file ``rel``. Raises FileNotFoundError if it is not there, and
        :class:`~gtcompile.errors.StoreError` for a link or a file that is not a
        regular file (nothing inside a store is followed; a FIFO never blocks)."""

    def make_root(self) -> None:
        """Create the store's folder (and its parents) where the medium has folders."""

    def mkdir(self, rel: str, *, parents: bool = False) -> None:
        """Create the folder ``rel`` if missing (object storage: nothing to do)."""

    def replace(self, rel: str, data: bytes) -> None:
        """Make ``data`` the content of ``rel`` atomically (a reader sees the old or
        the new bytes) and durably: local, a temporary sibling, ``fsync``, rename,
        ``fsync`` of the folder; object storage, one PUT."""

    def publish(self, rel: str, files) -> None:
        """Create the new folder ``rel`` holding ``files`` (``[(name inside it,
        bytes)]``, written in that order; the bytes of a file may also be a list of
        ``bytes``, its content back to back): local, assembled in a staging folder,
        made durable and renamed into place (whole or absent); object storage, one
        PUT each in order (the last one marks it complete), removed again if one
        fails."""

    def remove(self, rel: str) -> None:
        """Remove the entry ``rel`` (a folder with what it holds); missing is fine;
        a link is removed itself, never followed."""

    def lock(self, rel: str, store) -> Lock:
        """The writer lock kept at ``rel`` (``store``: what its messages name):
        an ``flock`` locally, a lease object on object storage."""

    def size(self) -> int:
        """Bytes of every file of the store (0 for nothing there)."""
