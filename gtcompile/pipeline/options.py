"""What a build is asked to do: :func:`gtcompile.build`'s 22 keywords as six groups of
options (:class:`BuildOptions`), with their checks and defaults.

=================  =====================================================================
``selection``      which samples (:class:`Selection`: dataset layout, split, views, ...)
``table``          the clustering parameters (:class:`TableOptions` -> ``TableParams``)
``output``         what may happen to the store (:class:`StoreOptions`: backend,
                   overwrite, prune, dry run)
``commit``         how results are committed (:class:`CommitOptions`: keep going past a
                   broken source, how often to flush)
``execution``      where the samples run (:class:`Execution`: local threads or Dask)
``callbacks``      what the caller hears (:class:`Callbacks`: progress, warn, notify)
=================  =====================================================================

The field names are the keywords of :func:`gtcompile.build`, and their defaults are
its defaults (``tests/test_build.py`` checks both).
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any, Callable, Sequence

from gtcompile.errors import BuildError
from gtcompile.params import parse_window
from gtcompile.progress import ProgressEvent
from gtcompile.params import TableParams

__all__ = ["BuildOptions", "Selection", "TableOptions", "StoreOptions", "CommitOptions",
           "Execution", "Callbacks", "EXECUTORS", "build_params", "default_workers"]

#: Values of ``executor`` that :func:`gtcompile.build` accepts.
EXECUTORS = ("local", "dask")


@dataclasses.dataclass(frozen=True)
class Selection:
    """Which samples of the dataset a build takes (:func:`gtcompile.datasets.discover`);
    every sample's provenance records them."""

    dataset: str | None = None
    split: str = "all"
    views: Sequence[str] = ("left",)
    kitti_gt: str = "occ"
    list_file: Any = None
    column: int = 0
    pattern: str | None = None

    def discovery(self) -> dict:
        """The keywords of :func:`~gtcompile.pipeline.plan_build` that pick the samples."""
        return dict(dataset=self.dataset, split=self.split, views=self.views,
                    kitti_gt=self.kitti_gt, list_file=self.list_file, column=self.column,
                    pattern=self.pattern)

    def recorded(self, dataset: str) -> dict:
        """The discovery options recorded in every sample's provenance (``dataset``: the
        layout the plan settled on)."""
        return {"dataset": dataset, "split": self.split, "views": list(self.views),
                "kitti_gt": self.kitti_gt, "pattern": self.pattern,
                "list_file": None if self.list_file is None else os.fspath(self.list_file),
                "column": self.column}


@dataclasses.dataclass(frozen=True)
class TableOptions:
    """The clustering parameters as a build takes them (``window`` may be ``"MxN"``)."""

    window: Any = (1, 9)
    eps: float = 3.0
    min_pts: int = 1
    max_disp: float | None = 192.0
    semantics: str = "dbscan"

    def params(self) -> TableParams:
        """The :class:`TableParams`; bad values raise :class:`BuildError`."""
        return build_params(self.window, self.eps, self.min_pts, self.max_disp,
                            self.semantics)


@dataclasses.dataclass(frozen=True)
class StoreOptions:
    """What a build may do to its store: the backend (None: from the suffix), empty it
    first (``overwrite``), delete samples whose source is gone (``prune``), or only plan
    (``dry_run``)."""

    format: str | None = None
    overwrite: bool = False
    prune: bool = False
    dry_run: bool = False


@dataclasses.dataclass(frozen=True)
class CommitOptions:
    """How results are committed: record a broken source and go on (``keep_going``)
    instead of stopping, and commit at least every ``flush_interval`` seconds or
    ``flush_every`` samples."""

    keep_going: bool = False
    flush_interval: float = 2.0
    flush_every: int = 256


@dataclasses.dataclass(frozen=True)
class Execution:
    """Where the samples run: ``"local"`` worker threads (``workers``), or Dask tasks
    (``scheduler``, ``batch_size``; ``workers`` sizes a ``LocalCluster``)."""

    executor: str = "local"
    workers: int | None = None
    scheduler: Any = None
    batch_size: int | None = None


@dataclasses.dataclass(frozen=True)
class Callbacks:
    """What the caller hears: a :class:`~gtcompile.progress.ProgressEvent` per result
    (``progress``), each warning (``warn``; default: ``logging``) and informational
    messages (``notify``)."""

    progress: Callable[[ProgressEvent], None] | None = None
    warn: Callable[[str], None] | None = None
    notify: Callable[[str], None] | None = None


@dataclasses.dataclass(frozen=True)
class BuildOptions:
    """Everything a build is asked: the dataset ``root``, the ``store`` and the groups."""

    root: Any
    store: Any
    selection: Selection = Selection()
    table: TableOptions = TableOptions()
    output: StoreOptions = StoreOptions()
    commit: CommitOptions = CommitOptions()
    execution: Execution = Execution()
    callbacks: Callbacks = Callbacks()

    @classmethod
    def from_keywords(cls, root, store, *, dataset, window, eps, min_pts, max_disp,
                      semantics, split, views, kitti_gt, list_file, column, pattern, format,
                      workers, keep_going, prune, overwrite, dry_run, progress, warn,
                      flush_interval, flush_every, executor, scheduler, batch_size,
                      notify) -> "BuildOptions":
        """The groups of the flat keywords that :func:`gtcompile.build` and
        :func:`gtcompile.distributed.build_dask` take (one mapping for both)."""
        return cls(
            root, store,
            selection=Selection(dataset=dataset, split=split, views=views,
                                kitti_gt=kitti_gt, list_file=list_file, column=column,
                                pattern=pattern),
            table=TableOptions(window=window, eps=eps, min_pts=min_pts, max_disp=max_disp,
                               semantics=semantics),
            output=StoreOptions(format=format, overwrite=overwrite, prune=prune,
                                dry_run=dry_run),
            commit=CommitOptions(keep_going=keep_going, flush_interval=flush_interval,
                                 flush_every=flush_every),
            execution=Execution(executor=executor, workers=workers, scheduler=scheduler,
                                batch_size=batch_size),
            callbacks=Callbacks(progress=progress, warn=warn, notify=notify))


def build_params(window, eps, min_pts, max_disp, semantics) -> TableParams:
    """The :class:`TableParams` of a build's options (``window`` may be ``"MxN"``);
    bad values raise :class:`BuildError` (both executors)."""
    try:
        return TableParams(window=parse_window(window), eps=eps, min_pts=min_pts,
                           max_disp=max_disp, semantics=semantics)
    except ValueError as e:
        raise BuildError(str(e)) from None


def default_workers() -> int:
    """Cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
