"""Numba environment set-up, imported before numba by ``gtcompile``.

* Compiled kernels are cached (``cache=True``). Where the package directory is not
  writable (a read-only site-packages), the cache goes to
  ``$XDG_CACHE_HOME/gtcompile/numba`` unless ``NUMBA_CACHE_DIR`` is already set.
* Threading layer: unless the user chose one (``NUMBA_THREADING_LAYER``), prefer a
  fork-safe layer. GNU OpenMP aborts in forked children (DataLoader workers), so
  gtcompile selects ``workqueue`` (always present, fork-safe) unless told otherwise.
"""
from __future__ import annotations

import os

FASTMATH = {"contract", "arcp", "afn"}  # never nnan/ninf: they would delete isnan guards


def configure() -> None:
    here = os.path.dirname(os.path.abspath(__file__))
    if "NUMBA_CACHE_DIR" not in os.environ and not os.access(here, os.W_OK):
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        os.environ["NUMBA_CACHE_DIR"] = os.path.join(base, "gtcompile", "numba")
    if "NUMBA_THREADING_LAYER" not in os.environ:
        os.environ["NUMBA_THREADING_LAYER"] = "workqueue"
        import sys

        numba = sys.modules.get("numba")
        if numba is not None and numba.config.THREADING_LAYER == "default":
            # numba was imported before gtcompile: its config already read the
            # environment, so choose the layer programmatically (allowed until the
            # first parallel launch)
            numba.config.THREADING_LAYER = "workqueue"


# ------------------------------------------------------------------ first run
#: What a build says (once) while it compiles the kernels into an empty cache.
COMPILING_MESSAGE = "compiling kernels, first run only"
_ready: set = set()  # kernel sets this process has checked or compiled
_busy = None  # threading.local: this thread is inside ensure_kernels (its own calls)


def _build_kernels(params, *, store: bool = True) -> list:
    """The top-level kernels a build with ``params`` runs (the callees are inside
    their compiled code): the row driver of its window kind, the compaction, and
    (``store``) the segment encoder."""
    m, n = params.window
    if params.semantics == "dbscan":
        from gtcompile.cluster import _dbscan as k

        if m == 1 and params.min_pts <= 1:
            out = [k._rows_1d]
        elif params.min_pts <= 1:
            out = [k._prep_rows, k._rows_steps]
        else:
            out = ([] if m == 1 else [k._prep_rows]) + [k._rows_general]
        out.append(k._compact)
    else:
        from gtcompile.cluster import _dbscan as k
        from gtcompile.cluster import _reference as r

        out = [k._clean_rows, r._block_rows]
    if store:
        from gtcompile.store import _kernels as s

        out.append(s._fill_bands)
    return out


def _cached(dispatcher) -> bool:
    """The on-disk cache holds a fresh compiled version of ``dispatcher`` (reads its
    small index file; numba's own check of the source stamp decides 'fresh')."""
    cache = getattr(dispatcher, "_cache", None)
    index = getattr(cache, "_cache_file", None)
    try:
        return bool(index._load_index())
    except Exception:  # noqa: BLE001 - no cache (NullCache), unreadable index: compile
        return False


def kernels_cold(params, *, store: bool = True) -> bool:
    """True when a build with ``params`` would compile kernels (the cache lacks one)."""
    return not all(_cached(k) for k in _build_kernels(params, store=store))


def _exercise(params, *, store: bool) -> None:
    """Call the kernels of ``params`` on a tiny map: compiles exactly the
    specialisations a build uses (the types do not depend on the map's size)."""
    import numpy as np

    from gtcompile.cluster import window_modes

    d = np.full((6, 24), 10.0, np.float32)
    d[:, 12:] = 30.0          # a depth edge: edge windows take every slow path
    d[2, 3] = np.nan          # a hole
    t = window_modes(d, window=params.window, eps=params.eps, min_pts=params.min_pts,
                     max_disp=params.max_disp, semantics=params.semantics, num_threads=1)
    if store:
        from gtcompile.store._codec import encode_table

        encode_table(t)


def _lock_path(params, store: bool) -> str | None:
    for k in _build_kernels(params, store=store):
        path = getattr(getattr(k, "_cache", None), "_cache_path", None)
        if path:
            return os.path.join(os.path.dirname(path), ".gtcompile-compile.lock")
    return None


def _machine_lock(path: str | None):
    """An exclusive ``flock`` on ``path`` (a context manager; no lock where none can
    be taken): processes of one machine sharing a cache compile one after the
    other, and the later ones then load what the first compiled."""
    import contextlib

    @contextlib.contextmanager
    def held():
        f = None
        if path is not None:
            try:
                import fcntl

                os.makedirs(os.path.dirname(path), exist_ok=True)
                f = open(path, "a")
                fcntl.flock(f, fcntl.LOCK_EX)
            except (OSError, ImportError):
                if f is not None:
                    f.close()
                f = None
        try:
            yield
        finally:
            if f is not None:
                f.close()  # releases the lock

    return held()


#: What the helper process runs to compile ``_span_modes`` (the biggest kernel of the
#: 1-row path, ~2 s) with exactly the argument types ``_rows_1d`` passes it, on
#: arguments that make it return at once (an empty span).
_SPAN_CODE = """\
import numpy as np
from gtcompile.cluster import _dbscan as k
W = 8
f8 = np.zeros((3, W))
i8 = np.zeros((2, W), np.int64)
k._span_modes(np.zeros(W, np.float32), 1, 0, 0, 3.0, np.zeros(3, np.int64), np.int64(0),
              np.int64(0), np.zeros((6, W)), np.zeros((5, W), np.int64), f8[0], f8[1], f8[2],
              i8[0], i8[1], np.zeros(W, np.int32), np.zeros(W, np.int32),
              np.zeros(W, np.float32), np.zeros(W, np.uint16))
"""
#: ... and the store's encoder, on a hand-made table (no clustering kernel), after
#: the dbscan compaction (``_compact``, independent of the row kind and called from
#: Python: compiled first, so that it is cached before the build's process needs it).
_COMPACT_CODE = """\
import numpy as np
from gtcompile.cluster import _dbscan as k
z = np.zeros(1, np.int64)
k._compacted(0, 8, np.empty(8, np.int32), np.empty(8, np.int32), np.empty(8, np.float32),
             np.empty(8, np.uint16), z, z.copy(), z.copy(), z.copy())
"""
_ENCODER_CODE = """\
import numpy as np
from gtcompile.table import ModeTable, TableParams
from gtcompile.store._codec import encode_table
encode_table(ModeTable(np.ones((2, 4), bool), np.array([1]), np.array([0, 2]),
                       np.array([10, 30], np.float32), np.array([5, 4], np.uint16),
                       TableParams(), None, check=False))
"""


def _helper(span: bool, encoder: bool, compact: bool = False) -> "object | None":
    """A second process that compiles ``_span_modes`` (then prints a line) and/or
    ``_compact`` and the store's encoder into the cache while this one compiles the other kernels (numba
    compiles one function at a time per process); None on a single core or where no
    process can be started."""
    import subprocess
    import sys

    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    if cores < 2 or not (span or encoder):
        return None
    code = (_SPAN_CODE if span else "") + "print('span', flush=True)\n" + (
        _COMPACT_CODE if compact else "") + (_ENCODER_CODE if encoder else "")
    try:
        return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    except OSError:
        return None


def _compile_row_spans_and_compact() -> None:
    """Compile ``_row_spans`` and ``_compact`` with the types the 1-row path uses
    (on a one-row map), while the helper compiles ``_span_modes``."""
    import numpy as np

    from gtcompile.cluster import _dbscan as k

    W = 8
    flags = np.empty(W, np.uint8)
    k._row_spans(np.ones((1, W), np.float32), np.float32(192.0), np.empty((1, W), np.bool_),
                 0, 1, 3.0, np.empty(W, np.float32), flags, flags.view(np.uint64),
                 np.empty((2, W), np.int64))
    z = np.zeros(1, np.int64)
    k._compacted(0, W, np.empty(W, np.int32), np.empty(W, np.int32), np.empty(W, np.float32),
                 np.empty(W, np.uint16), z, z.copy(), z.copy(), z.copy())


def ensure_kernels(params, *, store: bool = True, notify=None) -> bool:
    """Make sure the kernels a build with ``params`` runs are compiled and cached,
    before the build starts its workers: once per machine (the cache is shared,
    and an exclusive lock beside it makes concurrent processes wait for the first
    one instead of all compiling), never once per worker thread or process. When
    the cache lacks them, ``notify`` (if given) gets :data:`COMPILING_MESSAGE` once.
    Returns True when this call compiled (or waited for) kernels.

    Checking costs a stat and a small unpickle per kernel (numba is imported, which
    a build that clusters needs anyway); after the first check in a process it is
    free.
    """
    global _busy
    key = (params.window, params.min_pts, params.semantics, bool(store))
    if key in _ready:
        return False
    if _busy is None:
        import threading

        _busy = threading.local()
    if getattr(_busy, "on", False):  # window_modes called from _exercise below
        return False
    if not kernels_cold(params, store=store):
        _ready.add(key)
        return False
    if notify is not None:
        notify(COMPILING_MESSAGE)
    _busy.on = True
    try:
        _compile_locked(params, store)
    finally:
        _busy.on = False
    _ready.add(key)
    if store:  # the clustering kernels alone are ready too
        _ready.add(key[:-1] + (False,))
    return True


def _compile_locked(params, store: bool) -> None:
    with _machine_lock(_lock_path(params, store)):
        # another process may have compiled them while this one waited
        from gtcompile.cluster import _dbscan

        one_d = (params.semantics == "dbscan" and params.window[0] == 1
                 and params.min_pts <= 1 and not _cached(_dbscan._rows_1d))
        encoder = False
        if store:
            from gtcompile.store import _kernels

            encoder = not _cached(_kernels._fill_bands)
        # The helper compiles _compact and the encoder (~0.5 + 3 s) while this process
        # compiles the row kernels (~4.5 s); with no encoder to compile it takes
        # _span_modes.
        span = one_d and not encoder and not _cached(_dbscan._span_modes)
        compact = (encoder and params.semantics == "dbscan"
                   and not _cached(_dbscan._compact))
        helper = _helper(span, encoder, compact)
        if helper is not None and span:
            _compile_row_spans_and_compact()
            helper.stdout.readline()  # _span_modes is in the cache (or the helper died)
        _exercise(params, store=False)  # the drivers; loads what the helper cached
        if helper is not None:
            helper.communicate()
        if store:
            _exercise(params, store=True)  # loads what the helper cached (or compiles)
