"""The local executor: :func:`process_sample` on worker threads of this process; it
only produces results, in plan order, for the :class:`~gtcompile.pipeline.commit.Committer`
running in this process (:func:`run_local`)."""
from __future__ import annotations

import collections
import logging
import time
from typing import Iterator, Sequence

from gtcompile import jit
from gtcompile.errors import BuildError
from gtcompile.pipeline.commit import Committer, _store_oserror
from gtcompile.pipeline.options import BuildOptions, default_workers
from gtcompile.pipeline.plan import _Todo
from gtcompile.pipeline.run import drive
from gtcompile.pipeline.sample import SampleResult, process_sample
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.table import TableParams

__all__ = ["run_local"]

logger = logging.getLogger("gtcompile.build")


def run_local(opts: BuildOptions) -> BuildSummary:
    """Build on ``workers`` threads of this process (``executor="local"``)."""
    ex = opts.execution
    for name, value in (("scheduler", ex.scheduler), ("batch_size", ex.batch_size)):
        if value is not None:
            raise BuildError(f"{name} is an option of executor='dask' (the local executor "
                             f"got {name}={value!r})")
    t_start = time.perf_counter()
    params = opts.table.params()
    if ex.workers is not None and int(ex.workers) < 1:
        raise BuildError(f"workers must be >= 1, got {ex.workers!r}")
    workers = default_workers() if ex.workers is None else int(ex.workers)

    def execute(plan, summary, options) -> str | None:
        todo = plan.todo
        to_prune = list(plan.missing) if opts.output.prune else []
        if todo:
            from gtcompile.pipeline.kernels import start_build_helpers_early

            # a first run's helpers compile while this process opens the store and
            # imports numba; ensure_build_kernels adopts them
            start_build_helpers_early(params)
        try:
            return open_and_build(plan, summary, options, todo, to_prune)
        finally:
            jit.stop_early()  # one never adopted (the store refused the build)

    def open_and_build(plan, summary, options, todo, to_prune) -> str | None:
        from gtcompile.store import open_store
        try:
            writer = open_store(plan.store, mode="a", params=params, format=plan.format,
                                overwrite=opts.output.overwrite)
        except OSError as e:
            raise _store_oserror(e, plan.store) from None
        if todo:
            # once per machine, before the workers start: they all run these kernels
            from gtcompile.pipeline.kernels import ensure_build_kernels

            ensure_build_kernels(params, notify=opts.callbacks.notify)
        runner = _Runner(todo, params, root=plan.root, workers=workers, options=options,
                         codec=writer.codec)
        summary.workers = runner.workers
        committer = Committer(writer, plan, summary, opts.commit, total=len(todo),
                              progress=opts.callbacks.progress, background=True,
                              on_first_error=runner.stop)
        try:
            return committer.run((((res,), None) for res in runner), to_prune)
        except OSError as e:
            raise _store_oserror(e, plan.store) from None

    return drive(opts, params, t_start, execute, executor="local", log=logger)


class _Runner:
    """Runs :func:`process_sample` over todo items on ``workers`` threads; yields the
    results in submission order.

    Each thread runs numba's serial kernels (``num_threads=1``: nogil, no thread
    pool), so the workers together keep ``workers`` cores busy and the reading,
    hashing and encoding of one sample overlap the clustering of another. Splitting
    a map's clustering over threads costs CPU (a thread started per call, the row
    split; ~1 ms of a 540x960 map's ~10), so ``workers=1`` means one core, not one
    map at a time on all of them. Only when there are fewer samples than
    ``workers`` does each map get the threads left over (``workers // samples``).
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
        # cores this build may use per sample in flight (1 unless samples are fewer)
        self.threads = max(1, int(workers) // self.workers)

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
