"""The mode store: many samples' :class:`~gtcompile.ModeTable`\\ s in one Zarr v3 directory
or one HDF5 file, keyed by the disparity file's path relative to the dataset root.

Reading::

    with gtcompile.open_store("sceneflow.zarr") as store:
        store.keys()                                   # sorted sample keys
        table = store.read(key, crop=(0, 288, 0, 576))  # reads only the crop's chunks
        store.verify(key)                               # checksum + invariants

Writing (one writer at a time; crash-safe commits)::

    with gtcompile.open_store("sceneflow.zarr", "a", params=TableParams(window=(1, 9))) as w:
        w.put(key, table, {"source_sha256": ...})
        w.flush()                                      # durable from here on

Encoding elsewhere (a build worker thread)::

    enc = encode_sample(key, table, prov, w.params, codec=chunk_codec(w.backend))
    w.put_encoded(enc)                                 # no encoding in the writer

Distributed builds: :func:`write_part` in the workers, :meth:`StoreWriter.commit_part`
in the client. The on-disk format is specified in ``docs/format.md``; what a backend
must do, in ``gtcompile/store/_backend.py``.

Locations: :func:`parse_location` (local path or fsspec URL), :func:`store_exists` and
:func:`bytes_on_disk` answer the build's questions about a store location before one
is opened; an HDF5 store at a URL is refused with :data:`HDF5_URL_MESSAGE`.
"""
from gtcompile.store._codec import sample_checksum
from gtcompile.store._keys import validate_key
from gtcompile.store._parts import ChunkCodec, EncodedSample, encode_sample
from gtcompile.store._store import (PartInfo, Store, StoreWriter, bytes_on_disk, chunk_codec,
                                    open_store, store_exists, write_part)

__all__ = ["open_store", "Store", "StoreWriter", "write_part", "PartInfo", "sample_checksum",
           "validate_key", "chunk_codec", "ChunkCodec", "EncodedSample", "encode_sample",
           "parse_location", "HDF5_URL_MESSAGE", "store_exists", "bytes_on_disk"]

#: Loaded on first use: the fsspec side (``_remote``), which a local store never needs.
_REMOTE_NAMES = ("parse_location", "HDF5_URL_MESSAGE")


def __getattr__(name):
    if name not in _REMOTE_NAMES:
        raise AttributeError(f"module 'gtcompile.store' has no attribute {name!r}")
    from gtcompile.store import _remote

    value = getattr(_remote, name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_REMOTE_NAMES))
