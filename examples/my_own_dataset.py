""""My own Dataset" recipe: keep your Dataset class, its crops and its flips; add the
crop's mode table with ``store.read(key, crop=..., disparity=...)`` and batch the
tables with ``collate_modes``.

Most stereo codebases have their own dataset class (file lists, their own random
crop and augmentation). Nothing of it has to change to train with ADL. The store is
keyed by the ground truth's path relative to the dataset root (``docs/datasets.md``),
and ``store.read(key, crop=(y0, y1, x0, x1), disparity=gt)`` returns the table of
exactly the crop you cut from ``gt`` (reading only the rows the crop needs; the
whole map ``gt`` fills in each kept pixel's first mode, which the store does not
repeat). Two rules:

* crop the table with the same box as the images and the ground truth;
* a horizontal flip of a stereo pair swaps the views: the presented pair is
  ``(flip(right), flip(left))``, its ground truth the *right* view's disparity
  flipped, and its table the right view's table, read with the box mirrored
  (``x0, x1 -> W - x1, W - x0``) and flipped with ``ModeTable.flip_lr()``. (Flipping
  the left view's table alone would pair it with the wrong ground truth.) The store
  then needs both views: build it with ``--views left,right``.

A vertical flip or a photometric change needs nothing: rows do not mix in a 1xN
window, and the tables do not depend on the images. A scale change does change the
ground truth, so its tables must be computed on the fly (``window_modes``).

A tiny concatenation-volume network on the bundled sample, CPU::

    python examples/my_own_dataset.py --steps 20 --workers 2
"""
from __future__ import annotations

import glob
import os

import numpy as np
import torch
import torch.nn as nn
from PIL import Image

from _common import (MAX_DISP, Features, concat_volume, conv3d, maybe_compile, parse_args,
                     sample_store, train, upsample_volume)
import gtcompile
from gtcompile.torch import ADLLoss, collate_modes


class MySceneFlow(torch.utils.data.Dataset):
    """A user's own SceneFlow dataset: its file list, random crop and flip. The only
    gtcompile calls are ``read_disparity`` (any PFM reader would do), ``open_store``
    and ``store.read``."""

    def __init__(self, root, store_path, crop=(48, 96), flip=0.5):
        self.root, self.store_path = root, store_path
        self.crop, self.flip = crop, flip
        # the user's own file list: every left training disparity and its views
        self.items = []
        for d in sorted(glob.glob(os.path.join(root, "*", "disparity", "**", "left", "*.pfm"),
                                  recursive=True)):
            rel = os.path.relpath(d, root).replace(os.sep, "/")
            if "/TEST/" in rel:
                continue
            self.items.append({v: rel.replace("/left/", f"/{v}/") for v in ("left", "right")})
        self._store, self._pid = None, None

    def __len__(self):
        return len(self.items)

    def store(self):
        # open per process (DataLoader workers fork or spawn): never share a handle
        if self._store is None or self._pid != os.getpid():
            self._store, self._pid = gtcompile.open_store(self.store_path), os.getpid()
        return self._store

    def __getstate__(self):  # spawned workers open their own store
        return {**self.__dict__, "_store": None, "_pid": None}

    def _image(self, disp_key):
        path = os.path.join(self.root, disp_key.replace("/disparity/", "/frames_cleanpass/")
                            .replace(".pfm", ".png"))
        return np.asarray(Image.open(path).convert("RGB"))

    def __getitem__(self, i):
        # torch's RNG: the DataLoader seeds it per worker and per epoch
        keys = self.items[i]
        left, right = self._image(keys["left"]), self._image(keys["right"])
        flip = bool(torch.rand(()) < self.flip)
        view = "right" if flip else "left"          # whose ground truth is presented
        gt_full = gtcompile.io.read_disparity(os.path.join(self.root, keys[view]))
        H, W = gt_full.shape
        h, w = self.crop
        y0, x0 = int(torch.randint(0, H - h + 1, ())), int(torch.randint(0, W - w + 1, ()))
        y1, x1 = y0 + h, x0 + w                     # the box in the presented frame
        if flip:
            left, right = right[:, ::-1], left[:, ::-1]
            table = self.store().read(keys["right"], crop=(y0, y1, W - x1, W - x0),
                                      disparity=gt_full).flip_lr()
            gt = gt_full[:, ::-1][y0:y1, x0:x1]
        else:
            table = self.store().read(keys["left"], crop=(y0, y1, x0, x1), disparity=gt_full)
            gt = gt_full[y0:y1, x0:x1]
        assert table.shape == (h, w)

        def tensor(img):
            return torch.from_numpy(np.ascontiguousarray(img[y0:y1, x0:x1].transpose(2, 0, 1),
                                                         dtype=np.float32) / 255)

        # NaN marks invalid ground truth; the loss skips it (valid: finite, 0 < gt < D)
        return {"left": tensor(left), "right": tensor(right),
                "gt": torch.from_numpy(np.ascontiguousarray(gt, dtype=np.float32)),
                "table": table, "box": torch.tensor([y0, y1, x0, x1]), "flipped": flip}


def collate(items):
    """The user's collate_fn: tensors stacked as usual, tables with collate_modes."""
    out = torch.utils.data.default_collate([{k: v for k, v in it.items() if k != "table"}
                                            for it in items])
    out["modes"] = collate_modes([it["table"] for it in items])
    return out


class TinyNet(nn.Module):
    def __init__(self, max_disp=MAX_DISP, c=8):
        super().__init__()
        self.max_disp = max_disp
        self.features = Features(c)
        self.aggregate = nn.Sequential(conv3d(2 * c, c), nn.Conv3d(c, 1, 3, 1, 1))

    def forward(self, left, right):
        fl, fr = self.features(left), self.features(right)
        cost = self.aggregate(concat_volume(fl, fr, self.max_disp // 4))
        return upsample_volume(cost, self.max_disp, left.shape[-2:])  # (B, D, H, W)


def main(argv=None) -> int:
    args = parse_args(__doc__, argv=argv, extra=lambda ap: ap.add_argument(
        "--workers", type=int, default=0, help="DataLoader workers (default 0)"))
    with sample_store(args, views=("left", "right")) as (root, store):
        ds = MySceneFlow(root, store, crop=tuple(args.crop))
        print(f"my dataset: {len(ds)} pairs, crops {args.crop[0]}x{args.crop[1]}, "
              f"flip 0.5 (views swapped)")
        loader = torch.utils.data.DataLoader(ds, batch_size=args.batch_size, shuffle=True,
                                             drop_last=True, num_workers=args.workers,
                                             collate_fn=collate)
        crit = ADLLoss(alpha=0.8, b=0.8)

        def step(net, left, right, gt, modes):
            return crit(net(left, right), gt, modes)

        step = maybe_compile(step, args)
        train(TinyNet(), loader, args.steps,
              lambda net, b: step(net, b["left"], b["right"], b["gt"], b["modes"]),
              name="ADL loss")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
