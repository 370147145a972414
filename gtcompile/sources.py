"""Sources: reading a dataset's files and telling whether they changed.

The file access and the provenance a build records for every source, local path or
fsspec URL (``s3://``, ``gs://``, ``memory://``, ...):

- :func:`open_regular` opens a local file only if it is a regular file (never a FIFO
  or a device); :func:`read_source` reads the object at a URL (one GET);
  :func:`read_text_file` and :func:`read_text_url` the text of a small file (a list
  file), local or at a URL, at most :data:`MAX_TEXT_BYTES`.
- Source stamps (change detection without reading a file): :func:`source_stamp` from
  ``os.stat`` or what ``fs.info``/``fs.ls`` report (:func:`remote_stamp`), compared
  with :func:`same_stamp`.
- Content hashes: :data:`HASH_ALGORITHM`, :func:`hash_bytes`, :func:`source_hash`,
  and what a provenance record holds (:func:`recorded_hash`, :func:`same_content`).
- :func:`url_fs`: the fsspec file system of a URL, with an error naming the extra to
  install.

The dataset trees that list a root (local folders, fsspec URLs) are in
:mod:`gtcompile.datasets.tree`.
"""
from __future__ import annotations

import datetime
import hashlib
import os
import stat

from gtcompile.errors import DatasetLayoutError, DisparityReadError
from gtcompile.locations import is_url, url_protocol

__all__ = ["is_url", "remote_stamp", "source_stamp", "same_stamp", "open_regular",
           "not_regular_reason", "missing_reason", "read_source", "read_text_url",
           "source_sha256", "source_hash", "hash_bytes", "recorded_hash", "same_content",
           "HASH_ALGORITHM", "HASH_ALGORITHMS", "url_fs", "fs_read_text", "read_text_file",
           "MAX_TEXT_BYTES", "READ_WHOLE", "read_and_hash"]

#: The gtcompile extra that installs the file system of a protocol.
EXTRAS = {"s3": "s3", "s3a": "s3", "gs": "gcs", "gcs": "gcs"}
#: ``fs.info`` fields tried, in order, for a source's modification time.
MTIME_FIELDS = ("mtime", "LastModified", "last_modified", "updated", "modified",
                "created", "ctime")
#: ``fs.info`` fields tried, in order, for a version tag of an object.
ETAG_FIELDS = ("ETag", "etag", "generation", "md5Hash", "version_id", "VersionId")
_HASH_CHUNK = 1 << 20
#: The most bytes a small text file read whole (a list file) may hold: a list of
#: every SceneFlow sample with its two images is about 10 MB. A bigger file (or a pipe
#: that goes on) is refused with an error instead of being read into memory.
MAX_TEXT_BYTES = 256 << 20
_BOM = b"\xef\xbb\xbf"


def _fsspec(what: str):
    try:
        import fsspec
    except ImportError:
        raise DatasetLayoutError(f"{what}: URLs need fsspec: pip install 'gtcompile[dask]' "
                                 f"(and s3fs / gcsfs for s3:// / gs://)") from None
    return fsspec


def url_fs(url: str, *, what: str = "dataset root"):
    """``(filesystem, native path)`` of ``url`` (:func:`fsspec.core.url_to_fs`).

    Raises
    ------
    DatasetLayoutError
        fsspec, or the file system of the URL's protocol, is not installed (the
        message names the extra to install), or fsspec does not know the protocol.
    """
    fsspec = _fsspec(f"{what} {url}")
    try:
        return fsspec.core.url_to_fs(url)
    except ImportError as e:
        proto = url_protocol(url)
        extra = EXTRAS.get(proto)
        how = (f"pip install 'gtcompile[{extra}]'" if extra else
               f"install the fsspec implementation of {proto}:// (e.g. adlfs for az://)")
        raise DatasetLayoutError(f"{what} {url}: the file system for {proto}:// is not "
                                 f"installed ({e}); {how}") from None
    except ValueError as e:
        raise DatasetLayoutError(f"{what} {url}: not a URL fsspec understands ({e})") from None



# --------------------------------------------------------------------------- stamps
def _as_ns(value) -> int | None:
    """Nanoseconds since the epoch from a float/int of seconds, a datetime or an ISO
    8601 string, to the microsecond; None when it is none of them."""
    if isinstance(value, bool) or value is None:
        return None
    if isinstance(value, (int, float)):  # seconds; kept to the microsecond, which a
        # float of seconds holds exactly (a datetime of the same time gives the same)
        return int(round(float(value) * 1e6)) * 1000
    if isinstance(value, str):
        try:
            value = datetime.datetime.fromisoformat(value.replace("Z", "+00:00"))
        except ValueError:
            return None
    if isinstance(value, datetime.datetime):
        if value.tzinfo is None:
            value = value.replace(tzinfo=datetime.timezone.utc)
        delta = value - datetime.datetime(1970, 1, 1, tzinfo=datetime.timezone.utc)
        return (delta.days * 86400 + delta.seconds) * 10**9 + delta.microseconds * 1000
    return None


def remote_stamp(info: dict) -> dict:
    """``{"size", "mtime_ns", "etag"}`` of an object from its ``fs.info`` entry.

    ``mtime_ns`` is the first of :data:`MTIME_FIELDS` that the file system reports
    (``mtime`` local/SFTP, ``LastModified`` S3, ``updated`` GCS, ``last_modified``
    Azure, ``created`` memory://), in nanoseconds; ``etag`` the first of
    :data:`ETAG_FIELDS` (S3's ``ETag``, GCS's ``generation``, ...) as a string.
    Either is None when the file system gives none of them; a source without both
    is then hashed on every build (its content hash decides).
    """
    mtime = None
    for f in MTIME_FIELDS:
        mtime = _as_ns(info.get(f))
        if mtime is not None:
            break
    etag = None
    for f in ETAG_FIELDS:
        v = info.get(f)
        if v not in (None, ""):
            etag = str(v)
            break
    size = info.get("size")
    return {"size": None if size is None else int(size), "mtime_ns": mtime, "etag": etag}


def source_stamp(path) -> dict:
    """``{"size", "mtime_ns", "etag"}`` of a source: ``os.stat`` for a local path
    (``etag`` None), :func:`remote_stamp` of ``fs.info`` for a URL.

    Raises
    ------
    OSError
        The source does not exist or cannot be reached (``FileNotFoundError`` for a
        missing one).
    """
    if not is_url(path):
        st = os.stat(path)
        return {"size": int(st.st_size), "mtime_ns": int(st.st_mtime_ns), "etag": None}
    fs, native = _open_fs(path)
    info = fs.info(native)
    if info.get("type") == "directory":
        raise IsADirectoryError(f"{path} is a directory")
    return remote_stamp(info)


def same_stamp(recorded: dict, stamp: dict) -> bool:
    """The provenance ``recorded`` names this exact source version: sizes equal,
    and the mtime and the etag equal wherever ``stamp`` has them (at least one)."""
    if recorded.get("size") != stamp.get("size"):
        return False
    known = False
    for f in ("mtime_ns", "etag"):
        if stamp.get(f) is not None:
            if recorded.get(f) != stamp[f]:
                return False
            known = True
    return known


def _open_fs(url: str):
    try:
        return url_fs(url, what="source")
    except DatasetLayoutError as e:
        raise OSError(str(e)) from None


def _file_kind(mode: int) -> str:
    for test, what in ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return what
    return f"not a regular file (mode {stat.filemode(mode)})"


def missing_reason(path) -> str:
    """Why a local ``path`` that ``os.stat`` did not find cannot be read: a symbolic
    link whose target does not exist (named, as the link holds it), or no file."""
    try:
        target = os.readlink(path)
    except OSError:
        return "no such file"
    return f"is a symbolic link to {target!r}, which does not exist"


def not_regular_reason(path) -> str | None:
    """Why the local ``path`` cannot be read as a regular file, judged after following
    links (a dataset tree's links are followed), or None when it can:
    :func:`missing_reason` where nothing is there, ``"is a directory"``, ``"is a FIFO,
    not a regular file; only regular files are read"`` (a device or a socket
    likewise), or ``"cannot open: <why>"``. Only a stat: nothing is opened."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return missing_reason(path)
    except OSError as err:
        return f"cannot open: {err.strerror or err}"
    return _mode_reason(st.st_mode)


def _mode_reason(mode: int) -> str | None:
    if stat.S_ISDIR(mode):
        return "is a directory"
    if not stat.S_ISREG(mode):
        return f"is {_file_kind(mode)}, not a regular file; only regular files are read"
    return None


def open_regular(path) -> int:
    """A read-only descriptor of ``path`` if it is a regular file, judged after
    following links, else :class:`DisparityReadError` with the reason
    (:func:`not_regular_reason`): a FIFO, a device or a socket is never opened for
    reading (it could block forever or never end)."""
    reason = not_regular_reason(path)
    if reason is not None:
        raise DisparityReadError(path, reason)
    try:  # non-blocking: if a FIFO replaced the file since the stat, open cannot hang
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)
                     | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise DisparityReadError(path, missing_reason(path)) from None
    except IsADirectoryError:
        raise DisparityReadError(path, "is a directory") from None
    except OSError as err:
        raise DisparityReadError(path, f"cannot open: {err.strerror or err}") from None
    reason = _mode_reason(os.fstat(fd).st_mode)
    if reason is not None:
        os.close(fd)
        raise DisparityReadError(path, reason)
    os.set_blocking(fd, True)
    return fd


def read_source(url: str) -> bytes:
    """All bytes of the object at ``url`` (one GET).

    Raises
    ------
    DisparityReadError
        The object is missing, a directory, or cannot be read (names the URL).
    """
    try:
        fs, native = url_fs(url, what="source")
    except DatasetLayoutError as e:
        raise DisparityReadError(url, str(e).split(": ", 1)[-1]) from None
    try:
        return bytes(fs.cat_file(native))
    except FileNotFoundError:
        raise DisparityReadError(url, "no such file") from None
    except IsADirectoryError:
        raise DisparityReadError(url, "is a directory, not a disparity file") from None
    except (OSError, ValueError) as e:  # permissions, network, credentials
        raise DisparityReadError(url, f"cannot read: {e}") from None


#: Content hash of the sources this version records (provenance ``hash_algorithm``
#: and ``hash``): XXH3-128, ~40 GB/s on one core here, against 1.5 GB/s for SHA-256
#: and 3.4 GB/s for BLAKE3 (benchmarks/bench_build.py prints it). Change detection
#: guards against accidents (an edited, re-exported or truncated file), not against
#: an adversary who controls the sources anyway; 128 bits keep accidental
#: collisions out of reach.
HASH_ALGORITHM = "xxh3-128"
#: Algorithms a recorded content hash may use: format 3.0 stores recorded sha256.
HASH_ALGORITHMS = ("xxh3-128", "sha256")


def _hasher(algorithm: str):
    if algorithm == "xxh3-128":
        import xxhash

        return xxhash.xxh3_128()
    if algorithm == "sha256":
        return hashlib.sha256()
    raise ValueError(f"unknown content hash algorithm {algorithm!r} (known: "
                     f"{', '.join(HASH_ALGORITHMS)})")


def hash_bytes(data, algorithm: str = HASH_ALGORITHM) -> str:
    """Hex content hash of ``data`` (bytes or any buffer; not copied)."""
    if algorithm == "xxh3-128":
        import xxhash

        return xxhash.xxh3_128_hexdigest(data)
    h = _hasher(algorithm)
    h.update(data)
    return h.hexdigest()


#: A local source up to this size is read into memory once, hashed and decoded from
#: those bytes (a 540x960 PFM is 2 MB); a bigger one is hashed in a streaming pass.
READ_WHOLE = 256 << 20


def read_and_hash(path, algorithm: str = HASH_ALGORITHM) -> tuple[bytes | None, str]:
    """``(bytes, hex content hash)`` of a source, read once: the object at a URL (one
    GET), or a local regular file (:func:`open_regular`) of at most :data:`READ_WHOLE`
    bytes; a bigger local file is hashed in a streaming pass and comes back as
    ``(None, hash)`` (the reader then reads it itself). Raises ``FileNotFoundError``
    for a missing local file, ``OSError`` for one that cannot be read and
    :class:`DisparityReadError` for one that is not a regular file or a URL that
    cannot be fetched."""
    if is_url(path):
        data = read_source(path)
        return data, hash_bytes(data, algorithm)
    if os.stat(path).st_size > READ_WHOLE:
        return None, source_hash(path, algorithm=algorithm)
    with open(open_regular(path), "rb") as f:  # never a FIFO or device
        data = f.read()
    return data, hash_bytes(data, algorithm)


def source_hash(path, data=None, algorithm: str = HASH_ALGORITHM) -> str:
    """Hex content hash of a source's bytes (``data`` if already read; a local path
    is hashed in 1 MiB chunks, a URL read with :func:`read_source`)."""
    if data is not None:
        return hash_bytes(data, algorithm)
    if is_url(path):
        return hash_bytes(read_source(path), algorithm)
    h = _hasher(algorithm)
    with open(open_regular(path), "rb") as f:  # a FIFO in its place is refused, not read
        while True:
            chunk = f.read(_HASH_CHUNK)
            if not chunk:
                break
            h.update(chunk)
    return h.hexdigest()


def source_sha256(path, data: bytes | None = None) -> str:
    """Hex sha256 of a source's bytes (what format 3.0 recorded; see
    :func:`source_hash`)."""
    return source_hash(path, data, "sha256")


def recorded_hash(provenance) -> tuple[str, str] | None:
    """``(algorithm, hex)`` of the content hash a provenance record holds: the
    ``hash_algorithm``/``hash`` pair this version writes, or the ``sha256`` of a
    format 3.0 record; None when it holds none (or an algorithm this version does
    not know, which then never matches)."""
    if not isinstance(provenance, dict):
        return None
    alg, value = provenance.get("hash_algorithm"), provenance.get("hash")
    if isinstance(alg, str) and isinstance(value, str) and alg in HASH_ALGORITHMS:
        return alg, value
    value = provenance.get("sha256")
    if isinstance(value, str):
        return "sha256", value
    return None


def same_content(path, provenance) -> bool | None:
    """Whether the source at ``path`` still has the content hash its provenance
    records, computed with the recorded algorithm (a 3.0 record is checked with
    SHA-256); None when the record holds no usable hash. Raises what reading does."""
    rec = recorded_hash(provenance)
    if rec is None:
        return None
    return source_hash(path, algorithm=rec[0]) == rec[1]


def _too_big(what: str, loc, limit: int, size: int | None = None) -> DatasetLayoutError:
    have = f"is {size} bytes, more" if size is not None else "holds more"
    return DatasetLayoutError(f"{what} {loc} {have} than {limit} bytes "
                              f"(gtcompile.sources.MAX_TEXT_BYTES)")


def _text(data, loc, what: str) -> str:
    """``data`` decoded as UTF-8, a leading byte order mark (which some editors write)
    dropped rather than made part of the first line."""
    mv = memoryview(data)
    if mv[:3] == _BOM:
        mv = mv[3:]
    try:
        return str(mv, "utf-8")
    except UnicodeDecodeError as err:
        raise DatasetLayoutError(f"{what} {loc} is not UTF-8 text: {err}") from None


def fs_read_text(fs, native: str, loc: str, what: str) -> str:
    """The UTF-8 text of the small file ``native`` of ``fs`` (a list file), named
    ``loc`` in errors (:class:`DatasetLayoutError`): at most :data:`MAX_TEXT_BYTES`
    (no more is fetched), a leading UTF-8 byte order mark dropped."""
    limit = MAX_TEXT_BYTES
    try:
        data = fs.cat_file(native, start=0, end=limit + 1)
    except FileNotFoundError:
        raise DatasetLayoutError(f"{what} {loc} does not exist") from None
    except IsADirectoryError:
        raise DatasetLayoutError(f"{what} {loc} is a directory") from None
    except (OSError, ValueError) as e:
        raise DatasetLayoutError(f"cannot read {what} {loc}: {e}") from None
    if len(data) > limit:
        raise _too_big(what, loc, limit)
    return _text(data, loc, what)


def _text_mode_reason(mode: int) -> str | None:
    """Why a file of ``mode`` is no text file to read whole: a directory, a device or
    a socket (a regular file and a pipe are read)."""
    if stat.S_ISDIR(mode):
        return "is a directory"
    if not (stat.S_ISREG(mode) or stat.S_ISFIFO(mode)):
        return (f"is {_file_kind(mode)}, not a regular file or a pipe; only those are "
                f"read")
    return None


def read_text_file(path, what: str) -> str:
    """The UTF-8 text of the small local file ``path`` (a list file), named ``what``
    in errors.

    A regular file or a pipe (a FIFO, a shell's ``<(...)``) is read, never a device
    (``/dev/zero`` would never end) or a socket, judged after following links. A pipe
    is opened without blocking, so a FIFO that nobody writes to reads as empty instead
    of hanging; one with a writer is read to its end. At most :data:`MAX_TEXT_BYTES`
    are read; a leading UTF-8 byte order mark is dropped.

    Raises
    ------
    DatasetLayoutError
        The file is missing, a directory, a device or a socket, larger than
        :data:`MAX_TEXT_BYTES`, not UTF-8, or cannot be read (one line naming it).
    """
    limit = MAX_TEXT_BYTES
    try:
        st = os.stat(path)
    except FileNotFoundError:
        why = missing_reason(path)
        raise DatasetLayoutError(f"{what} {path} "
                                 f"{'does not exist' if why == 'no such file' else why}") \
            from None
    except OSError as err:
        raise DatasetLayoutError(f"cannot read {what} {path}: {err.strerror or err}") \
            from None
    reason = _text_mode_reason(st.st_mode)
    if reason is not None:
        raise DatasetLayoutError(f"{what} {path} {reason}")
    if stat.S_ISREG(st.st_mode) and st.st_size > limit:
        raise _too_big(what, path, limit, st.st_size)
    try:  # non-blocking: a FIFO without a writer opens at once (and then reads EOF)
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0)
                     | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise DatasetLayoutError(f"{what} {path} does not exist") from None
    except OSError as err:
        raise DatasetLayoutError(f"cannot read {what} {path}: {err.strerror or err}") \
            from None
    try:
        reason = _text_mode_reason(os.fstat(fd).st_mode)  # replaced since the stat?
        if reason is not None:
            raise DatasetLayoutError(f"{what} {path} {reason}")
        os.set_blocking(fd, True)  # a pipe with a writer: wait for its data
        buf = bytearray()
        while len(buf) <= limit:
            chunk = os.read(fd, min(limit + 1 - len(buf), 1 << 20))
            if not chunk:
                break
            buf += chunk
    except OSError as err:
        raise DatasetLayoutError(f"cannot read {what} {path}: {err.strerror or err}") \
            from None
    finally:
        os.close(fd)
    if len(buf) > limit:
        raise _too_big(what, path, limit)
    return _text(buf, path, what)


def read_text_url(url: str, what: str) -> str:
    """UTF-8 text of a file at a URL (a ``--list`` file at a URL)."""
    fs, native = url_fs(url, what=what)
    return fs_read_text(fs, native, url, what)
