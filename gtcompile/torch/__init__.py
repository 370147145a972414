"""The training side of gtcompile (needs the ``torch`` extra: ``pip install gtcompile[torch]``).

* :func:`collate_modes` / :class:`ModeBatch`: the mode tables of a batch as flat tensors.
* :func:`adl_loss` / :class:`ADLLoss`: the adaptive multi-modal cross-entropy, with
  :func:`target_distribution` (the dense reference target), :func:`multi_head_loss`
  (one loss per head: volume heads ADL, disparity heads :func:`smooth_l1_disparity`)
  and the baselines :func:`unimodal_laplacian_ce` and :func:`smooth_l1_soft_argmax`.
  On CPU ``adl_loss`` compiles with ``torch.compile(fullgraph=True)`` (a custom op,
  :mod:`gtcompile.torch._ops`).
* Estimators :func:`soft_argmax`, :func:`sme`, :func:`dme`; metrics :func:`epe`,
  :func:`outlier_rate`, :func:`d1`, :func:`count_modes`, :func:`mode_statistics`.
* :class:`StereoModesDataset` / :func:`collate_stereo` (``gtcompile.torch.data``): images,
  ground truth and the crop's cached table for a DataLoader.

``import gtcompile`` never imports this package (nor torch).
"""
try:
    import torch  # noqa: F401
except ImportError as exc:  # pragma: no cover - depends on the environment
    raise ImportError("gtcompile.torch needs PyTorch: pip install 'gtcompile[torch]'") from exc

from gtcompile.torch.batch import ModeBatch, collate_modes, mode_weights_torch
from gtcompile.torch.estimators import dme, sme, soft_argmax
from gtcompile.torch.loss import (
    ADLLoss,
    adl_loss,
    band_radius,
    multi_head_loss,
    smooth_l1_disparity,
    smooth_l1_soft_argmax,
    target_distribution,
    unimodal_laplacian_ce,
)
from gtcompile.torch.metrics import count_modes, d1, epe, mode_statistics, outlier_rate


def __getattr__(name):
    # the DataLoader side pulls in the store, the dataset layouts and Pillow: load on use
    if name in ("StereoModesDataset", "collate_stereo"):
        from gtcompile.torch import data

        return getattr(data, name)
    raise AttributeError(f"module 'gtcompile.torch' has no attribute {name!r}")

__all__ = [
    "ModeBatch", "collate_modes", "mode_weights_torch",
    "adl_loss", "ADLLoss", "target_distribution", "multi_head_loss",
    "unimodal_laplacian_ce", "smooth_l1_soft_argmax", "smooth_l1_disparity", "band_radius",
    "soft_argmax", "sme", "dme",
    "epe", "outlier_rate", "d1", "count_modes", "mode_statistics",
    "StereoModesDataset", "collate_stereo",
]
