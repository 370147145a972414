"""The kernels a build runs, compiled once per machine before its workers start.

A build clusters (:mod:`gtcompile.cluster.warmup` names the kernels of its window
and semantics) and encodes segments (:mod:`gtcompile.store.warmup`);
:func:`gtcompile.jit.ensure_kernels` compiles the cold ones into the shared cache
under a machine-wide lock and says so once ("compiling kernels, first run only").
"""
from __future__ import annotations

from gtcompile.params import TableParams


def ensure_build_kernels(params: TableParams, *, notify=None) -> bool:
    """Compile (or load) every kernel a build with ``params`` runs; True when some had
    to be compiled."""
    from gtcompile import jit

    return jit.ensure_kernels(*_sets(params), notify=notify)


def _sets(params: TableParams) -> tuple:
    """The kernel sets of a build: clustering into row buffers and encoding those
    (``"dbscan"``: ``process_sample`` encodes the rows), or into tables and encoding
    those (``"reference"``)."""
    from gtcompile.cluster import warmup as cluster_warmup
    from gtcompile.store import warmup as store_warmup

    rows = params.semantics == "dbscan"
    return cluster_warmup.kernel_set(params, rows=rows), store_warmup.kernel_set(rows=rows)


def start_build_helpers_early(params: TableParams) -> None:
    """On a first run (no warm stamp in the kernel cache), start the compile helpers
    of a build with ``params`` now, before this process has imported numba: they
    compile while it starts up, and :func:`ensure_build_kernels` adopts them. Pair
    with :func:`gtcompile.jit.stop_early` where the build ends."""
    from gtcompile import jit

    jit.start_early(*_sets(params))
