"""Names from a store -> paths inside it: the one place that does it.

A store may come from someone else (a copied directory, a tarball from a paper's
page), so everything in it is untrusted: part names and sidecar entries of its
manifest, the files and folders on disk. This module is where a name read from a
store becomes a path, and where the store's own files are opened and removed:

* :func:`part_name` admits only what writers produce (``[A-Za-z0-9_-]``, at most
  :data:`MAX_PART_NAME` characters: a ``uuid4().hex[:16]`` or a ``write_part``
  ``<part_id>-<8 hex>``): no separator, no dot, so a name is one directory entry.
* :func:`child` joins such an entry to a folder of the store and checks that the
  folder resolves inside the store (the final check: a name that passed the
  pattern can still not leave it).
* :func:`check_no_link` refuses a store whose internal file or folder is a symbolic
  link (naming the link); :func:`open_in` opens a file of the store walking its
  folders with ``O_NOFOLLOW`` (so no link inside is ever followed, even one planted
  after the check) and admits only regular files (a FIFO never blocks a reader).
* :func:`remove_entry` deletes one entry of a store folder without following a
  link (a link is unlinked itself; a directory is removed by ``shutil.rmtree``,
  which does not follow links on this platform).
* :func:`load_json` parses a JSON document of the store: nesting too deep for the
  parser is a ``ValueError`` like any other bad JSON (never a ``RecursionError``).

The store's own location (the path the user passes) may itself be a link: it is
the user's choice; nothing *inside* it is followed.
"""
from __future__ import annotations

import errno
import json
import os
import re
import shutil
import stat
from pathlib import Path

from gtcompile.errors import StoreCorruptError, StoreError

__all__ = ["MAX_PART_NAME", "part_name", "is_part_name", "child", "check_no_link",
           "check_inside", "open_in", "read_in", "remove_entry", "load_json", "LinkError"]

#: Longest part name a reader admits (writers make 16 or, via ``write_part``, at most
#: 64 + 9 characters).
MAX_PART_NAME = 128
_PART_NAME = re.compile(r"[A-Za-z0-9_-]{1,%d}\Z" % MAX_PART_NAME)
_NOFOLLOW = getattr(os, "O_NOFOLLOW", 0)
_DIRECTORY = getattr(os, "O_DIRECTORY", 0)
_CLOEXEC = getattr(os, "O_CLOEXEC", 0)
_NONBLOCK = getattr(os, "O_NONBLOCK", 0)
#: shutil.rmtree follows no link inside the tree it removes (fd-based on Linux)
_RMTREE_SAFE = getattr(shutil.rmtree, "avoids_symlink_attacks", False)


class LinkError(StoreError):
    """A file or folder inside a store is a symbolic link (which gtcompile never
    follows there)."""


def is_part_name(name) -> bool:
    return type(name) is str and _PART_NAME.match(name) is not None


def part_name(name, where: str, field: str = "parts") -> str:
    """``name`` if it is a part name writers make, else :class:`StoreCorruptError`
    naming the store (``where``) and the manifest field it came from."""
    if not is_part_name(name):
        raise StoreCorruptError(
            f"{where}: {field} names part {name!r}, which is not a part name (1-"
            f"{MAX_PART_NAME} characters of [A-Za-z0-9_-]: no separators, no dots); the "
            f"store was not written by gtcompile or was tampered with")
    return name


def _link_message(path: Path) -> str:
    try:
        target = os.readlink(path)
    except OSError:
        target = "?"
    return (f"{path} is a symbolic link (to {target}); gtcompile follows no links inside "
            f"a store: replace it with what it points to (e.g. copy the store with "
            f"cp -rL) or rebuild the store")


def check_no_link(path) -> None:
    """Raise :class:`LinkError` naming ``path`` if it is a symbolic link (a missing
    path is fine)."""
    if os.path.islink(path):
        raise LinkError(_link_message(Path(path)))


def check_inside(root, path) -> Path:
    """``path`` (an entry of a folder of the store at ``root``) if its folder
    resolves inside ``root``, else :class:`StoreError`."""
    path = Path(path)
    real_root = os.path.realpath(root)
    real_dir = os.path.realpath(path.parent)
    if real_dir != real_root and not real_dir.startswith(real_root.rstrip(os.sep) + os.sep):
        raise StoreError(f"{path} resolves to {real_dir}{os.sep}{path.name}, outside the "
                         f"store {root}; refusing to touch it")
    return path


def child(root, folder, name: str) -> Path:
    """``folder / name`` for one directory entry ``name`` (no separator, not ``.`` or
    ``..``: a part name, or a fixed name like ``f"{part}.h5"``) of a folder of the
    store at ``root``, checked to lie inside it (:func:`check_inside`)."""
    if (type(name) is not str or not name or name in (".", "..") or "/" in name
            or os.sep in name or "\x00" in name):
        raise StoreError(f"{name!r} is not a single file name inside store {root}")
    return check_inside(root, Path(folder) / name)


def _is_link_error(e: OSError, dir_fd: int, name: str) -> bool:
    if e.errno == errno.ELOOP:
        return True
    if e.errno == errno.ENOTDIR:
        try:
            return stat.S_ISLNK(os.lstat(name, dir_fd=dir_fd).st_mode)
        except OSError:
            return False
    return False


def open_in(base, parts, flags: int = os.O_RDONLY, mode: int = 0o644) -> int:
    """A descriptor of the file ``base / parts[0] / ... / parts[-1]``, opened without
    following a link at any of ``parts`` (``base`` itself, the store or one of its
    folders already checked, may be one). Only a regular file is admitted (opened
    non-blocking, so a FIFO planted there cannot hang us).

    Raises
    ------
    LinkError
        One of the components is a symbolic link (the message names it).
    StoreError
        The file is not a regular file.
    FileNotFoundError, OSError
        As ``os.open``.
    """
    parts = list(parts)
    fd = os.open(base, os.O_RDONLY | _DIRECTORY | _CLOEXEC)
    try:
        path = Path(base)
        for i, name in enumerate(parts):
            path = path / name
            last = i == len(parts) - 1
            fl = ((flags | _NONBLOCK) if last else (os.O_RDONLY | _DIRECTORY))
            try:
                nfd = os.open(name, fl | _NOFOLLOW | _CLOEXEC, mode, dir_fd=fd)
            except OSError as e:
                if _is_link_error(e, fd, name):
                    raise LinkError(_link_message(path)) from None
                raise
            os.close(fd)
            fd = nfd
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise StoreError(f"{path} is not a regular file (mode {stat.filemode(st.st_mode)})")
        if _NONBLOCK and not flags & _NONBLOCK:
            os.set_blocking(fd, True)
        return fd
    except BaseException:
        os.close(fd)
        raise


def read_in(base, parts) -> bytes:
    """The bytes of the regular file ``base / parts...`` (see :func:`open_in`)."""
    fd = open_in(base, parts)
    try:
        chunks = []
        while True:
            b = os.read(fd, 1 << 20)
            if not b:
                break
            chunks.append(b)
        return b"".join(chunks)
    finally:
        os.close(fd)


def load_json(raw):
    """``json.loads(raw)`` of a document read from a store. Raises ``ValueError`` for
    anything that is not JSON, including arrays or objects nested too deeply for the
    parser (``"[" * 100000``, which makes ``json.loads`` raise ``RecursionError``):
    callers report both the way they report bad JSON."""
    try:
        return json.loads(raw)
    except RecursionError:
        raise ValueError("arrays or objects nested too deeply to parse") from None


def remove_entry(root, path) -> None:
    """Remove ``path`` (one entry of a store folder inside ``root``) without following
    a link: a link or a file is unlinked, a directory removed with ``shutil.rmtree``
    (which never follows links inside it here). Missing is fine."""
    path = check_inside(root, path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        if not _RMTREE_SAFE:  # pragma: no cover (not Linux)
            raise StoreError(f"cannot remove {path} safely on this platform")
        shutil.rmtree(path, ignore_errors=True)
        if os.path.lexists(path):  # something really could not be removed: say what
            shutil.rmtree(path)
        return
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
