"""The torch definitions of the target and of the valid mask.

* :func:`laplacian_torch`: the target's Laplacians, ``softmax_d(-|d - mu| / b)``;
  :func:`target_distribution` weights and sums them into the mixture (the weights
  are :func:`gtcompile.torch.batch.mode_weights_torch`). Numpy twin:
  :func:`gtcompile.targets.mixture_np`.
* :func:`valid_mask_torch`: ``isfinite(gt) & (0 < gt < D) & mask``, the pixels a
  loss counts. Numpy twin: :func:`gtcompile.cluster.valid_mask`.

Every implementation of the loss (the numba kernels of ``_cpu``, the torch band path
of ``_band``, the custom op of ``_ops``) takes its valid pixels from
:func:`valid_mask_torch` and is tested against :func:`target_distribution`.
"""
from __future__ import annotations

import torch

from gtcompile.targets import check_num_disp
from gtcompile.torch._common import _check_b, _check_mask, _check_modes, _shape
from gtcompile.torch.batch import ModeBatch

__all__ = ["target_distribution", "laplacian_torch", "valid_mask_torch"]


def valid_mask_torch(gt: torch.Tensor, D: int | None, mask) -> torch.Tensor:
    """``isfinite(gt) & (0 < gt < D) & mask`` (``D=None``: no upper bound; ``mask``
    None or a tensor like ``gt``, checked here), a bool tensor on ``gt``'s device.

    ``gt < D`` compares exact values: a float16 or bfloat16 ``gt`` is compared as
    float32 (torch would round ``D`` to ``gt``'s dtype: a bfloat16 256 is not below
    257 there), so every path decides validity as the float64 kernels do."""
    _check_mask(mask, gt)
    valid = torch.isfinite(gt) & (gt > 0)
    if D is not None:
        g = gt.float() if gt.dtype in (torch.float16, torch.bfloat16) else gt
        valid = valid & (g < D)
    if mask is not None:
        valid = valid & mask.to(device=gt.device, dtype=torch.bool)
    return valid


def laplacian_torch(mu: torch.Tensor, d: torch.Tensor, b: float) -> torch.Tensor:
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
    valid = valid_mask_torch(g, D, mask).reshape(-1)
    d = torch.arange(D, dtype=torch.float64, device=gt.device)

    out = torch.zeros(B * H * W, D, dtype=torch.float64, device=gt.device)
    plain = valid.clone()
    if modes is not None and modes.num_kept:
        plain[modes.index] = False
    out[plain] = laplacian_torch(g.reshape(-1)[plain], d, b)
    if modes is not None and modes.num_mode_entries:
        pix = modes.index[modes.mode_pixel]
        keep = valid[pix]
        w = modes.weights(alpha).to(torch.float64)[keep]
        mu = modes.mu[keep].to(torch.float64)
        out.index_add_(0, pix[keep], w[:, None] * laplacian_torch(mu, d, b))
    return out.reshape(B, H, W, D).permute(0, 3, 1, 2).contiguous().to(dtype)
