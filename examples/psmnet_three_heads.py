"""PSMNet-style recipe: three full-resolution cost-volume heads, each trained with ADL.

PSMNet's stacked hourglass emits three cost volumes; each is upsampled to full
resolution ``(B, D, H, W)`` and gets the loss, weighted 0.5 / 0.7 / 1.0. With ADL
the only change to PSMNet's training step is the loss: the three volumes' logits
and the batch's mode tables go to ``multi_head_loss``, which calls ``adl_loss`` per
head (``F.smooth_l1_loss`` on a soft-argmax in the original). Inference would take
``dme(volume.softmax(1))`` of the last head.

A tiny network (a 1/4-resolution concatenation volume, three 3-D stages) on the
bundled sample, CPU::

    python examples/psmnet_three_heads.py --steps 20
"""
from __future__ import annotations

import torch.nn as nn

from _common import (MAX_DISP, Features, concat_volume, conv3d, maybe_compile, parse_args,
                     sample_store, sceneflow_loader, train, upsample_volume)
from gtcompile.torch import dme, epe, multi_head_loss


class TinyPSMNet(nn.Module):
    """Features -> concatenation volume over D/4 shifts -> three stacked 3-D stages,
    each with its own classifier; returns three logit volumes (B, D, H, W)."""

    def __init__(self, max_disp=MAX_DISP, c=8):
        super().__init__()
        self.max_disp = max_disp
        self.features = Features(c)
        self.stem = conv3d(2 * c, c)
        self.stages = nn.ModuleList(conv3d(c, c) for _ in range(3))
        self.classifiers = nn.ModuleList(nn.Conv3d(c, 1, 3, 1, 1) for _ in range(3))

    def forward(self, left, right):
        fl, fr = self.features(left), self.features(right)
        x = self.stem(concat_volume(fl, fr, self.max_disp // 4))
        outs = []
        for stage, cls in zip(self.stages, self.classifiers):
            x = x + stage(x)  # stacked refinement of one volume
            outs.append(upsample_volume(cls(x), self.max_disp, left.shape[-2:]))
        return outs  # coarsest first, each (B, D, H, W)


def main(argv=None) -> int:
    args = parse_args(__doc__, argv=argv)
    with sample_store(args) as (root, store):
        loader = sceneflow_loader(root, store, args)
        net = TinyPSMNet()

        def step(net, left, right, gt, modes):
            outs = net(left, right)
            # one ADL per head, valid pixels 0 < gt < D; weights as in PSMNet
            return multi_head_loss(outs, gt, modes, weights=(0.5, 0.7, 1.0), alpha=0.8,
                                   b=0.8)

        step = maybe_compile(step, args)
        train(net, loader, args.steps,
              lambda net, b: step(net, b["left"], b["right"], b["gt"], b["modes"]),
              name="ADL loss (3 heads)")
        batch = next(iter(loader))
        net.eval()
        pred = dme(net(batch["left"], batch["right"])[-1].softmax(1))
        print(f"last head on a training batch: DME EPE "
              f"{epe(pred, batch['gt'], max_disp=MAX_DISP).item():.2f} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
