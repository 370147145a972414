"""A Ctrl-C that reaches the command it interrupts (``build`` and ``export``).

Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT arrives.
When that is inside a weakref callback or a ``__del__``, the exception is printed
("Exception ignored in ...") and dropped, and the command runs on to its end as if no
Ctrl-C had come: an export of 160 maps, interrupted after its third, exited 0 with
all 160 written. :func:`interrupt_guard` records every SIGINT; at each progress event
(one per sample, in the main thread, where the library commits what it built and
re-raises) it raises again one that was dropped, and it keeps the dropped one's
traceback off the terminal.
"""
from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator

__all__ = ["InterruptGuard", "interrupt_guard"]


class InterruptGuard:
    """What :func:`interrupt_guard` yields: ``pending`` is True once a SIGINT came."""

    def __init__(self):
        self.pending = False

    def _on_sigint(self, signum, frame) -> None:
        self.pending = True
        raise KeyboardInterrupt

    def check(self) -> None:
        """Raise ``KeyboardInterrupt`` if a SIGINT came (main thread only)."""
        if self.pending and threading.current_thread() is threading.main_thread():
            raise KeyboardInterrupt

    def wrap(self, progress: Callable | None) -> Callable:
        """A progress callback that first raises a pending interrupt, then calls
        ``progress`` (if any): the library calls it after every sample."""
        def call(event) -> None:
            self.check()
            if progress is not None:
                progress(event)
        return call


@contextlib.contextmanager
def interrupt_guard() -> Iterator[InterruptGuard]:
    """Within: SIGINT raises ``KeyboardInterrupt`` as usual and is also recorded, and a
    ``KeyboardInterrupt`` dropped as unraisable is not printed (the guard's
    :meth:`~InterruptGuard.check` raises it again). Outside the main thread, or where
    SIGINT does not have Python's default handler (ignored, or someone else's), nothing
    is changed."""
    guard = InterruptGuard()
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield guard
        return
    old_hook = sys.unraisablehook

    def hook(unraisable) -> None:
        if isinstance(unraisable.exc_value, KeyboardInterrupt):
            guard.pending = True  # raised again at the next check
            return
        old_hook(unraisable)

    signal.signal(signal.SIGINT, guard._on_sigint)
    sys.unraisablehook = hook
    try:
        yield guard
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.unraisablehook = old_hook
