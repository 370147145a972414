"""The local executor: :func:`process_sample` on worker threads of this process, each
result committed by this process (:func:`build`)."""
from __future__ import annotations

import collections
import logging
import time
from typing import Callable, Iterator, Sequence

from gtcompile.errors import BuildError
from gtcompile.pipeline.commit import _BackgroundWriter, _refresh, _store_oserror, save_and_release
from gtcompile.pipeline.options import build_params, default_workers
from gtcompile.pipeline.plan import _Todo
from gtcompile.pipeline.run import _finish, _first_error, _options, _plan_and_summary
from gtcompile.pipeline.sample import SampleResult, process_sample
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.progress import ProgressEvent
from gtcompile.table import TableParams

__all__ = ["build"]

logger = logging.getLogger("gtcompile.build")


class _Runner:
    """Runs :func:`process_sample` over todo items on ``workers`` threads; yields the
    results in submission order.

    More than one worker: each thread runs numba's serial kernels (``num_threads=1``:
    nogil, no thread pool), so the workers together keep every core busy and the
    reading, hashing and encoding of one sample overlap the clustering of another.
    One worker: each map's kernels run on numba's thread count of plain threads.
    """

    def __init__(self, todo: Sequence[_Todo], params: TableParams, *, root: str,
                 workers: int, options: dict, codec=None):
        self.todo = todo
        self.params = params
        self.root = root
        self.workers = max(1, min(int(workers), len(todo) or 1))
        self.options = options
        self.codec = codec
        self.stopped = False
        self.threads = None if self.workers == 1 else 1

    def stop(self) -> None:
        """Submit nothing more (in-flight samples are still yielded)."""
        self.stopped = True

    def __iter__(self) -> Iterator[SampleResult]:
        from concurrent.futures import ThreadPoolExecutor

        ex = ThreadPoolExecutor(max_workers=self.workers, thread_name_prefix="gtcompile-build")
        window = 2 * self.workers + 2
        pending: collections.deque = collections.deque()
        items = iter(self.todo)

        def fill():
            while not self.stopped and len(pending) < window:
                t = next(items, None)
                if t is None:
                    return
                pending.append(ex.submit(process_sample, t.sample, self.params, root=self.root,
                                         expect_hash=t.expect_hash,
                                         num_threads=self.threads, options=self.options,
                                         codec=self.codec))

        try:
            fill()
            while pending:
                res = pending.popleft().result()
                fill()
                yield res
        finally:
            self.stopped = True
            for f in pending:
                f.cancel()
            ex.shutdown(wait=True)


def build(root, store, *, dataset: str | None = None, window=(1, 9), eps: float = 3.0,
          min_pts: int = 1, max_disp: float | None = 192.0, semantics: str = "dbscan",
          split: str = "all", views: Sequence[str] = ("left",), kitti_gt: str = "occ",
          list_file=None, column: int = 0, pattern: str | None = None,
          format: str | None = None, workers: int | None = None, keep_going: bool = False,
          prune: bool = False, overwrite: bool = False, dry_run: bool = False,
          progress: Callable[[ProgressEvent], None] | None = None,
          warn: Callable[[str], None] | None = None,
          flush_interval: float = 2.0, flush_every: int = 256, executor: str = "local",
          scheduler=None, batch_size: int | None = None,
          notify: Callable[[str], None] | None = None) -> BuildSummary:
    """Build (or bring up to date) the mode store ``store`` from the dataset at ``root``.

    Parameters
    ----------
    root : path
        Dataset root (layout per ``dataset``; see :mod:`gtcompile.datasets`).
    store : path
        Output store; created if missing. ``.h5``/``.hdf5`` gives HDF5, else Zarr.
    dataset : {"sceneflow", "kitti2015", "kitti2012", "middlebury", "eth3d", "list", "glob"}
        Layout of ``root``; None detects it from marker folders when unambiguous
        (:func:`detect_dataset`).
    window, eps, min_pts, max_disp, semantics
        Clustering parameters (see :func:`gtcompile.window_modes`); ``window`` is
        ``(m, n)`` or ``"MxN"``.
    split, views, kitti_gt, list_file, column, pattern
        Sample selection, passed to :func:`gtcompile.datasets.discover`.
    format : {"zarr", "hdf5"}, optional
        Store backend (default from the suffix).
    workers : int, optional
        Worker threads, each running the serial kernels (one sample at a time per
        thread); 1 runs each map on numba's thread count. Default: all cores.
        Tables do not depend on it.
    keep_going : bool
        Record broken sources as failures in the store and build the rest (the
        summary lists them) instead of stopping at the first one.
    prune : bool
        Delete store samples whose source file is gone.
    overwrite : bool
        Empty the store and rebuild it from scratch (needed when the existing store
        has other parameters, else refused).
    dry_run : bool
        Only plan: write nothing, do not create the store.
    progress : callable, optional
        Called with a :class:`~gtcompile.progress.ProgressEvent` after each sample.
    warn : callable, optional
        Called with each warning message (default: ``logging`` warning).
    flush_interval, flush_every : float, int
        Commit the store at least this often (seconds, samples).
    executor : {"local", "dask"}
        ``"local"``: worker threads of this process. ``"dask"``: tasks on a
        ``dask.distributed`` cluster, each writing its own part of the store, committed
        here (:func:`gtcompile.distributed.build_dask`; same tables, same guarantees).
    scheduler : str, distributed.Client or cluster, optional
        ``executor="dask"``: the scheduler address (``"tcp://host:8786"``), client or
        cluster to use; None starts a ``LocalCluster`` of ``workers`` processes.
    batch_size : int, optional
        ``executor="dask"``: samples per task (and per part); default about four
        tasks per worker thread.
    notify : callable, optional
        Called with informational messages: ``"compiling kernels, first run only"``
        when numba's cache lacks the build's kernels (once, before the samples
        start); ``executor="dask"``: the cluster size and the dashboard link.

    Returns
    -------
    BuildSummary
        With ``keep_going``, failed samples are in ``summary.failed``.

    Raises
    ------
    BuildError
        A source is broken (without ``keep_going``; the samples built before it are
        committed first), the store has other parameters, or it cannot be written.
    StoreLockedError
        Another live build is writing the store.
    DatasetLayoutError
        ``root`` is missing or does not match ``dataset``.
    """
    if executor == "dask":
        from gtcompile.pipeline.dask import build_dask

        return build_dask(root, store, scheduler=scheduler, batch_size=batch_size,
                          dataset=dataset, window=window, eps=eps, min_pts=min_pts,
                          max_disp=max_disp, semantics=semantics, split=split, views=views,
                          kitti_gt=kitti_gt, list_file=list_file, column=column,
                          pattern=pattern, format=format, workers=workers,
                          keep_going=keep_going, prune=prune, overwrite=overwrite,
                          dry_run=dry_run, progress=progress, warn=warn, notify=notify,
                          flush_interval=flush_interval, flush_every=flush_every)
    if executor != "local":
        raise BuildError(f"executor must be 'local' or 'dask', got {executor!r}")
    for name, value in (("scheduler", scheduler), ("batch_size", batch_size)):
        if value is not None:
            raise BuildError(f"{name} is an option of executor='dask' (the local executor "
                             f"got {name}={value!r})")
    t_start = time.perf_counter()
    params = build_params(window, eps, min_pts, max_disp, semantics)
    if workers is not None and int(workers) < 1:
        raise BuildError(f"workers must be >= 1, got {workers!r}")
    workers = default_workers() if workers is None else int(workers)
    warnings_seen: list[str] = []

    def _warn(msg: str) -> None:
        warnings_seen.append(msg)
        (warn or logger.warning)(msg)

    plan, summary, finished = _plan_and_summary(
        root, store, params, dict(dataset=dataset, split=split, views=views,
                                  kitti_gt=kitti_gt, list_file=list_file, column=column,
                                  pattern=pattern, format=format),
        overwrite=overwrite, prune=prune, dry_run=dry_run, warn=_warn, t_start=t_start)
    if finished:
        return summary
    todo = plan.todo
    to_prune = list(plan.missing) if prune else []

    from gtcompile.store import open_store
    options = _options(plan, split=split, views=views, kitti_gt=kitti_gt, pattern=pattern,
                       list_file=list_file, column=column)
    try:
        writer = open_store(plan.store, mode="a", params=params, format=plan.format,
                            overwrite=overwrite)
    except OSError as e:
        raise _store_oserror(e, plan.store) from None

    if todo:
        # once per machine, before the workers start: they all run these kernels
        # TODO(lead): gtcompile.jit after merge
        from gtcompile._numba_setup import ensure_kernels

        ensure_kernels(params, notify=notify)
    changed_keys = {s.key for s in plan.changed}
    runner = _Runner(todo, params, root=plan.root, workers=workers, options=options,
                     codec=writer.codec)
    summary.workers = runner.workers
    first_error: SampleResult | None = None
    last_flush = time.monotonic()
    since_flush = 0
    done = 0
    t_proc = time.perf_counter()
    bg = _BackgroundWriter(writer)
    try:
        try:
            for res in runner:
                if first_error is not None:
                    continue  # in flight behind the first broken source: not stored, so
                    # what is saved does not depend on the worker count
                done += 1
                if res.error is not None:
                    summary.failed.append((res.key, res.error))
                    if keep_going:
                        if res.key in changed_keys:  # its stored table is stale now
                            bg.submit(writer.delete, res.key)
                        bg.submit(writer.record_failure, res.key, res.error)
                    elif first_error is None:
                        first_error = res
                        runner.stop()
                elif res.refreshed:
                    bg.submit(_refresh, writer, res.key, res.provenance)
                    summary.refreshed += 1
                else:
                    if res.encoded is not None:
                        bg.submit(writer.put_encoded, res.encoded)
                    else:
                        bg.submit(writer.put, res.key, res.table, res.provenance)
                    summary.add_built(res, changed_keys)
                since_flush += 1
                now = time.monotonic()
                if since_flush >= flush_every or now - last_flush >= flush_interval:
                    bg.submit(writer.flush)
                    last_flush, since_flush = now, 0
                if progress is not None:
                    progress(ProgressEvent(done=done, total=len(todo), pixels=summary.pixels,
                                           elapsed=time.perf_counter() - t_proc))
            for k in to_prune:
                bg.submit(writer.delete, k)
                summary.pruned.append(k)
            if to_prune:
                summary.missing = [k for k in summary.missing if k not in set(to_prune)]
            bg.stop()
            # flush, merge parts only if the file budget needs it, consolidate (HDF5),
            # release the lock; errors propagate
            writer.close(compact="auto")
        except BaseException:
            bg.stop(raise_error=False)  # what was queued before the error still runs
            save_and_release(writer)
            raise
    except OSError as e:
        raise _store_oserror(e, plan.store) from None
    if progress is not None:
        progress(ProgressEvent(done=done, total=len(todo), pixels=summary.pixels,
                               elapsed=time.perf_counter() - t_proc, final=True))
    _finish(summary, params, plan, warn=_warn, t_start=t_start, warnings_seen=warnings_seen)
    if first_error is not None:
        raise _first_error(first_error.error, summary)
    return summary
