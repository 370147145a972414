"""The ``kitti2015`` and ``kitti2012`` layouts (sparse 16-bit PNG)."""
from __future__ import annotations

import fnmatch

from gtcompile.datasets.layout import Layout, _found
from gtcompile.errors import DatasetLayoutError


class _KittiLayout(Layout):
    sparse = True
    splits = ("train",)
    options = frozenset({"kitti_gt"})
    gt_dirs: dict[tuple[str, str], str] = {}
    image_dirs = ("", "")
    other_dirs: tuple[str, ...] = ()
    other_name = ""

    def detects(self, tree, root, names, base):
        return any(tree.isdir(tree.join(root, "training", self.gt_dirs[(kind, "left")]))
                   for kind in ("occ", "noc"))

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        training = tree.join(root, "training")
        first = self.gt_dirs[(opts.kitti_gt, opts.views[0])]
        if not tree.isdir(training):
            hint = ""
            dirs, _ = tree.listing(root)
            if first in dirs:
                hint = " (ROOT looks like the training/ folder itself: pass its parent)"
            raise DatasetLayoutError(f"expected training/{first}/*_10.png under {root} "
                                     f"({self.summary}); {_found(tree, root)}{hint}")
        train_dirs, _ = tree.listing(training)
        gt: dict[str, set[str]] = {}
        for (kind, view), d in self.gt_dirs.items():
            if kind == opts.kitti_gt:
                gt[view] = {f for f in tree.listing(tree.join(training, d))[1]
                            if fnmatch.fnmatchcase(f, "*_10.png")}
        for view in opts.views:
            d = self.gt_dirs[(opts.kitti_gt, view)]
            if d not in train_dirs:
                hint = ""
                if any(x in train_dirs for x in self.other_dirs):
                    hint = f" (this looks like {self.other_name}: use dataset=" \
                           f"{self.other_name.lower().replace(' ', '')!r})"
                raise DatasetLayoutError(
                    f"expected training/{d}/*_10.png under {root} ({self.summary}); "
                    f"in training/ {_found(tree, training)}{hint}")
            if not gt[view]:
                raise DatasetLayoutError(f"no KITTI ground truth under {root}: "
                                         f"training/{d}/*_10.png matched nothing")
        img_l = set(tree.listing(tree.join(training, self.image_dirs[0]))[1])
        img_r = set(tree.listing(tree.join(training, self.image_dirs[1]))[1])
        out = []
        for view in opts.views:
            d = self.gt_dirs[(opts.kitti_gt, view)]
            other_view = "right" if view == "left" else "left"
            od = self.gt_dirs.get((opts.kitti_gt, other_view))
            for name in gt[view]:
                other = f"training/{od}/{name}" if od and name in gt.get(other_view, ()) \
                    else None
                left = right = None
                if name in img_l and name in img_r:
                    left = tree.path(training, self.image_dirs[0], name)
                    right = tree.path(training, self.image_dirs[1], name)
                out.append(self._sample(tree, root, root_path, f"training/{d}/{name}", view,
                                        "training", "train", other, left, right))
        return out


class Kitti2015Layout(_KittiLayout):
    """KITTI 2015 scene flow, sparse 16-bit PNG ground truth (``value / 256``, 0 invalid).

    ROOT holds the ``training/`` folder (``testing/`` has no ground truth)::

        ROOT/
            training/
                disp_occ_0/  000000_10.png ...   left view, all pixels (default)
                disp_noc_0/  000000_10.png ...   left view, non-occluded (kitti_gt="noc")
                disp_occ_1/  000000_10.png ...   views=("left", "right"): see the note below
                disp_noc_1/  000000_10.png ...
                image_2/     000000_10.png 000000_11.png ...   left images
                image_3/     000000_10.png 000000_11.png ...   right images

    Only ``*_10.png`` frames have ground truth; ``_11`` files are never matched. A
    pair's images are the same file name in ``image_2/`` and ``image_3/``.

    Honours ``kitti_gt`` (``"occ"``, ``"noc"``) and ``views``. Samples have
    subset ``"training"``, split ``"train"`` and ``sparse=True``.

    ``disp_*_1`` is what ``views=("left", "right")`` adds; KITTI's devkit defines it
    as the second frame's (t+1) disparity mapped into the reference frame, not a
    right-view disparity, so it is no flip target (the training loader refuses
    flips for this layout).
    """

    name = "kitti2015"
    summary = "KITTI 2015: training/disp_{occ,noc}_{0,1}/*_10.png"
    views = ("left", "right")
    gt_dirs = {("occ", "left"): "disp_occ_0", ("noc", "left"): "disp_noc_0",
               ("occ", "right"): "disp_occ_1", ("noc", "right"): "disp_noc_1"}
    image_dirs = ("image_2", "image_3")
    other_dirs = ("disp_occ", "disp_noc", "colored_0")
    other_name = "KITTI 2012"
    images = "training/image_2/ and training/image_3/, same file name"
    no_flip_reason = ("disp_occ_1/ holds the disparity of the second frame (t+1), not the "
                      "right view's")
    detected_by = "``training/disp_occ_0/`` or ``training/disp_noc_0/``"


class Kitti2012Layout(_KittiLayout):
    """KITTI 2012 stereo, sparse 16-bit PNG ground truth (``value / 256``, 0 invalid).

    ROOT holds the ``training/`` folder::

        ROOT/
            training/
                disp_occ/    000000_10.png ...   all pixels (default)
                disp_noc/    000000_10.png ...   non-occluded (kitti_gt="noc")
                colored_0/   000000_10.png 000000_11.png ...   left images
                colored_1/   000000_10.png 000000_11.png ...   right images

    Only ``*_10.png`` frames have ground truth; ``_11`` files are never matched.
    KITTI 2012 has no right-view ground truth: ``views`` must be ``("left",)``.

    Honours ``kitti_gt`` (``"occ"``, ``"noc"``). Samples have subset
    ``"training"``, split ``"train"`` and ``sparse=True``.
    """

    name = "kitti2012"
    summary = "KITTI 2012: training/disp_{occ,noc}/*_10.png"
    views = ("left",)
    gt_dirs = {("occ", "left"): "disp_occ", ("noc", "left"): "disp_noc"}
    image_dirs = ("colored_0", "colored_1")
    other_dirs = ("disp_occ_0", "disp_noc_0", "image_2")
    other_name = "KITTI 2015"
    images = "training/colored_0/ and training/colored_1/, same file name"
    detected_by = "``training/disp_occ/`` or ``training/disp_noc/``"
