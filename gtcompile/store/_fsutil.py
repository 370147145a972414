"""Small durable file-system primitives used by both backends.

Every change a writer makes to a store is either the creation of a new file or
directory under a temporary name followed by an atomic ``os.replace``/``os.rename``
to its final name, or the deletion of something no committed state refers to.
"""
from __future__ import annotations

import os
import shutil
import stat
import uuid
from pathlib import Path

__all__ = ["atomic_write_bytes", "fsync_dir", "fsync_tree", "remove_path", "tmp_name",
           "tree_size", "tree_files"]


def tmp_name(final: str | os.PathLike) -> Path:
    """A unique temporary sibling of ``final`` (same directory, hence same file system)."""
    final = Path(final)
    return final.with_name(f".{final.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}")


def fsync_dir(path: str | os.PathLike) -> None:
    """Make the entries of directory ``path`` durable (no-op where unsupported)."""
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_tree(path: str | os.PathLike) -> None:
    """fsync every file and directory under ``path`` (and ``path`` itself)."""
    for root, dirs, files in os.walk(path):
        for name in files:
            fd = os.open(os.path.join(root, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(root)


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` so that a crash leaves either the old or the new file."""
    path = Path(path)
    tmp = tmp_name(path)
    try:
        # a fresh name, never an existing file or a link planted under it
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_NOFOLLOW", 0)
                     | getattr(os, "O_CLOEXEC", 0), 0o644)
        with open(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        remove_path(tmp)
        raise
    fsync_dir(path.parent)


def remove_path(path: str | os.PathLike) -> None:
    """Remove a file or a directory tree; missing paths are fine. A symbolic link is
    removed itself, never followed (``lstat``; ``shutil.rmtree`` follows no link
    inside the tree)."""
    path = Path(path)
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    if stat.S_ISDIR(st.st_mode):
        shutil.rmtree(path, ignore_errors=True)
        if os.path.lexists(path):  # something really could not be removed: say what
            shutil.rmtree(path)
        return
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def tree_files(path: str | os.PathLike) -> list[Path]:
    """Every file (not directory) under ``path``."""
    out = []
    for root, _dirs, files in os.walk(path):
        out.extend(Path(root) / f for f in files)
    return out


def tree_size(path: str | os.PathLike) -> int:
    """Bytes of every file under ``path`` (a file: its size; missing: 0)."""
    path = Path(path)
    try:
        if path.is_file():
            return path.stat().st_size
    except FileNotFoundError:
        return 0
    total = 0
    for f in tree_files(path):
        try:
            total += f.lstat().st_size
        except FileNotFoundError:
            pass
    return total
