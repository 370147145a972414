"""Distributed builds on Dask: :func:`build_dask` (``gtcompile build --executor dask``).

The build is the same as :func:`gtcompile.build.build` (same plan, same tables, same
summary); only the execution differs:

1. **Plan** in the calling process (the *client*): :func:`~gtcompile.build.plan_build`
   compares the sources with the store's provenance.
2. The client **opens the store's writer** (it takes the write lock and
   garbage-collects parts no committed state refers to) *before* any task starts.
3. The samples to build are cut into **batches** (consecutive keys); one
   ``dask.distributed`` task per batch runs on a worker: it reads and clusters each
   sample (:func:`~gtcompile.build.process_sample`) and writes the batch's tables as
   one immutable *part* of the store (:func:`gtcompile.store.write_part`). A task
   returns only small metadata (the part's :class:`~gtcompile.store.PartInfo`, the
   per-sample statistics and errors), never the tables.
4. The client **commits** the parts in batch (key) order, each once its task and
   those before it are complete (:meth:`~gtcompile.store.StoreWriter.commit_part`),
   as a local build writes its results in key order; a commit is atomic and
   durable. Failures (``keep_going``) and provenance refreshes are recorded by the
   client's writer too. Without ``keep_going`` a task stops at a broken source and
   the client commits exactly the samples before it (as a local build does),
   cancelling the later batches.

Why this is as safe as a local build:

* A part is invisible until the client commits it; a task that dies half way leaves
  at most an uncommitted part (or a staging leftover), which no reader sees.
* Part names are unique per *attempt* (:func:`write_part` adds a random suffix), so
  the retry of a task whose worker died never collides with the dead attempt's
  files; the client commits only the part of the attempt whose result it received.
* Uncommitted parts of dead attempts are removed by
  :meth:`~gtcompile.store.StoreWriter.discard_orphans` once every task of this build
  has finished (and, failing that, by the next writer that opens the store).
* A crashed client (or an interrupted build) loses only the parts not yet
  committed; a rerun plans again from the committed state and builds the rest.
* Tables are pure functions of ``(source, params)``: whichever worker, thread count
  or attempt computes a sample, its table (and checksum) is the same, so a
  distributed build equals a local one sample for sample.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import time
import uuid
from typing import Callable, Sequence

from gtcompile.errors import BuildError
from gtcompile.pipeline.commit import Committer, _store_oserror
from gtcompile.pipeline.options import (EXECUTORS, BuildOptions, CommitOptions,
                                        default_workers)
from gtcompile.pipeline.run import drive
from gtcompile.pipeline.sample import process_sample
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.progress import ProgressEvent
from gtcompile.table import TableParams

__all__ = ["build_dask", "run_dask", "BatchResult", "run_batch", "default_batch_size",
           "EXECUTORS"]

logger = logging.getLogger("gtcompile.distributed")

#: A batch (one task, one part) holds at most this many samples.
MAX_BATCH = 256
#: Batches per worker thread the default batch size aims at (load balance, retries).
BATCHES_PER_THREAD = 4
#: Times dask retries a task that *raised* (a worker that died is retried by dask's
#: own ``distributed.scheduler.allowed-failures``, 3 by default).
TASK_RETRIES = 2
#: Seconds to wait for the scheduler at ``--scheduler`` (and for a first worker).
CONNECT_TIMEOUT = 30.0


# -------------------------------------------------------------------------- the task
@dataclasses.dataclass
class BatchResult:
    """What one batch task returns to the client (small; no tables).

    Attributes
    ----------
    batch : int
        Index of the batch in the build.
    part : dict or None
        :meth:`PartInfo.to_dict` of the part the task wrote (None when no sample of
        the batch produced a table: all failed or were only refreshed).
    results : list of SampleResult
        One per sample of the batch, in key order, with ``table`` set to None.
    worker : str or None
        Address of the worker that ran the task.
    seconds : float
        Wall time of the task (clustering and writing).
    """

    batch: int
    part: dict | None
    results: list
    worker: str | None = None
    seconds: float = 0.0


def _numba_threads(host_threads: dict | None) -> int:
    """Numba threads for one task on this worker.

    Where several tasks can run at once in this process (a worker with
    ``nthreads > 1``, or several in-process workers), each clusters serially: the
    ``workqueue`` threading layer must not be entered from two threads, and the
    tasks already use the cores. A lone one-thread worker process gets its share
    of the host's cores: ``cores // (dask threads of all workers on this host)``.
    """
    try:
        from distributed import get_worker
        from distributed.worker import Worker

        w = get_worker()
        in_process = sum(int(x.state.nthreads) for x in list(Worker._instances))
        host = _host(w.address)
    except (ImportError, ValueError, AttributeError):
        return 1
    if max(in_process, int(w.state.nthreads)) > 1:
        return 1
    load = (host_threads or {}).get(host, 1)
    return max(1, default_workers() // max(1, int(load)))


#: Tune glibc's malloc in each worker process that runs a batch (see :func:`_tune_malloc`).
TUNE_MALLOC = True


def _tune_malloc() -> None:
    """Keep a worker's large temporaries on the heap (once per process, glibc only:
    :func:`gtcompile.pipeline.memory.tune_malloc`).

    Dask's nanny starts workers with ``MALLOC_TRIM_THRESHOLD_=65536`` (to return freed
    memory to the system early). That also freezes glibc's mmap threshold at 128 KiB,
    so every map-sized array (a 540x960 map is 2 MiB) is a fresh ``mmap`` whose pages
    fault in on first touch and are unmapped when freed: about 3,400 page faults and
    ~9 ms of system time per 540x960 map, a third more CPU than a local build. Here
    the thresholds become ``MALLOC_MMAP_THRESHOLD`` / ``MALLOC_TRIM_THRESHOLD`` of
    :mod:`gtcompile.pipeline.memory` (a worker then keeps up to the latter of freed
    memory). ``TUNE_MALLOC = False`` leaves the worker's malloc alone.
    """
    if TUNE_MALLOC:
        from gtcompile.pipeline.memory import tune_malloc

        tune_malloc()


def _is_local(scheduler) -> bool:
    """A scheduler whose workers run on this machine: a cluster object started here
    (``LocalCluster``), or an address on the loopback interface."""
    if isinstance(scheduler, str):
        return _host(scheduler) in ("127.0.0.1", "localhost", "::1", "[::1]")
    return type(scheduler).__name__ == "LocalCluster"


def _host(address: str) -> str:
    """``"tcp://10.0.0.5:4321"`` -> ``"10.0.0.5"``."""
    rest = address.split("://", 1)[-1]
    return rest.rsplit(":", 1)[0] if ":" in rest else rest


def run_batch(batch: int, todo: Sequence, params: TableParams, *, root: str, store: str,
              format: str, options: dict, part_prefix: str,
              host_threads: dict | None = None, num_threads: int | None = None,
              stop_at_error: bool = False) -> BatchResult:
    """Cluster one batch of samples and write their tables as one part (a Dask task).

    Parameters
    ----------
    batch : int
        Index of the batch (names the part: ``<part_prefix>-<batch>-<random>``).
    todo : sequence of gtcompile.pipeline.plan._Todo
        The samples (with the stored hash of changed ones).
    params : TableParams
    root, store, format : str
        Dataset root, store path or URL and backend.
    options : dict
        Discovery options recorded in the provenance.
    part_prefix : str
        Identifies the build (part ids are ``[A-Za-z0-9_-]``).
    host_threads : dict, optional
        ``{host: dask threads on that host}`` (to share cores between the workers of
        one machine; see :func:`_numba_threads`).
    num_threads : int, optional
        Numba threads per sample; None: from ``host_threads``.
    stop_at_error : bool
        Stop at the first broken source (its result is the last one returned) and
        write only the samples before it, as a local build without ``keep_going``
        stores only the samples before the first broken one.

    Returns
    -------
    BatchResult
        Broken sources come back as ``SampleResult.error``; only a store that cannot
        be written raises (and dask retries the task).
    """
    from gtcompile.store import chunk_codec, write_part

    _tune_malloc()
    from gtcompile.pipeline.kernels import ensure_build_kernels

    # a worker whose machine's cache lacks the kernels compiles them; the workers of
    # one machine take turns (a lock beside the cache), so the later ones load them
    ensure_build_kernels(params)
    t0 = time.perf_counter()
    threads = _numba_threads(host_threads) if num_threads is None else int(num_threads)
    codec = chunk_codec(format)  # each table is compressed as soon as it is computed:
    # a batch holds its samples' compressed chunks, not their tables
    results = []
    for t in todo:
        r = process_sample(t.sample, params, root=root, expect_hash=t.expect_hash,
                           num_threads=threads, options=options, codec=codec)
        results.append(r)
        if stop_at_error and r.error is not None:
            break
    good = [r.encoded for r in results if r.error is None and not r.refreshed]
    part = None
    if good:
        info = write_part(store, f"{part_prefix}-{batch:05d}", good, params, format=format)
        part = info.to_dict()
    for r in results:
        r.table = r.encoded = None  # the client needs only the statistics
    try:
        from distributed import get_worker

        worker = get_worker().address
    except (ImportError, ValueError):
        worker = None
    return BatchResult(batch=batch, part=part, results=results, worker=worker,
                       seconds=time.perf_counter() - t0)


# ----------------------------------------------------------------------- the client
def default_batch_size(n: int, threads: int) -> int:
    """Samples per task: about :data:`BATCHES_PER_THREAD` tasks per worker thread
    (so that a slow or lost task does not hold up the end of the build), at most
    :data:`MAX_BATCH` (parts of 256 maps are the store's default), and at least what
    keeps a fresh Zarr store of ``n`` samples within its file budget of
    ``n / 50 + 40`` files at 2 files per part
    (:meth:`~gtcompile.store.StoreWriter.over_file_budget`), so that the client never
    has to merge the parts the workers wrote."""
    if n <= 0:
        return 1
    max_parts = max(1, int((n / 50 + 40 - 4) // 2))
    floor = math.ceil(n / max_parts)
    want = math.ceil(n / (BATCHES_PER_THREAD * max(1, threads)))
    return max(1, min(MAX_BATCH, max(floor, want)))


def _batches(todo: list, size: int) -> list[list]:
    return [todo[i:i + size] for i in range(0, len(todo), size)]


class _DaskSession:
    """A ``distributed.Client`` for the build: connected to ``scheduler`` (an address,
    a ``Client`` or a cluster object), or to a ``LocalCluster`` of ``workers``
    one-thread processes started here (and closed by :meth:`close`)."""

    def __init__(self, scheduler=None, *, workers: int | None = None):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise BuildError("the dask executor needs dask.distributed: pip install "
                             "'gtcompile[dask]'") from None
        self.cluster = None
        self.own_client = True
        if scheduler is None:
            n = default_workers() if workers is None else int(workers)
            if n < 1:
                raise BuildError(f"workers must be >= 1, got {workers!r}")
            self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                        dashboard_address=":0")
            self.client = Client(self.cluster)
        elif isinstance(scheduler, Client):
            self.client = scheduler
            self.own_client = False
        elif isinstance(scheduler, str):
            if not scheduler.strip():
                raise BuildError("scheduler must be an address like tcp://host:8786, got ''")
            try:
                self.client = Client(scheduler, timeout=CONNECT_TIMEOUT)
            except (OSError, TimeoutError) as e:
                raise BuildError(f"cannot connect to the Dask scheduler {scheduler!r} "
                                 f"within {CONNECT_TIMEOUT:g} s ({e}); is it running and "
                                 f"reachable from here?") from None
            except ValueError as e:  # a malformed address
                raise BuildError(f"scheduler {scheduler!r} is not a Dask scheduler address "
                                 f"(e.g. tcp://10.0.0.5:8786): {e}") from None
        elif hasattr(scheduler, "scheduler_address"):  # a cluster object
            self.client = Client(scheduler)
        else:
            raise BuildError(f"scheduler must be an address (tcp://host:8786), a "
                             f"distributed.Client or a cluster, got {type(scheduler).__name__}")

    @property
    def dashboard(self) -> str | None:
        try:
            return self.client.dashboard_link or None
        except Exception:  # noqa: BLE001 - no dashboard (bokeh missing, ...)
            return None

    def host_threads(self) -> tuple[dict, int, int]:
        """``({host: dask threads}, workers, threads)`` of the cluster now (waits up to
        :data:`CONNECT_TIMEOUT` for a first worker)."""
        info = self.client.scheduler_info(n_workers=-1)
        if not info.get("workers"):
            try:
                self.client.wait_for_workers(1, timeout=CONNECT_TIMEOUT)
            except (TimeoutError, OSError):
                raise BuildError(f"the Dask cluster has no worker (none joined within "
                                 f"{CONNECT_TIMEOUT:g} s)") from None
            info = self.client.scheduler_info(n_workers=-1)
        hosts: dict[str, int] = {}
        total = 0
        for addr, w in info["workers"].items():
            n = int(w.get("nthreads", 1))
            h = _host(addr)  # the same key as the worker computes for itself
            hosts[h] = hosts.get(h, 0) + n
            total += n
        return hosts, len(info["workers"]), total

    def close(self) -> None:
        if self.own_client:
            try:
                self.client.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass
        if self.cluster is not None:
            try:
                self.cluster.close()
            except Exception:  # noqa: BLE001
                pass


def build_dask(root, store, *, scheduler=None, batch_size: int | None = None,
               dataset: str | None = None, window=(1, 9), eps: float = 3.0,
               min_pts: int = 1, max_disp: float | None = 192.0, semantics: str = "dbscan",
               split: str = "all", views: Sequence[str] = ("left",), kitti_gt: str = "occ",
               list_file=None, column: int = 0, pattern: str | None = None,
               format: str | None = None, workers: int | None = None,
               keep_going: bool = False, prune: bool = False, overwrite: bool = False,
               dry_run: bool = False, progress: Callable[[ProgressEvent], None] | None = None,
               warn: Callable[[str], None] | None = None,
               notify: Callable[[str], None] | None = None,
               flush_interval: float = 2.0, flush_every: int = 256):
    """Build (or bring up to date) the mode store ``store`` on a Dask cluster.

    Same arguments, result and guarantees as :func:`gtcompile.build.build` (which
    calls this for ``executor="dask"``), plus:

    Parameters
    ----------
    scheduler : str, distributed.Client or cluster, optional
        Where to run: a scheduler address (``"tcp://host:8786"``), an existing
        ``Client`` (left open) or a cluster object (``LocalCluster``,
        ``dask_jobqueue.SLURMCluster``, ...). None starts a ``LocalCluster`` of
        ``workers`` one-thread worker processes (default: all cores) for the build.
        The workers must see ``root`` and ``store`` under the same paths (shared file
        system) or URLs (object storage) as the client.
    batch_size : int, optional
        Samples per task (and per part). Default :func:`default_batch_size`: about
        four tasks per worker thread, at most 256.
    notify : callable, optional
        Called with informational messages (the dashboard link, the cluster size).
    workers : int, optional
        Worker processes of the ``LocalCluster`` started when ``scheduler`` is None
        (ignored otherwise).
    flush_interval, flush_every : float, int
        Failure records and provenance refreshes are committed at least this often;
        parts are committed in batch (key) order, each as soon as its task and those
        of all the batches before it have completed.

    Returns
    -------
    BuildSummary
        ``workers`` is the number of Dask worker threads.

    Raises
    ------
    BuildError
        As :func:`~gtcompile.build.build`; also: the scheduler cannot be reached, the
        cluster has no worker, or a task kept failing (a worker died on it
        repeatedly, or the store cannot be written from the workers). Everything
        committed before stays committed; rerun to resume.
    """
    return run_dask(BuildOptions.from_keywords(
        root, store, dataset=dataset, window=window, eps=eps, min_pts=min_pts,
        max_disp=max_disp, semantics=semantics, split=split, views=views, kitti_gt=kitti_gt,
        list_file=list_file, column=column, pattern=pattern, format=format, workers=workers,
        keep_going=keep_going, prune=prune, overwrite=overwrite, dry_run=dry_run,
        progress=progress, warn=warn, flush_interval=flush_interval, flush_every=flush_every,
        executor="dask", scheduler=scheduler, batch_size=batch_size, notify=notify))


def run_dask(opts: BuildOptions) -> BuildSummary:
    """Build on a Dask cluster (``executor="dask"``; see :func:`build_dask`)."""
    ex = opts.execution
    t_start = time.perf_counter()
    params = opts.table.params()
    if ex.batch_size is not None and int(ex.batch_size) < 1:
        raise BuildError(f"batch_size must be >= 1, got {ex.batch_size!r}")
    if ex.workers is not None and int(ex.workers) < 1:
        raise BuildError(f"workers must be >= 1, got {ex.workers!r}")
    notify = opts.callbacks.notify

    def _note(msg: str) -> None:
        (notify or logger.info)(msg)

    def execute(plan, summary, options) -> str | None:
        todo = plan.todo
        to_prune = list(plan.missing) if opts.output.prune else []

        from gtcompile.store import open_store

        if todo and (ex.scheduler is None or _is_local(ex.scheduler)):
            # the workers share this machine's kernel cache: compile into it once, here,
            # before they start (each worker then loads, none compiles)
            from gtcompile.pipeline.kernels import ensure_build_kernels

            ensure_build_kernels(params, notify=_note)
        session = _DaskSession(ex.scheduler, workers=ex.workers) if todo else None
        try:
            try:
                writer = open_store(plan.store, mode="a", params=params, format=plan.format,
                                    overwrite=opts.output.overwrite)
            except OSError as e:
                raise _store_oserror(e, plan.store) from None
            try:
                return _run(session, writer, plan, todo, to_prune, params, summary, options,
                            commit=opts.commit, batch_size=ex.batch_size,
                            progress=opts.callbacks.progress, note=_note)
            except OSError as e:
                raise _store_oserror(e, plan.store) from None
        finally:
            if session is not None:
                session.close()

    return drive(opts, params, t_start, execute, executor="dask", log=logger)


def _task_error(e: BaseException, batch: list) -> BuildError:
    first, last = batch[0].sample.key, batch[-1].sample.key
    what = f"samples {first} .. {last}" if len(batch) > 1 else f"sample {first}"
    name = type(e).__name__
    if name == "KilledWorker":
        return BuildError(f"Dask workers died repeatedly while building {what} (out of "
                          f"memory? see the worker logs); the samples already built are "
                          f"saved, rerun to resume")
    return BuildError(f"a Dask task building {what} failed: {name}: {e}; the samples "
                      f"already built are saved, rerun to resume")


def _run(session, writer, plan, todo, to_prune, params, summary, options, *,
         commit: CommitOptions, batch_size, progress, note) -> str | None:
    """Submit the batches and hand their results to the :class:`Committer` **in batch
    (key) order**, as a local build commits its results in key order: a batch that
    completes early waits (its part is written, not yet visible) until the ones before
    it are committed. So a killed client loses only uncommitted parts, and a build
    stopped by a broken source (without ``keep_going``) has committed exactly the
    samples before it, whatever the cluster. Closes the writer (also on error, after
    committing what is done). Returns the first broken source's error (without
    ``keep_going``)."""
    from distributed import as_completed

    from gtcompile.store import PartInfo

    futures: list = []
    clean = True  # every task this build started has finished
    # commit_part compacts small parts on the client; a distributed build sizes its
    # parts by batch instead (the client does not rewrite what the workers wrote,
    # unless the store ends up over its file budget: close(compact="auto"))
    writer.compact_small_parts = 0
    committer = Committer(writer, plan, summary, commit, total=len(todo), progress=progress)

    def units():
        """``(results, part)`` of each batch, in batch order, up to the first broken
        source (without ``keep_going``) or the batch before a task that kept failing."""
        nonlocal clean
        if not todo:
            return
        task_error: BuildError | None = None
        hosts, n_workers, n_threads = session.host_threads()
        summary.workers = n_threads
        size = int(batch_size) if batch_size else default_batch_size(len(todo), n_threads)
        batches = _batches(todo, size)
        dash = session.dashboard
        summary.dashboard = dash
        note(f"Dask: {n_workers} worker(s), {n_threads} thread(s); {len(todo)} sample(s) "
             f"in {len(batches)} task(s) of up to {size}"
             + (f"; dashboard {dash}" if dash else ""))
        prefix = uuid.uuid4().hex[:12]
        client = session.client
        for i, b in enumerate(batches):
            futures.append(client.submit(
                run_batch, i, b, params, root=plan.root, store=plan.store,
                format=plan.format, options=options, part_prefix=prefix,
                host_threads=hosts, stop_at_error=not commit.keep_going,
                key=f"gtcompile-batch-{i:05d}-{prefix}", retries=TASK_RETRIES,
                pure=False, priority=-i))
        index = {f.key: i for i, f in enumerate(futures)}
        ready: dict[int, BatchResult] = {}
        nxt = 0  # the next batch to commit
        last = len(batches) - 1  # the last batch whose part may be committed
        for fut in as_completed(futures):
            i = index[fut.key]
            if i > last:
                continue  # behind a broken source or a failed task: not committed
            try:
                res: BatchResult = fut.result()
            except Exception as e:  # noqa: BLE001 - a task that kept failing
                task_error = _task_error(e, batches[i])
                last = i - 1
            else:
                ready[i] = res
                if not commit.keep_going and any(r.error is not None for r in res.results):
                    last = i  # up to this batch (its part stops before the error)
            if last < len(batches) - 1:
                clean = False
                _cancel(client, futures[last + 1:])
            while nxt <= last and nxt in ready:
                res = ready.pop(nxt)
                yield res.results, (None if res.part is None else PartInfo.from_dict(res.part))
                nxt += 1
            if nxt > last:
                break
        if task_error is not None:
            raise task_error

    def before_close() -> None:
        writer.flush()
        if futures and clean:  # every task finished: no write_part is in flight any more
            writer.discard_orphans()  # uncommitted parts of dead attempts
        # (cancelled tasks may still be running: their parts are left to the next
        # writer's clean-up; a writer removes unreferenced parts when it opens)

    def on_abort() -> None:
        _cancel(session.client if session is not None else None, futures)

    return committer.run(units(), to_prune, before_close=before_close, on_abort=on_abort)


def _cancel(client, futures) -> None:
    if client is None or not futures:
        return
    try:
        client.cancel([f for f in futures if not f.done()], force=True)
    except Exception:  # noqa: BLE001 - best effort
        pass
