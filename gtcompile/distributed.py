"""Distributed builds on Dask (``gtcompile build --executor dask``): the 0.3/0.4 import
path of :mod:`gtcompile.pipeline.dask`.

This module *is* that module (``sys.modules`` maps both names to it), so that its
settings, e.g. ``gtcompile.distributed.TUNE_MALLOC = False`` (docs/scale.md), reach
the executor that reads them, as they did when the executor lived here.
"""
import sys

import gtcompile.pipeline.dask

sys.modules[__name__] = gtcompile.pipeline.dask
