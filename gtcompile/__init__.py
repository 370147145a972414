"""gtcompile: offline precompiler of ADL multi-modal ground-truth distributions.

Typical use::

    import gtcompile
    d = gtcompile.io.read_disparity("disp0GT.pfm")
    table = gtcompile.window_modes(d, window=(1, 9), eps=3.0)
    table.num_modes()        # (H, W) uint8: 0 invalid, 1 uni-modal, K otherwise

The core library needs numpy and numba only; ``gtcompile.torch`` (the loss) needs
the ``torch`` extra.
"""
import sys as _sys
import types as _types

from gtcompile import jit as _jit

_jit.configure()

from gtcompile import io  # noqa: E402
from gtcompile.errors import *  # noqa: E402,F401,F403
from gtcompile.table import FORMAT_VERSION, ModeTable, TableParams  # noqa: E402
from gtcompile.cluster import window_modes  # noqa: E402
from gtcompile.version import __version__  # noqa: E402,F401

__all__ = ["window_modes", "ModeTable", "TableParams", "FORMAT_VERSION", "io",
           "open_store", "build"]


def __getattr__(name):
    # the store and build layers import zarr/h5py; load them on first use only
    if name == "open_store":
        from gtcompile.store import open_store
        return open_store
    if name == "build":
        from gtcompile.build import build
        return build
    raise AttributeError(f"module 'gtcompile' has no attribute {name!r}")


class _Package(_types.ModuleType):
    """Importing the ``gtcompile.build`` submodule makes Python bind it as the
    package attribute ``build``, which would hide the ``gtcompile.build()``
    function; keep the function there (the module stays in ``sys.modules``)."""

    def __setattr__(self, name, value):
        if name == "build" and isinstance(value, _types.ModuleType) and hasattr(value, "build"):
            value = value.build
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
