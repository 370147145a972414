"""glibc malloc settings for a process that builds: map-sized temporaries kept on the
heap (:func:`tune_malloc`), so that a build does not fault in and unmap the pages of
every 2 MiB buffer of every map.

By default glibc serves an allocation above its mmap threshold (128 KiB, raised only
to the size of the largest freed mapping) with a fresh ``mmap``: each page faults in
on first touch, and the mapping is returned to the system when freed. A loop whose
buffers are all the same size (a file's bytes, the decoded map) can stay on that path
for good: ~1,000 page faults per 540x960 map, 1.3-4.4 ms of CPU on the 2-core CI
VM (``benchmarks/bench_build.py``), a fifth to two thirds of what reading and
clustering the map cost. Whether a process lands there depends on what it allocated
before; Dask's nanny (``MALLOC_TRIM_THRESHOLD_=65536``) always does. The CLI's local build (``gtcompile build``, a process of its own) and
each Dask worker that runs a batch call :func:`tune_malloc`; the library's
:func:`gtcompile.build` leaves the calling process's malloc alone.
"""
from __future__ import annotations

__all__ = ["tune_malloc", "MALLOC_MMAP_THRESHOLD", "MALLOC_TRIM_THRESHOLD"]

#: The thresholds set: allocations up to MMAP come from the heap, and up to TRIM of
#: free heap is kept instead of being returned to the system after every sample.
MALLOC_MMAP_THRESHOLD = 32 << 20
MALLOC_TRIM_THRESHOLD = 128 << 20
_tuned: bool | None = None  # None: not tried yet in this process


def tune_malloc() -> bool:
    """Set :data:`MALLOC_MMAP_THRESHOLD` and :data:`MALLOC_TRIM_THRESHOLD` in this
    process (tried once; glibc only, elsewhere nothing). The process then keeps up
    to the latter of freed memory for reuse. Returns True when the settings took."""
    global _tuned
    if _tuned is not None:
        return _tuned
    _tuned = False
    try:
        import ctypes
        import ctypes.util

        try:
            libc = ctypes.CDLL("libc.so.6")  # no search (find_library runs ldconfig)
        except OSError:
            libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False  # not glibc
    m_trim_threshold, m_mmap_threshold = -1, -3
    ok = bool(mallopt(m_mmap_threshold, MALLOC_MMAP_THRESHOLD))
    ok = bool(mallopt(m_trim_threshold, MALLOC_TRIM_THRESHOLD)) and ok
    _tuned = ok
    return ok
