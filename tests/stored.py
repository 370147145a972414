"""What a store gives back for a table read without its ground truth.

The store does not keep mode-1 means (each is the pixel's own disparity): a table
read with ``store[key]`` / ``store.read(key, crop=...)`` has NaN there. Tests compare
such reads with ``as_stored(original)``, and reads with ``disparity=`` with the
original itself.
"""
from __future__ import annotations

import numpy as np

from gtcompile import ModeTable


def as_stored(table: ModeTable) -> ModeTable:
    """``table`` with every mode-1 mean replaced by NaN and no disparity."""
    mu = table.mu.copy()
    mu[table.offsets[:-1]] = np.float32(np.nan)
    return ModeTable(table.valid, table.index, table.offsets, mu, table.count, table.params,
                     None, check=False)


def lacks_mode1(table: ModeTable) -> bool:
    """True when every kept pixel's mode-1 mean is NaN (a read without ground truth)."""
    return bool(table.num_kept) and bool(np.isnan(table.mu[table.offsets[:-1]]).all())


def same_table(a: ModeTable, b: ModeTable) -> bool:
    """``a == b`` (bitwise), where either may be a store read without ground truth.

    A read (NaN mode-1 means) must equal the other table less its mode-1 means, and,
    filled from the other's disparity when that carries one (``window_modes`` tables
    do), equal it completely.
    """
    if a.shape != b.shape:
        return False
    ra, rb = lacks_mode1(a), lacks_mode1(b)
    if not (ra or rb):
        return a == b
    if as_stored(a) != as_stored(b):
        return False
    fresh = b if ra else a
    if ra and rb or fresh.disparity is None:
        return True
    read = a if ra else b
    return read.with_disparity(fresh.disparity) == fresh
