"""The 0.4 home of :mod:`gtcompile.sources` and of the dataset trees
(:mod:`gtcompile.datasets.tree`)."""
# alias for other branches; removed after merge
from gtcompile.datasets.tree import RemoteTree, join, split_root  # noqa: F401
from gtcompile.locations import is_url  # noqa: F401
from gtcompile.sources import (  # noqa: F401
    EXTRAS, ETAG_FIELDS, HASH_ALGORITHM, HASH_ALGORITHMS, MTIME_FIELDS, fs_read_text,
    hash_bytes, open_regular, read_source, read_text_url, recorded_hash, remote_stamp,
    same_content, same_stamp, source_hash, source_sha256, source_stamp, url_fs)

__all__ = ["is_url", "split_root", "RemoteTree", "remote_stamp", "source_stamp",
           "read_source", "source_sha256", "source_hash", "hash_bytes", "recorded_hash",
           "same_content", "HASH_ALGORITHM", "url_fs", "join"]
