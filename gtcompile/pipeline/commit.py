"""Committing a build's results to the store's writer (both executors)."""
from __future__ import annotations

import errno

from gtcompile.errors import BuildError

__all__ = ["save_and_release"]


def _store_oserror(e: OSError, store: str) -> BuildError:
    if e.errno == errno.ENOSPC:
        msg = (f"no space left on device while writing store {store!r}; the samples "
               f"already built are saved, free some space and rerun to resume")
    elif e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        what = "read-only file system" if e.errno == errno.EROFS else "permission denied"
        msg = f"cannot write store {store!r}: {what} ({e.filename or store})"
    else:
        msg = f"cannot write store {store!r}: {e.strerror or e}"
    return BuildError(msg)


def _refresh(writer, key: str, prov: dict) -> None:
    """Rewrite only the provenance of a sample whose source was touched."""
    setp = getattr(writer, "set_provenance", None)
    if callable(setp):
        setp(key, prov)
        return
    writer.put(key, writer[key], prov)


class _BackgroundWriter:
    """Runs the store writer's calls, in order, on one thread of its own, so that
    encoding and committing overlap the clustering (numba releases the GIL) and the
    unpickling of worker results. Only this thread touches the writer until
    :meth:`stop` returns. An error stops further calls and is re-raised in the
    calling thread by the next :meth:`submit` or by :meth:`stop`."""

    def __init__(self, writer, maxsize: int = 8):
        import queue
        import threading

        self.writer = writer
        self.error: BaseException | None = None
        self._q: "queue.Queue" = queue.Queue(maxsize)
        self._t = threading.Thread(target=self._run, name="gtcompile-store-writer",
                                   daemon=True)
        self._t.start()

    def _run(self) -> None:
        while True:
            op = self._q.get()
            if op is None:
                return
            if self.error is not None:
                continue  # drain without running anything after a failure
            try:
                op[0](*op[1:])
            except BaseException as e:  # noqa: BLE001 - handed to the caller
                self.error = e

    def _raise(self) -> None:
        if self.error is not None:
            raise self.error

    def submit(self, fn, *args) -> None:
        self._raise()
        self._q.put((fn,) + args)

    def stop(self, *, raise_error: bool = True) -> None:
        """Run what is queued, end the thread; re-raise its error if any."""
        if self._t.is_alive():
            self._q.put(None)
            self._t.join()
        if raise_error:
            self._raise()


def save_and_release(writer) -> None:
    """After an error: commit what was built before it, then let go of the lock (both
    executors; their own errors are swallowed, the first error is the one to report)."""
    try:
        writer.flush()
    except Exception:  # noqa: BLE001
        pass
    try:
        writer.close(compact=False)
    except Exception:  # noqa: BLE001
        pass
