r"""The adaptive multi-modal cross-entropy loss (ADL) and its baselines.

For a valid pixel with modes :math:`(\mu_k, w_k)` (from a :class:`ModeBatch`; a pixel
absent from the batch has the single mode :math:`(d_{gt}, 1)`), the target over the
disparity candidates :math:`d = 0..D-1` is the mixture of discrete Laplacians

.. math::

    p_{gt}(d) = \sum_k w_k \, \frac{e^{-|d - \mu_k| / b}}{Z(\mu_k)}, \qquad
    Z(\mu) = \sum_{d'=0}^{D-1} e^{-|d' - \mu| / b},

and the loss is the mean over valid pixels of :math:`-\sum_d p_{gt}(d) \log p(d)`.

Fast path
---------
The dense target is never built. Splitting :math:`\mu = k + f` (``k = floor(mu)``),
the Laplacian left of ``k`` is :math:`(e^{-f/b}/Z) \, r^{k-d}` and right of it
:math:`(e^{-(1-f)/b}/Z) \, r^{d-k-1}` with :math:`r = e^{-1/b}`; :math:`Z` has a
closed form (two geometric series over ``0..D-1``). Each mode therefore costs
``2 * (R + 1)`` multiply-adds over a band of radius :math:`R = \lceil 30\,b \rceil`
around ``k``; the weight left out of the band is below :math:`e^{-30} \approx 10^{-13}`
of the mode, whatever ``b``.

On CPU (float32/float64) vectorised torch ops compute ``e = exp(x - max)`` and its
sum over ``D``; one numba sweep over the bands sums the loss and folds the band part
of the gradient into ``e``; the backward multiplies ``e`` in place by a per-pixel
factor. A step allocates one dense buffer (``F.cross_entropy``: three). Other
devices use a torch path (one ``log_softmax``, a gather of the bands, a segment
sum), differentiated by autograd.

This module is the API and the choice of implementation. The definitions the
implementations are tested against are in :mod:`gtcompile.torch.targets`; the numba
kernels in ``_cpu``, the torch band path in ``_band``, the ``torch.compile`` custom
ops in :mod:`gtcompile.torch._ops`, the shared checks in ``_common``.
"""
from __future__ import annotations

from typing import Callable, Sequence

import torch
import torch.nn.functional as F

from gtcompile.torch import _ops
from gtcompile.torch._band import _per_pixel_torch
from gtcompile.torch._common import (  # noqa: F401  (the old names, kept importable here)
    _REDUCTIONS,
    BAND_NATS,
    PROB_EPS,
    _check_b,
    _check_gt,
    _check_mask,
    _check_modes,
    _check_x,
    _reduce,
    _shape,
    band_radius,
)
from gtcompile.torch._cpu import (  # noqa: F401  (the old names, kept importable here)
    _BLOCK,
    _adl_backward,
    _adl_forward,
    _ADLBandCE,
    _band_backward_probs,
    _band_forward,
    _block_entries,
    _kernel_tables,
    _mode_geometry,
    _numba_threads_like_torch,
    _valid_numpy,
)
from gtcompile.torch.batch import ModeBatch
from gtcompile.torch.targets import target_distribution, valid_mask_torch


__all__ = [
    "adl_loss",
    "ADLLoss",
    "target_distribution",
    "multi_head_loss",
    "unimodal_laplacian_ce",
    "smooth_l1_soft_argmax",
    "smooth_l1_disparity",
    "band_radius",
]


def _batch_tensors(modes):
    """``(index, offsets, mu, count)`` of a batch, or four Nones."""
    if modes is None:
        return None, None, None, None
    return modes.index, modes.offsets, modes.mu, modes.count


def _adl_cpu(x, gt, modes, mask, alpha, b, radius, from_logits, reduction):
    """The CPU path of :func:`adl_loss` (float32/float64 ``x``)."""
    B, D, H, W = x.shape
    semantics = "dbscan" if modes is None else modes.semantics
    if torch.compiler.is_compiling():
        # torch.compile cannot trace numpy/numba: the same kernel as a custom op with a
        # fake-tensor implementation and a registered backward (gtcompile.torch._ops)
        index, offsets, mu, count = _batch_tensors(modes)
        if modes is None:
            index = offsets = count = torch.zeros(0, dtype=torch.int64)
            mu = torch.zeros(0, dtype=torch.float32)
        fold = from_logits and x.requires_grad and torch.is_grad_enabled()
        per = _ops.adl_band_ce(x, gt, mask, index, offsets, mu, count, semantics, alpha, b,
                               radius, from_logits, fold)[0]
        if reduction == "none":
            return per
        total = per.sum()
        if reduction == "sum":
            return total
        return total / valid_mask_torch(gt, D, mask).sum().clamp(min=1)
    gt_n, valid_n = _valid_numpy(gt, D, mask)
    tables = _kernel_tables(*_batch_tensors(modes), semantics, alpha, B, H, W)
    per = _ADLBandCE.apply(x, gt_n, valid_n, tables, b, radius, from_logits)
    if reduction == "none":
        return per
    total = per.sum()
    return total if reduction == "sum" else total / max(int(valid_n.sum()), 1)


# ---------------------------------------------------------------- the loss
def adl_loss(x: torch.Tensor, gt: torch.Tensor, modes: ModeBatch | None = None, *,
             alpha: float = 0.8, b: float = 0.8, mask: torch.Tensor | None = None,
             from_logits: bool = True, reduction: str = "mean",
             implementation: str = "auto") -> torch.Tensor:
    r"""Adaptive multi-modal cross-entropy (ADL) of a cost volume against the mode targets.

    .. math::

        \mathcal{L} = \frac{1}{|V|} \sum_{(b, y, x) \in V} -\sum_{d=0}^{D-1}
        p_{gt}(d) \, \log p(d)

    with :math:`p_{gt}` the mixture of Laplacians of :func:`target_distribution` and
    :math:`p = \mathrm{softmax}_d(x)` (``from_logits=True``) or :math:`p = x` with
    :math:`\log(p + 10^{-30})` (``from_logits=False``, as in the authors' code).

    Parameters
    ----------
    x : tensor (B, D, H, W)
        Logits (or probabilities) over the D disparity candidates ``d = 0..D-1``.
        Any floating dtype: float32/float64 are computed in their own precision,
        float16/bfloat16 are upcast to float32 (the result is then float32; the
        gradient reaches ``x`` in its own dtype).
    gt : tensor (B, H, W)
        Ground-truth disparity in pixels. Valid pixels: finite and ``0 < gt < D``.
    modes : ModeBatch or None
        The batch's modes (:func:`collate_modes`), on ``x``'s device; ``None`` makes
        every pixel uni-modal (the uni-modal Laplacian cross-entropy). The weight
        rule comes from ``modes.semantics``.
    alpha : float in [0, 1]
        Weight of the centre pixel in the mode weights.
    b : float > 0
        Laplacian scale in pixels of disparity.
    mask : bool tensor (B, H, W), optional
        ANDed with the validity of ``gt``.
    from_logits : bool
        ``x`` holds logits (log-softmax over D is taken) or probabilities.
    reduction : {"none", "mean", "sum"}
        ``"none"`` gives the per-pixel loss (B, H, W), zero at invalid pixels;
        ``"mean"`` divides the sum by the number of valid pixels (0 if none).
    implementation : {"auto", "numba", "torch"}
        ``"auto"``: the fused numba kernel for CPU tensors, the torch path elsewhere.

    Returns
    -------
    tensor
        Scalar, or (B, H, W) for ``reduction="none"``.

    Raises
    ------
    ValueError
        A shape that is not a cost volume, in particular ``D == 1``: a
        ``(B, 1, H, W)`` disparity head needs a disparity loss
        (:func:`smooth_l1_disparity`, with :func:`multi_head_loss` taking one loss per
        head). The checks read shapes only.

    Notes
    -----
    Compiles with ``torch.compile(..., fullgraph=True)``: on CPU the numba kernel
    runs as the custom op ``gtcompile::adl_band_ce`` while compiling
    (:mod:`gtcompile.torch._ops`), the torch path traces as it is.

    Equals the cross-entropy of the untruncated :func:`target_distribution` up to the
    band truncation (relative weight below ``exp(-30)``); neither a
    ``(B, K, D, H, W)`` mixture nor a dense target is built. Kept pixels use the
    modes stored in ``modes`` (mode 1 is the table's copy of the centre's ground
    truth); other valid pixels are uni-modal at ``gt``. Mode centres outside
    ``[0, D-1]`` give the same Laplacian as the nearest end (exactly).

    Shape
    -----
    x: (B, D, H, W); gt, mask: (B, H, W); output: () or (B, H, W).

    Examples
    --------
    >>> x = torch.randn(2, 32, 4, 5, requires_grad=True)
    >>> gt = torch.full((2, 4, 5), 7.3)
    >>> loss = adl_loss(x, gt)
    >>> loss.backward()
    >>> bool(torch.isclose(loss, unimodal_laplacian_ce(x, gt)))
    True
    """
    B, D, H, W = _check_x(x)
    _check_gt(gt, B, H, W, D=D)
    _check_modes(modes, B, H, W, x.device)
    b = _check_b(b)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if implementation not in ("auto", "numba", "torch"):
        raise ValueError(f"implementation must be 'auto', 'numba' or 'torch', "
                         f"got {implementation!r}")
    alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha!r}")
    _check_mask(mask, gt)
    gt = gt.to(x.device)
    xc = x if x.dtype in (torch.float32, torch.float64) else x.float()
    radius = band_radius(b)
    use_numba = implementation == "numba" or (implementation == "auto" and x.device.type == "cpu")
    if use_numba:
        if x.device.type != "cpu":
            raise ValueError(f"implementation='numba' needs CPU tensors, x is on {x.device}")
        return _adl_cpu(xc, gt, modes, mask, alpha, b, radius, bool(from_logits), reduction)
    valid = valid_mask_torch(gt, D, mask)
    weight = None if modes is None else modes.weights(alpha)
    per = _per_pixel_torch(xc, gt, valid, modes, weight, b, radius, bool(from_logits))
    return _reduce(per, valid, reduction)


class ADLLoss(torch.nn.Module):
    r"""Module form of :func:`adl_loss` (``forward`` only calls the function).

    Parameters
    ----------
    alpha, b, from_logits, reduction
        As in :func:`adl_loss`.

    Examples
    --------
    >>> crit = ADLLoss(b=0.8)
    >>> x = torch.randn(1, 16, 3, 3)
    >>> crit(x, torch.full((1, 3, 3), 5.0)).shape
    torch.Size([])
    """

    def __init__(self, *, alpha: float = 0.8, b: float = 0.8, from_logits: bool = True,
                 reduction: str = "mean"):
        super().__init__()
        self.alpha = alpha
        self.b = b
        self.from_logits = from_logits
        self.reduction = reduction

    def forward(self, x, gt, modes=None, mask=None):
        return adl_loss(x, gt, modes, alpha=self.alpha, b=self.b, mask=mask,
                        from_logits=self.from_logits, reduction=self.reduction)

    def extra_repr(self) -> str:
        return (f"alpha={self.alpha}, b={self.b}, from_logits={self.from_logits}, "
                f"reduction={self.reduction!r}")


# --------------------------------------------------------------- baselines
def unimodal_laplacian_ce(x: torch.Tensor, gt: torch.Tensor, *, b: float = 0.8, mask=None,
                          from_logits: bool = True, reduction: str = "mean") -> torch.Tensor:
    """Uni-modal Laplacian cross-entropy (the paper's "UM" baseline): ADL with no modes.

    Same parameters, shapes and numbers as ``adl_loss(x, gt, None, ...)``.
    """
    return adl_loss(x, gt, None, b=b, mask=mask, from_logits=from_logits,
                    reduction=reduction)


def smooth_l1_soft_argmax(x: torch.Tensor, gt: torch.Tensor, *, mask=None,
                          from_logits: bool = True, beta: float = 1.0,
                          reduction: str = "mean") -> torch.Tensor:
    r"""Smooth L1 on the soft-argmax disparity (the PSMNet-style regression baseline).

    :math:`\hat d = \sum_d d \, p(d)` with :math:`p = \mathrm{softmax}_d(x)`
    (``from_logits=True``) or :math:`p = x`; loss
    ``0.5 e^2 / beta`` if ``|e| < beta`` else ``|e| - 0.5 beta`` with ``e = d_hat - gt``.

    Parameters
    ----------
    x : tensor (B, D, H, W)
    gt : tensor (B, H, W)
    mask : bool tensor (B, H, W), optional
        ANDed with ``isfinite(gt) & (0 < gt < D)``.
    beta : float
        Transition point of the smooth L1 in pixels (1.0 as in the paper).
    reduction : {"none", "mean", "sum"}
        ``"none"``: (B, H, W), zero at invalid pixels; ``"mean"``: over valid pixels.
    """
    B, D, H, W = _check_x(x, loss="smooth_l1_soft_argmax")
    _check_gt(gt, B, H, W, D=D)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    from gtcompile.torch.estimators import soft_argmax

    gt = gt.to(x.device)
    valid = valid_mask_torch(gt, D, mask)
    p = torch.softmax(x, dim=1) if from_logits else x
    pred = soft_argmax(p)
    target = torch.where(valid, gt.to(pred.dtype), pred.detach())
    per = F.smooth_l1_loss(pred, target, beta=beta, reduction="none")
    per = torch.where(valid, per, torch.zeros((), dtype=per.dtype, device=per.device))
    return _reduce(per, valid, reduction)


def smooth_l1_disparity(pred: torch.Tensor, gt: torch.Tensor, modes: ModeBatch | None = None,
                        *, mask=None, max_disp: int | None = None, beta: float = 1.0,
                        reduction: str = "mean") -> torch.Tensor:
    r"""Smooth L1 between a predicted disparity map and the ground truth (a disparity head).

    For the heads that output a disparity rather than a cost volume: PCWNet's
    refinement, IGEV's and RAFT-Stereo's iterations, a soft-argmax taken inside the
    network. Loss ``0.5 e^2 / beta`` if ``|e| < beta`` else ``|e| - 0.5 beta`` with
    ``e = pred - gt``, over valid pixels.

    Parameters
    ----------
    pred : tensor (B, 1, H, W) or (B, H, W)
        Predicted disparity in pixels (any floating dtype).
    gt : tensor (B, H, W)
    modes : ModeBatch or None
        Accepted and not used, so that the function takes the place of a volume loss in
        :func:`multi_head_loss` (which passes a batch's modes to every head).
    mask : bool tensor (B, H, W), optional
        ANDed with ``isfinite(gt) & (gt > 0)`` (and ``gt < max_disp``).
    max_disp : int, optional
        Pixels with ``gt >= max_disp`` are invalid; give the volume heads' ``D`` so
        that every head of a network averages over the same pixels.
    beta : float
        Transition point in pixels (1.0: PSMNet, IGEV's ``smooth_l1_loss`` default).
    reduction : {"none", "mean", "sum"}
        ``"none"``: (B, H, W), zero at invalid pixels; ``"mean"``: over valid pixels
        (0 if none).

    Examples
    --------
    >>> pred = torch.full((1, 1, 2, 2), 5.0)
    >>> smooth_l1_disparity(pred, torch.full((1, 2, 2), 7.0)).item()
    1.5
    """
    if not isinstance(pred, torch.Tensor):
        raise TypeError(f"pred must be a torch.Tensor, got {type(pred).__name__}")
    if not pred.dtype.is_floating_point:
        raise ValueError(f"pred must be a floating-point tensor, got {pred.dtype}")
    if pred.ndim == 4 and pred.shape[1] == 1:
        p = pred[:, 0]
    elif pred.ndim == 3:
        p = pred
    elif pred.ndim == 4:
        raise ValueError(f"expected pred of shape (B, 1, H, W) or (B, H, W), got "
                         f"{_shape(pred)}: a cost volume with D = {pred.shape[1]} candidates "
                         f"needs a volume loss (adl_loss, smooth_l1_soft_argmax)")
    else:
        raise ValueError(f"expected pred of shape (B, 1, H, W) or (B, H, W), got "
                         f"{_shape(pred)}")
    B, H, W = p.shape
    _check_gt(gt, B, H, W)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    if max_disp is not None and not (isinstance(max_disp, int) and max_disp >= 1):
        raise ValueError(f"max_disp must be a positive int or None, got {max_disp!r}")
    gt = gt.to(p.device)
    valid = valid_mask_torch(gt, max_disp, mask)
    # invalid pixels compare the prediction with itself: no NaN from gt reaches the graph
    target = torch.where(valid, gt.to(p.dtype), p.detach())
    per = F.smooth_l1_loss(p, target, beta=beta, reduction="none")
    per = torch.where(valid, per, torch.zeros((), dtype=per.dtype, device=per.device))
    return _reduce(per, valid, reduction)


def multi_head_loss(outputs: Sequence[torch.Tensor], gt: torch.Tensor,
                    modes: ModeBatch | None = None, weights: Sequence[float] = (0.5, 0.7, 1.0),
                    loss_fn: Callable[..., torch.Tensor]
                    | Sequence[Callable[..., torch.Tensor]] = adl_loss,
                    **kw) -> torch.Tensor:
    """Weighted sum of per-head losses over a network's output heads.

    PSMNet's three hourglasses (one loss for every head), or a mixed network such as
    IGEV or PCWNet: a cost-volume head with ADL and disparity heads (iterations,
    refinement) with smooth L1, in one call::

        multi_head_loss([volume, disp1, disp2], gt, modes, weights=(1.0, 0.5, 1.0),
                        loss_fn=[adl_loss, smooth_l1_disparity, smooth_l1_disparity])

    Parameters
    ----------
    outputs : sequence of tensors
        One output per head, each given to its loss function unchanged, whatever its
        shape: (B, D, H, W) volumes, (B, 1, H, W) or (B, H, W) disparities.
    gt : tensor (B, H, W)
    modes : ModeBatch or None
        Passed to every head's function as third argument when not None (so baselines
        without a ``modes`` parameter work with ``modes=None``; a disparity loss for a
        mixed network accepts and ignores it, as :func:`smooth_l1_disparity` does).
    weights : sequence of float
        One per head (PSMNet: 0.5, 0.7, 1.0).
    loss_fn : callable or sequence of callables
        ``loss_fn(out, gt[, modes], **kw)`` for every head (default :func:`adl_loss`),
        or one function per head (a sequence as long as ``outputs``). Options for one
        head only go in the function (``ADLLoss(b=1.0)``, ``functools.partial``).
    **kw
        Keyword arguments given to every head's function (``mask``, or ``alpha`` and
        ``b`` when all heads are ADL).

    Returns
    -------
    tensor
        ``sum_i weights[i] * loss_fn[i](outputs[i], gt, modes, **kw)``.
    """
    if isinstance(outputs, torch.Tensor):
        raise TypeError("outputs must be a sequence of tensors (one per head), got one tensor; "
                        "wrap it in a list")
    outputs = list(outputs)
    weights = list(weights)
    if len(outputs) != len(weights):
        raise ValueError(f"got {len(outputs)} outputs but {len(weights)} weights")
    if not outputs:
        raise ValueError("outputs is empty")
    if callable(loss_fn) and not isinstance(loss_fn, torch.nn.ModuleList):
        fns = [loss_fn] * len(outputs)
    else:
        try:
            fns = list(loss_fn)  # a list, a tuple, an nn.ModuleList of loss modules
        except TypeError:
            raise TypeError(f"loss_fn must be a callable or a sequence of callables (one per "
                            f"head), got {type(loss_fn).__name__}") from None
        if len(fns) != len(outputs):
            raise ValueError(f"got {len(outputs)} outputs but {len(fns)} loss functions; "
                             f"pass one loss function per head, or a single one for all")
        for i, fn in enumerate(fns):
            if not callable(fn):
                raise TypeError(f"loss_fn[{i}] must be callable, got {type(fn).__name__}")
    total = None
    for out, wgt, fn in zip(outputs, weights, fns):
        term = fn(out, gt, **kw) if modes is None else fn(out, gt, modes, **kw)
        total = wgt * term if total is None else total + wgt * term
    return total

