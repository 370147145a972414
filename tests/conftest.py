import os
import sys

import numpy as np
import pytest
from hypothesis import settings

sys.path.insert(0, os.path.dirname(__file__))  # tests import the oracles as plain modules

# Hypothesis profiles. "ci" (chosen by `make test` when CI is set, or by
# --hypothesis-profile=ci): the same examples on every run and no example database,
# so a clean clone replays exactly what CI ran. "dev" (the default): a fresh seed each
# run; every property test must pass under any seed (`--hypothesis-seed=N` replays one).
settings.register_profile("ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("dev")
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "dev"))


@pytest.fixture(scope="session")
def motorcycle() -> np.ndarray:
    """The real Middlebury Motorcycle disparity (float32, inf holes) from scikit-image."""
    from skimage.data import stereo_motorcycle

    return np.ascontiguousarray(stereo_motorcycle()[2], dtype=np.float32)


@pytest.fixture
def mem():
    """fsspec's memory file system; what a test adds to it is removed afterwards."""
    fsspec = pytest.importorskip("fsspec")
    fs = fsspec.filesystem("memory")
    before, dirs = set(fs.store), set(fs.pseudo_dirs)
    yield fs
    for k in set(fs.store) - before:
        fs.store.pop(k, None)
    fs.pseudo_dirs[:] = [d for d in fs.pseudo_dirs if d in dirs]


@pytest.fixture(autouse=True)
def _torch_seed():
    """Tests that draw with torch's global generator (torch.randn) see the same numbers
    whatever ran before them: the outcome never depends on test order or selection."""
    torch = sys.modules.get("torch")  # only where a test module already imported it
    if torch is not None:
        torch.manual_seed(0)


@pytest.fixture(scope="module")
def threads_on_small_maps():
    """Default calls run on 3 threads even for the small maps of a test module (the
    kernels otherwise keep maps under 65,536 pixels on one thread, and a 1-core
    machine would never run the threaded path). Modules opt in with
    ``pytestmark = pytest.mark.usefixtures("threads_on_small_maps")``."""
    from gtcompile.cluster import _dbscan

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_dbscan, "MIN_PIXELS_PER_THREAD", 1)
        mp.setattr(_dbscan, "default_threads", lambda: 3)
        yield


# ------------------------------------------------------- subprocesses started early
# Some tests only run a subprocess and check what it did: the example scripts, run as
# a user would, and a build of the kernels with bounds checks into an empty numba
# cache (tens of seconds of compiling by design). The suite runs in one process that
# mostly keeps one core busy, so once the tests are collected one background thread
# runs the subprocesses of the selected tests that opt in, one at a time, in test
# order, on the other core. Each test still waits for its own subprocess and checks
# everything it checked before (exit status, output); a test whose subprocess has not
# started when the test is reached starts it itself, and a test run alone just runs
# it. A test opts in with ``@start_early(make)`` and takes the ``early_process``
# fixture; ``make(tmpdir, params)`` (params: the test's parametrisation) returns
# ``(args, popen_kwargs)``; stdout and stderr go to files, never an unread pipe.
import shutil
import subprocess
import tempfile
import threading


def start_early(make):
    """Decorator: run the test's subprocess ``make(tmpdir, params)`` early."""
    def mark(fn):
        fn._start_early = make
        return fn
    return mark


class _Early:
    def __init__(self, make, params):
        self.make, self.params = make, params
        self.lock = threading.Lock()
        self.proc = self.tmp = None

    def start(self) -> subprocess.Popen:
        """Start the subprocess unless it was (thread-safe, once)."""
        with self.lock:
            if self.proc is None:
                self.tmp = tempfile.mkdtemp(prefix="gtcompile-early-")
                args, kwargs = self.make(self.tmp, self.params)
                with open(os.path.join(self.tmp, "stdout"), "w") as out, \
                        open(os.path.join(self.tmp, "stderr"), "w") as err:
                    self.proc = subprocess.Popen(args, stdout=out, stderr=err, text=True,
                                                 **kwargs)
            return self.proc

    def wait(self, timeout):
        """``(returncode, stdout, stderr)``; kills it past ``timeout`` seconds of waiting
        here and raises ``subprocess.TimeoutExpired``."""
        proc = self.start()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
            raise
        with open(os.path.join(self.tmp, "stdout")) as out, \
                open(os.path.join(self.tmp, "stderr")) as err:
            return proc.returncode, out.read(), err.read()

    def close(self):
        with self.lock:
            if self.proc is None:
                self.proc = False  # never start it now
                return
        if self.proc and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if self.tmp:
            shutil.rmtree(self.tmp, ignore_errors=True)


_EARLY: dict = {}
_STOP = threading.Event()


def _run_in_background(entries):
    for e in entries:
        if _STOP.is_set():
            return
        try:
            proc = e.start()
        except Exception:  # noqa: BLE001 - the test starts it again and reports
            proc = None
        if proc:
            while proc.poll() is None and not _STOP.wait(0.1):
                pass


def pytest_collection_finish(session):
    if session.config.option.collectonly:
        return
    entries = []
    for item in session.items:
        make = getattr(getattr(item, "function", None), "_start_early", None)
        if make is not None:
            params = dict(getattr(getattr(item, "callspec", None), "params", {}))
            _EARLY[item.nodeid] = _Early(make, params)
            entries.append(_EARLY[item.nodeid])
    if len(entries) > 1 or (entries and len(session.items) > 1):
        threading.Thread(target=_run_in_background, args=(entries,), daemon=True,
                         name="gtcompile-early").start()


@pytest.fixture
def early_process(request):
    """The test's subprocess (an ``_Early``: ``.wait(timeout)`` gives ``(returncode,
    stdout, stderr)``), started early or now."""
    entry = _EARLY.pop(request.node.nodeid, None)
    if entry is None:
        params = dict(getattr(getattr(request.node, "callspec", None), "params", {}))
        entry = _Early(request.function._start_early, params)
    try:
        yield entry
    finally:
        entry.close()


def pytest_sessionfinish(session):
    _STOP.set()
    while _EARLY:  # started for tests that never ran (an interrupted session)
        _EARLY.popitem()[1].close()
