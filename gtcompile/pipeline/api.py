"""The public entry point of a build: :func:`build` (``gtcompile.build(...)``) takes
the 0.3 keywords, groups them as :class:`~gtcompile.pipeline.options.BuildOptions` and
hands them to the executor they name (:func:`run_build`)."""
from __future__ import annotations

from typing import Callable, Sequence

from gtcompile.errors import BuildError
from gtcompile.pipeline.local import run_local
from gtcompile.pipeline.options import BuildOptions
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.progress import ProgressEvent

__all__ = ["build", "run_build"]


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
        thread, so 1 uses one core). Default: all cores.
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
    return run_build(BuildOptions.from_keywords(
        root, store, dataset=dataset, window=window, eps=eps, min_pts=min_pts,
        max_disp=max_disp, semantics=semantics, split=split, views=views, kitti_gt=kitti_gt,
        list_file=list_file, column=column, pattern=pattern, format=format, workers=workers,
        keep_going=keep_going, prune=prune, overwrite=overwrite, dry_run=dry_run,
        progress=progress, warn=warn, flush_interval=flush_interval, flush_every=flush_every,
        executor=executor, scheduler=scheduler, batch_size=batch_size, notify=notify))


def run_build(options: BuildOptions) -> BuildSummary:
    """Run the build ``options`` describe on the executor they name (see :func:`build`)."""
    executor = options.execution.executor
    if executor == "dask":
        from gtcompile.pipeline.dask import run_dask

        return run_dask(options)
    if executor != "local":
        raise BuildError(f"executor must be 'local' or 'dask', got {executor!r}")
    return run_local(options)
