"""Window clustering: one disparity map in, one :class:`~gtcompile.ModeTable` out.

Two semantics (see ``docs/algorithm.md``):

* ``"dbscan"`` (default): the paper's definition, exactly as
  ``sklearn.cluster.DBSCAN`` labels each window's valid values.
* ``"reference"``: reproduces the targets of the authors' public training code.
"""
from __future__ import annotations

from gtcompile.lazy import on_first_use
from gtcompile.params import TableParams, parse_window
from gtcompile.table import ModeTable, RowModes, TableTally, as_disparity, tally_table

np = on_first_use("numpy", globals(), "np")

__all__ = ["window_modes", "window_modes_tallied", "window_modes_rows", "valid_mask",
           "parse_window"]


def valid_mask(disparity: np.ndarray, max_disp: float | None = 192.0) -> np.ndarray:
    """Valid ground truth: finite, ``> 0`` and (unless ``max_disp`` is None) ``< max_disp``."""
    d = np.asarray(disparity)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(d) & (d > 0)
        if max_disp is not None:
            ok &= d < max_disp
    return ok


def window_modes(disparity, *, window=(1, 9), eps: float = 3.0, min_pts: int = 1,
                 max_disp: float | None = 192.0, semantics: str = "dbscan",
                 num_threads: int | None = None) -> ModeTable:
    """Cluster every valid pixel's window and return the sparse mode table.

    Parameters
    ----------
    disparity : array_like (H, W)
        Ground-truth disparity in pixels. Invalid pixels (NaN, inf, ``<= 0``,
        ``>= max_disp``) take part in no window.
    window : (m, n) or "MxN"
        Odd window height and width (1x9 for SceneFlow, 3x9 for sparse KITTI).
    eps : float
        DBSCAN distance threshold (inclusive in ``"dbscan"``, strict in ``"reference"``).
    min_pts : int
        DBSCAN density threshold, counting the point itself.
    max_disp : float or None
        Upper bound of valid disparity (exclusive); ``None`` for no bound.
    semantics : {"dbscan", "reference"}
    num_threads : int, optional
        Threads for this call (default: numba's thread count, see
        ``numba.set_num_threads``; maps under 65,536 pixels use one). The kernels
        are serial and nogil; more than one thread runs them on plain Python threads
        started for the call, never numba's thread pool, so every count is safe in
        forked DataLoader workers and ``1`` starts no thread at all. Tables do not
        depend on it.

    Returns
    -------
    ModeTable
        Carries ``disparity`` (as float32) for :meth:`ModeTable.modes`.
    """
    return _modes(disparity, window, eps, min_pts, max_disp, semantics, num_threads,
                  tallied=False)[0]


def window_modes_tallied(disparity, *, window=(1, 9), eps: float = 3.0, min_pts: int = 1,
                         max_disp: float | None = 192.0, semantics: str = "dbscan",
                         num_threads: int | None = None) -> tuple[ModeTable, TableTally]:
    """:func:`window_modes`, and the table's :class:`~gtcompile.table.TableTally` (row
    pointers, most modes per pixel, pixels with >= 2/3/4 modes, largest cluster): what
    encoding the table for a store and a build's statistics need. The ``"dbscan"``
    kernel counts it while it writes the table (no pass of its own, where
    :func:`~gtcompile.table.tally_table` makes several over the arrays); the
    ``"reference"`` semantics gets it from ``tally_table``. A build encodes with it
    (``encode_sample(..., tally=)``)."""
    return _modes(disparity, window, eps, min_pts, max_disp, semantics, num_threads,
                  tallied=True)


def window_modes_rows(disparity, *, window=(1, 9), eps: float = 3.0, min_pts: int = 1,
                      max_disp: float | None = 192.0, semantics: str = "dbscan",
                      num_threads: int | None = None) -> RowModes | None:
    """The modes of :func:`window_modes_tallied` as its row pass leaves them, before
    they are compacted into a table: a :class:`~gtcompile.table.RowModes`, whose
    buffers stay valid until this thread clusters again. What a build encodes for a
    store (``gtcompile.store.encode_sample`` takes one), saving the copy into the
    table's arrays (~0.35 ms of a 540x960 map's ~2.6). None for the ``"reference"``
    semantics, and for maps whose rows do not fit one block of the row pass (about
    2,000 rows or more): call :func:`window_modes_tallied` there."""
    params, d, threads = _prepared(disparity, window, eps, min_pts, max_disp, semantics,
                                   num_threads, rows=True)
    if semantics != "dbscan":
        return None
    from gtcompile.cluster._dbscan import dbscan_rows

    md = np.inf if params.max_disp is None else params.max_disp
    got = dbscan_rows(d, md, *params.window, params.eps, params.min_pts, threads)
    return None if got is None else RowModes(*got, params)


def _prepared(disparity, window, eps, min_pts, max_disp, semantics, num_threads, *,
              rows: bool = False) -> tuple:
    """``(params, float32 C-contiguous map, threads)`` of a clustering call, its
    arguments checked and its kernels compiled (``rows``: those of
    :func:`window_modes_rows`)."""
    m, n = parse_window(window)
    params = TableParams(window=(m, n), eps=eps, min_pts=min_pts, max_disp=max_disp,
                         semantics=semantics)
    d = np.ascontiguousarray(as_disparity(disparity), dtype=np.float32)
    from gtcompile.cluster import warmup

    # an empty kernel cache: the kernels compile in two processes at once (a set
    # look-up once they are ready); a rows call of the reference semantics runs none
    if not rows or params.semantics == "dbscan":
        warmup.ensure(params, rows=rows)
    from gtcompile.cluster._dbscan import default_threads

    if num_threads is None:
        threads = default_threads()
    elif isinstance(num_threads, bool) or int(num_threads) < 1:
        raise ValueError(f"num_threads must be >= 1 or None, got {num_threads!r}")
    else:
        threads = int(num_threads)
    return params, d, threads


def _modes(disparity, window, eps, min_pts, max_disp, semantics, num_threads, *,
           tallied: bool) -> tuple:
    params, d, threads = _prepared(disparity, window, eps, min_pts, max_disp, semantics,
                                   num_threads)
    m, n = params.window
    md = np.inf if params.max_disp is None else params.max_disp
    from gtcompile.cluster._dbscan import clean_map, dbscan_modes

    if semantics == "dbscan":
        valid, index, offsets, mu, count, tally = dbscan_modes(d, md, m, n, params.eps,
                                                               params.min_pts, threads)
        return ModeTable(valid, index, offsets, mu, count, params, d, check=False), tally
    else:
        from gtcompile.cluster._reference import reference_modes

        clean, valid = clean_map(d, md, threads)  # == valid_mask(d, max_disp)
        # the reference code sees every invalid value as 0
        zeroed = np.where(valid, d, np.float32(0)).astype(np.float32)
        index, offsets, mu, count = reference_modes(zeroed, valid, m, n, params.eps,
                                                    params.min_pts, md, threads)
    table = ModeTable(valid, index, offsets, mu, count, params, d, check=False)
    return table, (tally_table(table) if tallied else None)
