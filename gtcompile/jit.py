"""Numba set-up and first-run compilation, shared by every jitted layer of gtcompile.

Imported before numba by ``gtcompile`` (:func:`configure`), and a leaf: it imports no
other gtcompile module. The kernels themselves live with their layer
(``gtcompile/cluster/``, ``gtcompile/store/``); each layer describes what a first
run must compile as a :class:`KernelSet` (``gtcompile.cluster.warmup``,
``gtcompile.store.warmup``), and :func:`ensure_kernels` compiles the sets a caller
needs, once per machine.

* Compiled kernels are cached (``cache=True``). Where the package directory is not
  writable (a read-only site-packages), the cache goes to
  ``$XDG_CACHE_HOME/gtcompile/numba`` unless ``NUMBA_CACHE_DIR`` is already set.
* Threading layer: unless the user chose one (``NUMBA_THREADING_LAYER``), prefer a
  fork-safe layer. GNU OpenMP aborts in forked children (DataLoader workers), so
  gtcompile selects ``workqueue`` (always present, fork-safe) unless told otherwise.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Callable

__all__ = ["FASTMATH", "configure", "COMPILING_MESSAGE", "KernelSet", "is_cached",
           "kernels_cold", "ensure_kernels", "machine_lock", "start_helper"]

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


@dataclasses.dataclass(frozen=True)
class KernelSet:
    """What one layer compiles for one kind of call.

    ``key``: identifies the set (a process checks each key once); ``kernels()``: the
    top-level dispatchers whose cache entries mean "warm" (their callees are inside
    their compiled code); ``helper_code()``: Python source that compiles part of the
    set in a second process (numba compiles one function at a time per process), or
    None when nothing is left for one; ``compile_here()``: what this process compiles
    while the helper runs (independent of the helper's part); ``exercise()``: calls
    the whole set on tiny inputs with exactly the argument types real calls use, so
    it compiles the remaining kernels, loading what the helper cached.
    """

    key: tuple
    kernels: Callable[[], list]
    exercise: Callable[[], None]
    helper_code: Callable[[], "str | None"] = lambda: None
    compile_here: Callable[[], None] = lambda: None


def is_cached(dispatcher) -> bool:
    """The on-disk cache holds a fresh compiled version of ``dispatcher`` (reads its
    small index file; numba's own check of the source stamp decides 'fresh')."""
    cache = getattr(dispatcher, "_cache", None)
    index = getattr(cache, "_cache_file", None)
    try:
        return bool(index._load_index())
    except Exception:  # noqa: BLE001 - no cache (NullCache), unreadable index: compile
        return False


def kernels_cold(*sets: KernelSet) -> bool:
    """True when calling the kernels of ``sets`` would compile (the cache lacks one)."""
    return not all(is_cached(k) for s in sets for k in s.kernels())


def _lock_path(sets) -> str | None:
    for s in sets:
        for k in s.kernels():
            path = getattr(getattr(k, "_cache", None), "_cache_path", None)
            if path:
                return os.path.join(os.path.dirname(path), ".gtcompile-compile.lock")
    return None


@contextlib.contextmanager
def machine_lock(path: str | None):
    """An exclusive ``flock`` on ``path`` (no lock where none can be taken):
    processes of one machine sharing a cache compile one after the other, and the
    later ones then load what the first compiled."""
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


#: ``GTCOMPILE_COMPILE_HELPERS``: ``auto`` (default) starts helper processes only
#: where a core is idle, ``1`` wherever there are two cores, ``0`` never.
HELPERS_ENV = "GTCOMPILE_COMPILE_HELPERS"


def helpers_help() -> bool:
    """Whether a compile helper process can shorten a first run here: two cores or
    more, and (``auto``) at least one of them idle over the last minute (load average
    <= cores - 1). On a busy machine a helper only adds its own start-up (~1 s CPU:
    numpy, numba and gtcompile imported again) to what every process waits for."""
    mode = os.environ.get(HELPERS_ENV, "auto").strip().lower()
    if mode in ("0", "no", "false", "off"):
        return False
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    if cores < 2:
        return False
    if mode in ("1", "yes", "true", "on"):
        return True
    try:
        return os.getloadavg()[0] <= cores - 1
    except (AttributeError, OSError):
        return True


def start_helper(code: str | None):
    """A second process running ``python -c code`` (its output discarded), or None
    for no code, where :func:`helpers_help` says no, or where no process can be
    started."""
    import subprocess
    import sys

    if not code or not helpers_help():
        return None
    try:
        return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    except OSError:
        return None


_ready: set = set()  # keys of the sets this process has checked or compiled
_busy = None  # threading.local: this thread is inside ensure_kernels (its own calls)


def ensure_kernels(*sets: KernelSet, notify=None) -> bool:
    """Make sure the kernels of ``sets`` are compiled and cached, before a build starts
    its workers: once per machine (the cache is shared, and an exclusive lock beside
    it makes concurrent processes wait for the first one instead of all compiling),
    never once per worker thread or process. When the cache lacks some, ``notify``
    (if given) gets :data:`COMPILING_MESSAGE` once. Returns True when this call
    compiled (or waited for) kernels.

    Checking costs a stat and a small unpickle per kernel; after the first check in a
    process it is a set look-up. Each cold set's helper process (if it has one)
    starts at once; this process compiles every set's ``compile_here`` part, then
    exercises the sets in order, each after its own helper finished, so the later
    helpers keep compiling meanwhile.
    """
    global _busy
    todo = [s for s in sets if s.key not in _ready]
    if not todo:
        return False
    if _busy is None:
        import threading

        _busy = threading.local()
    if getattr(_busy, "on", False):  # a kernel call made from an exercise below
        return False
    cold = [s for s in todo if kernels_cold(s)]
    if not cold:
        _ready.update(s.key for s in todo)
        return False
    if notify is not None:
        notify(COMPILING_MESSAGE)
    _busy.on = True
    try:
        with machine_lock(_lock_path(cold)):
            # another process may have compiled them while this one waited
            cold = [s for s in cold if kernels_cold(s)]
            helpers = [start_helper(s.helper_code()) for s in cold]
            try:
                for s in cold:
                    s.compile_here()
                for s, h in zip(cold, helpers):
                    if h is not None:
                        h.wait()  # its part is in the cache (or it died: compiled here)
                    s.exercise()
            finally:  # an error or an interrupt here leaves no helper behind
                for h in helpers:
                    if h is not None and h.poll() is None:
                        h.kill()
                        h.wait()
    finally:
        _busy.on = False
    _ready.update(s.key for s in todo)
    return True
