"""The ``eth3d`` layout: ETH3D two-view stereo (PFM)."""
from __future__ import annotations

from gtcompile.datasets.scenes import _SceneFolderLayout


class Eth3dLayout(_SceneFolderLayout):
    """ETH3D two-view stereo, PFM ground truth (``inf`` invalid), left view only.

    ROOT holds scene folders with ``disp0GT.pfm`` (and the images beside them), or
    is ``two_view_training_gt/`` next to ``two_view_training/`` (images there), or
    holds those two folders (the archives unpacked side by side)::

        ROOT/                      ROOT/                     (ROOT = ETH3D/)
            delivery_area_1l/          two_view_training_gt/
                disp0GT.pfm                delivery_area_1l/disp0GT.pfm
                im0.png im1.png        two_view_training/
            electro_1l/                    delivery_area_1l/im0.png im1.png
                ...

    Keys of the last form start with ``two_view_training_gt/``. Subset = scene
    name; split None. Honours no option (``views`` must be ``("left",)``).
    """

    name = "eth3d"
    summary = "ETH3D: <scene>/disp0GT.pfm"
    gt_names = (("disp0GT.pfm", None),)
    expected = "scene folders with disp0GT.pfm (e.g. delivery_area_1l/disp0GT.pfm)"
    images = "im0.png and im1.png in the scene folder (or in two_view_training/<scene>/)"
    detected_by = "ROOT is or holds ``two_view_training_gt/``"

    def detects(self, tree, root, names, base):
        return base == "two_view_training_gt" or tree.isdir(
            tree.join(root, "two_view_training_gt"))

    def _scan_root(self, tree, root):
        dirs, _ = tree.listing(root)
        if "two_view_training_gt" in dirs and not any(
                tree.isfile(tree.join(root, d, "disp0GT.pfm")) for d in dirs):
            return tree.join(root, "two_view_training_gt"), "two_view_training_gt/"
        return root, ""

    def _image_dir(self, tree, root, scenes_dir, pre, scene):
        if pre:
            return tree.join(root, "two_view_training", scene)
        if tree.basename(root) == "two_view_training_gt":
            sib = tree.join(tree.dirname(root), "two_view_training",
                               scene)
            if tree.isdir(sib):
                return sib
        return tree.join(root, scene)

    def _hint(self, tree, root, dirs):
        if "two_view_training" in dirs or tree.basename(root) == "two_view_training":
            return (" (two_view_training/ holds only images; the ground truth ships "
                    "separately as two_view_training_gt/)")
        return ""
