"""``gtcompile.build``: the 0.3/0.4 import path of the build pipeline.

The build lives in :mod:`gtcompile.pipeline` (options, plan, per-sample processing,
the committer and the local and Dask executors; its docstring tells the steps). This
module re-exports its public names, so ``from gtcompile.build import build,
plan_build, process_sample, BuildSummary, ...`` keeps working, and
``gtcompile.build(...)`` stays the function (``gtcompile/__init__.py``). Dataset
detection (:func:`detect_dataset`) still lives here.
"""
from __future__ import annotations

import os

from gtcompile.datasets import LAYOUTS
from gtcompile.disk import disk_usage  # noqa: F401
from gtcompile.errors import DatasetLayoutError
from gtcompile.locations import is_url, store_format  # noqa: F401
from gtcompile.pipeline.api import build  # noqa: F401
from gtcompile.pipeline.commit import save_and_release  # noqa: F401
from gtcompile.pipeline.local import logger  # noqa: F401
from gtcompile.pipeline.options import build_params, default_workers  # noqa: F401
from gtcompile.pipeline.paths import dataset_root, store_location  # noqa: F401
from gtcompile.pipeline.plan import BuildPlan, plan_build  # noqa: F401
from gtcompile.pipeline.run import MAX_DISP_WARN_SHARE  # noqa: F401
from gtcompile.pipeline.sample import SampleResult, file_sha256, process_sample  # noqa: F401
from gtcompile.pipeline.summary import BuildSummary  # noqa: F401

__all__ = ["build", "plan_build", "process_sample", "BuildPlan", "BuildSummary",
           "SampleResult", "DATASETS", "detect_dataset", "store_format", "file_sha256",
           "default_workers", "store_location", "dataset_root"]

#: Dataset layouts ``build`` understands: the names of :data:`gtcompile.datasets.LAYOUTS`.
DATASETS = tuple(LAYOUTS)


def detect_dataset(root) -> str:
    """Tell the dataset layout of ``root`` from its folders, when unambiguous.

    ============  =====================================================================
    sceneflow     ``FlyingThings3D/``, ``Driving/`` or ``Monkaa/`` (any case), or ROOT
                  is one of them and holds ``disparity/``
    kitti2015     ``training/disp_occ_0/`` or ``training/disp_noc_0/``
    kitti2012     ``training/disp_occ/`` or ``training/disp_noc/``
    middlebury    ROOT is ``trainingQ``/``trainingH``/``trainingF`` (MiddEval3), or its
                  scene folders hold ``disp0.pfm`` (2014 scenes)
    eth3d         ROOT is or holds ``two_view_training_gt/``
    ============  =====================================================================

    Scene folders holding only ``disp0GT.pfm`` could be MiddEval3 or ETH3D: pass
    ``dataset=`` there (and for ``list``/``glob``, which are never detected).
    ``root`` may be a URL (the folders are listed through fsspec).

    Raises
    ------
    DatasetLayoutError
        ``root`` is missing, or matches none or several layouts.
    """
    from gtcompile.datasets import _tree_for

    tree, where = _tree_for(root)
    return _detect(tree, where if tree.remote or is_url(root) else os.fspath(root))


def _detect(tree, root: str) -> str:
    """:func:`detect_dataset` over a discovery tree (local or remote)."""
    import re

    if not tree.isdir(root):
        raise DatasetLayoutError(f"dataset root {root} does not exist or is not a directory")
    isdir = lambda *p: tree.isdir(tree.join(root, *p))  # noqa: E731
    if tree.remote:
        names = sorted(n for n, _k in tree.entries(root, lambda n: not n.startswith(".")))
    else:
        try:
            names = sorted(e.name for e in os.scandir(root) if not e.name.startswith("."))
        except OSError as e:
            raise DatasetLayoutError(f"cannot list dataset root {root}: "
                                     f"{e.strerror or e}") from None
    base = tree.basename(root.rstrip("/") if tree.remote
                         else os.path.normpath(os.path.abspath(root)))
    found = []
    parts = {"flyingthings3d", "driving", "monkaa"}
    if any(n.lower() in parts and isdir(n) for n in names) or (
            base.lower() in parts and isdir("disparity")):
        found.append("sceneflow")
    if isdir("training", "disp_occ_0") or isdir("training", "disp_noc_0"):
        found.append("kitti2015")
    if isdir("training", "disp_occ") or isdir("training", "disp_noc"):
        found.append("kitti2012")
    if re.fullmatch(r"training[QHF]", base) or any(
            tree.isfile(tree.join(root, n, "disp0.pfm")) for n in names):
        found.append("middlebury")
    if base == "two_view_training_gt" or isdir("two_view_training_gt"):
        found.append("eth3d")
    if len(found) != 1:
        what = "none of them" if not found else " and ".join(found)
        raise DatasetLayoutError(
            f"cannot tell the dataset layout of {root} (it looks like {what}); pass "
            f"--dataset, one of {', '.join(DATASETS)}")
    return found[0]
