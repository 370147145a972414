"""Build a mode store from a dataset tree: parallel, resumable, idempotent, crash-safe.

:func:`build` is what ``gtcompile build`` runs. In outline:

1. **Plan** (cheap, no clustering): discover the dataset's samples, ``os.stat`` every
   source and compare ``(relative path, size, mtime_ns)`` with the store's
   provenance (one :meth:`Store.provenance_all` call). Each sample is *new*,
   *up to date*, or *changed*; store keys whose source file is gone are *missing*.
   A complete store thus costs a directory walk and a stat per file to re-check;
   numba is not even imported. A root at an fsspec URL (``s3://``, ``gs://``, ...)
   is listed through fsspec instead, and its sources are compared by the size,
   modification time and ETag/generation the listing reports (no request per file;
   see ``docs/datasets.md``); each is then read with one GET, for hash and table.
2. **Process** the new and changed samples with :func:`process_sample`, a pure
   function of ``(sample, params)`` (so any executor can run it): it reads the
   source once, hashes those bytes (XXH3-128, :data:`gtcompile._fs.HASH_ALGORITHM`),
   and for a changed sample whose content hash equals the stored one (checked with
   the stored record's algorithm: SHA-256 in format 3.0 stores) returns a
   provenance refresh only; otherwise it loads the disparity, clusters
   it with :func:`gtcompile.window_modes` and (in a build) encodes and compresses
   the table for the store. Samples run on ``workers`` *threads* of the calling
   process, each running numba's serial kernels (the kernels, file reads, hashing
   and most of the encoding release the GIL), so there is no worker start-up, no
   pickling and no second copy of numba; one worker runs each map's kernels on
   numba's thread count of plain threads instead. Before the workers start, the
   kernels the parameters need are compiled into numba's cache if it lacks them
   (:func:`gtcompile._numba_setup.ensure_kernels`: once per machine, announced
   through ``notify``). At most ``2 * workers + 2`` samples are in flight, and
   results are written in plan (key) order.
3. **Write**: the calling process is the store's only writer (on a thread of its
   own, so committing overlaps the clustering; it only writes the compressed chunks
   the workers made). It flushes (an atomic, durable commit) every
   ``flush_interval`` seconds or ``flush_every`` samples, so a crash (even
   ``kill -9``) loses at most the samples since the last flush and a rerun of the
   same build resumes where it stopped. A broken source stops the build after the
   samples before it are committed (``keep_going`` records it as a failure in the
   store instead and goes on).

Tables do not depend on the worker count or the thread count: the same inputs and
parameters give the same tables (and checksums), however the build is run.
"""
from __future__ import annotations

import os

from gtcompile.datasets import LAYOUTS
from gtcompile.disk import disk_usage  # noqa: F401
from gtcompile.errors import DatasetLayoutError
from gtcompile.locations import is_url, store_format  # noqa: F401
from gtcompile.pipeline.commit import save_and_release  # noqa: F401
from gtcompile.pipeline.api import build  # noqa: F401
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
