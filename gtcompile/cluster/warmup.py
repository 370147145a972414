"""What a first clustering call compiles (a :class:`gtcompile.jit.KernelSet` per
parameter set): exactly the kernels and specialisations its window kind uses.

For the paper's 1-row windows (``min_pts = 1``) a helper process compiles
``_row_spans`` while this one compiles the biggest kernel, ``_span_modes`` (~2 s);
``_compact`` goes to whichever of the two finishes its parts first (under a lock of
its own: for a first ``window_modes`` the helper; in a build, where the helper
compiles the store's encoder before it, usually this process); the row driver
``_rows_1d`` then compiles here as soon as the helper's kernel is cached, loading it
(so the helper's start-up is not on the way to the first table). Taller windows
with ``min_pts = 1`` (3x9 for KITTI) split the same way: the helper compiles the
prepare pass ``_prep_rows`` while this process compiles the row pass
``_rows_steps``, and ``_compact`` after them. ``window_modes`` calls :func:`ensure`
before its first kernel call; a build calls ``gtcompile.jit.ensure_kernels`` with
this set and the store's (``gtcompile.store.warmup``), so both compile at the same
time.
"""
from __future__ import annotations

from gtcompile import jit
from gtcompile.lazy import on_first_use

np = on_first_use("numpy", globals(), "np")  # kernel_set() is needed before numpy is

__all__ = ["kernel_set", "ensure"]

_SETS: dict = {}


def _kind(params) -> str:
    m, _n = params.window
    if params.semantics != "dbscan":
        return "reference"
    if m == 1 and params.min_pts <= 1:
        return "1d"
    return "steps" if params.min_pts <= 1 else "general"


def _kernels(params, rows: bool = False) -> list:
    """The top-level kernels a call with ``params`` runs (the callees are inside
    their compiled code): the row driver of its window kind and the compaction
    (``rows``, :func:`gtcompile.cluster.window_modes_rows`: the tally instead)."""
    from gtcompile.cluster import _dbscan as k

    kind = _kind(params)
    if kind == "reference":
        from gtcompile.cluster import _reference as r

        return [k._clean_rows, r._block_rows]
    last = _finisher(rows)
    if kind == "1d":
        return [k._rows_1d, last]
    if kind == "steps":
        return [k._prep_rows, k._rows_steps, last]
    return ([] if params.window[0] == 1 else [k._prep_rows]) + [k._rows_general, last]


def _finisher(rows: bool):
    """The kernel that runs after the row pass: ``_row_tally`` for a rows call (a
    build), ``_compact`` for a table."""
    from gtcompile.cluster import _dbscan as k

    return k._row_tally if rows else k._compact


def _exercise(params, rows: bool = False) -> None:
    """Cluster a tiny map with ``params``: compiles exactly the specialisations a call
    uses (the types do not depend on the map's size). Calls the kernels' Python
    drivers, as :func:`gtcompile.cluster.window_modes` (``rows``:
    :func:`~gtcompile.cluster.window_modes_rows`) does."""
    from gtcompile.cluster import _dbscan as k

    d = np.full((6, 24), 10.0, np.float32)
    d[:, 12:] = 30.0          # a depth edge: edge windows take every slow path
    d[2, 3] = np.nan          # a hole
    m, n = params.window
    md = np.inf if params.max_disp is None else params.max_disp
    if params.semantics == "dbscan":
        (k.dbscan_rows if rows else k.dbscan_modes)(d, md, m, n, params.eps, params.min_pts, 1)
    else:
        from gtcompile.cluster._reference import reference_modes

        _clean, valid = k.clean_map(d, md, 1)
        zeroed = np.where(valid, d, np.float32(0)).astype(np.float32)
        reference_modes(zeroed, valid, m, n, params.eps, params.min_pts, md, 1)


#: What the helper process runs for the 1-row path: ``_row_spans``
#: (:func:`_row_spans_there`), independent of ``_span_modes``.
ROW_CODE = "from gtcompile.cluster.warmup import _row_spans_there\n_row_spans_there()\n"
#: What a helper runs after its parts (of this set and, in a build, the store's):
#: ``_compact``, unless the other process got to it first (:func:`_compact_here`);
#: for a build (rows), ``_row_tally`` (:func:`_tally_here`) instead.
COMPACT_CODE = "from gtcompile.cluster.warmup import _compact_here\n_compact_here()\n"
TALLY_CODE = "from gtcompile.cluster.warmup import _tally_here\n_tally_here()\n"


def _tally_and_span_modes_here() -> None:
    """:func:`_compact_and_span_modes_here` of a build: ``_row_tally`` instead of
    ``_compact``."""
    _span_modes_here()
    _tally_here()


def _compact_and_span_modes_here() -> None:
    """Compile ``_span_modes`` (callee-only: no Python wrapper, so by signature) with
    exactly the argument types ``_rows_1d`` passes it, then ``_compact`` unless the
    helper has (:func:`_compact_here`: whichever process finishes its parts first
    compiles it; for a first ``window_modes`` that is the helper, in a build, where
    the helper compiles the store's encoder before it, usually this process)."""
    _span_modes_here()
    _compact_here()


def _span_modes_here() -> None:
    from numba import typeof

    from gtcompile.cluster import _dbscan as k

    if jit.is_cached(k._span_modes) or jit.is_cached(k._rows_1d):
        return
    W = 8
    f8 = np.zeros((3, W))
    i8 = np.zeros((2, W), np.int64)
    args = (np.zeros(W, np.float32), 1, 0, 0, 3.0, np.zeros(3, np.int64), np.int64(0),
            np.int64(0), np.zeros((6, W)), np.zeros((5, W), np.int64), f8[0], f8[1], f8[2],
            i8[0], i8[1], np.zeros(W, np.int32), np.zeros(W, np.int32),
            np.zeros(W, np.float32), np.zeros(W, np.uint16))
    k._span_modes.compile(tuple(typeof(a) for a in args))


def _row_helper() -> str | None:
    from gtcompile.cluster import _dbscan as k

    if jit.is_cached(k._rows_1d) or jit.is_cached(k._row_spans):
        return None
    return ROW_CODE


def _row_spans_there() -> None:
    """Compile ``_row_spans`` (by signature: callee-only) with the types the 1-row
    path uses."""
    from numba import typeof

    from gtcompile.cluster import _dbscan as k

    W = 8
    if not jit.is_cached(k._row_spans):
        flags = np.empty(W, np.uint8)
        args = (np.ones((1, W), np.float32), np.float32(192.0), np.empty((1, W), np.bool_),
                0, 1, 3.0, np.empty(W, np.float32), flags, flags.view(np.uint64),
                np.empty((2, W), np.int64))
        k._row_spans.compile(tuple(typeof(a) for a in args))


def _compact_here() -> None:
    """Compile ``_compact`` with the types every row kind passes (on an empty block),
    unless it is cached: under its own lock (:func:`_compile_once`), so that of the
    build's process and the helper, which both call this after their own part, the
    first compiles it and the other then finds it cached."""
    from gtcompile.cluster import _dbscan as k

    def call():
        W = 8
        z = np.zeros(1, np.int64)
        k._compacted(0, W, np.empty(W, np.int32), np.empty(W, np.int32),
                     np.empty(W, np.float32), np.empty(W, np.uint16), z, z.copy(), z.copy(),
                     z.copy())

    _compile_once(k._compact, call)


def _tally_here() -> None:
    """:func:`_compact_here` of ``_row_tally`` (a build's finisher), with the types
    :func:`gtcompile.cluster._dbscan.dbscan_rows` passes."""
    from gtcompile.cluster import _dbscan as k

    def call():
        z = np.zeros(1, np.int64)
        k._row_tally(np.empty(8, np.int32), np.empty(8, np.uint16), z, z.copy(),
                     np.empty(1, np.int64), np.empty(1, np.int64), np.zeros(5, np.int64))

    _compile_once(k._row_tally, call)


def _compile_once(kernel, call) -> None:
    """``call()`` (which compiles ``kernel``) unless ``kernel`` is cached, under the
    kernel's own lock (:func:`gtcompile.jit.kernel_lock`): of two processes that get
    here at once, the later one finds it cached."""
    if jit.is_cached(kernel):
        return
    with jit.kernel_lock(kernel):
        if not jit.is_cached(kernel):
            call()


def _row_kernels() -> list:
    from gtcompile.cluster import _dbscan as k

    return [k._row_spans]


#: What the helper process runs for taller windows with ``min_pts = 1``: the prepare
#: pass ``_prep_rows`` (:func:`_prep_here`), independent of the row pass.
PREP_CODE = "from gtcompile.cluster.warmup import _prep_here\n_prep_here()\n"


def _prep_helper() -> str | None:
    from gtcompile.cluster import _dbscan as k

    return None if jit.is_cached(k._prep_rows) else PREP_CODE


def _prep_here() -> None:
    """Compile ``_prep_rows`` (and its callees) with the argument types
    ``dbscan_modes`` passes, on an empty row range (nothing is read or written)."""
    from gtcompile.cluster import _dbscan as k

    W = 8
    k._prep_rows(np.ones((1, W), np.float32), np.float32(192.0), np.empty((1, W), np.float32),
                 np.empty((1, W), np.bool_), 4, 3.0, np.empty((1, W), np.uint8),
                 np.empty((1, W + 1), np.int32), True, 0, 0)


def _rows_steps_here(rows: bool = False) -> None:
    """Compile the row pass of taller windows, ``_rows_steps``, with the argument
    types ``dbscan_modes`` passes, on an empty row range (the drivers return at once),
    while the helper compiles the prepare pass; then ``_compact`` (``rows``:
    ``_row_tally``) unless the helper has (:func:`_compact_here`)."""
    from gtcompile.cluster import _dbscan as k

    W = 8
    z = np.zeros(1, np.int64)
    if not jit.is_cached(k._rows_steps):
        k._rows_steps(np.empty((1, W), np.float32), np.empty((1, W), np.uint8),
                      np.empty((1, W + 1), np.int32), 0, 0, 3, 9, 3.0, 40,
                      np.empty(W, np.int32), np.empty(W, np.int32), np.empty(W, np.float32),
                      np.empty(W, np.uint16), z, z.copy(), z.copy(), z.copy(), 8, z.copy(),
                      *k._scratch_steps(27))
    (_tally_here if rows else _compact_here)()


def _prep_kernels() -> list:
    from gtcompile.cluster import _dbscan as k

    return [k._prep_rows]


def _compact_last() -> str | None:
    from gtcompile.cluster import _dbscan as k

    return None if jit.is_cached(k._compact) else COMPACT_CODE


def _tally_last() -> str | None:
    from gtcompile.cluster import _dbscan as k

    return None if jit.is_cached(k._row_tally) else TALLY_CODE


#: Per window kind (and table or rows): how its :class:`~gtcompile.jit.KernelSet`
#: splits the work with a helper; the reference semantics and min_pts > 1 compile in
#: this process alone.
_SPLITS = {
    ("1d", False): dict(helper_code=_row_helper, compile_here=_compact_and_span_modes_here,
                        helper_kernels=_row_kernels, helper_last=_compact_last,
                        early_code=ROW_CODE, early_last=COMPACT_CODE),
    ("1d", True): dict(helper_code=_row_helper, compile_here=_tally_and_span_modes_here,
                       helper_kernels=_row_kernels, helper_last=_tally_last,
                       early_code=ROW_CODE, early_last=TALLY_CODE),
    ("steps", False): dict(helper_code=_prep_helper, compile_here=_rows_steps_here,
                           helper_kernels=_prep_kernels, helper_last=_compact_last,
                           early_code=PREP_CODE, early_last=COMPACT_CODE),
    ("steps", True): dict(helper_code=_prep_helper,
                          compile_here=lambda: _rows_steps_here(rows=True),
                          helper_kernels=_prep_kernels, helper_last=_tally_last,
                          early_code=PREP_CODE, early_last=TALLY_CODE),
}


def kernel_set(params, rows: bool = False) -> jit.KernelSet:
    """The :class:`~gtcompile.jit.KernelSet` of clustering with ``params``
    (a :class:`~gtcompile.params.TableParams`) into a table, or (``rows``) into
    :class:`~gtcompile.table.RowModes` for a build
    (:func:`~gtcompile.cluster.window_modes_rows`; the reference semantics has no
    rows, so the same set as a table)."""
    kind = _kind(params)
    rows = bool(rows) and kind != "reference"
    key = ("cluster", kind, params.window, params.min_pts, params.semantics) + (
        ("rows",) if rows else ())
    got = _SETS.get(key)
    if got is None:
        got = _SETS[key] = jit.KernelSet(
            key=key, kernels=lambda: _kernels(params, rows),
            exercise=lambda: _exercise(params, rows), **_SPLITS.get((kind, rows), {}))
    return got


def ensure(params, notify=None, *, rows: bool = False) -> bool:
    """:func:`gtcompile.jit.ensure_kernels` of the clustering kernels alone."""
    return jit.ensure_kernels(kernel_set(params, rows), notify=notify)
