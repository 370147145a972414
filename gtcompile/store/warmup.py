"""What a build's store side compiles on a first run: the segment encoder's kernel
(``_fill_bands``), as a :class:`gtcompile.jit.KernelSet`. Its helper process
compiles it while the build's process compiles the clustering kernels
(``gtcompile.cluster.warmup``); the readers' decoders compile on first read, in the
reading process, and are not part of a build.
"""
from __future__ import annotations

from gtcompile import jit

__all__ = ["kernel_set", "ENCODER_CODE"]

#: What the helper process runs (:func:`_exercise` in a second process).
ENCODER_CODE = "from gtcompile.store.warmup import _exercise; _exercise()\n"


def _kernels() -> list:
    from gtcompile.store import _kernels as s

    return [s._fill_bands]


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


_SET = jit.KernelSet(key=("store-encoder",), kernels=_kernels, exercise=_exercise,
                     helper_code=_helper, helper_kernels=_kernels, early_code=ENCODER_CODE)


def kernel_set() -> jit.KernelSet:
    """The :class:`~gtcompile.jit.KernelSet` of writing samples into a store."""
    return _SET
