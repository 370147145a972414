"""Locations: whether a path is an fsspec URL, which protocols are local, and which
store backend a store's name selects.

The one home of these rules for the dataset side (:mod:`gtcompile.datasets`), the store
(:mod:`gtcompile.store`) and the build. Light on purpose: it imports neither fsspec
nor a store backend.
"""
from __future__ import annotations

from typing import NamedTuple

__all__ = ["LOCAL_PROTOCOLS", "STORE_BACKENDS", "HDF5_SUFFIXES", "is_url", "url_protocol",
           "LocationParts", "split_location", "names_hdf5", "store_format"]

#: Protocols whose URLs are local paths (``file://``).
LOCAL_PROTOCOLS = ("file", "local")
#: The store backends, by the name ``format=`` takes.
STORE_BACKENDS = ("zarr", "hdf5")
#: A new store whose name ends with one of these (any case) is an HDF5 file.
HDF5_SUFFIXES = (".h5", ".hdf5")


def is_url(path) -> bool:
    """True for a string that fsspec would read as a URL (``proto://...`` or a
    ``::`` chain)."""
    return isinstance(path, str) and ("://" in path or "::" in path)


class LocationParts(NamedTuple):
    """What :func:`split_location` reads from a location."""

    #: a URL (``proto://...`` or a ``::`` chain), not a plain path
    url: bool
    #: the protocol of the URL's first link as written (``"S3"`` for ``S3://b/k``);
    #: ``""`` for a plain path
    protocol: str
    #: the URL chains file systems (``simplecache::s3://...``)
    chained: bool


def split_location(path) -> LocationParts:
    """The parts of a location (a path or an fsspec URL): whether it is a URL, its
    first link's protocol as written, and whether it is a ``::`` chain.

    The one parser of locations: the store (:func:`gtcompile.store.parse_location`)
    and the dataset side each decide from these parts what is local, with their own
    rule for the protocol's case and their own error. The protocol is what fsspec's
    ``get_protocol`` gives: the text before the first ``::`` or ``://``.
    """
    if not is_url(path):
        return LocationParts(False, "", False)
    head = path.split("::", 1)[0]
    protocol = head.split("://", 1)[0] if "://" in head else head
    return LocationParts(True, protocol, "::" in path)


def url_protocol(url: str) -> str:
    """The protocol of ``url``'s first link, lower-case (``"s3"`` for ``S3://b/k``;
    ``""`` for a plain path)."""
    return split_location(url).protocol.lower()


def names_hdf5(path) -> bool:
    """``str(path)`` (a string, URL or path object) ends with an HDF5 suffix."""
    return str(path).lower().endswith(HDF5_SUFFIXES)


def store_format(path, format: str | None = None) -> str:
    """The store backend for ``path``: ``format`` if given, else ``"hdf5"`` for a
    ``.h5``/``.hdf5`` suffix and ``"zarr"`` otherwise."""
    if format is not None:
        if format not in STORE_BACKENDS:
            raise ValueError(f"format must be 'zarr' or 'hdf5', got {format!r}")
        return format
    return "hdf5" if names_hdf5(path) else "zarr"
