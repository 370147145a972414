"""Mixed-head recipe (IGEV, PCWNet): a cost-volume head with ADL plus iterative and
refinement disparity heads with smooth L1, in one ``multi_head_loss`` call.

IGEV-Stereo regresses an initial disparity from its geometry encoding volume and
refines it with ConvGRU iterations; PCWNet adds a refinement network after its
volume. Only the volume head carries a distribution over disparities, so only it
gets ADL (upsampled to full resolution, as in ``coarse_volume.py``); the iterations
and the refinement output disparity maps, ``(B, 1, H, W)`` or ``(B, H, W)``, and keep
their regression loss. ``multi_head_loss`` takes one loss function per head::

    multi_head_loss([volume, *iterations, refined], gt, modes, weights,
                    loss_fn=[adl_loss] + [smooth_l1_disparity] * (n + 1))

``adl_loss`` refuses a ``(B, 1, H, W)`` input (a disparity map, not a volume) with a
message pointing here. Weights follow IGEV: ``gamma ** (n - i)`` for iteration ``i``.

A tiny IGEV-like network on the bundled sample, CPU; ``--compile aot_eager`` runs
the step under ``torch.compile(fullgraph=True)``::

    python examples/mixed_heads.py --steps 20
"""
from __future__ import annotations

import functools

import torch
import torch.nn as nn
import torch.nn.functional as F

from _common import (MAX_DISP, Features, conv2d, conv3d, groupwise_correlation,
                     maybe_compile, parse_args, sample_store, sceneflow_loader, train,
                     upsample_volume)
from gtcompile.torch import adl_loss, multi_head_loss, smooth_l1_disparity


class TinyIGEV(nn.Module):
    """Returns ``(volume, iterations, refined)``: the 1/4-resolution volume's logits
    (B, D/4, h, w), ``iters`` disparity maps (B, 1, H, W) and a refined map (B, H, W),
    all disparities in full-resolution pixels."""

    def __init__(self, max_disp=MAX_DISP, c=16, groups=4, iters=3):
        super().__init__()
        self.max_disp, self.groups, self.iters = max_disp, groups, iters
        self.features = Features(c)
        self.volume = nn.Sequential(conv3d(groups, 8), nn.Conv3d(8, 1, 3, 1, 1))
        self.update = nn.Sequential(conv2d(c + 1, c), nn.Conv2d(c, 1, 3, 1, 1))
        self.refine = nn.Sequential(conv2d(3 + 1, 8), nn.Conv2d(8, 1, 3, 1, 1))

    def forward(self, left, right):
        H, W = left.shape[-2:]
        fl, fr = self.features(left), self.features(right)
        cost = self.volume(groupwise_correlation(fl, fr, self.max_disp // 4, self.groups))
        cost = cost[:, 0]                                      # (B, D/4, h, w)
        d4 = torch.arange(cost.shape[1], dtype=cost.dtype, device=cost.device)
        disp = (cost.softmax(1) * d4[:, None, None]).sum(1, keepdim=True)  # 1/4 px
        iterations = []
        for _ in range(self.iters):  # stands in for IGEV's ConvGRU updates
            disp = disp + self.update(torch.cat([fl, disp / self.max_disp], 1))
            iterations.append(4 * F.interpolate(disp, size=(H, W), mode="bilinear",
                                                align_corners=False))  # (B, 1, H, W)
        last = iterations[-1]
        refined = last + self.refine(torch.cat([left, last / self.max_disp], 1))
        return cost, iterations, refined[:, 0]                 # refined: (B, H, W)


def main(argv=None) -> int:
    args = parse_args(__doc__, argv=argv)
    gamma = 0.9
    # the disparity heads use the volume head's valid pixels (0 < gt < D)
    disp_loss = functools.partial(smooth_l1_disparity, max_disp=MAX_DISP)

    def step(net, left, right, gt, modes):
        cost, iterations, refined = net(left, right)
        volume = upsample_volume(cost, MAX_DISP, left.shape[-2:])    # (B, D, H, W)
        n = len(iterations)
        heads = [volume, *iterations, refined]
        weights = [1.0] + [gamma ** (n - 1 - i) for i in range(n)] + [1.0]
        return multi_head_loss(heads, gt, modes, weights,
                               loss_fn=[adl_loss] + [disp_loss] * (n + 1))

    step = maybe_compile(step, args)
    with sample_store(args) as (root, store):
        loader = sceneflow_loader(root, store, args)
        net = TinyIGEV()
        train(net, loader, args.steps,
              lambda net, b: step(net, b["left"], b["right"], b["gt"], b["modes"]),
              name="ADL + smooth L1 loss")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
