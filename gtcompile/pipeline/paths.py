"""Where a build reads and writes: the store's location, the dataset root, and a
source's path relative to it (as the provenance records them)."""
from __future__ import annotations

import os

from gtcompile.errors import BuildError
from gtcompile.locations import is_url, names_hdf5

__all__ = ["store_location", "dataset_root"]


def store_location(store) -> str:
    """``store`` as :func:`gtcompile.open_store` takes it: a local path (``file://``
    URLs become their path) or an fsspec URL (``s3://``, ``gs://``, ``memory://``,
    ...). An HDF5 store at a URL is refused."""
    if not is_url(store):
        return os.fspath(store)
    from gtcompile.store import HDF5_URL_MESSAGE, parse_location

    remote, where = parse_location(store)
    if remote and names_hdf5(where):
        raise BuildError(HDF5_URL_MESSAGE.format(url=where))
    return os.fspath(where)


def dataset_root(root) -> str:
    """A dataset root as a build records it: the absolute local path (a ``file://``
    URL becomes its path), or the URL (no trailing ``/``) of a root on a remote
    fsspec file system (``s3://``, ``gs://``, ``memory://``, ...).

    Raises
    ------
    DatasetLayoutError
        fsspec, or the file system of the URL's protocol, is not installed (the
        message names the extra, e.g. ``pip install 'gtcompile[s3]'``).
    """
    if not is_url(root):
        return os.fspath(root)
    from gtcompile.datasets import split_root

    _remote, where = split_root(root)
    return where


def _relpath(path, root) -> str:
    path, root = os.fspath(path), os.fspath(root)
    if is_url(root):  # a source at a URL is ROOT/<relative path>
        base = root.rstrip("/") + "/"
        return path[len(base):] if path.startswith(base) else path
    return os.path.relpath(path, root).replace(os.sep, "/")


def _relpath_under(root):
    """``lambda path: _relpath(path, root)`` for the many sources below one ``root``
    (a build's plan): a normalised absolute path under the local root is cut at the
    root's length instead of being made absolute and split again for each source (what
    :func:`os.path.relpath` does, and would give the same for those); any other path
    takes :func:`_relpath`."""
    root = os.fspath(root)
    if is_url(root):
        return lambda path: _relpath(path, root)
    base = os.path.abspath(root)
    prefix = base if base.endswith(os.sep) else base + os.sep
    cut = len(prefix)
    normpath, sep = os.path.normpath, os.sep

    def rel(path) -> str:
        p = os.fspath(path)
        # (p[cut] != sep: under the root "/", "//a" is normal but not "/" + "/a")
        if p.startswith(prefix) and len(p) > cut and p[cut] != sep and normpath(p) == p:
            return p[cut:] if sep == "/" else p[cut:].replace(sep, "/")
        return _relpath(p, root)

    return rel


def _root_text(root) -> str:
    """A root as the provenance records it: absolute path, or the URL."""
    root = os.fspath(root)
    return root.rstrip("/") if is_url(root) else os.path.abspath(root)
