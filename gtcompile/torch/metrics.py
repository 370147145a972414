"""Evaluation metrics and the paper's mode statistics.

Error metrics compare a predicted disparity ``pred`` (B, H, W) with ``gt`` over the
valid pixels ``isfinite(gt) & (0 < gt < max_disp)`` (ANDed with ``mask`` when given)
and return a 0-d tensor; rates are fractions in [0, 1] (the paper prints percent).
With no valid pixel they return NaN.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch

from gtcompile.table import ModeTable
from gtcompile.torch.batch import ModeBatch, collate_modes
from gtcompile.torch.estimators import _check_p, _index, dme
from gtcompile.torch.targets import valid_mask_torch

__all__ = ["epe", "outlier_rate", "d1", "count_modes", "mode_statistics"]


def _prepare(pred, gt, mask, max_disp):
    for name, t in (("pred", pred), ("gt", gt)):
        if not isinstance(t, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {tuple(pred.shape)} "
                         f"and {tuple(gt.shape)}")
    gt = gt.to(pred.device)
    valid = valid_mask_torch(gt, max_disp, None)
    if mask is not None:
        if tuple(mask.shape) != tuple(gt.shape):
            raise ValueError(f"mask must have shape {tuple(gt.shape)}, got {tuple(mask.shape)}")
        valid &= mask.to(device=gt.device, dtype=torch.bool)
    dt = torch.float64 if torch.float64 in (pred.dtype, gt.dtype) else torch.float32
    err = (pred.to(dt) - gt.to(dt)).abs()
    return err, gt.to(dt), valid, dt


def _mean_over(x: torch.Tensor, valid: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """Mean of ``x`` over ``valid`` (accumulated in float64), NaN if nothing is valid."""
    n = int(valid.sum())
    if n == 0:
        return torch.tensor(float("nan"), dtype=dtype, device=x.device)
    return (x.to(torch.float64)[valid].sum() / n).to(dtype)


def epe(pred: torch.Tensor, gt: torch.Tensor, *, mask=None, max_disp: float | None = 192
        ) -> torch.Tensor:
    """End-point error: mean ``|pred - gt|`` in pixels over valid pixels.

    Parameters
    ----------
    pred, gt : tensor (B, H, W) (or any equal shapes)
        Disparities in pixels.
    mask : bool tensor like ``gt``, optional
    max_disp : float or None
        Valid pixels have ``0 < gt < max_disp`` (``None``: no upper bound).

    Examples
    --------
    >>> epe(torch.tensor([1.0, 5.0, 9.0]), torch.tensor([2.0, 5.0, 0.0])).item()
    0.5
    """
    err, _, valid, dt = _prepare(pred, gt, mask, max_disp)
    return _mean_over(err, valid, dt)


def outlier_rate(pred: torch.Tensor, gt: torch.Tensor, *, k: float = 3.0, mask=None,
                 max_disp: float | None = 192) -> torch.Tensor:
    """Fraction of valid pixels with ``|pred - gt| > k`` pixels (the paper's ">k px")."""
    err, _, valid, dt = _prepare(pred, gt, mask, max_disp)
    return _mean_over(err > k, valid, dt)


def d1(pred: torch.Tensor, gt: torch.Tensor, *, mask=None, max_disp: float | None = 192
       ) -> torch.Tensor:
    """KITTI D1: fraction of valid pixels whose error is ``> 3`` px *and* ``> 5%`` of gt."""
    err, g, valid, dt = _prepare(pred, gt, mask, max_disp)
    return _mean_over((err > 3.0) & (err > 0.05 * g), valid, dt)


def count_modes(p: torch.Tensor, *, min_peak: float = 0.01) -> torch.Tensor:
    """Number of local maxima of each distribution whose peak is ``>= min_peak``.

    A maximum is a plateau (a run of equal values, possibly one long) entered by a
    strict ascent or starting at ``d = 0``, and left by a strict descent or ending at
    ``d = D-1``; it counts once however long. The paper counts modes whose peak
    density is at least 1% (``min_peak=0.01``).

    Parameters
    ----------
    p : tensor (B, D, H, W)
        Probabilities.
    min_peak : float >= 0

    Returns
    -------
    int64 tensor (B, H, W)

    Examples
    --------
    >>> p = torch.tensor([0.3, 0.1, 0.2, 0.2, 0.005, 0.195]).view(1, 6, 1, 1)
    >>> count_modes(p).item()
    3
    """
    min_peak = float(min_peak)
    if not min_peak >= 0:
        raise ValueError(f"min_peak must be >= 0, got {min_peak!r}")
    q = _check_p(p)
    D = q.shape[1]
    sgn = torch.sign(q[:, 1:] - q[:, :-1]).to(torch.int8)
    sgn = torch.cat([torch.ones_like(sgn[:, :1]), sgn], 1)     # d = 0 starts a plateau "up"
    idx = _index(q)
    nz = torch.where(sgn != 0, idx, torch.full_like(idx, D))
    nxt = torch.cummin(nz.flip(1), dim=1).values.flip(1)
    nxt = torch.cat([nxt[:, 1:], torch.full_like(nxt[:, :1], D)], 1)  # first e > d with a slope
    # no slope after d counts as a descent (the plateau ends at D-1)
    nxt_sign = torch.cat([sgn, -torch.ones_like(sgn[:, :1])], 1).gather(1, nxt)
    peak = (sgn == 1) & (nxt_sign == -1) & (q >= min_peak)
    return peak.sum(1)


def _edge_map(modes, shape, device) -> torch.Tensor:
    if isinstance(modes, ModeTable):
        modes = collate_modes([modes])
    elif not isinstance(modes, ModeBatch):
        modes = collate_modes(list(modes))
    if modes.shape != tuple(shape):
        raise ValueError(f"the tables have shape {modes.shape}, but p has (B, H, W) = "
                         f"{tuple(shape)}")
    return modes.to(device).num_modes() >= 2


def mode_statistics(p: torch.Tensor, gt: torch.Tensor,
                    table_or_batch: ModeBatch | ModeTable | Sequence[ModeTable], *,
                    pred: torch.Tensor | None = None,
                    estimator: Callable[[torch.Tensor], torch.Tensor] = dme,
                    min_peak: float = 0.01, k: float = 3.0, mask=None,
                    max_disp: float | None = 192) -> dict[str, dict[str, float]]:
    """The paper's mode-statistics table for a network's output distributions.

    Pixels are split into *edge* (the ground-truth table has >= 2 modes there) and
    *non-edge*; for each group and for all valid pixels it reports how many output
    modes (:func:`count_modes` with ``min_peak``) the pixels have and the outlier rate
    (``|pred - gt| > k``).

    Parameters
    ----------
    p : tensor (B, D, H, W)
        Output probabilities.
    gt : tensor (B, H, W)
        Ground-truth disparity.
    table_or_batch : ModeBatch, ModeTable (B = 1) or sequence of B ModeTables
        The ground-truth mode tables of the same pixels.
    pred : tensor (B, H, W), optional
        Predicted disparity; default ``estimator(p)``.
    estimator : callable
        Used when ``pred`` is None (default :func:`~gtcompile.torch.estimators.dme`).
    min_peak, k : float
        Mode peak threshold and outlier threshold in pixels.
    mask, max_disp
        Validity as in :func:`epe`.

    Returns
    -------
    dict
        ``{"all" | "edge" | "non_edge": {"pixels": n, "modes_0": f0, "modes_1": f1,
        "modes_2": f2, "modes_3plus": f3, "outliers": fo}}`` with fractions of the
        group's pixels (``modes_0`` counts flat outputs with no peak >= ``min_peak``;
        NaN for an empty group).
    """
    q = _check_p(p)
    B, D, H, W = q.shape
    if not isinstance(gt, torch.Tensor):
        raise TypeError(f"gt must be a torch.Tensor, got {type(gt).__name__}")
    if tuple(gt.shape) != (B, H, W):
        raise ValueError(f"expected gt of shape (B, H, W) = {(B, H, W)}, got {tuple(gt.shape)}")
    edge = _edge_map(table_or_batch, (B, H, W), q.device)
    if pred is None:
        pred = estimator(q)
    err, _, valid, _ = _prepare(pred, gt, mask, max_disp)
    n_modes = count_modes(q, min_peak=min_peak)
    outlier = err > k
    out = {}
    for name, group in (("all", valid), ("edge", valid & edge), ("non_edge", valid & ~edge)):
        n = int(group.sum())

        def share(sel, n=n, group=group):
            return float((sel & group).sum()) / n if n else float("nan")

        out[name] = {
            "pixels": n,
            "modes_0": share(n_modes == 0),
            "modes_1": share(n_modes == 1),
            "modes_2": share(n_modes == 2),
            "modes_3plus": share(n_modes >= 3),
            "outliers": share(outlier),
        }
    return out
