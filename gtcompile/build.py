"""``gtcompile.build``: the 0.3/0.4 import path of the build pipeline.

The build lives in :mod:`gtcompile.pipeline` (options, plan, per-sample processing,
the committer and the local and Dask executors; its docstring tells the steps). This
module re-exports its public names, so ``from gtcompile.build import build,
plan_build, process_sample, BuildSummary, ...`` keeps working, and
``gtcompile.build(...)`` stays the function (``gtcompile/__init__.py``). Dataset
detection (:func:`detect_dataset`) lives in :mod:`gtcompile.datasets`.
"""
from __future__ import annotations

from gtcompile.datasets import LAYOUTS, detect_dataset  # noqa: F401
from gtcompile.locations import store_format  # noqa: F401
from gtcompile.pipeline.api import build  # noqa: F401
from gtcompile.pipeline.commit import save_and_release  # noqa: F401
from gtcompile.pipeline.local import logger  # noqa: F401
from gtcompile.pipeline.options import build_params, default_workers  # noqa: F401
from gtcompile.pipeline.paths import dataset_root, store_location  # noqa: F401
from gtcompile.pipeline.plan import BuildPlan, plan_build  # noqa: F401
from gtcompile.pipeline.run import MAX_DISP_WARN_SHARE  # noqa: F401
from gtcompile.pipeline.sample import SampleResult, file_sha256, process_sample  # noqa: F401
from gtcompile.pipeline.summary import BuildSummary  # noqa: F401
from gtcompile.store import bytes_on_disk as disk_usage  # noqa: F401

__all__ = ["build", "plan_build", "process_sample", "BuildPlan", "BuildSummary",
           "SampleResult", "DATASETS", "detect_dataset", "store_format", "file_sha256",
           "default_workers", "store_location", "dataset_root"]

#: Dataset layouts ``build`` understands: the names of :data:`gtcompile.datasets.LAYOUTS`.
DATASETS = tuple(LAYOUTS)
