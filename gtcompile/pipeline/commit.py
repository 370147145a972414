"""Committing a build's results: :class:`Committer`, the per-result commit loop that
both executors feed, in plan (key) order, through one :class:`StoreWriter`.

An executor only produces results. The local one yields one :class:`SampleResult` at a
time, carrying its encoded table; the Dask one yields a batch's results together with
the part its task wrote (the tables are in the part, so only the part is committed).
The committer stores each result, or records its failure (``keep_going``) or its
provenance refresh, stops at the first broken source otherwise, counts it in the
:class:`BuildSummary`, flushes at least every ``flush_interval`` seconds or
``flush_every`` samples, reports progress, prunes, and closes the writer; on an error
it commits what came before and releases the store's lock.
"""
from __future__ import annotations

import errno
import time
from typing import Callable, Iterable, Sequence

from gtcompile.errors import BuildError
from gtcompile.pipeline.options import CommitOptions
from gtcompile.pipeline.sample import SampleResult
from gtcompile.progress import ProgressEvent

__all__ = ["Committer", "save_and_release"]


class Committer:
    """Commits results to ``writer`` in the order they are given (plan order).

    Parameters
    ----------
    writer : StoreWriter
        Opened for this build (holds the store's lock).
    plan : BuildPlan
        Its changed samples are the ones counted as rebuilt (and whose stale table a
        recorded failure deletes).
    summary : BuildSummary
        Updated as results come in.
    options : CommitOptions
    total : int
        Samples to process (for the progress events).
    progress : callable, optional
        Called with a :class:`ProgressEvent` after each :meth:`add`.
    background : bool
        Run the writer's calls on a thread of their own (:class:`_BackgroundWriter`),
        so that committing overlaps the clustering (the local executor).
    on_first_error : callable, optional
        Called at the first broken source (without ``keep_going``), so that the
        executor submits nothing more.
    """

    def __init__(self, writer, plan, summary, options: CommitOptions, *, total: int,
                 progress: Callable[[ProgressEvent], None] | None = None,
                 background: bool = False, on_first_error: Callable[[], None] | None = None):
        self.writer = writer
        self.summary = summary
        self.options = options
        self.total = total
        self.progress = progress
        self.on_first_error = on_first_error
        self.changed_keys = {s.key for s in plan.changed}
        #: ``"<path>: <reason>"`` of the first broken source (without ``keep_going``)
        self.first_error: str | None = None
        self.done = 0
        self._unsaved = 0  # results written to the writer since the last flush
        self._last_flush = time.monotonic()
        self._t0 = time.perf_counter()
        self._bg = _BackgroundWriter(writer) if background else None
        self._do = self._bg.submit if background else _call

    def add(self, results: Sequence[SampleResult], part=None) -> None:
        """Commit ``results``; ``part`` (a :class:`~gtcompile.store.PartInfo`) holds
        their tables when a task wrote them (else each table is put here)."""
        if self.first_error is not None:
            return  # in flight behind the first broken source: not stored, so what is
            # saved does not depend on the worker count
        if part is not None:
            self._do(self.writer.commit_part, part)
        for res in results:
            self._record(res, in_part=part is not None)
        o = self.options
        now = time.monotonic()
        if self._unsaved and (self._unsaved >= o.flush_every
                              or now - self._last_flush >= o.flush_interval):
            self._do(self.writer.flush)
            self._unsaved, self._last_flush = 0, now
        self._progress()

    def _record(self, res: SampleResult, *, in_part: bool) -> None:
        if self.first_error is not None:
            return
        self.done += 1
        summary, writer = self.summary, self.writer
        if res.error is not None:
            summary.failed.append((res.key, res.error))
            if self.options.keep_going:
                if res.key in self.changed_keys:  # its stored table is stale now
                    self._do(writer.delete, res.key)
                self._do(writer.record_failure, res.key, res.error)
                self._unsaved += 1
            else:
                self.first_error = res.error
                if self.on_first_error is not None:
                    self.on_first_error()
        elif res.refreshed:
            self._do(_refresh, writer, res.key, res.provenance)
            summary.refreshed += 1
            self._unsaved += 1
        else:
            if not in_part:
                if res.encoded is not None:
                    self._do(writer.put_encoded, res.encoded)
                else:
                    self._do(writer.put, res.key, res.table, res.provenance)
                self._unsaved += 1
            summary.add_built(res, self.changed_keys)

    def _progress(self, final: bool = False) -> None:
        if self.progress is not None:
            self.progress(ProgressEvent(done=self.done, total=self.total,
                                        pixels=self.summary.pixels,
                                        elapsed=time.perf_counter() - self._t0, final=final))

    def run(self, units: Iterable[tuple], to_prune: Sequence[str] = (), *,
            before_close: Callable[[], None] | None = None,
            on_abort: Callable[[], None] | None = None) -> str | None:
        """Commit every ``(results, part)`` of ``units``, prune ``to_prune``, close the
        writer; return the first broken source's error (without ``keep_going``).

        ``before_close`` runs after the last write, before the writer closes;
        ``on_abort`` first thing on an error, before what was built is committed and
        the lock released (the error then propagates)."""
        summary = self.summary
        try:
            for results, part in units:
                self.add(results, part)
            for k in to_prune:
                self._do(self.writer.delete, k)
                summary.pruned.append(k)
            if to_prune:
                summary.missing = [k for k in summary.missing if k not in set(to_prune)]
            if self._bg is not None:
                self._bg.stop()
            if before_close is not None:
                before_close()
            # flush, merge parts only if the file budget needs it, consolidate (HDF5),
            # release the lock; errors propagate
            self.writer.close(compact="auto")
        except BaseException:
            if on_abort is not None:
                on_abort()
            if self._bg is not None:
                self._bg.stop(raise_error=False)  # what was queued before the error still runs
            save_and_release(self.writer)
            raise
        self._progress(final=True)
        return self.first_error


def _call(fn, *args) -> None:
    fn(*args)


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
