"""The CPU implementation of the ADL loss: numba kernels over the bands, the eager
``autograd.Function`` around them, and the forward/backward that the custom ops of
:mod:`gtcompile.torch._ops` share with it (see :mod:`gtcompile.torch.loss`, "Fast
path")."""
from __future__ import annotations

import contextlib
import math

import numpy as np
import torch
from numba import njit, prange

from gtcompile.jit import FASTMATH
from gtcompile.table import mode_weights
from gtcompile.torch._common import PROB_EPS
from gtcompile.torch.targets import valid_mask_torch

#: Pixels of an image row the CPU kernel sweeps together (d outermost within a block).
_BLOCK = 32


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


@njit(fastmath=FASTMATH, cache=True, inline="always")
def _block_task(task, nblk, block, gt, valid, blk_ptr, index, offsets, mu, weight, b, rpow,
                radius):
    """The set-up the forward and the backward share for one task: block ``task`` of
    ``nblk`` blocks of ``block`` pixels per image row, and its modes.

    Returns ``(bi, y, w0, n, ne, dmin, dmax, ew, ek, eleft, eright, elo, ehi)``: the
    block is pixels ``w0..w0+n-1`` of row ``y`` of sample ``bi``; the rest is what
    :func:`_block_entries` lists (``ne`` entries in arrays sized for the block's kept
    and plain pixels).
    """
    H, W = valid.shape[1], valid.shape[2]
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
    ne, dmin, dmax = _block_entries(gt, valid, index, offsets, mu, weight, b, rpow, radius,
                                    bi, y, w0, n, c0, c1, ew, ek, eleft, eright, elo, ehi)
    return bi, y, w0, n, ne, dmin, dmax, ew, ek, eleft, eright, elo, ehi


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
        bi, y, w0, n, ne, dmin, dmax, ew, ek, eleft, eright, elo, ehi = _block_task(
            task, nblk, block, gt, valid, blk_ptr, index, offsets, mu, weight, b, rpow,
            radius)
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
        bi, y, w0, n, ne, dmin, dmax, ew, ek, eleft, eright, elo, ehi = _block_task(
            task, nblk, block, gt, valid, blk_ptr, index, offsets, mu, weight, b, rpow,
            radius)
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
    """``(gt as float64, valid)`` of CPU tensors as the kernels' numpy arrays, the
    valid pixels by :func:`gtcompile.torch.targets.valid_mask_torch` of the float64
    ``gt`` (as the kernels see it, whatever ``gt``'s dtype)."""
    # (float64 in torch first: numpy has no bfloat16; exact for every float dtype)
    g = np.ascontiguousarray(gt.detach().to(torch.float64).numpy())
    valid = np.ascontiguousarray(valid_mask_torch(torch.from_numpy(g), D, mask).numpy())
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
