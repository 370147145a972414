"""Coarse-volume recipe (GwcNet, ACVNet, IGEV's geometry volume): a 1/4-resolution
cost volume upsampled to full resolution before the ADL loss.

GwcNet and ACVNet build their volume at 1/4 resolution over D/4 disparities and, in
training, upsample each output cost trilinearly to ``(B, D, H, W)`` before the loss;
IGEV's geometry encoding volume is the same kind of 1/4-resolution volume. ADL goes
exactly there: the mode tables are built from the full-resolution ground truth, so
the loss wants logits over the full-resolution candidates ``d = 0..D-1``.
Upsampling ``(d, y, x)`` together turns the coarse volume into such logits (the
disparity axis is stretched by 4 as well, so candidate ``d`` means ``d`` pixels of
the full image). Downsampling the ground truth instead would need tables of the
downsampled maps, i.e. a store built from them.

A tiny GwcNet (group-wise correlation, 3-D aggregation) on the bundled sample, CPU;
``--compile aot_eager`` (or ``inductor``) runs the step under
``torch.compile(fullgraph=True)``::

    python examples/coarse_volume.py --steps 20
"""
from __future__ import annotations

import torch.nn as nn

from _common import (MAX_DISP, Features, conv3d, groupwise_correlation, maybe_compile,
                     parse_args, sample_store, sceneflow_loader, train, upsample_volume)
from gtcompile.torch import ADLLoss


class TinyGwcNet(nn.Module):
    """Features -> group-wise correlation over D/4 shifts -> 3-D aggregation ->
    coarse cost (B, D/4, H/4, W/4). The network's output stays coarse (what it uses
    at inference, e.g. for a soft-argmax at 1/4 resolution); the training step
    upsamples it for the loss."""

    def __init__(self, max_disp=MAX_DISP, c=16, groups=4):
        super().__init__()
        self.max_disp, self.groups = max_disp, groups
        self.features = Features(c)
        self.aggregate = nn.Sequential(conv3d(groups, 8), conv3d(8, 8),
                                       nn.Conv3d(8, 1, 3, 1, 1))

    def forward(self, left, right):
        fl, fr = self.features(left), self.features(right)
        vol = groupwise_correlation(fl, fr, self.max_disp // 4, self.groups)
        return self.aggregate(vol)[:, 0]  # (B, D/4, H/4, W/4)


def main(argv=None) -> int:
    args = parse_args(__doc__, argv=argv)
    crit = ADLLoss(alpha=0.8, b=0.8)

    def step(net, left, right, gt, modes):
        coarse = net(left, right)                                    # (B, D/4, h, w)
        logits = upsample_volume(coarse, MAX_DISP, left.shape[-2:])  # (B, D, H, W)
        return crit(logits, gt, modes)

    step = maybe_compile(step, args)
    with sample_store(args) as (root, store):
        loader = sceneflow_loader(root, store, args)
        net = TinyGwcNet()
        train(net, loader, args.steps,
              lambda net, b: step(net, b["left"], b["right"], b["gt"], b["modes"]),
              name="ADL loss")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
