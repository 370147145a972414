"""The numba band cross-entropy as ``torch.library`` custom ops, for ``torch.compile``.

Dynamo cannot trace numpy or numba code, so under ``torch.compile`` :func:`adl_loss`
(CPU, ``implementation="numba"`` or ``"auto"``) calls :func:`adl_band_ce` instead of
the eager ``autograd.Function``. The op runs the same kernels (``_band_forward``,
``_band_backward_probs`` of ``gtcompile.torch._cpu``) on real tensors; its
fake-tensor implementation gives the output shapes from ``x``'s alone, and its
backward is registered with ``register_autograd``:

* logits: the forward returns ``e = exp(x - max)`` with the band part of the
  gradient already folded in (when ``fold``), the band mass and ``s = sum_d e``; the
  backward is ``e * (g * mass / s)``, plain torch ops that the compiler traces.
  Unlike eager it is not done in place in ``e`` (a compiled graph may not mutate a
  saved output), so a compiled step holds one more dense buffer in the backward.
* probabilities: the backward is a second custom op, :func:`adl_band_ce_backward_probs`.

Neither op is differentiable twice (as in eager, ``once_differentiable``).
"""
from __future__ import annotations

from typing import Optional

import numpy as np
import torch
from torch import Tensor

from gtcompile.torch._cpu import (
    _band_backward_probs,
    _band_forward,
    _kernel_tables,
    _valid_numpy,
)

__all__ = ["adl_band_ce", "adl_band_ce_backward_probs"]


def _prepare(x, gt, mask, index, offsets, mu, count, semantics, alpha):
    xd = x.detach().contiguous()
    B, D, H, W = xd.shape
    gt_n, valid_n = _valid_numpy(gt.detach(), D, mask)
    tables = _kernel_tables(index, offsets, mu, count, semantics, alpha, B, H, W)
    return xd, gt_n, valid_n, tables


@torch.library.custom_op("gtcompile::adl_band_ce", mutates_args=(), device_types="cpu")
def adl_band_ce(x: Tensor, gt: Tensor, mask: Optional[Tensor], index: Tensor, offsets: Tensor,
                mu: Tensor, count: Tensor, semantics: str, alpha: float, b: float, radius: int,
                from_logits: bool, fold: bool) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per-pixel ADL band cross-entropy of ``x`` (B, D, H, W) float32/float64 on CPU.

    ``gt`` (B, H, W), ``mask`` (B, H, W) or None, and the batch's ``index``,
    ``offsets``, ``mu``, ``count`` (empty for no modes) as in :class:`ModeBatch`.

    Returns ``(loss, mass, e, s)``: the per-pixel loss (B, H, W) in ``x``'s dtype
    (zero at invalid pixels), the band mass (B, H, W) float64, for logits ``e``
    (B, D, H, W) ``exp(x - max)`` with the band gradient folded in if ``fold`` (else
    an empty tensor) and ``s = sum_d exp(x - max)`` (B, H, W) float64 (zeros for
    probabilities). Only ``loss`` is meant for the user; the rest feed the backward.
    """
    xd, gt_n, valid_n, tables = _prepare(x, gt, mask, index, offsets, mu, count, semantics,
                                         alpha)
    loss, mass, e, s_n, _ = _band_forward(xd, gt_n, valid_n, tables, b, radius, from_logits,
                                          fold and from_logits)
    if e is None:
        e = xd.new_empty((0,))
    return (torch.from_numpy(loss).to(xd.dtype), torch.from_numpy(mass), e,
            torch.from_numpy(np.ascontiguousarray(s_n, dtype=np.float64)))


@adl_band_ce.register_fake
def _adl_band_ce_fake(x, gt, mask, index, offsets, mu, count, semantics, alpha, b, radius,
                      from_logits, fold):
    torch._check(x.dim() == 4, lambda: f"expected x of shape (B, D, H, W), got {x.shape}")
    B, D, H, W = x.shape
    e = x.new_empty((B, D, H, W)) if from_logits else x.new_empty((0,))
    return (x.new_empty((B, H, W)), x.new_empty((B, H, W), dtype=torch.float64), e,
            x.new_empty((B, H, W), dtype=torch.float64))


@torch.library.custom_op("gtcompile::adl_band_ce_backward_probs", mutates_args=(),
                         device_types="cpu")
def adl_band_ce_backward_probs(x: Tensor, g: Tensor, gt: Tensor, mask: Optional[Tensor],
                               index: Tensor, offsets: Tensor, mu: Tensor, count: Tensor,
                               semantics: str, alpha: float, b: float,
                               radius: int) -> Tensor:
    """Gradient of ``sum(g * loss)`` w.r.t. probabilities ``x`` (``from_logits=False``)."""
    xd, gt_n, valid_n, tables = _prepare(x, gt, mask, index, offsets, mu, count, semantics,
                                         alpha)
    coef = np.ascontiguousarray(g.detach().numpy() * valid_n, dtype=np.float64)
    return _band_backward_probs(xd, coef, gt_n, valid_n, tables, b, radius)


@adl_band_ce_backward_probs.register_fake
def _adl_band_ce_backward_probs_fake(x, g, gt, mask, index, offsets, mu, count, semantics,
                                     alpha, b, radius):
    return torch.empty_like(x, memory_format=torch.contiguous_format)


def _setup_context(ctx, inputs, output):
    x, gt, mask, index, offsets, mu, count, semantics, alpha, b, radius, from_logits, fold = inputs
    _, mass, e, s = output
    ctx.from_logits = from_logits
    ctx.fold = fold
    ctx.params = (semantics, alpha, b, radius)
    if from_logits:
        ctx.save_for_backward(e, mass, s)
    else:
        ctx.save_for_backward(x, gt, mask, index, offsets, mu, count)


def _backward(ctx, g, g_mass, g_e, g_s):
    nones = (None,) * 12
    semantics, alpha, b, radius = ctx.params
    if ctx.from_logits:
        if not ctx.fold:
            raise RuntimeError("gtcompile::adl_band_ce ran with fold=False (no gradient was "
                               "expected) but a backward was requested")
        e, mass, s = ctx.saved_tensors
        # the same float64 rounding as the eager backward: (g * mass) / s, then x's dtype
        scale = (g.to(torch.float64) * mass / s).to(e.dtype).unsqueeze(1)
        return (e * scale,) + nones
    x, gt, mask, index, offsets, mu, count = ctx.saved_tensors
    grad = adl_band_ce_backward_probs(x, g, gt, mask, index, offsets, mu, count, semantics,
                                      alpha, b, radius)
    return (grad,) + nones


adl_band_ce.register_autograd(_backward, setup_context=_setup_context)
