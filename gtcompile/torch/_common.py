"""What the loss API and its two implementations share: the band's constants, the
argument checks and the reduction (:mod:`gtcompile.torch.loss` is the API;
``_cpu`` the numba kernels, ``_band`` the torch band path)."""
from __future__ import annotations

import math

import torch

from gtcompile.targets import check_b as _check_b  # noqa: F401  (the one check of b)
from gtcompile.torch.batch import ModeBatch

#: Band half-width in units of ``b``: the weight a band leaves out is < exp(-BAND_NATS).
BAND_NATS = 30.0
#: Added to probabilities before the log when ``from_logits=False`` (the authors' code).
PROB_EPS = 1e-30
_REDUCTIONS = ("none", "mean", "sum")


def band_radius(b: float) -> int:
    """Band radius ``R = ceil(BAND_NATS * b)`` in disparity candidates for scale ``b``."""
    return int(math.ceil(BAND_NATS * float(b)))


# ----------------------------------------------------------------- validation
def _shape(t) -> tuple:
    return tuple(t.shape)


def _check_gt(gt, B, H, W, who: str = "gt", D: int | None = None) -> None:
    """``gt`` a (B, H, W) tensor (integer disparities are disparities too). ``D``: the
    volume's second size, for the hint that a volume given channels-last,
    (B, H, W, D), reads as (B, D, H, W) with its H as D (the mismatch is then
    reported on ``gt``)."""
    if not isinstance(gt, torch.Tensor):
        raise TypeError(f"{who} must be a torch.Tensor, got {type(gt).__name__}")
    if gt.ndim != 3 or _shape(gt) != (B, H, W):
        hint = ""
        if D is not None and _shape(gt) == (B, D, H):
            hint = (f"; the volume looks channels-last, (B, H, W, D) = {(B, D, H, W)}: "
                    f"give it as (B, D, H, W), e.g. x.permute(0, 3, 1, 2)")
        raise ValueError(f"expected {who} of shape (B, H, W) = {(B, H, W)}, got "
                         f"{_shape(gt)}{hint}")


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
    if mask.dtype.is_floating_point or mask.dtype.is_complex:
        # an integer mask means mask != 0; a float one of weights (0.3) would count
        # as True where the caller may have meant a weight or a threshold
        raise ValueError(f"mask must be a bool (or integer: != 0) tensor, got {mask.dtype}; "
                         f"e.g. mask > 0.5")


def _reduce(per_pixel: torch.Tensor, valid: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "none":
        return per_pixel
    total = per_pixel.sum()
    if reduction == "sum":
        return total
    n = valid.sum().clamp(min=1).to(per_pixel.dtype)
    return total / n
