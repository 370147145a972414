import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))  # tests import the oracles as plain modules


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
