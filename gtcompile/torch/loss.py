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
"""
from __future__ import annotations

import contextlib
import math
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from numba import njit, prange

from gtcompile._numba_setup import FASTMATH
from gtcompile.cluster import valid_mask
from gtcompile.table import mode_weights
from gtcompile.torch.batch import ModeBatch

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

#: Band half-width in units of ``b``: the weight a band leaves out is < exp(-BAND_NATS).
BAND_NATS = 30.0
#: Added to probabilities before the log when ``from_logits=False`` (the authors' code).
PROB_EPS = 1e-30
#: Pixels of an image row the CPU kernel sweeps together (d outermost within a block).
_BLOCK = 32
_REDUCTIONS = ("none", "mean", "sum")


def band_radius(b: float) -> int:
    """Band radius ``R = ceil(BAND_NATS * b)`` in disparity candidates for scale ``b``."""
    return int(math.ceil(BAND_NATS * float(b)))


# ----------------------------------------------------------------- validation
def _shape(t) -> tuple:
    return tuple(t.shape)


def _check_b(b) -> float:
    b = float(b)
    if not (math.isfinite(b) and b > 0):
        raise ValueError(f"b must be a finite number > 0, got {b!r}")
    return b


def _check_gt(gt, B, H, W, who: str = "gt") -> None:
    if not isinstance(gt, torch.Tensor):
        raise TypeError(f"{who} must be a torch.Tensor, got {type(gt).__name__}")
    if gt.ndim != 3 or _shape(gt) != (B, H, W):
        raise ValueError(f"expected {who} of shape (B, H, W) = {(B, H, W)}, got {_shape(gt)}")


def _check_modes(modes, B, H, W, device) -> None:
    if modes is None:
        return
    if not isinstance(modes, ModeBatch):
        raise TypeError(f"modes must be a ModeBatch (see collate_modes) or None, "
                        f"got {type(modes).__name__}")
    if modes.shape != (B, H, W):
        raise ValueError(f"modes has shape {modes.shape}, but x and gt have (B, H, W) = "
                         f"{(B, H, W)}")
    if modes.device != device:
        raise ValueError(f"modes is on {modes.device} but x is on {device}; "
                         f"call modes.to(x.device)")


def _check_x(x, who: str = "x", loss: str = "adl_loss"):
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{who} must be a torch.Tensor, got {type(x).__name__}")
    if x.ndim != 4:
        hint = (" (a (B, H, W) disparity map needs a disparity loss such as "
                "smooth_l1_disparity; multi_head_loss takes one loss per head)"
                if x.ndim == 3 else "")
        raise ValueError(f"expected {who} of shape (B, D, H, W), got {_shape(x)}{hint}")
    if not x.dtype.is_floating_point:
        raise ValueError(f"{who} must be a floating-point tensor, got {x.dtype}")
    B, D, H, W = x.shape
    if D < 1:
        raise ValueError(f"expected {who} of shape (B, D, H, W) with D >= 1, got {_shape(x)}")
    if D == 1:
        # a disparity-regression head (PCWNet/IGEV refinement, (B, 1, H, W)): every gt
        # would fail 0 < gt < D and the loss would be a silent 0. Shapes only, so the
        # check costs nothing under torch.compile.
        raise ValueError(
            f"{who} has shape {_shape(x)}: D = 1 disparity candidate. {loss} expects a cost "
            f"volume (B, D, H, W) with D candidates (logits or probabilities over "
            f"d = 0..D-1); a (B, 1, H, W) or (B, H, W) output is a disparity map. For "
            f"disparity heads use a disparity loss such as smooth_l1_disparity, e.g. "
            f"multi_head_loss(outputs, gt, modes, weights, loss_fn=[adl_loss, ..., "
            f"smooth_l1_disparity]) with one loss per head")
    return B, D, H, W


def _check_mask(mask, gt) -> None:
    if mask is None:
        return
    if not isinstance(mask, torch.Tensor):
        raise TypeError(f"mask must be a bool torch.Tensor or None, got {type(mask).__name__}")
    if _shape(mask) != _shape(gt):
        raise ValueError(f"expected mask of shape (B, H, W) = {_shape(gt)}, "
                         f"got {_shape(mask)}")


def _valid_mask(gt: torch.Tensor, D: int | None, mask) -> torch.Tensor:
    """``isfinite(gt) & (0 < gt < D) & mask`` (``D=None``: no upper bound)."""
    _check_mask(mask, gt)
    valid = torch.isfinite(gt) & (gt > 0)
    if D is not None:
        valid = valid & (gt < D)
    if mask is not None:
        valid = valid & mask.to(device=gt.device, dtype=torch.bool)
    return valid


def _reduce(per_pixel: torch.Tensor, valid: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return per_pixel
    total = per_pixel.sum()
    if reduction == "sum":
        return total
    n = valid.sum().clamp(min=1).to(per_pixel.dtype)
    return total / n


# ------------------------------------------------------------- dense target
def _laplacians(mu: torch.Tensor, d: torch.Tensor, b: float) -> torch.Tensor:
    """``(N,) -> (N, D)``: ``softmax_d(-|d - mu| / b)`` over the candidates ``d``.

    The one torch definition of the target's Laplacians; :func:`target_distribution`
    weights and sums them into the mixture (numpy twin:
    :func:`gtcompile.targets.mixture_np`). The numba kernels and the band path keep
    their own inner loops and are tested against :func:`target_distribution`.
    """
    return torch.softmax(-(d[None, :] - mu[:, None]).abs() / b, dim=1)


def target_distribution(gt: torch.Tensor, modes: ModeBatch | None = None, *, max_disp: int,
                        alpha: float = 0.8, b: float = 0.8, mask=None,
                        dtype: torch.dtype | None = None) -> torch.Tensor:
    r"""The dense target :math:`p_{gt}` (reference definition, for tests and inspection).

    Parameters
    ----------
    gt : tensor (B, H, W)
        Ground-truth disparity in pixels.
    modes : ModeBatch or None
        Modes of the kept pixels (``None``: every valid pixel uni-modal at its ``gt``).
    max_disp : int
        Number of disparity candidates D (required; ``d = 0..D-1``).
    alpha, b : float
        Centre weight in [0, 1] and Laplacian scale in pixels (> 0).
    mask : bool tensor (B, H, W), optional
        ANDed with the default validity ``isfinite(gt) & (0 < gt < D)``.
    dtype : torch.dtype, optional
        Of the result (default: ``gt``'s if floating, else float32). The
        computation is float64.

    Returns
    -------
    tensor (B, D, H, W)
        ``p_gt(d)`` per pixel; all zero at invalid pixels. With ``"reference"``
        semantics a pixel's target may sum to less than one.

    Notes
    -----
    Builds every mode's Laplacian over all of ``D`` with a softmax: memory
    ``O(B * D * H * W)``. The loss never calls it.

    Examples
    --------
    >>> gt = torch.full((1, 2, 2), 3.0)
    >>> target_distribution(gt, max_disp=8).sum(1)
    tensor([[[1., 1.],
             [1., 1.]]])
    """
    from gtcompile.targets import check_num_disp

    D = check_num_disp(max_disp)
    b = _check_b(b)
    if not isinstance(gt, torch.Tensor) or gt.ndim != 3:
        raise ValueError(f"expected gt of shape (B, H, W), got "
                         f"{_shape(gt) if isinstance(gt, torch.Tensor) else type(gt).__name__}")
    B, H, W = gt.shape
    _check_modes(modes, B, H, W, gt.device)
    if dtype is None:
        dtype = gt.dtype if gt.dtype.is_floating_point else torch.float32
    g = gt.to(torch.float64)
    valid = _valid_mask(g, D, mask).reshape(-1)
    d = torch.arange(D, dtype=torch.float64, device=gt.device)

    out = torch.zeros(B * H * W, D, dtype=torch.float64, device=gt.device)
    plain = valid.clone()
    if modes is not None and modes.num_kept:
        plain[modes.index] = False
    out[plain] = _laplacians(g.reshape(-1)[plain], d, b)
    if modes is not None and modes.num_mode_entries:
        pix = modes.index[modes.mode_pixel]
        keep = valid[pix]
        w = modes.weights(alpha).to(torch.float64)[keep]
        mu = modes.mu[keep].to(torch.float64)
        out.index_add_(0, pix[keep], w[:, None] * _laplacians(mu, d, b))
    return out.reshape(B, H, W, D).permute(0, 3, 1, 2).contiguous().to(dtype)


# ------------------------------------------------------------ numba kernels
@njit(fastmath=FASTMATH, cache=True, inline="always")
def _mode_geometry(mu, D, b, rpow):
    """Band centre ``k = floor(mu)`` and the Laplacian's values at ``k`` and ``k + 1``.

    ``mu`` is clamped to ``[0, D-1]`` (the same normalised Laplacian, exactly);
    ``rpow[i] = exp(-i / b)``. Left of ``k`` the Laplacian is ``left * r**(k-d)``,
    right of it ``right * r**(d-k-1)``, ``Z`` summing both geometric series.
    """
    if mu < 0.0:
        mu = 0.0
    elif mu > D - 1.0:
        mu = D - 1.0
    k = int(math.floor(mu))
    if k > D - 1:
        k = D - 1
    f = mu - k
    el = math.exp(-f / b)
    er = math.exp(-(1.0 - f) / b)
    z = (el * (1.0 - rpow[k + 1]) + er * (1.0 - rpow[D - 1 - k])) / (1.0 - rpow[1])
    return k, el / z, er / z


@njit(fastmath=FASTMATH, cache=True, inline="always")
def _block_entries(gt, valid, index, offsets, mu, weight, b, rpow, radius, bi, y, w0, n, c0,
                   c1, ew, ek, eleft, eright, elo, ehi):
    """List the modes of the valid pixels ``w0..w0+n-1`` of row ``y`` of sample ``bi``.

    Kept pixels ``c0..c1-1`` (batch order) contribute their stored modes, every other
    valid pixel the single mode ``(gt, 1)``. Entry ``e`` gets its pixel ``ew`` (0..n-1
    in the block), band centre ``ek``, scaled Laplacian values ``eleft``/``eright``
    at ``k``/``k+1`` (weight included) and band ``[elo, ehi]``. Returns
    ``(number of entries, dmin, dmax)`` (``dmin > dmax`` when there is none).
    """
    H, W = valid.shape[1], valid.shape[2]
    D = rpow.shape[0] - 1
    base = (bi * H + y) * W
    ne = 0
    dmin = D
    dmax = -1
    c = c0
    for i in range(n):
        w = w0 + i
        kept = c < c1 and index[c] == base + w
        j0 = offsets[c] if kept else 0
        j1 = offsets[c + 1] if kept else 1
        if kept:
            c += 1
        if not valid[bi, y, w]:
            continue
        for j in range(j0, j1):
            m = mu[j] if kept else gt[bi, y, w]
            wt = weight[j] if kept else 1.0
            k, lft, rgt = _mode_geometry(m, D, b, rpow)
            ew[ne] = i
            ek[ne] = k
            eleft[ne] = wt * lft
            eright[ne] = wt * rgt
            elo[ne] = max(k - radius, 0)
            ehi[ne] = min(k + 1 + radius, D - 1)
            dmin = min(dmin, elo[ne])
            dmax = max(dmax, ehi[ne])
            ne += 1
    return ne, dmin, dmax


@njit(parallel=True, fastmath=FASTMATH, cache=True)
def _adl_forward(x, lse, gt, valid, blk_ptr, block, index, offsets, mu, weight, b, radius,
                 from_logits, fold_grad, loss, mass, e, esum):
    """Per-pixel band cross-entropy, bands only (no dense pass over the volume).

    One task per block of ``block`` pixels of an image row; the block's modes are
    summed sweeping ``d`` outermost, so each step reads one short contiguous run of a
    single ``(b, d, y)`` line (few cache lines, one page) for all of them.

    ``x`` (B, D, H, W) logits or probabilities; ``lse`` (B, H, W) the log-sum-exp of
    the logits over D (unused for probabilities); ``blk_ptr[t]`` the first kept pixel
    at or after block ``t``. Writes ``loss`` and ``mass`` (the target weight inside
    the bands, in closed form), (B, H, W) float64, zero at invalid pixels.

    ``fold_grad`` (logits only): ``e`` (B, D, H, W) holds ``exp(x - max)`` and ``esum``
    (B, H, W) its sum over D. In the same sweep ``e`` loses ``q(d) * esum / mass``
    over the bands, so that the backward is one multiplication:
    ``grad = e * (g * mass / esum) = g * (mass * softmax - q)``.
    """
    B, D, H, W = x.shape
    rpow = np.exp(-np.arange(D + 1) / b)
    one_m_r = 1.0 - rpow[1]
    nblk = (W + block - 1) // block
    for task in prange(B * H * nblk):
        row = task // nblk
        w0 = (task - row * nblk) * block
        bi = row // H
        y = row - bi * H
        n = min(block, W - w0)
        c0 = blk_ptr[task]
        c1 = blk_ptr[task + 1]
        cap = n + (offsets[c1] - offsets[c0]) - (c1 - c0)
        ew = np.empty(cap, np.int64)
        ek = np.empty(cap, np.int64)
        elo = np.empty(cap, np.int64)
        ehi = np.empty(cap, np.int64)
        eleft = np.empty(cap)
        eright = np.empty(cap)
        ne, dmin, dmax = _block_entries(gt, valid, index, offsets, mu, weight, b, rpow,
                                        radius, bi, y, w0, n, c0, c1, ew, ek, eleft, eright,
                                        elo, ehi)
        acc = np.zeros(n)
        ms = np.zeros(n)
        for j in range(ne):  # band mass: two geometric sums per mode
            k = ek[j]
            ms[ew[j]] += (eleft[j] * (1.0 - rpow[k - elo[j] + 1])
                          + eright[j] * (1.0 - rpow[ehi[j] - k])) / one_m_r
        lse_b = np.empty(n)
        fold = np.zeros(n)
        for i in range(n):
            lse_b[i] = lse[bi, y, w0 + i]
            if fold_grad and ms[i] > 0.0:
                fold[i] = esum[bi, y, w0 + i] / ms[i]
        for d in range(dmin, dmax + 1):
            xr = x[bi, d, y]
            er = e[bi, d, y] if fold_grad else xr
            for j in range(ne):
                if elo[j] <= d <= ehi[j]:
                    k = ek[j]
                    if d <= k:
                        cw = eleft[j] * rpow[k - d]
                    else:
                        cw = eright[j] * rpow[d - k - 1]
                    i = ew[j]
                    if from_logits:
                        acc[i] += cw * (lse_b[i] - xr[w0 + i])
                        if fold_grad:
                            er[w0 + i] -= cw * fold[i]
                    else:
                        acc[i] += cw * -math.log(xr[w0 + i] + PROB_EPS)
        for i in range(n):
            loss[bi, y, w0 + i] = acc[i]
            mass[bi, y, w0 + i] = ms[i]


@njit(parallel=True, fastmath=FASTMATH, cache=True)
def _adl_backward(x, coef, gt, valid, blk_ptr, block, index, offsets, mu, weight, b, radius,
                  from_logits, grad):
    """Subtract the band part of the gradient of ``sum(coef * loss)`` from ``grad``.

    Same blocks and sweep as :func:`_adl_forward`. ``coef`` (B, H, W) float64 is the
    incoming gradient, zero at invalid pixels; ``grad`` (B, D, H, W) holds the dense
    part on entry (``coef * mass * softmax`` for logits, zeros for probabilities)
    and loses ``coef * q(d)`` (logits) or ``coef * q(d) / (p(d) + eps)``
    (probabilities) over each band.
    """
    B, D, H, W = x.shape
    rpow = np.exp(-np.arange(D + 1) / b)
    nblk = (W + block - 1) // block
    for task in prange(B * H * nblk):
        row = task // nblk
        w0 = (task - row * nblk) * block
        bi = row // H
        y = row - bi * H
        n = min(block, W - w0)
        c0 = blk_ptr[task]
        c1 = blk_ptr[task + 1]
        cap = n + (offsets[c1] - offsets[c0]) - (c1 - c0)
        ew = np.empty(cap, np.int64)
        ek = np.empty(cap, np.int64)
        elo = np.empty(cap, np.int64)
        ehi = np.empty(cap, np.int64)
        eleft = np.empty(cap)
        eright = np.empty(cap)
        ne, dmin, dmax = _block_entries(gt, valid, index, offsets, mu, weight, b, rpow,
                                        radius, bi, y, w0, n, c0, c1, ew, ek, eleft, eright,
                                        elo, ehi)
        for e in range(ne):
            g = coef[bi, y, w0 + ew[e]]
            eleft[e] *= g
            eright[e] *= g
        for d in range(dmin, dmax + 1):
            gr = grad[bi, d, y]
            xr = x[bi, d, y]
            for e in range(ne):
                if elo[e] <= d <= ehi[e]:
                    k = ek[e]
                    if d <= k:
                        cw = eleft[e] * rpow[k - d]
                    else:
                        cw = eright[e] * rpow[d - k - 1]
                    w = w0 + ew[e]
                    if from_logits:
                        gr[w] -= cw
                    else:
                        gr[w] -= cw / (xr[w] + PROB_EPS)


@contextlib.contextmanager
def _numba_threads_like_torch():
    import numba

    old = numba.get_num_threads()
    numba.set_num_threads(max(1, min(torch.get_num_threads(), numba.config.NUMBA_NUM_THREADS)))
    try:
        yield
    finally:
        numba.set_num_threads(old)


def _kernel_tables(index, offsets, mu, count, semantics, alpha, B, H, W):
    """The kernels' numpy inputs from a batch's CPU tensors (``index is None``: no modes).

    Returns ``(index, offsets, mu, weight, blk_ptr)``: int64 / float64 arrays, weights
    by :func:`gtcompile.table.mode_weights`, ``blk_ptr[t]`` the first kept pixel at or
    after block ``t`` of ``_BLOCK`` pixels of an image row.
    """
    if index is None or index.shape[0] == 0:
        index = np.zeros(0, np.int64)
        offsets = np.zeros(1, np.int64)
        mu = np.zeros(0, np.float64)
        wt = np.zeros(0, np.float64)
    else:
        index = np.ascontiguousarray(index.detach().numpy(), dtype=np.int64)
        offsets = np.ascontiguousarray(offsets.detach().numpy(), dtype=np.int64)
        mu = mu.detach().numpy().astype(np.float64)
        wt = mode_weights(count.detach().numpy(), offsets, semantics, alpha).astype(np.float64)
    nblk = -(-W // _BLOCK)
    starts = (np.arange(B * H, dtype=np.int64)[:, None] * W
              + np.arange(nblk, dtype=np.int64)[None, :] * _BLOCK).reshape(-1)
    blk_ptr = np.searchsorted(index, np.append(starts, B * H * W)).astype(np.int64)
    return index, offsets, mu, wt, blk_ptr


def _valid_numpy(gt: torch.Tensor, D: int, mask) -> tuple[np.ndarray, np.ndarray]:
    """``(gt as float64, valid)`` for CPU tensors, in numpy (no torch thread pool).
    ``mask`` was checked by :func:`_check_mask`."""
    g = np.ascontiguousarray(gt.detach().numpy(), dtype=np.float64)
    valid = valid_mask(g, D)  # numpy twin of _valid_mask
    if mask is not None:
        valid &= mask.detach().cpu().numpy().astype(bool)
    return g, valid


def _band_forward(xd, gt_n, valid_n, tables, b, radius, from_logits, fold):
    """The CPU forward shared by :class:`_ADLBandCE` (eager) and the custom op
    ``gtcompile::adl_band_ce`` (``torch.compile``).

    ``xd`` (B, D, H, W) contiguous float32/float64, no autograd. Returns
    ``(loss, mass, e, s_n, m)``: per-pixel loss and band mass (B, H, W) float64
    arrays; for logits ``e = exp(x - max)`` (a tensor like ``xd``; the band part of
    the gradient folded in when ``fold``), ``s_n`` its sum over D (float64 array) and
    ``m`` the max (tensor (B, 1, H, W)); for probabilities ``e`` and ``m`` are None.
    """
    B, D, H, W = xd.shape
    index, offsets, mu, weight, blk_ptr = tables
    e = m = None
    if from_logits:
        m = xd.amax(1, keepdim=True)
        e = torch.sub(xd, m)
        e.exp_()
        s = e.sum(1, keepdim=True)
        s_n = s.numpy()[:, 0].astype(np.float64)
        lse = m.numpy()[:, 0].astype(np.float64) + np.log(s_n)
    else:
        lse = s_n = np.zeros((B, H, W), np.float64)
    e_n = e.numpy() if fold else np.zeros((1, 1, 1, 1), xd.numpy().dtype)
    loss = np.empty((B, H, W), np.float64)
    mass = np.empty((B, H, W), np.float64)
    with _numba_threads_like_torch():
        _adl_forward(xd.numpy(), lse, gt_n, valid_n, blk_ptr, _BLOCK, index, offsets, mu,
                     weight, float(b), int(radius), bool(from_logits), bool(fold), loss, mass,
                     e_n, s_n)
    return loss, mass, e, s_n, m


def _band_backward_probs(xd, coef, gt_n, valid_n, tables, b, radius):
    """Gradient of ``sum(coef * loss)`` for probabilities (``from_logits=False``)."""
    index, offsets, mu, weight, blk_ptr = tables
    grad = torch.zeros_like(xd)
    with _numba_threads_like_torch():
        _adl_backward(xd.numpy(), coef, gt_n, valid_n, blk_ptr, _BLOCK, index, offsets, mu,
                      weight, float(b), int(radius), False, grad.numpy())
    return grad


class _ADLBandCE(torch.autograd.Function):
    """Per-pixel band cross-entropy on CPU for float32/float64 ``x`` (eager mode).

    Dense work uses vectorised torch ops, the bands a numba kernel. Logits: the
    forward computes ``e = exp(x - max)`` and ``s = sum_d e`` (so ``lse = max + log s``);
    one band sweep sums the loss and folds the band part of the gradient into ``e``
    (see :func:`_adl_forward`); the backward is ``grad = e * (g * mass / s)``, in
    place in ``e``, so a step allocates one dense buffer. Probabilities: no dense work
    in the forward; the backward fills a zero gradient's bands.

    Under ``torch.compile`` :func:`adl_loss` calls the custom op of
    :mod:`gtcompile.torch._ops` instead (same kernel, same numbers).
    """

    @staticmethod
    def forward(ctx, x, gt, valid, tables, b, radius, from_logits):
        xd = x.detach().contiguous()
        fold = bool(from_logits) and bool(ctx.needs_input_grad[0])
        loss, mass, e, s_n, m = _band_forward(xd, gt, valid, tables, b, radius,
                                              from_logits, fold)
        ctx.save_for_backward(xd)
        ctx.dense = [e if fold else None, s_n, m]
        ctx.arrays = (gt, valid, tables, mass)
        ctx.params = (float(b), int(radius), bool(from_logits))
        return torch.from_numpy(loss).to(x.dtype)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, g):
        (xd,) = ctx.saved_tensors
        gt, valid, tables, mass = ctx.arrays
        b, radius, from_logits = ctx.params
        coef = np.ascontiguousarray(g.detach().cpu().numpy() * valid, dtype=np.float64)
        nones = (None,) * 6
        if not from_logits:
            return (_band_backward_probs(xd, coef, gt, valid, tables, b, radius),) + nones
        e, s_n, m = ctx.dense
        scale = torch.from_numpy((coef * mass / s_n)[:, None]).to(xd.dtype)
        if e is not None:  # the forward already folded the bands into e
            ctx.dense[0] = None
            return (e.mul_(scale),) + nones
        # a second backward (retain_graph=True): e was used up, rebuild it
        grad = torch.sub(xd, m)
        grad.exp_()
        grad.mul_(scale)
        index, offsets, mu, weight, blk_ptr = tables
        with _numba_threads_like_torch():
            _adl_backward(xd.numpy(), coef, gt, valid, blk_ptr, _BLOCK, index, offsets, mu,
                          weight, b, radius, True, grad.numpy())
        return (grad,) + nones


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
        return total / _valid_mask(gt, D, mask).sum().clamp(min=1)
    gt_n, valid_n = _valid_numpy(gt, D, mask)
    tables = _kernel_tables(*_batch_tensors(modes), semantics, alpha, B, H, W)
    per = _ADLBandCE.apply(x, gt_n, valid_n, tables, b, radius, from_logits)
    if reduction == "none":
        return per
    total = per.sum()
    return total if reduction == "sum" else total / max(int(valid_n.sum()), 1)


# --------------------------------------------------------------- torch path
def _per_pixel_torch(x, gt, valid, modes, weight, b, radius, from_logits):
    """Same numbers as the numba kernel with plain torch ops (autograd backward).

    Eager: one entry per valid non-kept pixel (its own ground truth, found with
    ``nonzero``) plus one per stored mode (weight 0 where its pixel is invalid).
    While compiling every shape must follow the inputs' shapes (``nonzero`` is a
    graph break), so every pixel gets an entry, of weight 0 unless it is valid and
    not kept: the same sums, with band work for invalid pixels too (about 2x slower
    than compacting on a KITTI-like map with 30% valid pixels, the same when dense).
    """
    B, D, H, W = x.shape
    dev, ct = x.device, x.dtype
    N = B * H * W
    vflat = valid.reshape(-1)
    zero = torch.zeros((), dtype=ct, device=dev)
    plain = vflat
    if modes is not None:
        kept = torch.zeros(N, dtype=torch.bool, device=dev).index_fill(0, modes.index, True)
        plain = vflat & ~kept
    if torch.compiler.is_compiling():
        pix = torch.arange(N, device=dev)
        mu = torch.where(plain, gt.reshape(-1).to(ct), zero)
        wt = plain.to(ct)
    else:
        pix = torch.nonzero(plain).squeeze(1)
        mu = gt.reshape(-1)[pix].to(ct)
        wt = torch.ones_like(mu)
    if modes is not None:
        mpix = modes.index[modes.mode_pixel]
        keep = vflat[mpix]
        pix = torch.cat([pix, mpix])
        mu = torch.cat([mu, torch.where(keep, modes.mu.to(ct), zero)])
        wt = torch.cat([wt, torch.where(keep, weight.to(ct), zero)])
    mu = mu.clamp(0.0, D - 1.0)
    k = torch.floor(mu).clamp(max=D - 1)
    f = mu - k
    el, er = torch.exp(-f / b), torch.exp(-(1.0 - f) / b)
    one_m_r = -math.expm1(-1.0 / b)
    z = (el * -torch.expm1(-(k + 1.0) / b) + er * -torch.expm1(-(D - 1.0 - k) / b)) / one_m_r
    j = torch.arange(-radius, radius + 2, device=dev, dtype=ct)
    d = k[:, None] + j[None, :]  # (E, 2R+2)
    use = (d >= 0) & (d <= D - 1) & (wt > 0)[:, None]
    q = wt[:, None] * torch.exp(-(d - mu[:, None]).abs() / b) / z[:, None]
    dc = d.clamp(0, D - 1).to(torch.int64)
    bidx, hw = pix // (H * W), pix % (H * W)
    flat = (bidx * (D * H * W) + hw)[:, None] + dc * (H * W)
    if from_logits:
        vals = F.log_softmax(x, dim=1).reshape(-1)[flat]
    else:
        vals = torch.log(x.reshape(-1)[flat] + PROB_EPS)
    per = -torch.where(use, q * vals, zero).sum(1)
    out = torch.zeros(N, dtype=ct, device=dev).index_add(0, pix, per)
    return out.reshape(B, H, W)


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
    _check_gt(gt, B, H, W)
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
    valid = _valid_mask(gt, D, mask)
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
    _check_gt(gt, B, H, W)
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    from gtcompile.torch.estimators import soft_argmax

    gt = gt.to(x.device)
    valid = _valid_mask(gt, D, mask)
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
    valid = _valid_mask(gt, max_disp, mask)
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


# the custom ops wrap the kernels above, so they are registered once those exist
from gtcompile.torch import _ops  # noqa: E402
