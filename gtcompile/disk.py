"""How many bytes a store takes on disk (``gtcompile info`` and a build's summary).

A module of its own, below both the build and the inspection commands, so that
``gtcompile info`` reads a store's size without importing the build."""
from __future__ import annotations

import os

from gtcompile.locations import is_url

__all__ = ["disk_usage"]


def disk_usage(path) -> int:
    """Bytes a store takes on disk (a file's size, or a folder's files summed; for a
    store at a URL, its objects summed)."""
    if is_url(path):
        return _remote_bytes(path)
    path = os.fspath(path)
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


def _remote_bytes(url) -> int:
    """The summed size of the objects of the Zarr store at ``url``."""
    # TODO(lead): use gtcompile.store.bytes_on_disk after merge
    from gtcompile.store._remote import RemoteZarrBackend

    return RemoteZarrBackend(url).bytes_on_disk()
