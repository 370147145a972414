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
# A few tests run a subprocess that spends tens of seconds compiling numba kernels into
# an empty cache by design (e.g. a bounds-checked build, which must never share the
# production cache). The suite runs in one process on one core; started as soon as
# the tests are collected, such a subprocess compiles on an otherwise idle core while
# the tests before it run. The test still waits for it and checks all it would have
# checked (exit status, output); nothing is skipped when it is deselected or run
# alone (then it starts when the test does). A test opts in with
# ``@start_early(popen_args_factory)`` and takes the ``early_process`` fixture.
_EARLY: dict = {}


def start_early(make):
    """Decorator: ``make(tmpdir)`` returns ``(args, kwargs)`` for ``subprocess.Popen``
    (stdout and stderr piped as text); the test gets the process from
    ``early_process`` and must wait for it."""
    def mark(fn):
        fn._start_early = make
        return fn
    return mark


def _popen_early(make):
    import subprocess
    import tempfile

    tmp = tempfile.mkdtemp(prefix="gtcompile-early-")
    args, kwargs = make(tmp)
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            **kwargs)
    return proc, tmp


def pytest_collection_finish(session):
    if session.config.option.collectonly:
        return
    for item in session.items:
        make = getattr(getattr(item, "function", None), "_start_early", None)
        if make is not None and item.nodeid not in _EARLY:
            _EARLY[item.nodeid] = _popen_early(make)


@pytest.fixture
def early_process(request):
    """The test's early-started ``subprocess.Popen`` (started now if it was not)."""
    import shutil

    entry = _EARLY.pop(request.node.nodeid, None)
    if entry is None:
        entry = _popen_early(request.function._start_early)
    proc, tmp = entry
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        shutil.rmtree(tmp, ignore_errors=True)


def pytest_sessionfinish(session):
    import shutil

    while _EARLY:  # started for tests that never ran (an interrupted session)
        _, (proc, tmp) = _EARLY.popitem()
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
        shutil.rmtree(tmp, ignore_errors=True)
