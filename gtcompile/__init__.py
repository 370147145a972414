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

from gtcompile.errors import *  # noqa: E402,F401,F403
from gtcompile.params import TableParams  # noqa: E402
from gtcompile.version import __version__  # noqa: E402,F401

__all__ = ["window_modes", "ModeTable", "TableParams", "FORMAT_VERSION", "io",
           "open_store", "build"]

#: The public names loaded on first use, and their homes. An up-to-date rebuild
#: (``gtcompile build`` on a complete store) needs none of them, and ``io`` imports
#: numpy (see :mod:`gtcompile.lazy`).
_LAZY = {"io": ("gtcompile.io", None), "ModeTable": ("gtcompile.table", "ModeTable"),
         "FORMAT_VERSION": ("gtcompile.table", "FORMAT_VERSION"),
         "window_modes": ("gtcompile.cluster", "window_modes"),
         "open_store": ("gtcompile.store", "open_store"),
         "build": ("gtcompile.pipeline.api", "build")}


def __getattr__(name):
    where = _LAZY.get(name)
    if where is None:
        raise AttributeError(f"module 'gtcompile' has no attribute {name!r}")
    import importlib

    module = importlib.import_module(where[0])
    value = module if where[1] is None else getattr(module, where[1])
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_LAZY))


class _Package(_types.ModuleType):
    """Importing the ``gtcompile.build`` submodule makes Python bind it as the
    package attribute ``build``, which would hide the ``gtcompile.build()``
    function; keep the function there (the module stays in ``sys.modules``)."""

    def __setattr__(self, name, value):
        if name == "build" and isinstance(value, _types.ModuleType) and hasattr(value, "build"):
            value = value.build
        super().__setattr__(name, value)


_sys.modules[__name__].__class__ = _Package
