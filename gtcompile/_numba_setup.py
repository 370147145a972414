"""Alias for other branches; removed after merge: the numba set-up moved to the public
:mod:`gtcompile.jit` (FASTMATH, configure, the first-run machinery), the clustering
warm-up to :mod:`gtcompile.cluster.warmup` and the store's to
:mod:`gtcompile.store.warmup`. A build's compile step is
``gtcompile.jit.ensure_kernels(cluster.warmup.kernel_set(params),
store.warmup.kernel_set(), notify=...)``, which :func:`ensure_kernels` below spells
the 0.4 way.
"""
from __future__ import annotations

from gtcompile.jit import COMPILING_MESSAGE, FASTMATH, configure  # noqa: F401
from gtcompile.jit import is_cached as _cached  # noqa: F401


def _sets(params, store: bool) -> list:
    from gtcompile.cluster import warmup as cluster_warmup

    sets = [cluster_warmup.kernel_set(params)]
    if store:
        from gtcompile.store import warmup as store_warmup

        sets.append(store_warmup.kernel_set())
    return sets


def _build_kernels(params, *, store: bool = True) -> list:
    return [k for s in _sets(params, store) for k in s.kernels()]


def kernels_cold(params, *, store: bool = True) -> bool:
    from gtcompile import jit

    return jit.kernels_cold(*_sets(params, store))


def ensure_kernels(params, *, store: bool = True, notify=None) -> bool:
    from gtcompile import jit

    return jit.ensure_kernels(*_sets(params, store), notify=notify)
