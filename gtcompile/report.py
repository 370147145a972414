"""What ``gtcompile info``, ``verify``, ``stats``, ``show`` and ``modes`` compute.

Each command has a function returning plain data (what ``--json`` prints) and a
``format_*`` function for the human-readable text. None of them writes to a store:
stores are opened read-only.

The code lives in :mod:`gtcompile.inspect` (one module per command); this module
keeps the 0.3 import path and re-exports the same names.
"""
from __future__ import annotations

from gtcompile.inspect import (VerifyReport, format_info, format_modes, format_stats,
                               format_verify, group_of, mixture, mode_stats, modes_summary,
                               recluster_keys, render_show, store_info, verify_store)
from gtcompile.inspect import COLOURS, colour_map  # noqa: F401  (public since 0.3)

__all__ = ["store_info", "format_info", "verify_store", "VerifyReport", "format_verify",
           "mode_stats", "format_stats", "group_of", "mixture", "render_show",
           "modes_summary", "format_modes", "recluster_keys"]
