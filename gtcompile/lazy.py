"""Imports deferred to first use, for the modules an up-to-date rebuild loads.

``gtcompile build`` on a complete store only lists the sources, stats them and reads
the store's manifest and part metadata (JSON): it needs no numpy. numpy alone costs
about 0.2 s CPU to import, more than the rest of such a rebuild together, so the
modules on that path (tables, the store, the pipeline) write::

    from gtcompile.lazy import on_first_use

    np = on_first_use("numpy", globals(), "np")

in place of ``import numpy as np``. The first ``np.<attribute>`` imports numpy and
binds the module itself to ``np`` in those globals, so every later use is the plain
module (no indirection on hot paths). Not for modules with numba-jitted functions:
numba resolves their globals itself and needs the real module.
"""
from __future__ import annotations

import importlib
import sys

__all__ = ["on_first_use"]


class _OnFirstUse:
    """Stands for module ``name`` in ``namespace[alias]`` until its first attribute
    is read (thread-safe: the import system serialises the import, and binding the
    module twice is harmless)."""

    __slots__ = ("_name", "_namespace", "_alias")

    def __init__(self, name: str, namespace: dict, alias: str):
        self._name = name
        self._namespace = namespace
        self._alias = alias

    def __getattr__(self, attr: str):
        module = importlib.import_module(self._name)
        if self._namespace.get(self._alias) is self:
            self._namespace[self._alias] = module
        return getattr(module, attr)

    def __repr__(self) -> str:
        return f"<module {self._name!r}, imported on first use>"


def on_first_use(name: str, namespace: dict, alias: str):
    """Module ``name`` for ``namespace[alias] = on_first_use(name, namespace, alias)``:
    the module itself if it is imported already, else a stand-in that imports it on
    its first attribute access and then replaces itself by the module in
    ``namespace``."""
    module = sys.modules.get(name)
    if module is not None:
        return module
    return _OnFirstUse(name, namespace, alias)
