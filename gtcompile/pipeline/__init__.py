"""The build pipeline: a mode store from a dataset tree, parallel, resumable,
idempotent, crash-safe. ``gtcompile.build(...)`` and ``gtcompile build`` run it.

===================  ===========================================================
``options.py``       :class:`BuildOptions`: ``build()``'s keywords in six groups
``plan.py``          :func:`plan_build` -> :class:`BuildPlan` (new, changed, ...)
``sample.py``        :func:`process_sample` -> :class:`SampleResult` (one sample)
``commit.py``        :class:`Committer`: the per-result commit loop, written once
``local.py``         the local executor (worker threads of this process)
``dask.py``          the Dask executor (:func:`build_dask`; batches -> parts)
``run.py``           the steps around either executor (plan, summary, warnings)
``api.py``           :func:`build`, the public entry point, and :func:`run_build`
``summary.py``       :class:`BuildSummary` (what ``gtcompile build`` prints)
``paths.py``         store location, dataset root, sources relative to it
===================  ===========================================================

The executors only produce results (in plan order); the committer, in the calling
process, is the store's only writer.

In outline (the local executor):

1. **Plan** (cheap, no clustering): discover the dataset's samples, ``os.stat`` every
   source and compare ``(relative path, size, mtime_ns)`` with the store's
   provenance (one :meth:`Store.provenance_all` call). Each sample is *new*,
   *up to date*, or *changed*; store keys whose source file is gone are *missing*.
   A complete local Zarr store thus costs a directory walk, a stat per file and
   the store's JSON metadata to re-check; numba, numpy, zarr and fsspec are not
   even imported (``tests/test_startup.py``). A root at an fsspec URL (``s3://``,
   ``gs://``, ...) is listed through fsspec instead, and its sources are compared by
   the size, modification time and ETag/generation the listing reports (no request
   per file; see ``docs/datasets.md``); each is then read with one GET, for hash and
   table.
2. **Process** the new and changed samples with :func:`process_sample`, a pure
   function of ``(sample, params)`` (so any executor can run it): it reads the
   source once, hashes those bytes (XXH3-128, :data:`gtcompile.sources.HASH_ALGORITHM`),
   and for a changed sample whose content hash equals the stored one (checked with
   the stored record's algorithm: SHA-256 in format 3.0 stores) returns a
   provenance refresh only; otherwise it loads the disparity, clusters
   it with :func:`gtcompile.window_modes` and (in a build) encodes and compresses
   the table for the store. Samples run on ``workers`` *threads* of the calling
   process, each running numba's serial kernels (the kernels, file reads, hashing
   and most of the encoding release the GIL), so there is no worker start-up, no
   pickling and no second copy of numba (``workers=1`` uses one core; only samples
   fewer than ``workers`` get threads of their own). Before the workers start, the
   kernels the parameters need are compiled into numba's cache if it lacks them
   (:func:`gtcompile.pipeline.kernels.ensure_build_kernels`: once per machine, announced
   through ``notify``; on a first run the compile helper is started before this
   process imports numba, :func:`~gtcompile.pipeline.kernels.start_build_helpers_early`).
   At most ``2 * workers + 2`` samples are in flight, and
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
__all__ = ["build", "build_dask", "run_build", "BuildOptions", "Selection", "TableOptions",
           "StoreOptions", "CommitOptions", "Execution", "Callbacks", "plan_build",
           "BuildPlan", "process_sample", "SampleResult", "Committer", "BuildSummary",
           "file_sha256", "store_location", "dataset_root"]

#: Where each public name lives; loaded on first use, so that ``gtcompile build`` on
#: an up-to-date store does not load the Dask executor (or anything it does not run).
_HOMES = {"build": "api", "run_build": "api", "Committer": "commit", "build_dask": "dask",
          "BuildOptions": "options", "Callbacks": "options", "CommitOptions": "options",
          "Execution": "options", "Selection": "options", "StoreOptions": "options",
          "TableOptions": "options", "dataset_root": "paths", "store_location": "paths",
          "BuildPlan": "plan", "plan_build": "plan", "SampleResult": "sample",
          "file_sha256": "sample", "process_sample": "sample", "BuildSummary": "summary"}


def __getattr__(name):
    home = _HOMES.get(name)
    if home is None:
        raise AttributeError(f"module 'gtcompile.pipeline' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(f"gtcompile.pipeline.{home}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_HOMES))
