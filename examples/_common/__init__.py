"""Helpers shared by the example scripts of ``examples/`` (not part of the library).

Each example is run from the repository root as ``python examples/NAME.py --steps N``
(Python puts ``examples/`` on ``sys.path``, so ``import _common`` finds this folder).
What lives here is the plumbing every recipe repeats: the command line, the bundled
sample and its store in a temporary folder, a DataLoader, small network blocks and
the training loop. What differs between network families -- the network and how
its outputs meet the loss -- stays in the example itself.
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
import tempfile
import time
from typing import Callable, Iterator

import torch
import torch.nn as nn
import torch.nn.functional as F

MAX_DISP = 48  # disparity candidates d = 0..47 at full resolution (the sample's crops)


# ------------------------------------------------------------------ command line
def parse_args(doc: str, *, crop=(48, 96), argv=None, extra: Callable | None = None):
    """``--steps`` (required by the recipes' contract), ``--batch-size``, ``--crop``,
    ``--seed``, ``--threads`` and ``--workdir``; ``extra(parser)`` adds more."""
    ap = argparse.ArgumentParser(description=doc.strip().splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="training steps (default 10)")
    ap.add_argument("--batch-size", type=int, default=2)
    ap.add_argument("--crop", type=int, nargs=2, default=crop, metavar=("H", "W"),
                    help=f"training crop, multiples of 8 (default {crop[0]} {crop[1]})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1,
                    help="torch threads (default 1: the networks are tiny)")
    ap.add_argument("--workdir", default=None,
                    help="where the sample and the store go (default: a temporary folder, "
                         "removed at the end)")
    ap.add_argument("--compile", default="off",
                    choices=("off", "eager", "aot_eager", "inductor"),
                    help="torch.compile(step, fullgraph=True) with this backend (default "
                         "off; inductor needs a C++ compiler and compiles for a while)")
    if extra is not None:
        extra(ap)
    args = ap.parse_args(argv)
    if args.steps < 1:
        ap.error(f"--steps must be >= 1, got {args.steps}")
    if args.batch_size < 1:
        ap.error(f"--batch-size must be >= 1, got {args.batch_size}")
    if any(v < 8 or v % 8 for v in args.crop):
        ap.error(f"--crop sizes must be positive multiples of 8, got {args.crop}")
    torch.manual_seed(args.seed)
    torch.set_num_threads(max(1, args.threads))
    return args


# ------------------------------------------------------------- sample and store
@contextlib.contextmanager
def sample_store(args, *, views=("left", "right"), window=(1, 9), eps=3.0,
                 store_name="sceneflow_1x9.zarr") -> Iterator[tuple[str, str]]:
    """Write the bundled sample (``gtcompile sample``) and build a store of its
    SceneFlow part; yields ``(dataset root, store path)``, both in a temporary folder
    (or ``--workdir``) that is removed on exit."""
    from gtcompile.build import build
    from gtcompile.sample import write_sample

    with tempfile.TemporaryDirectory() as tmp:
        work = args.workdir or tmp
        t0 = time.perf_counter()
        write_sample(os.path.join(work, "sample"), seed=args.seed)
        root = os.path.join(work, "sample", "sceneflow")
        store = os.path.join(work, store_name)
        s = build(root, store, dataset="sceneflow", views=views, window=window, eps=eps,
                  workers=1)
        print(f"built {store}: {s.clustered} maps, {s.multimodal_share:.1%} multi-modal "
              f"pixels ({time.perf_counter() - t0:.1f} s)")
        yield root, store


def sceneflow_loader(root, store, args, *, hflip=0.5, workers=0):
    """Random crops of the sample's training pairs with their tables from ``store``."""
    from gtcompile.torch.data import StereoModesDataset, collate_stereo

    ds = StereoModesDataset(root, store, "sceneflow", split="train", crop=tuple(args.crop),
                            hflip=hflip, window=(1, 9), eps=3.0)
    return torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True,
                                       drop_last=True, num_workers=workers,
                                       collate_fn=collate_stereo)


def batches(loader, steps: int):
    """``steps`` batches, cycling over the loader's epochs."""
    n = 0
    while True:
        for batch in loader:
            yield batch
            n += 1
            if n == steps:
                return


# ------------------------------------------------------------- network blocks
def conv2d(cin, cout, stride=1):
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


def conv3d(cin, cout, stride=1):
    return nn.Sequential(nn.Conv3d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm3d(cout),
                         nn.ReLU(inplace=True))


class Features(nn.Module):
    """A 1/4-resolution feature extractor (two stride-2 convolutions)."""

    def __init__(self, channels: int = 8):
        super().__init__()
        self.net = nn.Sequential(conv2d(3, channels, 2), conv2d(channels, channels, 2),
                                 nn.Conv2d(channels, channels, 3, 1, 1))

    def forward(self, img):
        return self.net(img)


def concat_volume(fl, fr, num_disp: int):
    """PSMNet's concatenation volume (B, 2C, num_disp, h, w): left pixel x next to
    right pixel x - d."""
    B, C, h, w = fl.shape
    vol = fl.new_zeros(B, 2 * C, num_disp, h, w)
    for d in range(num_disp):
        vol[:, :C, d, :, d:] = fl[:, :, :, d:]
        vol[:, C:, d, :, d:] = fr[:, :, :, :w - d]
    return vol


def groupwise_correlation(fl, fr, num_disp: int, groups: int):
    """GwcNet's group-wise correlation volume (B, groups, num_disp, h, w)."""
    B, C, h, w = fl.shape
    vol = fl.new_zeros(B, groups, num_disp, h, w)
    for d in range(num_disp):
        prod = (fl[:, :, :, d:] * fr[:, :, :, :w - d]).view(B, groups, C // groups, h, w - d)
        vol[:, :, d, :, d:] = prod.mean(2)
    return vol


def upsample_volume(cost, num_disp: int, size) -> torch.Tensor:
    """A coarse cost (B, 1, D/4, h, w) or (B, D/4, h, w) as full-resolution logits
    (B, num_disp, H, W), trilinear in (d, y, x) as GwcNet, ACVNet and PSMNet do: the
    candidates ``d = 0..num_disp-1`` are then disparities in full-resolution pixels,
    which is what the ground truth and its mode tables are."""
    if cost.dim() == 4:
        cost = cost.unsqueeze(1)
    up = F.interpolate(cost, size=(num_disp, *size), mode="trilinear", align_corners=False)
    return up[:, 0]


# ----------------------------------------------------------------- training loop
def maybe_compile(step: Callable, args) -> Callable:
    """``step`` itself, or ``torch.compile(step, fullgraph=True)`` for ``--compile``.

    Compile a function of tensors (and the ``ModeBatch``), not of the batch dict:
    the dict's sample keys are strings that change every batch, and dynamo would
    recompile for each."""
    if args.compile == "off":
        return step
    print(f"torch.compile(step, fullgraph=True, backend={args.compile!r})")
    return torch.compile(step, fullgraph=True, backend=args.compile)


def train(net: nn.Module, loader, steps: int, loss_of_batch: Callable, *, lr=2e-3,
          name: str = "loss") -> float:
    """Adam over ``steps`` batches; ``loss_of_batch(net, batch) -> scalar loss``.
    Prints the loss of every step and returns the last one."""
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    print(f"training {sum(p.numel() for p in net.parameters())} parameters for {steps} "
          f"steps")
    net.train()
    t0 = time.perf_counter()
    last = math.nan
    for step, batch in enumerate(batches(loader, steps), start=1):
        loss = loss_of_batch(net, batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        last = loss.item()
        if not math.isfinite(last):
            raise SystemExit(f"step {step}: the loss is {last}")
        print(f"step {step}/{steps}  {name} {last:.4f}")
    print(f"trained in {time.perf_counter() - t0:.1f} s; final {name} {last:.4f}")
    return last
