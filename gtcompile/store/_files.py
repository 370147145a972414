"""The byte layer of a local store: its files, with rename, fsync and flock.

:class:`LocalFiles` implements :class:`gtcompile.store._backend.Files` for a folder
on a local file system (the fsspec twin is :class:`gtcompile.store._remote.FsspecFiles`).
The Zarr backend (:class:`~gtcompile.store._zarr.ZarrBackend`) talks to the store's
bytes only through one of the two, by names relative to the store's folder
(``"manifest.json"``, ``"parts/<name>/zarr.json"``):

* a name read from the store becomes a path here, checked by :mod:`._safe` (no link
  inside the store is followed; an entry's folder must resolve inside the store);
* a file is replaced by writing a temporary sibling, ``fsync``, ``os.replace`` and
  an ``fsync`` of its folder (:func:`._fsutil.atomic_write_bytes`);
* a new folder (a part) is written completely in the staging folder ``.staging/``,
  made durable, and renamed into place: it appears whole or not at all. Its big
  file may also be written ahead, piece by piece, as a :class:`StagedFile`
  (:meth:`LocalFiles.stage`), then completed by :meth:`LocalFiles.publish_staged`;
* the writer lock is an ``flock`` (:class:`._lock.WriteLock`).
"""
from __future__ import annotations

import os
import re
import uuid
from pathlib import Path

from gtcompile.store import _fsutil, _safe
from gtcompile.store._lock import WriteLock

__all__ = ["SYNC_EVERY", "LocalFiles", "StagedFile"]

#: The names :func:`._fsutil.tmp_name` makes.
TMP_NAME = re.compile(r"^\..+\.tmp-\d+-[0-9a-f]+$")
#: Where :meth:`LocalFiles.publish` assembles a folder before renaming it into place.
STAGING = ".staging"


#: Buffers per ``writev`` call (Linux's IOV_MAX is 1024).
_IOV_MAX = 1024


def _write_blobs(fd: int, blobs) -> int:
    """Write ``blobs`` back to back at ``fd``'s position; returns their bytes.

    ``blobs`` go to the kernel as they are (``writev``, ``_IOV_MAX`` at a time): a
    part's shard is its thousands of compressed chunks, and joining them first cost
    a copy of the whole shard, into memory freshly mapped for every part (a 44 MB
    shard: 42-45 ms of CPU and ~11,000 page faults, against 14-15 ms and none)."""
    writev = getattr(os, "writev", None)
    total = 0
    for i in range(0, len(blobs), _IOV_MAX):
        batch = blobs[i:i + _IOV_MAX]
        n = sum(map(len, batch))
        done = writev(fd, batch) if writev is not None and len(batch) > 1 else 0
        if done < n:  # a short write: the rest one by one
            mv = memoryview(b"".join(batch))[done:]
            while mv.nbytes:
                mv = mv[os.write(fd, mv):]
        total += n
    return total


def _create(path: Path, access: int = os.O_WRONLY) -> int:
    return os.open(path, access | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)


def _write_file(path: Path, blobs) -> None:
    """Create ``path`` holding ``blobs`` back to back, durably (fsync)."""
    fd = _create(path)
    try:
        _write_blobs(fd, blobs)
        os.fsync(fd)
    finally:
        os.close(fd)


def _make_dirs(top: Path, target: Path, made: list) -> None:
    """Create the folders between ``top`` (which exists) and the file ``target``,
    appending each one made to ``made``."""
    for d in reversed(target.relative_to(top).parents[:-1]):
        if not (top / d).is_dir():
            (top / d).mkdir()
            made.append(top / d)


#: A :class:`StagedFile` is made durable as it grows, each time this many bytes have
#: been appended since it last was (``fdatasync`` on the appending thread, a build's
#: store-writer thread): the kernel writes the file back while the build goes on,
#: and the commit's ``fsync`` finds at most this much left to write. Without it the
#: whole part went to the disk in that ``fsync``: ~60 ms for a 37 MB part of 256
#: SceneFlow maps on this project's VM, which a build's last part waited for.
SYNC_EVERY = 4 << 20


class StagedFile:
    """The file ``sub`` of a new folder ``folder`` (in the staging area), written
    ahead of the folder's :meth:`LocalFiles.publish_staged`: a part's shard, to which
    the store writer appends each sample's chunks as it buffers the sample (and then
    keeps only their sizes: :meth:`read` gives the bytes back).

    Nothing names it until it is published; :meth:`abort` removes it, and a writer
    killed meanwhile leaves it where the next writer's garbage collection removes
    every staging leftover. It stays open, and readable, until :meth:`close` or
    :meth:`abort`, also once published (renamed). After an ``OSError`` from
    :meth:`append` the bytes of that append are unknown (those before it are not)."""

    def __init__(self, folder: Path, sub: str):
        self.folder = folder
        self.sub = sub
        #: bytes and pieces appended so far
        self.nbytes = self.pieces = 0
        self._synced = 0
        self._fd: int | None = None
        folder.mkdir()
        self.dirs = [folder]
        try:
            target = folder / sub
            _make_dirs(folder, target, self.dirs)
            self._fd = _create(target, os.O_RDWR)  # read back by read()
        except BaseException:
            self.abort()
            raise

    def append(self, blobs) -> None:
        """Append ``blobs`` (a list of bytes-like) back to back."""
        if self._fd is None:
            raise ValueError(f"{self.folder / self.sub}: staged file is closed")
        self.nbytes += _write_blobs(self._fd, blobs)
        self.pieces += len(blobs)
        if self.nbytes - self._synced >= SYNC_EVERY:
            getattr(os, "fdatasync", os.fsync)(self._fd)
            self._synced = self.nbytes

    def finish(self, tail) -> None:
        """Append ``tail`` (not counted in :attr:`pieces` or :attr:`nbytes`) and make the
        file durable."""
        if self._fd is None:
            raise ValueError(f"{self.folder / self.sub}: staged file is closed")
        _write_blobs(self._fd, tail)
        os.fsync(self._fd)

    def read(self, offset: int, n: int) -> bytes:
        """The ``n`` bytes appended at ``offset`` (``0 <= offset``, ``offset + n <=
        nbytes``)."""
        if self._fd is None:
            raise ValueError(f"{self.folder / self.sub}: staged file is closed")
        if offset < 0 or n < 0 or offset + n > self.nbytes:
            raise ValueError(f"{self.folder / self.sub}: bytes {offset}:{offset + n} are not "
                             f"in the {self.nbytes} appended")
        out = bytearray()
        while len(out) < n:
            got = os.pread(self._fd, n - len(out), offset + len(out))
            if not got:
                raise OSError(f"{self.folder / self.sub}: ends before byte {offset + n}")
            out += got
        return bytes(out)

    def close(self) -> None:
        """Close it (its bytes stay where they are). Never raises."""
        fd, self._fd = self._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass

    def abort(self) -> None:
        """Close it and remove its folder from the staging area, if it is still there
        (not once published). Never raises."""
        self.close()
        try:
            _fsutil.remove_path(self.folder)
        except OSError:
            pass


class LocalFiles:
    """The files of the store folder ``root`` (see the module docstring)."""

    remote = False
    #: a folder exists by itself (it is not only the prefix of the files under it)
    folders = True

    def __init__(self, root):
        self.root = Path(root)
        self.location = self.root

    # -- names -----------------------------------------------------------------
    def path(self, rel: str) -> Path:
        return self.root / rel if rel else self.root

    def name(self, rel: str) -> str:
        return str(self.path(rel))

    def entry(self, folder: str, name: str) -> str:
        _safe.child(self.root, self.path(folder), name)
        return f"{folder}/{name}" if folder else name

    # -- looking ---------------------------------------------------------------
    def exists(self, rel: str) -> bool:
        return self.path(rel).exists()

    def isfile(self, rel: str) -> bool:
        return self.path(rel).is_file()

    def isdir(self, rel: str) -> bool:
        return self.path(rel).is_dir()

    def listdir(self, rel: str) -> list[str]:
        try:
            return [p.name for p in self.path(rel).iterdir()]
        except (FileNotFoundError, NotADirectoryError):
            return []

    def check_no_links(self, rels) -> None:
        for rel in rels:
            _safe.check_no_link(self.path(rel))

    def is_scratch(self, name: str) -> bool:
        return name == STAGING or TMP_NAME.match(name) is not None

    def removable(self, rel: str) -> bool:
        p = self.path(rel)
        return p.is_symlink() or p.is_dir()

    def scratch(self) -> list[str]:
        return [f"{STAGING}/{n}" for n in self.listdir(STAGING)] \
            if self.path(STAGING).is_dir() else []

    def temporaries(self, folder: str) -> list[str]:
        base = self.path(folder)
        return [str(p.relative_to(self.root)) for p in base.glob(".*.tmp-*")]

    # -- reading ---------------------------------------------------------------
    def read(self, rel: str) -> bytes:
        try:
            return _safe.read_in(self.root, rel.split("/"))
        except NotADirectoryError:
            raise FileNotFoundError(self.name(rel)) from None

    # -- writing ---------------------------------------------------------------
    def make_root(self) -> None:
        self.root.mkdir(parents=True, exist_ok=True)

    def mkdir(self, rel: str, *, parents: bool = False) -> None:
        self.path(rel).mkdir(parents=parents, exist_ok=True)

    def replace(self, rel: str, data: bytes) -> None:
        _fsutil.atomic_write_bytes(self.path(rel), data)

    def _staging_entry(self, name: str) -> Path:
        staging = self.path(STAGING)
        staging.mkdir(exist_ok=True)
        _safe.check_no_link(staging)
        return _safe.child(self.root, staging, f"{name}.{uuid.uuid4().hex[:8]}")

    @staticmethod
    def _fill(tmp: Path, files, dirs: list) -> None:
        for sub, data in files:
            target = tmp / sub
            _make_dirs(tmp, target, dirs)
            _write_file(target, [data] if isinstance(data, bytes) else list(data))

    def _rename_into_place(self, tmp: Path, dirs: list, rel: str) -> None:
        for d in reversed(dirs):
            _fsutil.fsync_dir(d)
        os.rename(tmp, self.path(rel))

    def publish(self, rel: str, files) -> None:
        folder, name = rel.rsplit("/", 1)
        tmp = self._staging_entry(name)
        dirs = [tmp]
        try:
            tmp.mkdir()
            self._fill(tmp, files, dirs)
            self._rename_into_place(tmp, dirs, rel)
        except BaseException:
            _fsutil.remove_path(tmp)
            raise
        _fsutil.fsync_dir(self.path(folder))

    def stage(self, sub: str) -> StagedFile:
        """A :class:`StagedFile` ``sub`` of a new folder in the staging area, for a
        later :meth:`publish_staged`."""
        return StagedFile(self._staging_entry("staged"), sub)

    def publish_staged(self, rel: str, staged: StagedFile, tail, files) -> None:
        """Like :meth:`publish`, for the folder of ``staged`` (from :meth:`stage`):
        ``tail`` (a list of bytes) completes its file, ``files`` are written next to
        it, and the folder is made durable and renamed to ``rel``. ``staged`` stays
        open (and the caller's to close or abort), whether this returns or raises."""
        folder = rel.rsplit("/", 1)[0]
        _safe.check_no_link(self.path(STAGING))
        staged.finish(tail)
        self._fill(staged.folder, files, staged.dirs)
        self._rename_into_place(staged.folder, staged.dirs, rel)
        _fsutil.fsync_dir(self.path(folder))

    def remove(self, rel: str) -> None:
        _safe.remove_entry(self.root, self.path(rel))

    def lock(self, rel: str, store) -> WriteLock:
        return WriteLock(self.path(rel), store)

    def size(self) -> int:
        return _fsutil.tree_size(self.root)
