"""The ``gtcompile`` command line (click). It only parses, calls the library and reports.

Domain errors (:class:`gtcompile.errors.GtcompileError`) and OS errors become a
one-line ``Error: ...`` with exit code 1; bad usage exits 2 (click's convention);
Ctrl-C exits 130. Results go to stdout (``--json`` for machine-readable output),
progress and warnings to stderr. With ``--json`` every failure, usage errors
included, also prints one JSON object ``{"error", "kind", "exit_code", ...}`` on
stdout (:class:`JsonErrorGroup`). Heavy modules (numba, the store backends) are
imported by the commands that need them, so ``gtcompile --help`` and an up-to-date
rebuild start fast.
"""
from __future__ import annotations

import functools
import json
import os
import re
import sys

import click

from gtcompile_cli.interrupts import interrupt_guard

__all__ = ["main", "WindowType", "PixelType", "MaxDispType", "ViewsType", "StoreType",
           "LocationType"]

CONTEXT = {"help_option_names": ["-h", "--help"], "max_content_width": 100}


# ------------------------------------------------------------------- param types
class DatasetChoice(click.Choice):
    """``click.Choice`` of the dataset layouts, read from the library's registry
    (:data:`gtcompile.datasets.LAYOUTS`) when first needed, so that importing the
    CLI (``gtcompile --help``) imports no library module."""

    def __init__(self):
        self.case_sensitive = True

    @property
    def choices(self) -> tuple[str, ...]:
        from gtcompile.datasets import LAYOUTS

        return tuple(LAYOUTS)


class DatasetOption(click.Option):
    """``--dataset``, whose help names the layouts that are detected and those that
    must be named, read from the registry when the help is shown (like
    :class:`DatasetChoice`)."""

    @property
    def help(self) -> str:
        from gtcompile.datasets import LAYOUTS

        found = [n for n, lay in LAYOUTS.items() if lay.detected_by]
        named = [n for n, lay in LAYOUTS.items() if not lay.detected_by]
        return (f"Layout of ROOT. Default: detected from its folders when unambiguous "
                f"({', '.join(found)}); {' and '.join(named)} must be named.")

    @help.setter
    def help(self, value) -> None:  # click.Option.__init__ sets it
        pass


class WindowType(click.ParamType):
    """``MxN`` with odd positive M and N, e.g. ``1x9`` -> ``(1, 9)``."""

    name = "MxN"

    def get_metavar(self, param, ctx=None):
        return "MxN"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        from gtcompile.params import MAX_WINDOW_PIXELS, split_window_text, window_is_valid

        split = split_window_text(value)
        if split is None:
            self.fail(f"{value!r} should be of format MxN, e.g. 1x9", param, ctx)
        m, n = split
        if not window_is_valid(m, n):
            self.fail(f"{value!r}: both window sizes must be odd and positive (at most "
                      f"{MAX_WINDOW_PIXELS} pixels in all), e.g. 1x9 or 3x9",
                      param, ctx)
        return (m, n)


class PixelType(click.ParamType):
    """``Y,X`` pixel coordinates (row, column), e.g. ``120,200``."""

    name = "Y,X"

    def get_metavar(self, param, ctx=None):
        return "Y,X"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        parts = str(value).split(",")
        try:
            y, x = (int(p) for p in parts)
        except ValueError:
            self.fail(f"{value!r} should be of format Y,X (row,column), e.g. 120,200",
                      param, ctx)
        if y < 0 or x < 0:
            self.fail(f"{value!r}: pixel coordinates must be >= 0", param, ctx)
        return (y, x)


class MaxDispType(click.ParamType):
    """A positive number, or ``none`` for no upper bound."""

    name = "D|none"

    def get_metavar(self, param, ctx=None):
        return "D|none"

    def convert(self, value, param, ctx):
        if value is None or isinstance(value, float):
            return value
        if str(value).strip().lower() in ("none", "inf", "off"):
            return None
        try:
            v = float(value)
        except ValueError:
            self.fail(f"{value!r} should be a positive number or 'none'", param, ctx)
        if not v > 0 or v != v or v == float("inf"):
            self.fail(f"{value!r} should be a positive number or 'none'", param, ctx)
        return v


class ViewsType(click.ParamType):
    """``left``, ``right`` or ``left,right``."""

    name = "left|left,right"

    def get_metavar(self, param, ctx=None):
        return "left|left,right"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        views = tuple(v.strip().lower() for v in str(value).split(",") if v.strip())
        if not views or any(v not in ("left", "right") for v in views) or \
                len(set(views)) != len(views):
            self.fail(f"{value!r} should be left, right or left,right", param, ctx)
        return views


class StoreType(click.ParamType):
    """An existing store: a local path (checked to exist) or an fsspec URL
    (``s3://bucket/store.zarr``, ``gs://...``; checked when opened)."""

    name = "STORE"

    def get_metavar(self, param, ctx=None):
        return "STORE"

    def convert(self, value, param, ctx):
        value = str(value)
        if "://" in value or "::" in value:
            return value
        return click.Path(exists=True, path_type=str).convert(value, param, ctx)


class LocationType(click.ParamType):
    """A local path (checked like ``click.Path(exists=..., file_okay=..., dir_okay=...)``)
    or an fsspec URL (``s3://bucket/SceneFlow``, ``memory://...``; checked by the
    library when it is listed or read, with a message naming the URL)."""

    name = "PATH|URL"

    def __init__(self, *, exists: bool = False, file_okay: bool = True,
                 dir_okay: bool = True):
        self.path = click.Path(exists=exists, file_okay=file_okay, dir_okay=dir_okay,
                               path_type=str)

    def get_metavar(self, param, ctx=None):
        return "PATH|URL"

    def convert(self, value, param, ctx):
        value = str(value)
        if "://" in value or "::" in value:
            return value
        return self.path.convert(value, param, ctx)


WINDOW = WindowType()
STORE = StoreType()
PIXEL = PixelType()
MAX_DISP = MaxDispType()
VIEWS = ViewsType()


# -------------------------------------------------------------------- helpers
class CliError(click.ClickException):
    """A failure the CLI reports: one line ``Error: ...`` on stderr, exit ``exit_code``;
    with ``--json`` also one JSON object on stdout with ``error`` and ``kind`` (and the
    fields of ``payload``, e.g. the build summary or the verify report)."""

    def __init__(self, message: str, *, kind: str = "error", exit_code: int = 1,
                 payload: dict | None = None, label: str = "Error"):
        super().__init__(_one_line(message))
        self.kind, self.exit_code, self.payload, self.label = kind, exit_code, payload, label

    def show(self, file=None) -> None:
        click.echo(f"{self.label}: {self.format_message()}", err=True)


def _kind(e: BaseException) -> str:
    """``DatasetLayoutError`` -> ``"dataset_layout"``, ``OSError`` -> ``"os"``, ..."""
    name = type(e).__name__
    if name.endswith("Error") and name != "Error":
        name = name[:-len("Error")]
    return re.sub(r"(?<!^)(?=[A-Z])", "_", name).lower()


def _wants_json(args) -> bool:
    """``--json`` among the command-line words (before a ``--``): usage errors happen
    before click has parsed the option, so the raw words decide."""
    for a in args:
        if a == "--":
            return False
        if a == "--json":
            return True
    return False


def _error_json(e: click.ClickException) -> dict:
    if isinstance(e, click.UsageError):
        kind = "usage"
    else:
        kind = getattr(e, "kind", None) or "error"
    obj = {"error": e.format_message(), "kind": kind, "exit_code": e.exit_code}
    if isinstance(e, click.UsageError) and e.ctx is not None:
        obj["command"] = e.ctx.command_path
    payload = getattr(e, "payload", None) or {}
    return {**obj, **{k: v for k, v in payload.items() if k not in obj}}


class JsonErrorGroup(click.Group):
    """The root group. Every failure exits non-zero with one line on stderr (click's
    usage text too, for usage errors); when the words hold ``--json``, it also prints
    ONE JSON object on stdout, ``{"error": ..., "kind": ..., "exit_code": ...}``, for
    usage errors (``kind: "usage"``, exit 2), domain errors (``kind`` from the error
    type: ``"dataset_layout"``, ``"store_locked"``, ``"build"``, ``"os"``, ...),
    failed checks (``"samples_failed"``, ``"verify_failed"``, with the summary's
    fields), Ctrl-C (``"interrupted"``, exit 130) and bugs (``"internal"``, with the
    traceback on stderr)."""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True,
             **extra):
        if not standalone_mode:
            return super().main(args, prog_name, complete_var, standalone_mode, **extra)
        args = list(sys.argv[1:] if args is None else args)
        as_json = _wants_json(args)
        try:
            rv = super().main(args, prog_name, complete_var, False, **extra)
        except click.ClickException as e:
            if as_json:
                _echo_json(_error_json(e))
            e.show()
            sys.exit(e.exit_code)
        except click.Abort as e:  # Ctrl-C outside a command's own handling
            interrupted = isinstance(e.__cause__, KeyboardInterrupt) or e.__cause__ is None
            err = CliError("interrupted" if interrupted else "aborted",
                           kind="interrupted" if interrupted else "aborted",
                           exit_code=130 if interrupted else 1, label="Interrupted")
            if as_json:
                _echo_json(_error_json(err))
            err.show()
            sys.exit(err.exit_code)
        except Exception as e:  # a bug: keep the traceback, but scripts get their JSON
            if as_json:
                import traceback

                traceback.print_exc()
                _echo_json({"error": _one_line(f"{type(e).__name__}: {e}"),
                            "kind": "internal", "exit_code": 1})
                sys.exit(1)
            raise
        sys.exit(rv if isinstance(rv, int) else 0)


def _domain_errors(f):
    """Turn library errors into a one-line ``Error: ...`` and exit code 1."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        from gtcompile.errors import GtcompileError
        try:
            return f(*args, **kwargs)
        except GtcompileError as e:
            raise CliError(str(e), kind=_kind(e)) from None
        except OSError as e:
            where = f": {e.filename}" if getattr(e, "filename", None) else ""
            raise CliError(f"{e.strerror or e}{where}", kind="os") from None

    return wrapper


def _interrupted(message: str, **payload):
    return CliError(message, kind="interrupted", exit_code=130, payload=payload,
                    label="Interrupted")


def _store_count(store) -> int | None:
    """Samples committed in ``store`` now (None if it cannot be opened)."""
    try:
        from gtcompile.store import open_store

        with open_store(store, mode="r") as s:
            return len(s)
    except Exception:  # noqa: BLE001 - no store yet, or not readable: unknown
        return None


def _looks_like(root, dataset) -> str | None:
    """The layout ``root`` is detected as, when that is not ``dataset``."""
    try:
        from gtcompile.datasets import detect_dataset

        found = detect_dataset(root)
    except Exception:  # noqa: BLE001 - no unambiguous layout: no hint
        return None
    return found if found != dataset else None


def _build_guard(f):
    """Around ``build``: Ctrl-C exits 130 saying what was saved (the library commits
    what it built before re-raising), and a layout error for an explicit
    ``--dataset`` names the layout the root looks like."""

    @functools.wraps(f)
    def wrapper(*args, **kwargs):
        from gtcompile.errors import DatasetLayoutError

        store, dataset = kwargs.get("store"), kwargs.get("dataset")
        before = None
        if store is not None and not kwargs.get("dry_run"):
            local = "://" not in str(store) and "::" not in str(store)
            before = 0 if local and not os.path.exists(store) else _store_count(store)
        try:
            return f(*args, **kwargs)
        except KeyboardInterrupt:
            after = _store_count(store)
            if after is None:
                msg = f"build interrupted before {store} held any sample"
            else:
                new = "" if before is None else f"{max(after - before, 0)} built by this run, "
                msg = (f"build interrupted: {store} holds {after} sample(s) ({new}all "
                       f"committed); rerun the same command to resume")
            raise _interrupted(msg, store=store, saved=after,
                               saved_this_run=None if before is None or after is None
                               else max(after - before, 0)) from None
        except (DatasetLayoutError, CliError) as e:
            if dataset is None or (isinstance(e, CliError) and e.kind != "dataset_layout"):
                raise
            other = _looks_like(kwargs.get("root"), dataset)
            if other is None:
                raise
            msg = e.format_message() if isinstance(e, CliError) else str(e)
            raise CliError(f"{msg}; this looks like {other}, not {dataset} (pass "
                           f"--dataset {other}, or leave --dataset out to detect it)",
                           kind="dataset_layout", payload={"detected": other}) from None

    return wrapper


def _one_line(msg: str) -> str:
    return " ".join(part.strip() for part in str(msg).splitlines() if part.strip())


def _warn(msg: str) -> None:
    click.echo(f"Warning: {msg}", err=True)


def _note(msg: str) -> None:
    click.echo(msg, err=True)


def _echo_json(obj) -> None:
    click.echo(json.dumps(obj, indent=2, sort_keys=False, default=_json_default))


def _json_default(o):
    import numpy as np
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


def _json_option(f):
    return click.option("--json", "as_json", is_flag=True,
                        help="Print the result, or the failure, as one JSON object on "
                             "stdout.")(f)


def _cluster_options(f):
    opts = [
        click.option("--window", type=WINDOW, default="1x9", show_default=True,
                     help="Window MxN (odd sizes) whose disparities are clustered; the "
                          "paper uses 1x9 for dense and 3x9 for sparse (KITTI) ground truth."),
        click.option("--eps", type=click.FloatRange(min=0.0), default=3.0, show_default=True,
                     help="DBSCAN distance threshold, in pixels of disparity."),
        click.option("--min-pts", type=click.IntRange(min=1), default=1, show_default=True,
                     help="DBSCAN density threshold (counts the point itself)."),
        click.option("--max-disp", type=MAX_DISP, default="192", show_default=True,
                     help="Disparities >= this are invalid; 'none' for no bound."),
        click.option("--semantics", type=click.Choice(["dbscan", "reference"]),
                     default="dbscan", show_default=True,
                     help="'dbscan': the paper's definition; 'reference': the targets of "
                          "the authors' public training code."),
    ]
    for o in reversed(opts):
        f = o(f)
    return f


# ------------------------------------------------------------------------ group
@click.group(cls=JsonErrorGroup, context_settings=CONTEXT)
@click.version_option(package_name="gtcompile", prog_name="gtcompile")
def main():
    """Precompile ADL multi-modal ground-truth mode tables for stereo training.

    Typical use: `gtcompile build ROOT -o STORE --dataset sceneflow`, then
    `gtcompile verify STORE --sources ROOT` in CI, `gtcompile stats STORE` for the
    mode-count table and `gtcompile show STORE --first -o modes.png` for a picture.
    """
    from gtcompile.jit import no_blas_threads

    no_blas_threads()  # before any command imports numpy: no command does linear algebra


# ------------------------------------------------------------------------ build
@main.command(context_settings=CONTEXT, short_help="Build or update a mode store from a dataset.")
@click.argument("root", type=LocationType(file_okay=False))
@click.option("-o", "--output", "store", required=True, metavar="STORE",
              type=click.Path(path_type=str),
              help="Store to create or bring up to date (.h5/.hdf5: HDF5, else Zarr): a "
                   "path, or a URL for a Zarr store on object storage (s3://, gs://, ...).")
@click.option("--dataset", cls=DatasetOption, type=DatasetChoice(), default=None)
@_cluster_options
@click.option("--split", type=click.Choice(["all", "train", "test"]), default="all",
              show_default=True,
              help="Split to build: train/test (FlyingThings3D TRAIN/TEST; Driving, Monkaa "
                   "and KITTI are train) or all. Layouts without splits take only all.")
@click.option("--views", type=VIEWS, default="left", show_default=True,
              help="Views to build: left, right or left,right.")
@click.option("--kitti-gt", type=click.Choice(["occ", "noc"]), default="occ",
              show_default=True, help="KITTI ground truth: disp_occ (all) or disp_noc.")
@click.option("--list", "list_file", type=LocationType(exists=True, dir_okay=False),
              help="--dataset list: text file naming one disparity file per line (a path "
                   "or a URL).")
@click.option("--column", type=int, default=0, show_default=True,
              help="--dataset list: 0-based whitespace-separated column holding the "
                   "disparity path (-1: the last).")
@click.option("--pattern", help="--dataset glob: glob (relative to ROOT) of disparity files.")
@click.option("--format", "fmt", type=click.Choice(["zarr", "hdf5"]), default=None,
              help="Store backend. Default: from the suffix of --output.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Worker threads, each running the serial kernels (1: one core). Default: "
                   "all cores. With --executor dask and no "
                   "--scheduler: the local cluster's worker processes (default: all cores).")
@click.option("--executor", type=click.Choice(["local", "dask"]), default="local",
              show_default=True,
              help="Where samples are clustered: 'local' (worker threads on this "
                   "machine) or 'dask' (tasks on a dask.distributed cluster, each writing "
                   "its own part of the store; see docs/scale.md).")
@click.option("--scheduler", metavar="ADDRESS", default=None,
              help="--executor dask: address of a running Dask scheduler, e.g. "
                   "tcp://10.0.0.5:8786. Default: start a local cluster of --workers "
                   "processes for this build.")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, metavar="N",
              help="--executor dask: samples per task (and per store part). Default: "
                   "about 4 tasks per worker thread, at most 256.")
@click.option("--commit-interval", type=click.FloatRange(min=0.0), default=2.0,
              show_default=True, metavar="SECONDS",
              help="Commit the store at least this often; a killed build loses at most "
                   "the samples of the last SECONDS.")
@click.option("--keep-going", is_flag=True,
              help="Record broken sources as failures and build the rest (exit 1 at the end).")
@click.option("--prune", is_flag=True,
              help="Remove store samples whose source file disappeared (and those "
                   "built from another dataset root, which a build refuses to mix in).")
@click.option("--overwrite", is_flag=True,
              help="Empty the store and rebuild it from scratch (needed to change the "
                   "parameters of an existing store).")
@click.option("--dry-run", is_flag=True,
              help="List what would be built (new/changed/up-to-date/missing); write nothing.")
@_json_option
@click.option("-q", "--quiet", is_flag=True, help="No progress and no summary (errors only).")
@_build_guard
@_domain_errors
def build(root, store, dataset, window, eps, min_pts, max_disp, semantics, split, views,
          kitti_gt, list_file, column, pattern, fmt, workers, executor, scheduler, batch_size,
          commit_interval, keep_going, prune, overwrite, dry_run, as_json, quiet):
    """Build (or bring up to date) the mode store STORE from the dataset at ROOT.

    ROOT is a local folder or an fsspec URL of one (s3://bucket/SceneFlow needs
    pip install 'gtcompile[s3]', gs://... 'gtcompile[gcs]'; file:// URLs are local
    paths): the layout is listed and every source read through the URL, by the Dask
    workers themselves with --executor dask.

    Resumable and idempotent: rerunning the same command completes an interrupted
    build, rebuilds changed sources only and does no clustering when everything is
    up to date. Samples are committed every few seconds, so a killed build loses
    at most those seconds.
    """
    from gtcompile.progress import ProgressPrinter

    if executor != "dask":
        for name, value in (("--scheduler", scheduler), ("--batch-size", batch_size)):
            if value is not None:
                raise click.UsageError(f"{name} needs --executor dask")
    elif scheduler is not None and workers is not None:
        raise click.UsageError("--workers sizes the local Dask cluster; with --scheduler "
                               "the cluster's own workers are used (drop --workers)")
    progress = None if (quiet or dry_run) else ProgressPrinter(sys.stderr)
    kw = dict(dataset=dataset, window=window, eps=eps, min_pts=min_pts, max_disp=max_disp,
              semantics=semantics, split=split, views=views, kitti_gt=kitti_gt,
              list_file=list_file, column=column, pattern=pattern, format=fmt,
              workers=workers, keep_going=keep_going, prune=prune, overwrite=overwrite,
              dry_run=dry_run, progress=progress, warn=_warn, flush_interval=commit_interval)
    from gtcompile.pipeline.api import build as run_build

    if executor == "local":  # this process builds: keep its map-sized buffers on the heap
        from gtcompile.pipeline.memory import tune_malloc

        tune_malloc()
    with interrupt_guard() as guard:  # a Ctrl-C that a destructor swallowed still stops it
        kw["progress"] = guard.wrap(progress)
        summary = run_build(root, store, executor=executor, scheduler=scheduler,
                            batch_size=batch_size, notify=None if quiet else _note, **kw)
    if as_json and not summary.failed:  # a failure prints its one JSON object below
        _echo_json(summary.to_dict())
    elif not quiet and not as_json:
        click.echo(summary.as_text())
    if summary.failed:
        names = "; ".join(m for _, m in summary.failed[:5])
        more = f" (and {len(summary.failed) - 5} more)" if len(summary.failed) > 5 else ""
        raise CliError(
            f"{len(summary.failed)} sample(s) failed and were recorded in the store: "
            f"{names}{more}", kind="samples_failed",
            payload=summary.to_dict() if as_json else None)


# ----------------------------------------------------------------------- export
@main.command(context_settings=CONTEXT,
              short_help="Write a store's tables as dense arrays that zarr or numpy "
                         "alone can read.")
@click.argument("store", type=STORE)
@click.argument("out", type=click.Path(file_okay=False, path_type=str))
@click.option("--sources", required=True, type=LocationType(exists=True, file_okay=False),
              help="Dataset root the store was built from (a path or a URL): mode 1 of "
                   "every pixel is its ground truth, read from there and checked against "
                   "the hash the store recorded.")
@click.option("--format", "fmt", type=click.Choice(["zarr", "npz"]), default="zarr",
              show_default=True,
              help="zarr: OUT is a Zarr v3 group, one subgroup per sample key; npz: one "
                   "OUT/<key>.npz per image (the same three arrays plus 'meta', a JSON "
                   "string; np.load(path) reads it without pickle) and OUT/export.json.")
@click.option("--overwrite", is_flag=True,
              help="Delete an earlier export at OUT first (needed when the store's "
                   "parameters or largest mode count changed).")
@_json_option
@click.option("-q", "--quiet", is_flag=True, help="No progress and no summary (errors only).")
@_domain_errors
def export(store, out, sources, fmt, overwrite, as_json, quiet):
    """Write the mode tables of STORE as plain dense arrays to the folder OUT.

    Per sample: num_modes (y, x) uint8, mu (mode, y, x) float32 and count
    (mode, y, x) uint16, the mode axis padded with NaN / 0 to the store's largest
    mode count, mode 1 first (the pixel's own ground truth, from --sources). Zarr
    arrays carry dimension_names (xarray names the axes mode, y, x); the root group's
    attributes record the parameters, the store and the sources.

    One sample at a time (bounded memory). Resumable: a rerun skips the samples
    already complete and unchanged, and redoes one a killed export left half-written.
    """
    from gtcompile.export import ExportInterrupted, export as run_export
    from gtcompile.progress import ProgressPrinter

    progress = None if quiet else ProgressPrinter(sys.stderr, label="export")
    with interrupt_guard() as guard:  # a Ctrl-C that a destructor swallowed still stops it
        try:
            summary = run_export(store, out, sources=sources, format=fmt,
                                 overwrite=overwrite, progress=guard.wrap(progress))
        except ExportInterrupted as e:
            raise _interrupted(str(e), out=e.out, saved=e.saved, total=e.total) from None
        except KeyboardInterrupt:  # while checking the store and OUT: nothing new written
            raise _interrupted(f"export interrupted before it wrote any sample to {out}; "
                               f"rerun the same command to resume", out=out,
                               saved=None) from None
    if as_json:
        _echo_json(summary.to_dict())
    elif not quiet:
        click.echo(summary.as_text())


# ------------------------------------------------------------------------- info
@main.command(context_settings=CONTEXT, short_help="Show a store's parameters, counts, sizes and failures.")
@click.argument("store", type=STORE)
@_json_option
@_domain_errors
def info(store, as_json):
    """Parameters, counts, sizes, provenance summary and failures of STORE."""
    from gtcompile.inspect import format_info, store_info

    data = store_info(store)
    if as_json:
        _echo_json(data)
    else:
        click.echo(format_info(data))


# ----------------------------------------------------------------------- verify
@main.command(context_settings=CONTEXT, short_help="Check a store is complete, intact and up to date.")
@click.argument("store", type=STORE)
@click.option("--sources", type=LocationType(exists=True, file_okay=False),
              help="Dataset root the store was built from (a path or a URL, like ROOT of "
                   "build): check the sources are unchanged and re-cluster a few.")
@click.option("--recluster", type=click.IntRange(min=0), default=3, show_default=True,
              help="With --sources: how many samples (deterministic choice) to re-cluster "
                   "and compare table for table.")
@_json_option
@_domain_errors
def verify(store, sources, recluster, as_json):
    """Check that STORE is complete and intact (exit 1 on any problem).

    Every sample's checksums and table invariants are checked; with --sources, every
    source's size/mtime (then content hash) is compared with its provenance and a
    few samples are re-clustered. The store is opened read-only.
    """
    from gtcompile.inspect import format_verify, verify_store

    rep = verify_store(store, sources=sources, recluster=recluster)
    if not as_json:
        click.echo(format_verify(rep))
    elif rep.ok:
        _echo_json(rep.to_dict())
    if not rep.ok:  # with --json: the report's fields in the one error object
        raise CliError(f"{store}: {len(rep.problems)} problem(s) found", kind="verify_failed",
                       payload=rep.to_dict() if as_json else None)


# ------------------------------------------------------------------------ stats
@main.command(context_settings=CONTEXT, short_help="Mode-count shares (K=1, 2, >=3) per subset/split/view.")
@click.argument("store", type=STORE)
@_json_option
@_domain_errors
def stats(store, as_json):
    """Share of valid pixels with 1, 2, >=3 modes, overall and per subset/split/view."""
    from gtcompile.inspect import format_stats, mode_stats

    data = mode_stats(store)
    if as_json:
        _echo_json(data)
    else:
        click.echo(format_stats(data))


# ------------------------------------------------------------------------- show
@main.command(context_settings=CONTEXT, short_help="Draw a sample's mode-count map and pixel targets.")
@click.argument("store", type=STORE)
@click.argument("key", required=False)
@click.option("-o", "--output", required=True, metavar="PNG",
              type=click.Path(dir_okay=False, path_type=str),
              help="PNG file to write.")
@click.option("--first", is_flag=True, help="Show the store's first key (instead of KEY).")
@click.option("--pixel", "pixels", type=PIXEL, multiple=True,
              help="Also plot the target mixture p_gt(d) of this pixel Y,X (repeatable).")
@click.option("--alpha", type=click.FloatRange(0.0, 1.0), default=0.8, show_default=True,
              help="Weight of the centre's mode in the plotted mixture.")
@click.option("--b", "scale", type=click.FloatRange(min=0.0, min_open=True), default=0.8,
              show_default=True, help="Laplacian scale b of the plotted mixture.")
@click.option("--sources", type=LocationType(exists=True, file_okay=False),
              help="Dataset root the store was built from: the plotted pixels' mode 1 "
                   "is their ground truth, read from the sample's source there (the store "
                   "does not keep it; without --sources it is not plotted).")
@_json_option
@_domain_errors
def show(store, key, output, first, pixels, alpha, scale, sources, as_json):
    """Draw the mode-count map of sample KEY of STORE (and chosen pixels' targets).

    Colours: invalid black, K=1 dark grey, K=2 / K=3 / K>=4 distinct colours, with a
    legend. Each --pixel adds a plot of sum_k w_k softmax_d(-|d - mu_k| / b) over
    d = 0..D-1 (D = the store's max_disp, or 192).
    """
    from gtcompile.inspect import render_show

    if first == (key is not None):
        raise click.UsageError("give either KEY or --first")
    data = render_show(store, key, output, pixels=pixels, alpha=alpha, b=scale,
                       sources=sources)
    if as_json:
        _echo_json(data)
    else:
        click.echo(f"wrote {output} ({data['key']}: {data['shape'][0]}x{data['shape'][1]}, "
                   f"{100 * data['multimodal_share']:.1f}% of valid pixels multi-modal)")
        if pixels and sources is None:
            built = data["recorded_root"]
            click.echo("note: the pixels' mode 1 is their ground truth, which the store does "
                       "not keep; --sources ROOT plots it"
                       + (f" (the store says it was built from {built})" if built else ""),
                       err=True)


# ----------------------------------------------------------------------- sample
@main.command(context_settings=CONTEXT, short_help="Write the bundled sample dataset.")
@click.argument("directory", type=click.Path(file_okay=False, path_type=str))
@click.option("--seed", type=int, default=0, show_default=True,
              help="Seed of the synthetic maps (the same seed gives the same files).")
@_json_option
@_domain_errors
def sample(directory, seed, as_json):
    """Write the bundled sample dataset (SceneFlow and KITTI 2015 layouts) to DIRECTORY.

    Deterministic synthetic disparity maps and images, small enough for a demo:
    DIRECTORY/sceneflow (FlyingThings3D TRAIN/TEST and Driving, PFM) and
    DIRECTORY/kitti2015/training (16-bit PNG disp_occ_0, disp_noc_0, disp_occ_1).
    """
    from gtcompile.sample import write_sample

    files = write_sample(directory, seed=seed)
    if as_json:
        _echo_json({"directory": directory, "files": files})
    else:
        click.echo(f"wrote {len(files)} files under {directory}")


# ------------------------------------------------------------------------ modes
@main.command(context_settings=CONTEXT, short_help="Cluster one disparity file and summarise it.")
@click.argument("disp", type=click.Path(exists=True, dir_okay=False, path_type=str))
@_cluster_options
@click.option("--pixel", "pixels", type=PIXEL, multiple=True,
              help="Print the modes and weights of this pixel Y,X (repeatable).")
@click.option("--alpha", type=click.FloatRange(0.0, 1.0), default=0.8, show_default=True,
              help="Weight of the centre's mode, for the printed weights.")
@_json_option
@_domain_errors
def modes(disp, window, eps, min_pts, max_disp, semantics, pixels, alpha, as_json):
    """Cluster one disparity file DISP (PFM, 16-bit PNG or .npy) and summarise it."""
    from gtcompile.inspect import format_modes, modes_summary

    data = modes_summary(disp, window=window, eps=eps, min_pts=min_pts, max_disp=max_disp,
                         semantics=semantics, pixels=pixels, alpha=alpha)
    if as_json:
        _echo_json(data)
    else:
        click.echo(format_modes(data))


if __name__ == "__main__":
    main()
