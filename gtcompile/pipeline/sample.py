"""One sample of a build: :func:`process_sample` reads, hashes, clusters and encodes
it, and returns a :class:`SampleResult`. Pure (no store access), so any executor runs it."""
from __future__ import annotations

import dataclasses
import datetime
import os
import time
from typing import Any

from gtcompile.lazy import on_first_use
from gtcompile.errors import GtcompileError
from gtcompile.locations import is_url
from gtcompile.pipeline.paths import _relpath, _root_text
from gtcompile.table import ModeTable, TableParams
from gtcompile.version import __version__

np = on_first_use("numpy", globals(), "np")

__all__ = ["process_sample", "SampleResult", "file_sha256"]


@dataclasses.dataclass
class SampleResult:
    """What :func:`process_sample` returns for one sample (picklable).

    Attributes
    ----------
    key, path : str
        The sample's store key and source file.
    table : ModeTable or None
        The mode table (without the disparity), None on failure or refresh, or when
        it was encoded for the store (``encoded``).
    encoded : gtcompile.store.EncodedSample or None
        The table encoded and compressed for a store (``process_sample(codec=...)``),
        ready for :meth:`StoreWriter.put_encoded`; None otherwise.
    provenance : dict or None
        Source key/path, size, mtime_ns, hash_algorithm and hash (the content
        hash, ``"xxh3-128"``), gtcompile version, built_at (UTC
        ISO), params and sample fields; None on failure.
    error : str or None
        ``"<path>: <reason>"`` when the sample could not be read or clustered.
    refreshed : bool
        The source was touched but its content hash equals the stored one: only the
        provenance needs rewriting, no table was computed.
    pixels, valid, over_max : int
        ``H * W``; valid pixels; pixels dropped only because ``d >= max_disp``.
    hist : (4,) int
        Valid pixels with K = 1, 2, 3, >= 4 modes.
    seconds : float
        Time spent on this sample.
    """

    key: str
    path: str
    table: ModeTable | None = None
    encoded: Any = None
    provenance: dict | None = None
    error: str | None = None
    refreshed: bool = False
    pixels: int = 0
    valid: int = 0
    over_max: int = 0
    hist: tuple = (0, 0, 0, 0)
    seconds: float = 0.0

    @property
    def ok(self) -> bool:
        return self.error is None


def _failure(sample, exc: BaseException) -> SampleResult:
    path = os.fspath(sample.path)
    if isinstance(exc, FileNotFoundError) and not is_url(path):
        from gtcompile.sources import missing_reason

        msg = f"{path}: {missing_reason(path)}"
    elif isinstance(exc, OSError):
        reason = exc.strerror or str(exc)
        msg = f"{path}: cannot read ({reason})"
    else:
        msg = str(exc)
        if path not in msg:
            msg = f"{path}: {msg}"
    return SampleResult(key=sample.key, path=path, error=msg)


#: Local sources up to this size are read into memory once, hashed and decoded from
#: those bytes (a 540x960 PFM is 2 MB); larger ones are hashed in a streaming pass.
_READ_WHOLE = 256 << 20


def process_sample(sample, params: TableParams, *, root=None, expect_hash=None,
                   num_threads: int | None = None, options: dict | None = None,
                   codec=None, expect_sha256: str | None = None) -> SampleResult:
    """Read, hash and cluster one sample. Pure (no store access); never raises for a
    broken source, which comes back as ``SampleResult.error``.

    Parameters
    ----------
    sample : gtcompile.datasets.Sample
    params : TableParams
    root : path, optional
        Dataset root; the provenance records the source relative to it.
    expect_hash : (algorithm, hex), optional
        The stored content hash of a source whose size/mtime changed
        (:func:`gtcompile.sources.recorded_hash` of its provenance). If the file still
        hashes to it (with that algorithm: a format 3.0 record is SHA-256), no
        clustering is done (``refreshed=True``) and the provenance is rewritten with
        this version's hash.
    expect_sha256 : str, optional
        Same as ``expect_hash=("sha256", expect_sha256)`` (the 0.3 spelling).
    num_threads : int, optional
        Numba threads for :func:`gtcompile.window_modes` (None: all).
    options : dict, optional
        Discovery options recorded in the provenance (``kitti_gt``, ...).
    codec : gtcompile.store.ChunkCodec, optional
        Encode and compress the table for a store written with this codec
        (:func:`gtcompile.store.chunk_codec`): the result then carries ``encoded``
        instead of ``table``.

    Returns
    -------
    SampleResult
    """
    from gtcompile.sources import HASH_ALGORITHM, hash_bytes, open_regular, source_hash

    t0 = time.perf_counter()
    path = os.fspath(sample.path)
    if expect_hash is None and expect_sha256 is not None:
        expect_hash = ("sha256", expect_sha256)
    data = None
    old = None  # the source hashed with the algorithm of an older record
    if is_url(path):  # a source at a URL: stamp, then one GET for hash and decoding
        from gtcompile.sources import read_source, source_stamp
        try:
            stamp = source_stamp(path)
            data = read_source(path)
        except (OSError, GtcompileError) as e:
            return _failure(sample, e)
        size, mtime_ns = stamp["size"], stamp["mtime_ns"]
    else:
        try:
            st = os.stat(path)
            if st.st_size <= _READ_WHOLE:  # read once: hashed and decoded from these bytes
                with open(open_regular(path), "rb") as f:  # never a FIFO or device
                    data = f.read()
            else:
                digest = source_hash(path)
                if expect_hash is not None and expect_hash[0] != HASH_ALGORITHM:
                    old = source_hash(path, algorithm=expect_hash[0])
        except (OSError, ValueError) as e:
            return _failure(sample, e)
        size, mtime_ns, stamp = int(st.st_size), int(st.st_mtime_ns), None
    if data is not None:
        digest = hash_bytes(data)
        if expect_hash is not None and expect_hash[0] != HASH_ALGORITHM:
            try:
                old = hash_bytes(data, expect_hash[0])
            except ValueError:
                old = None
    if expect_hash is not None and expect_hash[0] == HASH_ALGORITHM:
        old = digest
    prov = {
        "key": sample.key,
        "source": _relpath(path, root) if root is not None else path,
        "root": None if root is None else _root_text(root),
        "size": size,
        "mtime_ns": mtime_ns,
        "hash_algorithm": HASH_ALGORITHM,
        "hash": digest,
        "gtcompile_version": _version(),
        "built_at": _utc_now(),
        "params": params.to_dict(),
        "sample": _sample_fields(sample),
        "options": dict(options or {}),
    }
    if stamp is not None and stamp.get("etag") is not None:
        prov["etag"] = stamp["etag"]
    if expect_hash is not None and old == expect_hash[1]:
        return SampleResult(key=sample.key, path=path, provenance=prov, refreshed=True,
                            seconds=time.perf_counter() - t0)
    from gtcompile.cluster import window_modes_rows, window_modes_tallied
    from gtcompile.datasets import load_disparity
    try:
        d = np.asarray(load_disparity(sample, data=data))
        del data
        if d.ndim != 2:
            raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
        kw = dict(window=params.window, eps=params.eps, min_pts=params.min_pts,
                  max_disp=params.max_disp, semantics=params.semantics,
                  num_threads=num_threads)
        # for a store, the row pass's buffers are encoded where they are (no compacted
        # table); a map they cannot hold in one block, and the reference semantics,
        # go through a table
        table = window_modes_rows(d, **kw) if codec is not None else None
        if table is not None:
            tally = table.tally
        else:
            table, tally = window_modes_tallied(d, **kw)
    except (GtcompileError, OSError, ValueError) as e:
        return _failure(sample, e)
    H, W = d.shape
    valid = int(np.count_nonzero(table.valid))
    over = 0
    # finite values >= max_disp (NaN compares False); none where every pixel is valid
    # (most SceneFlow maps), so no pass over the map there
    if params.max_disp is not None and valid < H * W:
        over = int(np.count_nonzero(d >= params.max_disp))
        if over:  # a second pass over the map only where some value is that large
            over -= int(np.count_nonzero(d == np.inf))
    ge = tally.k_ge  # kept pixels with K >= 2, >= 3, >= 4
    multi = (ge[0] - ge[1], ge[1] - ge[2], ge[2])
    hist = (valid - ge[0],) + multi  # plain pixels and kept ones with K = 1 are uni-modal
    encoded = None
    if codec is not None:
        from gtcompile.store import encode_sample

        encoded = encode_sample(sample.key, table, prov, params, codec=codec, tally=tally)
        table = None
    else:  # the disparity is not shipped back
        table = ModeTable(table.valid, table.index, table.offsets, table.mu, table.count,
                          table.params, None, check=False)
    return SampleResult(key=sample.key, path=path, table=table, encoded=encoded, provenance=prov,
                        pixels=H * W, valid=valid, over_max=over, hist=hist,
                        seconds=time.perf_counter() - t0)


def _utc_now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _version() -> str:
    return __version__


def _sample_fields(sample) -> dict[str, Any]:
    """JSON-able description of a sample (paths made relative to nothing: kept out)."""
    out = {}
    for name in ("dataset", "view", "subset", "split", "sparse", "other_view_key"):
        v = getattr(sample, name, None)
        if v is None or isinstance(v, (str, int, float, bool)):
            out[name] = v
        else:
            out[name] = str(v)
    return out


def file_sha256(path) -> str:
    """Hex sha256 of a file's bytes (a local path, streamed; or a URL: the object is
    read)."""
    from gtcompile.sources import source_sha256

    return source_sha256(path)
