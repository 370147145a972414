"""What ``gtcompile show`` draws: the colours of the mode-count map, the target
mixture of a pixel and the sample's source disparity (no Pillow here; see
:mod:`gtcompile.inspect.render`)."""
from __future__ import annotations

import os

import numpy as np

from gtcompile.errors import GtcompileError
from gtcompile.targets import mixture_np
from gtcompile.inspect._common import _sample_from_provenance

__all__ = ["COLOURS", "mixture", "colour_map"]


#: Colours of the mode-count picture: invalid, K=1, K=2, K=3, K>=4.
COLOURS = ((0, 0, 0), (64, 64, 64), (255, 140, 0), (0, 200, 90), (230, 40, 230))
_LABELS = ("invalid", "K=1", "K=2", "K=3", "K>=4")


def mixture(mu, weights, *, b: float = 0.8, num_disp: int = 192) -> np.ndarray:
    """The discretised target ``p_gt(d) = sum_k w_k softmax_d(-|d - mu_k| / b)``.

    Parameters
    ----------
    mu, weights : array_like (K,)
        Mode means (pixels of disparity) and weights.
    b : float
        Laplacian scale (pixels).
    num_disp : int
        Candidates ``d = 0..num_disp-1``.

    Returns
    -------
    numpy.ndarray float64 (num_disp,)
        Sums to ``sum(weights)``.
    """
    return mixture_np(np.reshape(mu, -1), np.reshape(weights, -1), num_disp, b=b)


def colour_map(nm: np.ndarray) -> np.ndarray:
    """uint8 ``(H, W, 3)`` picture of a mode-count map (:data:`COLOURS`)."""
    lut = np.array(COLOURS, np.uint8)
    return lut[np.minimum(np.asarray(nm), 4)]


def _source_disparity(key: str, prov: dict | None, shape, root) -> tuple[np.ndarray, str]:
    """``(ground truth, its path)`` of sample ``key``, read from its recorded ``source``
    under ``root``, the dataset root the caller names (never the root the store
    recorded: the store may come from someone else). A one-line
    :class:`GtcompileError` when it cannot be read or no longer has the table's
    shape."""
    from gtcompile.datasets import load_disparity

    if not prov:
        raise GtcompileError(f"sample {key!r} has no provenance: its source under {root} "
                             f"is unknown")
    sample = _sample_from_provenance(key, prov, root)
    try:
        d = load_disparity(sample)
    except OSError as e:
        raise GtcompileError(f"{sample.path}: cannot read the sample's source "
                             f"({e.strerror or e})") from None
    if d.shape != tuple(shape):
        raise GtcompileError(f"{sample.path}: the source is {d.shape[0]}x{d.shape[1]}, the "
                             f"stored table {shape[0]}x{shape[1]}: it changed since the "
                             f"build (or --sources names another dataset)")
    return d, os.fspath(sample.path)
