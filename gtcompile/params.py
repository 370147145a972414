"""The parameters of a mode table: :class:`TableParams`, its validation, its text, and
the window parser.

This is the one home of what a valid window, eps, min_pts, max_disp and semantics are
(the table, the build, the torch dataset, the clustering entry point and the CLI all
ask here), and of the three ways the parameters are written as text
(:func:`params_text`). Each caller keeps its own error message; the rule is here.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any, Mapping

__all__ = ["TableParams", "SEMANTICS", "MAX_WINDOW_PIXELS", "parse_window",
           "split_window_text", "window_is_valid", "params_text"]

#: The two weight/clustering semantics (see docs/algorithm.md).
SEMANTICS = ("dbscan", "reference")
#: The most pixels a window may hold (``m * n``): a cluster's size is stored as a
#: uint16 (``ModeTable.count``), so a larger window could overflow it. (The paper's
#: windows hold 9 and 27; a window far larger clusters for hours per map.)
MAX_WINDOW_PIXELS = 65535


def window_is_valid(m: int, n: int) -> bool:
    """Both window sizes odd and positive, and at most :data:`MAX_WINDOW_PIXELS`
    pixels in all."""
    return not (m < 1 or n < 1 or m % 2 == 0 or n % 2 == 0 or m * n > MAX_WINDOW_PIXELS)


def split_window_text(text: str) -> tuple[int, int] | None:
    """``(m, n)`` from ``"MxN"`` (case-insensitive), or ``None`` if ``text`` does not
    have that format. Oddness is not checked (see :func:`window_is_valid`)."""
    parts = str(text).lower().split("x")
    if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
        return None
    return int(parts[0]), int(parts[1])


def parse_window(window) -> tuple[int, int]:
    """``(m, n)`` from a tuple or a string ``"MxN"`` (e.g. ``"1x9"``)."""
    if isinstance(window, str):
        split = split_window_text(window)
        if split is None:
            raise ValueError(f"window should be of format MxN, e.g. 1x9; got {window!r}")
        window = split
    try:
        m, n = (int(v) for v in window)
    except (TypeError, ValueError):
        raise ValueError(f"window must be (m, n) or 'MxN', got {window!r}") from None
    if not window_is_valid(m, n):
        raise ValueError(f"window sizes must be odd and positive, at most "
                         f"{MAX_WINDOW_PIXELS} pixels in all, got {m}x{n}")
    return m, n


@dataclasses.dataclass(frozen=True)
class TableParams:
    """Parameters a table was built with. JSON-serialisable via :meth:`to_dict`.

    Attributes
    ----------
    window : (m, n)
        Window height and width in pixels, both odd.
    eps : float
        DBSCAN distance threshold in pixels of disparity.
    min_pts : int
        DBSCAN density threshold (counts the point itself).
    max_disp : float or None
        Disparities ``>= max_disp`` are invalid; ``None`` means no upper bound.
    semantics : {"dbscan", "reference"}
        Which clustering/weight definition produced the table.
    """

    window: tuple[int, int] = (1, 9)
    eps: float = 3.0
    min_pts: int = 1
    max_disp: float | None = 192.0
    semantics: str = "dbscan"

    def __post_init__(self):
        m, n = (int(v) for v in self.window)
        object.__setattr__(self, "window", (m, n))
        object.__setattr__(self, "eps", float(self.eps))
        object.__setattr__(self, "min_pts", int(self.min_pts))
        if self.max_disp is not None:
            object.__setattr__(self, "max_disp", float(self.max_disp))
        if not window_is_valid(m, n):
            raise ValueError(f"window must be odd positive sizes (m, n), at most "
                             f"{MAX_WINDOW_PIXELS} pixels in all, got {self.window!r}")
        if not math.isfinite(self.eps) or self.eps < 0:
            raise ValueError(f"eps must be a finite number >= 0, got {self.eps!r}")
        if self.min_pts < 1:
            raise ValueError(f"min_pts must be >= 1, got {self.min_pts!r}")
        if self.max_disp is not None and not (self.max_disp > 0):
            raise ValueError(f"max_disp must be > 0 or None, got {self.max_disp!r}")
        if self.semantics not in SEMANTICS:
            raise ValueError(f"semantics must be one of {SEMANTICS}, got {self.semantics!r}")

    def to_dict(self) -> dict[str, Any]:
        return {
            "window": list(self.window),
            "eps": self.eps,
            "min_pts": self.min_pts,
            "max_disp": self.max_disp,
            "semantics": self.semantics,
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "TableParams":
        return cls(
            window=tuple(d["window"]),
            eps=d["eps"],
            min_pts=d["min_pts"],
            max_disp=d["max_disp"],
            semantics=d["semantics"],
        )

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)


#: ``style -> (separator between fields, separator between name and value)``.
_TEXT_STYLES = {
    "prose": (", ", " "),    # window 1x9, eps 3, min_pts 1, max_disp 192, semantics dbscan
    "compact": (" ", " "),   # window 1x9 eps 3 min_pts 1 max_disp 192 semantics dbscan
    "options": (" ", "="),   # window=1x9 eps=3 min_pts=1 max_disp=192 semantics=dbscan
}


def params_text(p: TableParams, style: str = "prose") -> str:
    """The parameters as one line of text, in one of three styles: ``"prose"``
    (reports and the torch dataset's errors), ``"compact"`` (the store's errors) and
    ``"options"`` (the build's summary and errors)."""
    sep, kv = _TEXT_STYLES[style]
    md = "none" if p.max_disp is None else f"{p.max_disp:g}"
    fields = (("window", f"{p.window[0]}x{p.window[1]}"), ("eps", f"{p.eps:g}"),
              ("min_pts", f"{p.min_pts}"), ("max_disp", md), ("semantics", p.semantics))
    return sep.join(f"{name}{kv}{value}" for name, value in fields)
