"""Build a mode store from a dataset tree: parallel, resumable, idempotent, crash-safe.

:func:`build` is what ``gtcompile build`` runs. In outline:

1. **Plan** (cheap, no clustering): discover the dataset's samples, ``os.stat`` every
   source and compare ``(relative path, size, mtime_ns)`` with the store's
   provenance (one :meth:`Store.provenance_all` call). Each sample is *new*,
   *up to date*, or *changed*; store keys whose source file is gone are *missing*.
   A complete store thus costs a directory walk and a stat per file to re-check;
   numba is not even imported. A root at an fsspec URL (``s3://``, ``gs://``, ...)
   is listed through fsspec instead, and its sources are compared by the size,
   modification time and ETag/generation the listing reports (no request per file;
   see ``docs/datasets.md``); each is then read with one GET, for hash and table.
2. **Process** the new and changed samples with :func:`process_sample`, a pure
   function of ``(sample, params)`` (so any executor can run it): it reads the
   source once, hashes those bytes (XXH3-128, :data:`gtcompile._fs.HASH_ALGORITHM`),
   and for a changed sample whose content hash equals the stored one (checked with
   the stored record's algorithm: SHA-256 in format 3.0 stores) returns a
   provenance refresh only; otherwise it loads the disparity, clusters
   it with :func:`gtcompile.window_modes` and (in a build) encodes and compresses
   the table for the store. Samples run on ``workers`` *threads* of the calling
   process, each running numba's serial kernels (the kernels, file reads, hashing
   and most of the encoding release the GIL), so there is no worker start-up, no
   pickling and no second copy of numba; one worker runs each map's kernels on
   numba's thread count of plain threads instead. Before the workers start, the
   kernels the parameters need are compiled into numba's cache if it lacks them
   (:func:`gtcompile._numba_setup.ensure_kernels`: once per machine, announced
   through ``notify``). At most ``2 * workers + 2`` samples are in flight, and
   results are written in plan (key) order.
3. **Write**: the calling process is the store's only writer (on a thread of its
   own, so committing overlaps the clustering; it only writes the compressed chunks
   the workers made). It flushes (an atomic, durable commit) every
   ``flush_interval`` seconds or ``flush_every`` samples, so a crash (even
   ``kill -9``) loses at most the samples since the last flush and a rerun of the
   same build resumes where it stopped. A broken source stops the build after the
   samples before it are committed (``keep_going`` records it as a failure in the
   store instead and goes on).

Tables do not depend on the worker count or the thread count: the same inputs and
parameters give the same tables (and checksums), however the build is run.
"""
from __future__ import annotations

import collections
import errno
import logging
import os
import time
from typing import Callable, Iterator, Sequence

from gtcompile.datasets import LAYOUTS
from gtcompile.disk import disk_usage  # noqa: F401 - the 0.4 import path
from gtcompile.errors import BuildError, DatasetLayoutError
from gtcompile.locations import is_url, store_format
from gtcompile.params import parse_window
from gtcompile.pipeline.paths import dataset_root, store_location  # noqa: F401
from gtcompile.pipeline.plan import BuildPlan, _Todo, plan_build
from gtcompile.pipeline.sample import SampleResult, file_sha256, process_sample  # noqa: F401
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.progress import ProgressEvent
from gtcompile.table import TableParams

__all__ = ["build", "plan_build", "process_sample", "BuildPlan", "BuildSummary",
           "SampleResult", "DATASETS", "detect_dataset", "store_format", "file_sha256",
           "default_workers", "store_location", "dataset_root"]

logger = logging.getLogger("gtcompile.build")

#: Dataset layouts ``build`` understands: the names of :data:`gtcompile.datasets.LAYOUTS`.
DATASETS = tuple(LAYOUTS)
#: Share of otherwise-valid pixels dropped by ``max_disp`` above which a build warns.
MAX_DISP_WARN_SHARE = 0.01


def default_workers() -> int:
    """Cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def detect_dataset(root) -> str:
    """Tell the dataset layout of ``root`` from its folders, when unambiguous.

    ============  =====================================================================
    sceneflow     ``FlyingThings3D/``, ``Driving/`` or ``Monkaa/`` (any case), or ROOT
                  is one of them and holds ``disparity/``
    kitti2015     ``training/disp_occ_0/`` or ``training/disp_noc_0/``
    kitti2012     ``training/disp_occ/`` or ``training/disp_noc/``
    middlebury    ROOT is ``trainingQ``/``trainingH``/``trainingF`` (MiddEval3), or its
                  scene folders hold ``disp0.pfm`` (2014 scenes)
    eth3d         ROOT is or holds ``two_view_training_gt/``
    ============  =====================================================================

    Scene folders holding only ``disp0GT.pfm`` could be MiddEval3 or ETH3D: pass
    ``dataset=`` there (and for ``list``/``glob``, which are never detected).
    ``root`` may be a URL (the folders are listed through fsspec).

    Raises
    ------
    DatasetLayoutError
        ``root`` is missing, or matches none or several layouts.
    """
    from gtcompile.datasets import _tree_for

    tree, where = _tree_for(root)
    return _detect(tree, where if tree.remote or is_url(root) else os.fspath(root))


def _detect(tree, root: str) -> str:
    """:func:`detect_dataset` over a discovery tree (local or remote)."""
    import re

    if not tree.isdir(root):
        raise DatasetLayoutError(f"dataset root {root} does not exist or is not a directory")
    isdir = lambda *p: tree.isdir(tree.join(root, *p))  # noqa: E731
    if tree.remote:
        names = sorted(n for n, _k in tree.entries(root, lambda n: not n.startswith(".")))
    else:
        try:
            names = sorted(e.name for e in os.scandir(root) if not e.name.startswith("."))
        except OSError as e:
            raise DatasetLayoutError(f"cannot list dataset root {root}: "
                                     f"{e.strerror or e}") from None
    base = tree.basename(root.rstrip("/") if tree.remote
                         else os.path.normpath(os.path.abspath(root)))
    found = []
    parts = {"flyingthings3d", "driving", "monkaa"}
    if any(n.lower() in parts and isdir(n) for n in names) or (
            base.lower() in parts and isdir("disparity")):
        found.append("sceneflow")
    if isdir("training", "disp_occ_0") or isdir("training", "disp_noc_0"):
        found.append("kitti2015")
    if isdir("training", "disp_occ") or isdir("training", "disp_noc"):
        found.append("kitti2012")
    if re.fullmatch(r"training[QHF]", base) or any(
            tree.isfile(tree.join(root, n, "disp0.pfm")) for n in names):
        found.append("middlebury")
    if base == "two_view_training_gt" or isdir("two_view_training_gt"):
        found.append("eth3d")
    if len(found) != 1:
        what = "none of them" if not found else " and ".join(found)
        raise DatasetLayoutError(
            f"cannot tell the dataset layout of {root} (it looks like {what}); pass "
            f"--dataset, one of {', '.join(DATASETS)}")
    return found[0]


# ----------------------------------------------------------------------- execution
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


def build_params(window, eps, min_pts, max_disp, semantics) -> TableParams:
    """The :class:`TableParams` of a build's options (``window`` may be ``"MxN"``);
    bad values raise :class:`BuildError` (both executors)."""
    try:
        return TableParams(window=parse_window(window), eps=eps, min_pts=min_pts,
                           max_disp=max_disp, semantics=semantics)
    except ValueError as e:
        raise BuildError(str(e)) from None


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
        from gtcompile.distributed import build_dask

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


def _plan_and_summary(root, store, params: TableParams, select: dict, *, overwrite: bool,
                      prune: bool, dry_run: bool, warn, t_start: float,
                      executor: str = "local") -> tuple[BuildPlan, BuildSummary, bool]:
    """Plan, start the summary, warn about the plan. ``finished`` is True when there is
    nothing to run (a dry run, or an up-to-date store): the summary is then complete.
    Shared by the local and the Dask executor."""
    plan = plan_build(root, store, params=params, overwrite=overwrite, **select)
    summary = BuildSummary(store=plan.store, format=plan.format, dataset=plan.dataset,
                           params=params, dry_run=dry_run, skipped=len(plan.up_to_date),
                           missing=list(plan.missing), other=plan.other, executor=executor)
    if plan.sparse and params.window[0] == 1:
        warn(f"{plan.dataset} ground truth is sparse and the window has 1 row "
             f"({params.window[0]}x{params.window[1]}): the paper uses 3x9 for sparse "
             f"ground truth (--window 3x9)")
    if plan.missing and not prune:
        warn(f"{len(plan.missing)} store sample(s) have no source any more (e.g. "
             f"{plan.missing[0]!r}); --prune removes them")
    finished = False
    if dry_run:
        summary.plan = {"new": sorted(s.key for s in plan.new),
                        "changed": sorted(s.key for s in plan.changed),
                        "up_to_date": sorted(plan.up_to_date),
                        "missing": list(plan.missing)}
        finished = True
    elif not plan.todo and not (prune and plan.missing) and not (
            overwrite and plan.store_exists and plan.store_params != params):
        finished = True
    if finished:
        summary.bytes_on_disk = disk_usage(plan.store) if plan.store_exists else 0
        summary.elapsed = time.perf_counter() - t_start
    return plan, summary, finished


def _options(plan: BuildPlan, *, split, views, kitti_gt, pattern, list_file, column) -> dict:
    """The discovery options recorded in every sample's provenance."""
    return {"dataset": plan.dataset, "split": split, "views": list(views),
            "kitti_gt": kitti_gt, "pattern": pattern,
            "list_file": None if list_file is None else os.fspath(list_file),
            "column": column}


def _finish(summary: BuildSummary, params: TableParams, plan: BuildPlan, *, warn,
            t_start: float, warnings_seen: list) -> None:
    """Time, size and the end-of-build warnings (both executors)."""
    summary.elapsed = time.perf_counter() - t_start
    summary.bytes_on_disk = disk_usage(plan.store)
    if summary.empty:
        warn(f"{len(summary.empty)} map(s) have no valid pixel and were stored as empty "
             f"tables: {', '.join(summary.empty[:5])}" + (" ..." if len(summary.empty) > 5 else ""))
    if params.max_disp is not None and summary.over_max:
        share = summary.over_max / (summary.valid_pixels + summary.over_max)
        if share > MAX_DISP_WARN_SHARE:
            warn(f"max_disp={params.max_disp:g} drops {100 * share:.1f}% of the otherwise "
                 f"valid pixels (disparity >= {params.max_disp:g}); full-resolution "
                 f"Middlebury/ETH3D need a larger --max-disp (or --max-disp none)")
    summary.warnings = warnings_seen


def _first_error(error: str, summary: BuildSummary) -> BuildError:
    return BuildError(f"{error} (the {summary.clustered + summary.refreshed} samples built "
                      f"before it are saved; --keep-going builds the rest)")
