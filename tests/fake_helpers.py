"""A stand-in for a compile helper process (``gtcompile.jit.start_helper`` returns a
``subprocess.Popen``): what ``jit`` calls on one, recorded."""
from __future__ import annotations


class FakeHelper:
    """A helper process that runs until killed (``done``: it has ended by itself)."""

    def __init__(self, done=False):
        self.killed = False
        self.done = done

    def poll(self):
        return 0 if self.killed or self.done else None

    def kill(self):
        self.killed = True

    def wait(self, timeout=None):
        return 0
