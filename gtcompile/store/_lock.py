"""The single-writer lock: ``fcntl.flock`` on a lock file.

The kernel releases a ``flock`` when its holder dies, so a lock left behind by a
killed writer never blocks the next one; the pid, host and time written into the
file are only for the message a second writer gets.
"""
from __future__ import annotations

import datetime as _dt
import fcntl
import json
import os
import socket
import stat
import weakref
from pathlib import Path

from gtcompile.errors import StoreError, StoreLockedError
from gtcompile.store import _safe

__all__ = ["WriteLock"]

# Locks held by this process. A forked child closes its copies of their descriptors,
# so that children outliving a killed writer (orphaned pool workers) never keep its
# flock alive; the parent's lock is unaffected (flock belongs to the open file
# description, which the parent still holds).
_HELD: "weakref.WeakSet[WriteLock]" = weakref.WeakSet()


def _after_fork_in_child() -> None:
    for lock in list(_HELD):
        fd, lock._fd = lock._fd, None
        if fd is not None:
            try:
                os.close(fd)
            except OSError:
                pass
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_after_fork_in_child)


class WriteLock:
    """Exclusive, non-blocking write lock of one store.

    Parameters
    ----------
    lock_path : path
        The lock file (created if missing).
    store : path
        The store it protects (named in the error message).
    remove_on_release : bool
        Unlink the lock file when releasing it (HDF5 stores keep no extra file at
        rest). Safe: a process that locks a file that was unlinked meanwhile notices
        (inode check) and retries on the new one.
    """

    def __init__(self, lock_path, store, *, remove_on_release: bool = False):
        self.lock_path = Path(lock_path)
        self.store = str(store)
        self.remove_on_release = remove_on_release
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> "WriteLock":
        if self._fd is not None:
            return self
        for _attempt in range(100):
            fd = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _read_holder(fd)
                os.close(fd)
                if holder.get("pid") is None:  # it locked the file, has not written yet
                    who = f"a process that took the lock just now; lock file {self.lock_path}"
                else:
                    who = (f"pid {holder.get('pid')} on host {holder.get('host', '?')}, since "
                           f"{holder.get('since', '?')}; lock file {self.lock_path}")
                raise StoreLockedError(
                    f"store {self.store} is being written by another live process "
                    f"({who}); wait for that build to finish or stop it") from None
            except BaseException:
                os.close(fd)
                raise
            # the file we locked must still be the one at lock_path (a releasing
            # holder may have unlinked it between our open and our flock)
            try:
                same = os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            info = {"pid": os.getpid(), "host": socket.gethostname(),
                    "since": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds")}
            os.ftruncate(fd, 0)
            os.pwrite(fd, json.dumps(info).encode(), 0)
            self._fd = fd
            _HELD.add(self)
            return self
        raise StoreLockedError(f"store {self.store}: could not take the write lock "
                               f"{self.lock_path} (it keeps being replaced)")

    def _open(self) -> int:
        """The lock file, created if missing: never through a symbolic link (a link
        planted at the lock's name, e.g. beside an HDF5 store in a shared folder,
        would make us truncate its target), and only a regular file with one name."""
        flags = (os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | getattr(os, "O_NOFOLLOW", 0)
                 | getattr(os, "O_NONBLOCK", 0))
        try:
            fd = os.open(self.lock_path, flags, 0o644)
        except OSError as e:
            if os.path.islink(self.lock_path):
                raise StoreError(
                    f"store {self.store}: its lock file {self.lock_path} is a symbolic link "
                    f"(to {os.readlink(self.lock_path)}); gtcompile never writes through a "
                    f"link: remove the link") from None
            raise StoreError(f"store {self.store}: cannot open its lock file "
                             f"{self.lock_path} ({e.strerror or e})") from None
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode) or st.st_nlink > 1:
            os.close(fd)
            what = ("is not a regular file" if not stat.S_ISREG(st.st_mode) else
                    f"has {st.st_nlink} names (a hard link to another file)")
            raise StoreError(f"store {self.store}: its lock file {self.lock_path} {what}; "
                             f"gtcompile writes its lock only into a file of its own: "
                             f"remove {self.lock_path}")
        return fd

    def check(self) -> None:
        """(Before every commit.) Nothing to check: a ``flock`` stays held until its
        holder releases it or dies, and cannot be taken over meanwhile."""

    def release(self) -> None:
        fd, self._fd = self._fd, None
        _HELD.discard(self)
        if fd is None:
            return
        try:
            if self.remove_on_release:
                try:
                    if os.stat(self.lock_path).st_ino == os.fstat(fd).st_ino:
                        os.unlink(self.lock_path)
                except FileNotFoundError:
                    pass
        finally:
            os.close(fd)  # closing the last descriptor releases the flock

    def __enter__(self):
        return self.acquire()

    def __exit__(self, *exc):
        self.release()


def _read_holder(fd: int) -> dict:
    try:
        data = os.pread(fd, 4096, 0)
        info = _safe.load_json(data.decode()) if data else {}
        return info if isinstance(info, dict) else {}
    except (OSError, ValueError):
        return {}
