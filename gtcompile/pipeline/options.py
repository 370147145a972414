"""What a build is asked to do: its options, and their checks and defaults."""
from __future__ import annotations

import os

from gtcompile.errors import BuildError
from gtcompile.params import parse_window
from gtcompile.table import TableParams

__all__ = ["build_params", "default_workers"]


def build_params(window, eps, min_pts, max_disp, semantics) -> TableParams:
    """The :class:`TableParams` of a build's options (``window`` may be ``"MxN"``);
    bad values raise :class:`BuildError` (both executors)."""
    try:
        return TableParams(window=parse_window(window), eps=eps, min_pts=min_pts,
                           max_disp=max_disp, semantics=semantics)
    except ValueError as e:
        raise BuildError(str(e)) from None


def default_workers() -> int:
    """Cores available to this process."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
