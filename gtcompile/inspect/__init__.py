"""Reading a store back: what ``gtcompile info``, ``verify``, ``stats``, ``show`` and
``modes`` compute.

One module per command (:mod:`~gtcompile.inspect.info`, :mod:`~gtcompile.inspect.verify`,
:mod:`~gtcompile.inspect.stats`, :mod:`~gtcompile.inspect.show` with its Pillow drawing
in :mod:`~gtcompile.inspect.render`, :mod:`~gtcompile.inspect.modes`). Each command has
a function returning plain data (what ``--json`` prints) and a ``format_*`` function
for the human-readable text. None of them writes to a store: stores are opened
read-only. :mod:`gtcompile.report` re-exports the same names (its 0.3 home).
"""
from __future__ import annotations

from gtcompile.inspect._common import recluster_keys
from gtcompile.inspect.info import format_info, store_info
from gtcompile.inspect.modes import format_modes, modes_summary
from gtcompile.inspect.render import render_show
from gtcompile.inspect.show import COLOURS, colour_map, mixture
from gtcompile.inspect.stats import format_stats, group_of, mode_stats
from gtcompile.inspect.verify import VerifyReport, format_verify, verify_store

__all__ = ["store_info", "format_info", "verify_store", "VerifyReport", "format_verify",
           "mode_stats", "format_stats", "group_of", "mixture", "render_show",
           "modes_summary", "format_modes", "recluster_keys", "COLOURS", "colour_map"]
