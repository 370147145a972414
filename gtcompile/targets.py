"""Dense ground-truth distributions from mode tables, with numpy only (no torch).

The numpy twin of :func:`gtcompile.torch.target_distribution`, for users who train
with another framework or want to look at a target. Both give the same numbers.

For a valid pixel with modes ``(mu_k, w_k)`` (a plain pixel: one mode at its own
ground truth with weight 1) the target over the disparity candidates
``d = 0, 1, ..., D-1`` is

.. math::

    p_{gt}(d) = \\sum_k w_k \\, \\frac{e^{-|d - \\mu_k| / b}}{Z(\\mu_k)}, \\qquad
    Z(\\mu) = \\sum_{d'=0}^{D-1} e^{-|d' - \\mu| / b}

Invalid pixels (ground truth not finite or not in ``0 < gt < D``, or masked out) get an
all-zero target. With ``"reference"`` semantics the weights of a pixel may sum to
less than one, and so may its target.
"""
from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from gtcompile.cluster import valid_mask
from gtcompile.table import ModeTable

__all__ = ["mixture_np", "laplacian_np", "target_distribution_np", "check_num_disp"]


def check_b(b: float) -> float:
    """``b`` as a float, else a ValueError; the one check of the Laplacian scale for
    the numpy and the torch targets."""
    b = float(b)
    if not (math.isfinite(b) and b > 0):  # math, not numpy: torch.compile traces this
        raise ValueError(f"b must be a finite number > 0, got {b!r}")
    return b


def check_num_disp(max_disp) -> int:
    """``max_disp`` as the number of disparity candidates D (an int >= 1), else a
    ValueError; the one check of D for the numpy and the torch targets."""
    if max_disp is None or isinstance(max_disp, bool) or int(max_disp) != max_disp \
            or int(max_disp) < 1:
        raise ValueError(f"max_disp must be the number of disparity candidates D "
                         f"(an integer >= 1), got {max_disp!r}")
    return int(max_disp)


def mixture_np(mu, weights, num_disp: int, *, b: float) -> np.ndarray:
    """The target formula, the one numpy definition of it:
    ``p(d) = sum_k w_k softmax_d(-|d - mu_k| / b)`` over ``d = 0..num_disp-1``.

    Every other numpy form (:func:`laplacian_np`, :func:`target_distribution_np`,
    :func:`gtcompile.report.mixture`) calls it; the loss's torch definition
    (:func:`gtcompile.torch.targets.target_distribution`) and the numba kernels are
    tested against them. The inputs are not checked (:func:`laplacian_np` checks).

    Parameters
    ----------
    mu, weights : array_like (..., K)
        Mode means (pixels of disparity) and weights; the last axis is the modes.
    num_disp : int
        Number of disparity candidates D.
    b : float
        Laplacian scale in pixels of disparity.

    Returns
    -------
    float64 array (..., D)
        Sums to ``sum(weights)`` over the last axis.
    """
    mu = np.asarray(mu, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    z = -np.abs(np.arange(int(num_disp), dtype=np.float64) - mu[..., None]) / float(b)
    z -= z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return (w[..., None] * e / e.sum(axis=-1, keepdims=True)).sum(axis=-2)


def laplacian_np(mu, num_disp: int, *, b: float = 0.8) -> np.ndarray:
    """Discrete Laplacians normalised over ``d = 0..num_disp-1``.

    Parameters
    ----------
    mu : array_like (...)
        Centres in pixels of disparity (any real value).
    num_disp : int
        Number of disparity candidates D.
    b : float
        Scale in pixels of disparity (> 0).

    Returns
    -------
    float64 array (..., D)
        ``softmax_d(-|d - mu| / b)``.
    """
    b = check_b(b)
    D = check_num_disp(num_disp)
    mu = np.asarray(mu, dtype=np.float64)[..., None]
    return mixture_np(mu, np.ones_like(mu), D, b=b)  # one mode of weight 1 each


def _one_target(gt: np.ndarray, table: ModeTable | None, D: int, alpha: float, b: float,
                mask: np.ndarray | None, who: str) -> np.ndarray:
    H, W = gt.shape
    valid = valid_mask(gt, D)
    if mask is not None:
        valid &= mask
    out = np.zeros((H * W, D), np.float64)
    vflat = valid.reshape(-1)
    out[vflat] = laplacian_np(gt.reshape(-1)[vflat], D, b=b)
    if table is not None:
        if not isinstance(table, ModeTable):
            raise TypeError(f"{who} must be a ModeTable or None, got {type(table).__name__}")
        if table.shape != (H, W):
            raise ValueError(f"{who} has shape {table.shape}, but gt has shape {(H, W)}")
        table = table.with_disparity(gt)  # mode-1 means of a store's table: the gt
        w = table.weights(alpha).astype(np.float64)
        pix = table.index[table.mode_pixel()]
        keep = vflat[pix]
        out[table.index[vflat[table.index]]] = 0.0
        np.add.at(out, pix[keep], w[keep, None] * laplacian_np(table.mu[keep], D, b=b))
    return out.T.reshape(D, H, W)


def target_distribution_np(gt, tables: ModeTable | Sequence[ModeTable] | None = None, *,
                           max_disp: int, alpha: float = 0.8, b: float = 0.8, mask=None,
                           dtype=np.float32) -> np.ndarray:
    """Dense target ``p_gt`` of one map or a batch (readable reference, numpy only).

    Parameters
    ----------
    gt : array_like (H, W) or (B, H, W)
        Ground-truth disparity in pixels; decides which pixels are valid
        (finite and ``0 < gt < D``) and the centre of plain pixels.
    tables : ModeTable, sequence of ModeTable, or None
        One table for a 2-D ``gt``, ``B`` tables for a 3-D one; ``None`` makes every
        valid pixel uni-modal. Kept pixels use the table's modes (mode 1 is the
        table's copy of the centre's ground truth).
    max_disp : int
        Number of disparity candidates D (required: the target is defined on
        ``d = 0..D-1``).
    alpha, b : float
        Centre weight (in [0, 1]) and Laplacian scale (pixels, > 0).
    mask : bool array_like like ``gt``, optional
        ANDed with the validity of ``gt``.
    dtype : numpy dtype
        Of the result; the computation is float64.

    Returns
    -------
    array (D, H, W) or (B, D, H, W)
        Zero at invalid pixels.

    Examples
    --------
    >>> import numpy as np
    >>> p = target_distribution_np(np.full((2, 3), 4.0), max_disp=16)
    >>> p.shape, round(float(p[:, 0, 0].sum()), 6)
    ((16, 2, 3), 1.0)
    """
    D = check_num_disp(max_disp)
    b = check_b(b)
    g = np.asarray(gt, dtype=np.float64)
    m = None if mask is None else np.asarray(mask, dtype=bool)
    if m is not None and m.shape != g.shape:
        raise ValueError(f"mask must have the shape of gt {g.shape}, got {m.shape}")
    if g.ndim == 2:
        if tables is not None and not isinstance(tables, ModeTable):
            raise TypeError(f"a 2-D gt takes one ModeTable (or None), "
                            f"got {type(tables).__name__}")
        return _one_target(g, tables, D, alpha, b, m, "table").astype(dtype)
    if g.ndim != 3:
        raise ValueError(f"expected gt of shape (H, W) or (B, H, W), got {g.shape}")
    if isinstance(tables, ModeTable):
        raise TypeError("a 3-D gt (B, H, W) takes a sequence of B ModeTables, got one table")
    if tables is not None:
        tables = list(tables)
        if len(tables) != g.shape[0]:
            raise ValueError(f"gt holds {g.shape[0]} maps but {len(tables)} tables were given")
    out = [_one_target(g[i], None if tables is None else tables[i], D, alpha, b,
                       None if m is None else m[i], f"tables[{i}]")
           for i in range(g.shape[0])]
    return np.stack(out).astype(dtype)
