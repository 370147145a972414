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
* BLAS threads: gtcompile does no linear algebra, but OpenBLAS (numpy's, and scipy's,
  which numba loads to probe for BLAS) starts a thread pool at import whose threads
  spin for ~0.1 s of CPU each before they sleep. Compile helpers, and the CLI
  (:func:`no_blas_threads`), run with one BLAS thread; a library caller's are left
  alone.
"""
from __future__ import annotations

import contextlib
import dataclasses
import os
from typing import Callable

__all__ = ["FASTMATH", "configure", "COMPILING_MESSAGE", "KernelSet", "is_cached",
           "kernels_cold", "ensure_kernels", "machine_lock", "start_helper", "helper_slots",
           "idle_cores", "NO_BLAS_THREADS", "no_blas_threads", "start_early", "stop_early"]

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


#: Environment of a process that runs no linear algebra (a compile helper, the CLI):
#: OpenBLAS then starts no thread pool (each pool's threads spin at start-up, ~0.1 s of
#: CPU per thread per library, while the process imports or compiles).
NO_BLAS_THREADS = {"OPENBLAS_NUM_THREADS": "1"}


def no_blas_threads() -> None:
    """Set :data:`NO_BLAS_THREADS` in ``os.environ`` where the user set none (call it
    before numpy is imported: OpenBLAS reads it when loaded). For processes of
    gtcompile's own, like the CLI; never done on ``import gtcompile``."""
    for k, v in NO_BLAS_THREADS.items():
        os.environ.setdefault(k, v)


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
    it compiles the remaining kernels, loading what the helper cached;
    ``helper_kernels()``: the kernels the helper code compiles, whose cache entries
    mean its part is done (a helper may go on to another set's part meanwhile);
    ``helper_last()``: code a helper runs after every set's ``helper_code`` it was
    given, for a part that this process's ``compile_here`` also compiles when it
    gets there first (both under a :func:`kernel_lock`: the other then finds it
    cached), or None. ``early_code``, ``early_last``: the same two codes as plain
    text, for :func:`start_early` (which runs before this process has imported
    numba, so cannot ask the cache what is cold): they must check the cache
    themselves and compile only what it lacks.
    """

    key: tuple
    kernels: Callable[[], list]
    exercise: Callable[[], None]
    helper_code: Callable[[], "str | None"] = lambda: None
    compile_here: Callable[[], None] = lambda: None
    helper_kernels: Callable[[], list] = lambda: []
    helper_last: Callable[[], "str | None"] = lambda: None
    early_code: "str | None" = None
    early_last: "str | None" = None


def _start_helpers(codes: list, lasts: list | None = None) -> dict:
    """Start helper processes for the non-empty ``codes`` (one per set), as many as
    :func:`helper_slots` allows; where there are fewer slots than codes, one process
    runs several codes one after the other, in order, and then the ``lasts`` (each
    set's ``helper_last`` code, or None) of its sets. Returns {set index: process}."""
    want = [i for i, c in enumerate(codes) if c]
    if not want:
        return {}
    lasts = lasts or [None] * len(codes)
    n = min(helper_slots(), len(want))
    helped = {}
    for j in range(n):
        group = want[j::n]
        code = "\n".join([codes[i] for i in group] + [lasts[i] for i in group if lasts[i]])
        h = start_helper(code, check=False)
        if h is not None:
            helped.update((i, h) for i in group)
    return helped


#: Seconds this process waits for a helper's part before compiling it itself (a
#: helper compiles for seconds; one that is stuck must not hold the build).
HELPER_TIMEOUT = 300.0


def _wait_for_part(s: "KernelSet", h, poll: float = 0.02,
                   timeout: float | None = None) -> None:
    """Wait until the helper ``h`` cached its part of ``s`` (every kernel of
    ``s.helper_kernels()``; the whole process where it names none), or ended, or
    :data:`HELPER_TIMEOUT` passed (then it is killed); what it did not cache, the
    exercise compiles here."""
    import time

    kernels = s.helper_kernels()
    end = time.monotonic() + (HELPER_TIMEOUT if timeout is None else timeout)
    while h.poll() is None and not (kernels and all(is_cached(k) for k in kernels)):
        if time.monotonic() > end:
            h.kill()
            h.wait()
            return
        time.sleep(poll)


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


def kernel_lock(dispatcher):
    """:func:`machine_lock` of one kernel (a file beside its cache entry): the build's
    process and a helper that may both compile it take turns, and the later one then
    finds it cached. Not the lock :func:`ensure_kernels` holds, which helpers never
    take."""
    path = getattr(getattr(dispatcher, "_cache", None), "_cache_path", None)
    name = getattr(dispatcher, "__name__", "kernel")
    return machine_lock(os.path.join(path, f".gtcompile-{name}.lock") if path else None)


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
#: on cores that are idle right now, ``1`` on every core but this process's, ``0``
#: never.
HELPERS_ENV = "GTCOMPILE_COMPILE_HELPERS"


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def _cpu_times():
    """(idle, total) clock ticks of all CPUs from ``/proc/stat``, or None."""
    try:
        with open("/proc/stat", "rb") as f:
            fields = [int(v) for v in f.readline().split()[1:9]]
    except (OSError, ValueError):
        return None
    if len(fields) < 5:
        return None
    return fields[3] + fields[4], sum(fields)  # idle + iowait; user .. steal


def idle_cores(window: float = 0.1) -> float:
    """Cores idle over the next ``window`` seconds (this process sleeps meanwhile):
    from ``/proc/stat`` where there is one, else the cores less the 1-minute load
    average. Measured, not averaged over a minute: the load average lags the
    machine by minutes and counts tasks waiting on the disk, so right after other
    work, or on a VM whose kernel threads sleep uninterruptibly, it reads as busy a
    machine whose cores are free."""
    import time

    cores = _cores()
    a = _cpu_times()
    if a is not None:
        time.sleep(window)
        b = _cpu_times()
        if b is not None and b[1] > a[1]:
            return cores * (b[0] - a[0]) / (b[1] - a[1])
    try:
        return max(0.0, cores - os.getloadavg()[0])
    except (AttributeError, OSError):
        return float(cores)


def helper_slots() -> int:
    """How many compile helper processes can shorten a first run here: one per core
    beside this process's, and (``auto``) only as many as there are idle cores
    beside the one this process compiles on. On a busy core a helper only adds its
    own start-up (~1 s CPU: numpy, numba and gtcompile imported again) to what
    every process waits for."""
    mode = os.environ.get(HELPERS_ENV, "auto").strip().lower()
    if mode in ("0", "no", "false", "off"):
        return 0
    cores = _cores()
    if cores < 2:
        return 0
    if mode in ("1", "yes", "true", "on"):
        return cores - 1
    return max(0, min(cores - 1, int(idle_cores() + 0.25) - 1))


def helpers_help() -> bool:
    """Whether one compile helper process can shorten a first run here
    (:func:`helper_slots` > 0)."""
    return helper_slots() > 0


def start_helper(code: str | None, *, check: bool = True):
    """A second process running ``python -c code`` with this process's ``sys.path``
    (its output discarded), or None for no code, where :func:`helpers_help` says no
    (``check``), or where no process can be started."""
    import subprocess
    import sys

    if not code or (check and not helpers_help()):
        return None
    # ``python -c`` puts the working directory first on sys.path: a gtcompile (or
    # numpy...) there would be what the helper imports and compiles, into cache
    # entries this process never looks up. The helper imports what this one does.
    code = f"import sys\nsys.path[:] = {list(sys.path)!r}\n" + code
    try:
        return subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                env=dict(os.environ, **NO_BLAS_THREADS))  # it only compiles
    except OSError:
        return None


_ready: set = set()  # keys of the sets this process has checked or compiled
_busy = None  # threading.local: this thread is inside ensure_kernels (its own calls)
_early: dict = {}  # set key -> helper process started by start_early, not yet adopted


def _stamp_path(key) -> str:
    """The file that says the set ``key`` was warm in the kernel cache this process
    uses (``NUMBA_CACHE_DIR``, else numba's in-tree cache of this package): a hint for
    :func:`start_early`, written by :func:`ensure_kernels`. It lives in the cache, so
    an emptied cache has none; a stale one (kernels changed since) only means the
    helpers start when they would without it."""
    import hashlib
    import sys

    root = os.environ.get("NUMBA_CACHE_DIR") or os.path.join(
        os.path.dirname(os.path.abspath(__file__)), "__pycache__")
    tag = hashlib.blake2b(repr((key, sys.implementation.cache_tag)).encode(),
                          digest_size=10).hexdigest()
    return os.path.join(root, f".gtcompile-warm-{tag}")


def _mark_warm(sets) -> None:
    for s in sets:
        path = _stamp_path(s.key)
        if not os.path.exists(path):
            try:
                os.makedirs(os.path.dirname(path), exist_ok=True)
                with open(path, "a"):
                    pass
            except OSError:  # a hint only
                pass


def _stop(helpers) -> None:
    for h in set(helpers):
        if h.poll() is None:
            h.kill()
            h.wait()


def start_early(*sets: KernelSet) -> None:
    """Start the helper processes of ``sets`` now, before this process imports numba
    to find out what is cold, where their cache holds no warm stamp (a first run):
    they import and begin compiling while this process is still starting up, and
    :func:`ensure_kernels` adopts them instead of starting its own. Runs each set's
    ``early_code`` and then its ``early_last``. Where the stamp was wrong (the cache
    is warm after all), ``ensure_kernels`` stops the helper; :func:`stop_early` stops
    one that was never adopted (call it where a build ends)."""
    if _early:
        return
    need = [s for s in sets if s.key not in _ready and s.early_code
            and not os.path.exists(_stamp_path(s.key))]
    if need:
        helped = _start_helpers([s.early_code for s in need], [s.early_last for s in need])
        _early.update((need[i].key, h) for i, h in helped.items())


def stop_early() -> None:
    """Stop the helpers of :func:`start_early` that no :func:`ensure_kernels` adopted."""
    helpers = list(_early.values())
    _early.clear()
    _stop(helpers)


def ensure_kernels(*sets: KernelSet, notify=None) -> bool:
    """Make sure the kernels of ``sets`` are compiled and cached, before a build starts
    its workers: once per machine (the cache is shared, and an exclusive lock beside
    it makes concurrent processes wait for the first one instead of all compiling),
    never once per worker thread or process. When the cache lacks some, ``notify``
    (if given) gets :data:`COMPILING_MESSAGE` once. Returns True when this call
    compiled (or waited for) kernels.

    Checking costs a stat and a small unpickle per kernel; after the first check in a
    process it is a set look-up. The cold sets' helper codes run in as many helper
    processes as :func:`helper_slots` allows (one process runs several codes in
    turn where slots are fewer); this process first compiles the sets without a
    helper whole and the ``compile_here`` part of the others, then exercises those
    in order, each as soon as its helper part is cached. On a 2-core machine a
    build's one helper compiles the clustering's row pass and then the encoder
    while this process compiles the clustering's biggest kernel and then the row
    driver: no third process competes for the two cores.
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
    early = {k: _early.pop(k) for k in [s.key for s in todo] if k in _early}
    cold = [s for s in todo if kernels_cold(s)]
    if not cold:
        _stop(early.values())
        _mark_warm(todo)
        _ready.update(s.key for s in todo)
        return False
    if notify is not None:
        notify(COMPILING_MESSAGE)
    _busy.on = True
    try:
        with machine_lock(_lock_path(cold)):
            # another process may have compiled them while this one waited
            cold = [s for s in cold if kernels_cold(s)]
            # a set with an early helper keeps it; the others get helpers now
            codes = [None if s.key in early else s.helper_code() for s in cold]
            lasts = [None if s.key in early else s.helper_last() for s in cold]
            helped = _start_helpers(codes, lasts)
            helped.update((i, early[s.key]) for i, s in enumerate(cold) if s.key in early)
            _stop(h for h in early.values() if h not in helped.values())
            try:
                for i, s in enumerate(cold):
                    if i in helped:
                        s.compile_here()
                    else:  # no helper: all of it here, while the helpers run
                        s.exercise()
                for i, s in enumerate(cold):
                    if i in helped:
                        _wait_for_part(s, helped[i])
                        s.exercise()
            finally:  # an error or an interrupt here leaves no helper behind
                _stop(helped.values())
    finally:
        _busy.on = False
        _stop(early.values())
    _mark_warm(todo)
    _ready.update(s.key for s in todo)
    return True
