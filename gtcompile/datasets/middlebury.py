"""The ``middlebury`` layout: 2014 scenes or MiddEval3 (PFM)."""
from __future__ import annotations

import re

from gtcompile.datasets.scenes import _SceneFolderLayout


class MiddleburyLayout(_SceneFolderLayout):
    """Middlebury (2014 scenes or MiddEval3), dense PFM ground truth (``inf`` invalid).

    ROOT holds scene folders directly, e.g. the 2014 scenes or one MiddEval3
    resolution folder (``MiddEval3/trainingH``)::

        ROOT/                          ROOT = MiddEval3/trainingH/ (or F, Q)
            Adirondack-perfect/            Adirondack/
                disp0.pfm  (left)              disp0GT.pfm  (left)
                disp1.pfm  (right)             disp1GT.pfm  (right, if present)
                im0.png im1.png                im0.png im1.png
            Motorcycle-imperfect/          Motorcycle/
                ...                            ...

    A scene holds ``disp0.pfm`` or ``disp0GT.pfm`` (both is an error); the right
    view is ``disp1.pfm`` / ``disp1GT.pfm`` beside it. A folder with ``im0.png``
    but no ground truth (a test scene) is an error; folders with neither are not
    scenes and are ignored. Subset = scene folder name; split None.

    Honours ``views``.
    """

    name = "middlebury"
    summary = "Middlebury: <Scene>/disp0.pfm or <Scene>/disp0GT.pfm (+ disp1*)"
    views = ("left", "right")
    gt_names = (("disp0.pfm", "disp1.pfm"), ("disp0GT.pfm", "disp1GT.pfm"))
    expected = "scene folders with disp0.pfm or disp0GT.pfm (e.g. Adirondack-perfect/disp0.pfm)"
    images = "im0.png and im1.png in the scene folder"
    detected_by = ("ROOT is ``trainingQ``/``trainingH``/``trainingF`` (MiddEval3), or its\n"
                   "scene folders hold ``disp0.pfm`` (2014 scenes)")

    def detects(self, tree, root, names, base):
        return bool(re.fullmatch(r"training[QHF]", base)) or any(
            tree.isfile(tree.join(root, n, "disp0.pfm")) for n in names)

    def _hint(self, tree, root, dirs):
        res = [d for d in dirs if re.fullmatch(r"training[FQH]", d)]
        if res:
            return (" (ROOT looks like MiddEval3/ itself: pass one resolution folder, "
                    + " or ".join(tree.join(root, d) for d in res) + ")")
        return ""
