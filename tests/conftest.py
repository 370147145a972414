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
