"""The expected flat table of an oracle, built with plain Python from
``{(y, x): (mu_list, count_list)}``, following the layout that gtcompile/table.py's
module docstring specifies (kept pixels in ascending flat index ``y * W + x``;
``offsets[i]:offsets[i+1]`` are pixel i's modes, mode 1 first; ``mu`` float32,
``count`` uint16). It does not use ``ModeTable``: the oracles must not build their
answer with the code they check. Compare it field by field with a real table.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class ExpectedTable:
    valid: np.ndarray
    index: np.ndarray
    offsets: np.ndarray
    mu: np.ndarray
    count: np.ndarray

    @property
    def shape(self):
        return self.valid.shape


def expected_table(valid, pixels) -> ExpectedTable:
    valid = np.asarray(valid, dtype=bool)
    H, W = valid.shape
    index, offsets, mu, count = [], [0], [], []
    for y in range(H):
        for x in range(W):
            if (y, x) not in pixels:
                continue
            mus, cnts = pixels[(y, x)]
            assert valid[y, x] and len(mus) == len(cnts) >= 1, (y, x)
            index.append(y * W + x)
            mu.extend(float(m) for m in mus)
            count.extend(int(c) for c in cnts)
            offsets.append(len(mu))
    assert len(index) == len(pixels), "pixels outside the map"
    return ExpectedTable(valid, np.array(index, np.int64), np.array(offsets, np.int64),
                         np.array(mu, np.float32), np.array(count, np.uint16))
