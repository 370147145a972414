"""What a build's store side compiles on a first run: the segment encoder's kernel
(``_fill_rows``, which encodes the clustering's row buffers; ``_fill_bands``, the
table encoder, for the reference semantics), as a :class:`gtcompile.jit.KernelSet`.
Its helper process
compiles it while the build's process compiles the clustering kernels
(``gtcompile.cluster.warmup``); the readers' decoders compile on first read, in the
reading process, and are not part of a build.
"""
from __future__ import annotations

from gtcompile import jit

__all__ = ["kernel_set", "ENCODER_CODE"]

#: What the helper process runs (:func:`_exercise` in a second process).
ENCODER_CODE = "from gtcompile.store.warmup import _exercise; _exercise()\n"
#: The same for the row encoder (:func:`_exercise_rows`).
ROWS_ENCODER_CODE = "from gtcompile.store.warmup import _exercise_rows; _exercise_rows()\n"


def _kernels() -> list:
    from gtcompile.store import _kernels as s

    return [s._fill_bands]


def _row_kernels() -> list:
    from gtcompile.store import _kernels as s

    return [s._fill_rows]


def _exercise_rows() -> None:
    """Encode hand-made row buffers (no clustering kernel) with the argument types of
    a build's (:class:`gtcompile.table.RowModes` of
    :func:`gtcompile.cluster.window_modes_rows`)."""
    import numpy as np

    from gtcompile.store._codec import encode_rows
    from gtcompile.table import RowModes, TableParams, TableTally

    ptr = np.array([0, 1, 1], np.int64)
    encode_rows(RowModes(np.ones((2, 4), bool), np.array([1], np.int32),
                         np.array([2], np.int32), np.array([10, 30], np.float32),
                         np.array([5, 4], np.uint16), np.zeros(2, np.int64),
                         np.zeros(2, np.int64), ptr * 2, TableTally(ptr, 2, (1, 0, 0), 5),
                         TableParams()))


def _exercise() -> None:
    """Encode a hand-made table (no clustering kernel) with the argument types of a
    build's tables: bool valid, int64 index and offsets, float32 means, uint16
    counts."""
    import numpy as np

    from gtcompile.store._codec import encode_table
    from gtcompile.table import ModeTable, TableParams

    encode_table(ModeTable(np.ones((2, 4), bool), np.array([1], np.int64),
                           np.array([0, 2], np.int64), np.array([10, 30], np.float32),
                           np.array([5, 4], np.uint16), TableParams(), None, check=False))


def _helper() -> str | None:
    from gtcompile.store import _kernels as s

    return None if jit.is_cached(s._fill_bands) else ENCODER_CODE


def _row_helper() -> str | None:
    from gtcompile.store import _kernels as s

    return None if jit.is_cached(s._fill_rows) else ROWS_ENCODER_CODE


_SET = jit.KernelSet(key=("store-encoder",), kernels=_kernels, exercise=_exercise,
                     helper_code=_helper, helper_kernels=_kernels, early_code=ENCODER_CODE)
_ROWS_SET = jit.KernelSet(key=("store-encoder", "rows"), kernels=_row_kernels,
                          exercise=_exercise_rows, helper_code=_row_helper,
                          helper_kernels=_row_kernels, early_code=ROWS_ENCODER_CODE)


def kernel_set(rows: bool = False) -> jit.KernelSet:
    """The :class:`~gtcompile.jit.KernelSet` of writing samples into a store: tables
    (``Store.put``, a build of the reference semantics), or (``rows``) a build's row
    buffers (:func:`gtcompile.store._codec.encode_rows`)."""
    return _ROWS_SET if rows else _SET
