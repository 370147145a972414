"""Disparity readers and writers: PFM (SceneFlow, Middlebury), KITTI 16-bit PNG, ``.npy``.

Reading
-------
:func:`read_disparity` returns a float32 ``(H, W)`` array in pixels of disparity,
with every invalid pixel as NaN:

* **PFM** (``Pf`` one channel, ``PF`` three channels of which the first is
  returned), either byte order (a negative scale means little endian; the
  magnitude of the scale is ignored), rows stored bottom-to-top as the format
  says. Any non-finite value (Middlebury's ``inf`` holes) becomes NaN.
* **16-bit grayscale PNG** (KITTI): ``value / 256``; ``0`` becomes NaN. The
  compressed image data must inflate to exactly the rows the header names
  (interlaced or not): more is "trailing data", never silently cut off.
  Ancillary chunks (text, ICC profiles, ...) are checked (CRC) but not decoded.
* **.npy**: a 2-D integer or floating array, cast to float32; non-finite
  values become NaN. A finite value outside the float32 range (a float64
  ``1e300``) is an error, not an invalid pixel: only ``inf`` and NaN mark
  those. Pickles are never loaded.

Finite values are returned as they are, zero and negative ones included:
whether a disparity is usable (``> 0``, ``< max_disp``) is decided later by
:func:`gtcompile.cluster.valid_mask` / :func:`gtcompile.window_modes`.

The format is chosen by suffix (``.pfm``, ``.png``, ``.npy``, any case) and the
content must then match it; files with any other suffix are recognised by their
first bytes.

Errors
------
Every problem with a file, a missing file included, raises
:class:`gtcompile.errors.DisparityReadError` (a ``ValueError``) whose message is
``"<path>: <reason>"``: wrong magic, truncated or trailing data, sizes or a scale
that do not parse or do not match the file size, zero sizes, an unsupported PNG
mode, a decompression bomb. Sizes declared in a header are checked against the
size of the file *before* anything is allocated, so a hostile header cannot make
the reader allocate more than the file could hold, and every format obeys one
pixel cap (:data:`MAX_PIXELS`, also known as :data:`MAX_PNG_PIXELS`). Decoding
a map peaks at about the file's bytes plus the float32 map (PFM: twice the map).
Only regular files are read (judged after following links): a FIFO, a device
or a socket is refused instead of blocking the reader.

The same holds for a file at an fsspec URL: :func:`read_disparity` fetches it whole
(one request) and :func:`decode_disparity` decodes the bytes, checking the headers
against their length; messages name the URL, and a URL whose file system is not
installed says which extra to install (``pip install 'gtcompile[s3]'``).

Writing
-------
:func:`write_pfm`, :func:`write_png16`, :func:`write_disparity` (by suffix) write
atomically: the data go to a temporary file in the target directory that then
replaces the target with :func:`os.replace`, so a killed writer never leaves a
half-written file under the target name. Invalid values are written so that
:func:`read_disparity` reads them back as NaN: PFM stores NaN as ``+inf`` (as
Middlebury does), PNG stores NaN, ``inf`` and values ``<= 0`` as ``0``.
"""
from __future__ import annotations

import bisect
import io as _io
import math
import os
import posixpath
import re
import struct
import tempfile
import threading
import tokenize
import zlib
from pathlib import Path

import numpy as np

from gtcompile.sources import open_regular
from gtcompile.errors import DisparityReadError

__all__ = [
    "read_disparity",
    "decode_disparity",
    "write_disparity",
    "write_pfm",
    "write_png16",
    "MAX_PIXELS",
    "MAX_PNG_PIXELS",
    "DisparityReadError",
]

#: Largest disparity map (width * height) read, in every format (PNG, PFM, .npy);
#: bigger headers are refused before anything is allocated. Below Pillow's own
#: default bomb limit.
MAX_PIXELS = 1 << 26
#: The PNG name of the cap (PNG had it first; also the limit of :func:`write_png16`).
#: Lowering either name lowers the cap of every reader (:func:`max_pixels`).
MAX_PNG_PIXELS = MAX_PIXELS


def max_pixels() -> int:
    """The pixel cap readers apply now: the smaller of :data:`MAX_PIXELS` and
    :data:`MAX_PNG_PIXELS`."""
    return min(MAX_PIXELS, MAX_PNG_PIXELS)


def _max_file_bytes() -> int:
    """No disparity file of at most :func:`max_pixels` pixels is larger (PFM ``PF``: 12
    bytes a pixel, .npy float64: 8, plus headers): bigger files are refused unread."""
    return 12 * max_pixels() + (1 << 20)


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_NPY_MAGIC = b"\x93NUMPY"
_PFM_MAX_HEADER = 1 << 16  # bytes; a header (with comments) longer than this is refused
_PFM_MAX_DIGITS = 18  # a size token longer than this is refused before int() parses it
_NPY_MAX_HEADER = 1 << 17  # bytes of a .npy header parsed (numpy refuses > 10000 anyway)
_PFM_WHITESPACE = frozenset(b" \t\n\r\v\f")
_PFM_INT = re.compile(rb"[0-9]+\Z")
_PFM_FLOAT = re.compile(rb"[+-]?(?:[0-9]+\.?[0-9]*|\.[0-9]+)(?:[eE][+-]?[0-9]+)?\Z")
# deflate cannot compress better than about 1032:1; with generous slack for the
# zlib header and chunk overhead this bounds how many raw bytes a PNG can hold.
_DEFLATE_MAX_RATIO = 1100
_PNG_COLOR_TYPES = {0: "grayscale", 2: "RGB", 3: "palette", 4: "grayscale+alpha", 6: "RGBA"}
#: Adam7 passes: (first column, first row, column step, row step).
_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4),
          (1, 0, 2, 2), (0, 1, 1, 2))
_PNG_INFLATE_IN = 1 << 16  # compressed bytes fed per step when inflating the image data
_PNG_INFLATE_OUT = 1 << 20  # most bytes inflated per step


# --------------------------------------------------------------------------- reading


def read_disparity(path) -> np.ndarray:
    """Read a disparity map.

    Parameters
    ----------
    path : str or os.PathLike
        A ``.pfm``, 16-bit ``.png`` or ``.npy`` file (other suffixes: sniffed
        from the content): a local path or an fsspec URL (``s3://``, ``gs://``,
        ``memory://``; ``file://`` URLs are local paths). An object at a URL is
        read whole with one request and decoded by :func:`decode_disparity`; its
        size is what header sizes are checked against.

    Returns
    -------
    numpy.ndarray, float32, shape (H, W)
        Disparity in pixels; invalid pixels are NaN (see the module docstring
        for the rules of each format).

    Raises
    ------
    DisparityReadError
        The file is missing, unreadable or broken; the message names the path
        and the problem.
    """
    path = os.fspath(path)
    if isinstance(path, str) and ("://" in path or "::" in path):
        from gtcompile.datasets.tree import split_root
        from gtcompile.sources import read_source

        remote, where = split_root(path)
        if remote:
            return decode_disparity(read_source(where), name=where)
        path = where
    suffix = Path(path).suffix.lower()
    data = _read_local(path, suffix)
    return _decode(data, len(data), bytes(data[:8]), suffix, path)


def _read_local(path: str, suffix: str) -> memoryview:
    """The bytes of a local disparity file, each read once, after checking what can
    be checked before allocating them: a regular file, no larger than any map
    under the pixel cap holds, and (PFM) a header that fits the file's size."""
    fd = open_regular(path)
    with open(fd, "rb", buffering=0) as f:
        try:
            size = os.fstat(fd).st_size
            if size > _max_file_bytes():
                raise DisparityReadError(
                    path, f"file is {size} bytes, more than a disparity map of at most "
                          f"{max_pixels()} pixels (gtcompile.io.MAX_PIXELS) can hold")
            head = f.read(min(size, _PFM_MAX_HEADER + 8))
            if suffix == ".pfm" or (suffix not in (".png", ".npy")
                                    and _sniff(head[:8]) == "PFM"):
                if head[:2] in (b"PF", b"Pf"):
                    _pfm_header(head, size, path)  # refuses a bad header unallocated
            buf = np.empty(size, np.uint8)  # not zero-filled: every byte is read into it
            n = len(head)
            buf[:n] = np.frombuffer(head, np.uint8)
            mv = memoryview(buf)
            while n < size:
                got = f.readinto(mv[n:])
                if not got:
                    break
                n += got
        except OSError as err:  # an I/O error while reading, not a format problem
            raise DisparityReadError(path, f"cannot read: {err.strerror or err}") from None
    return mv[:n]  # shorter if the file shrank while we read it: decoded as it is


def decode_disparity(data, *, name: str) -> np.ndarray:
    """Decode a disparity map from the bytes of a file.

    Parameters
    ----------
    data : bytes-like
        The whole file.
    name : str
        Its path or URL: its suffix chooses the format (as in
        :func:`read_disparity`) and every error message names it.

    Returns
    -------
    numpy.ndarray, float32, shape (H, W)
        As :func:`read_disparity`.

    Raises
    ------
    DisparityReadError
        The bytes are not a valid disparity file of that format (the message is
        ``"<name>: <reason>"``).
    """
    mv = memoryview(data)  # no copy: the readers parse and view these bytes
    if mv.ndim != 1 or mv.itemsize != 1:
        mv = mv.cast("B")
    name = os.fspath(name)
    suffix = posixpath.splitext(name.rsplit("/", 1)[-1])[1].lower()
    return _decode(mv, mv.nbytes, bytes(mv[:8]), suffix, name)


def _decode(data, size: int, head: bytes, suffix: str, path: str) -> np.ndarray:
    """Pick the reader by suffix (else by the first bytes) and run it."""
    if suffix == ".pfm":
        reader = _read_pfm
    elif suffix == ".png":
        reader = _read_png
    elif suffix == ".npy":
        reader = _read_npy
    else:
        kind = _sniff(head)
        if kind is None:
            raise DisparityReadError(
                path, f"unknown disparity format: suffix {suffix or '(none)'!r} is not "
                      f".pfm/.png/.npy and the content is none of PFM, PNG, NPY")
        reader = {"PFM": _read_pfm, "PNG": _read_png, "NPY": _read_npy}[kind]
    return reader(data, size, head, path)


def _sniff(head: bytes) -> str | None:
    if head[:2] in (b"PF", b"Pf") and len(head) > 2 and head[2] in _PFM_WHITESPACE:
        return "PFM"
    if head.startswith(_PNG_SIGNATURE):
        return "PNG"
    if head.startswith(_NPY_MAGIC):
        return "NPY"
    return None


def _looks_like(head: bytes) -> str:
    kind = _sniff(head)
    return f" (the content looks like {kind})" if kind else ""


#: Values per block of :func:`_finite_or_nan` (its mask is one byte per value).
_INF_BLOCK = 1 << 18


def _finite_or_nan(a: np.ndarray, src: np.ndarray | None = None,
                   path: str = "") -> np.ndarray:
    """Non-finite values of the float32 array ``a`` set to NaN, in place, a block of
    :data:`_INF_BLOCK` values at a time (the mask of a block is 256 KiB: decoding peaks
    at the file's bytes plus the map, not plus two full-size masks). A 540x960 or
    KITTI map is two blocks: six numpy calls, not the 24 that blocks of 2**16 values
    took (0.15 ms of a SceneFlow map when timed alone, GIL held between the calls;
    two threads decoding maps then ran slower than one).

    ``src``: the wider array (same shape) ``a`` was cast from; an infinity of ``a``
    where ``src`` is finite is a value beyond the float32 range, refused
    (:func:`_out_of_float32`) instead of becoming an invalid pixel."""
    flat = a.reshape(-1) if a.flags.c_contiguous else None
    if flat is None:
        m = np.isinf(a)
        if src is not None and m.any():
            _out_of_float32(src, np.flatnonzero(m), path)
        a[m] = np.nan
        return a
    step = _INF_BLOCK
    mask = np.empty(min(step, flat.shape[0]), bool)  # one mask for every block
    for i in range(0, flat.shape[0], step):
        blk = flat[i:i + step]
        m = np.isinf(blk, out=mask[:blk.shape[0]])
        if m.any():  # most maps have none: no masked assignment then
            if src is not None:
                _out_of_float32(src, np.flatnonzero(m) + i, path)
            blk[m] = np.nan  # NaN stays NaN; only the infinities change
    return a


def _out_of_float32(src: np.ndarray, where: np.ndarray, path: str) -> None:
    """Refuse a finite value of ``src`` among the (C-order flat) positions ``where``,
    whose float32 cast overflowed to an infinity."""
    rows, cols = np.unravel_index(where, src.shape)
    vals = src[rows, cols]
    finite = np.isfinite(vals)
    if finite.any():
        k = int(np.argmax(finite))
        raise DisparityReadError(
            path, f".npy value {float(vals[k])!r} at (row {int(rows[k])}, col "
                  f"{int(cols[k])}) does not fit in float32 (largest "
                  f"{np.finfo(np.float32).max:.8g}); only inf and NaN mark invalid "
                  f"pixels")


def _pfm_header(buf, size: int, path: str) -> tuple[int, int, int, bool, int]:
    """``(width, height, channels, little_endian, data offset)`` of a PFM whose first
    bytes are ``buf`` (at least the header, or the whole file) and whose size is
    ``size``; every check on the header and the size, before any data is touched."""
    head = bytes(buf[:8])
    if head[:2] not in (b"PF", b"Pf"):
        raise DisparityReadError(
            path, f"not a PFM file: magic is {head[:2]!r}, expected b'Pf' or b'PF'"
                  f"{_looks_like(head)}")
    buf = bytes(buf[:_PFM_MAX_HEADER])
    channels = 3 if buf[:2] == b"PF" else 1
    pos = 2
    tokens = []
    for name in ("width", "height", "scale"):
        start = pos
        while pos < len(buf) and (buf[pos] in _PFM_WHITESPACE or
                                  (buf[pos] == ord("#") and pos > start)):
            if buf[pos] == ord("#"):  # a comment runs to the end of its line
                while pos < len(buf) and buf[pos] not in b"\r\n":
                    pos += 1
            else:
                pos += 1
        if pos == start and pos < len(buf):
            raise DisparityReadError(
                path, f"bad PFM header: expected whitespace before the {name}, "
                      f"found {buf[pos:pos + 1]!r}")
        end = pos
        while end < len(buf) and buf[end] not in _PFM_WHITESPACE:
            end += 1
        if end >= len(buf):  # the token and the whitespace after it must fit
            if len(buf) < _PFM_MAX_HEADER:
                raise DisparityReadError(path, f"truncated PFM header: file ends before "
                                               f"the {name} is complete")
            raise DisparityReadError(path, f"PFM header longer than {_PFM_MAX_HEADER} "
                                           f"bytes (while reading the {name})")
        tokens.append(buf[pos:end])
        pos = end
    wtok, htok, stok = tokens
    dims = []
    for name, tok in (("width", wtok), ("height", htok)):
        if not _PFM_INT.match(tok):
            raise DisparityReadError(path, f"bad PFM header: {name} {_show(tok)} is not "
                                           f"a positive integer")
        if len(tok) > _PFM_MAX_DIGITS:  # before int(): no huge number is ever parsed
            raise DisparityReadError(path, f"truncated PFM data: the header's {name} has "
                                           f"{len(tok)} digits ({_show(tok)}), more than "
                                           f"the file's {size} bytes could hold")
        value = int(tok)
        if value <= 0:
            raise DisparityReadError(path, f"bad PFM header: {name} is {value}, "
                                           f"must be positive")
        dims.append(value)
    width, height = dims
    if not _PFM_FLOAT.match(stok):
        raise DisparityReadError(path, f"bad PFM header: scale {_show(stok)} is not a number")
    scale = float(stok)
    if scale == 0 or not math.isfinite(scale):
        raise DisparityReadError(path, f"bad PFM header: scale is {scale}, must be a "
                                       f"finite non-zero number (its sign is the byte order)")
    # exactly one whitespace byte ends the header; tolerate a Windows "\r\n" when
    # the size says so
    expected = width * height * channels * 4
    offset = pos + 1
    if buf[pos:pos + 2] == b"\r\n" and size - (pos + 2) == expected:
        offset = pos + 2
    have = size - offset
    shape_txt = f"{width}x{height} with {channels} channel{'s' * (channels > 1)}"
    if have < expected:
        raise DisparityReadError(path, f"truncated PFM data: header says {shape_txt} = "
                                       f"{expected} bytes, the file has {have} after the "
                                       f"header")
    if have > expected:
        raise DisparityReadError(path, f"trailing data in PFM: header says {shape_txt} = "
                                       f"{expected} bytes, the file has {have} after the "
                                       f"header ({have - expected} too many)")
    if width * height > max_pixels():
        raise DisparityReadError(path, f"PFM size {width}x{height} exceeds the limit of "
                                       f"{max_pixels()} pixels (gtcompile.io.MAX_PIXELS)")
    return width, height, channels, scale < 0, offset


def _read_pfm(data, size: int, head: bytes, path: str) -> np.ndarray:
    width, height, channels, little, offset = _pfm_header(data, size, path)
    dtype = np.dtype("<f4" if little else ">f4")
    img = np.frombuffer(data, dtype=dtype, count=width * height * channels,
                        offset=offset).reshape(height, width, channels)  # a view
    # the one copy: bottom-to-top rows flipped, channel 0, native byte order
    out = img[::-1, :, 0].astype(np.float32)
    return _finite_or_nan(out)


def _show(tok: bytes) -> str:
    return repr(tok[:32].decode("latin-1")) + ("..." if len(tok) > 32 else "")


def _read_png(data, size: int, head: bytes, path: str) -> np.ndarray:
    if not head.startswith(_PNG_SIGNATURE):
        raise DisparityReadError(path, f"not a PNG file: bad signature {head[:8]!r}"
                                       f"{_looks_like(head)}")
    data = data if isinstance(data, memoryview) else memoryview(data)  # never copied
    width, height, interlace, idat, keep = _check_png_chunks(data, path)
    raw = _png_raw_size(width, height, interlace)
    if raw > _DEFLATE_MAX_RATIO * sum(e - s for s, e in idat) + 1024:
        raise DisparityReadError(
            path, f"PNG header claims {width}x{height} pixels ({raw} raw bytes) but its "
                  f"{sum(e - s for s, e in idat)} bytes of compressed data cannot hold "
                  f"that much")

    from PIL import Image

    # honour Pillow's bomb limit ourselves, so that Pillow never warns (changing the
    # warning filters here would not be thread-safe)
    bomb = Image.MAX_IMAGE_PIXELS
    if bomb is not None and width * height > bomb:
        raise DisparityReadError(
            path, f"PNG refused as a decompression bomb: {width}x{height} pixels exceed "
                  f"PIL.Image.MAX_IMAGE_PIXELS = {bomb}")
    # The one inflate: exactly the rows the header names, or an error (Pillow would
    # stop at those rows and drop what follows unseen). Pillow gets them back as a
    # stored (level 0) zlib stream and only undoes the row filters: no file copy, no
    # second inflate, and no ancillary chunk (text, ICC profile) is decoded.
    rows = _inflate_png_data(data, idat, raw, f"{width}x{height}", path)
    stored = zlib.compress(rows, 0)
    del rows
    pieces = []
    for span in keep:
        if span is None:  # where the IDAT chunks were
            pieces += [struct.pack(">I4s", len(stored), b"IDAT"), stored,
                       struct.pack(">I", zlib.crc32(stored, zlib.crc32(b"IDAT")))]
        else:
            pieces.append(data[span[0]:span[1]])
    stream = _Pieces(pieces)
    del stored, pieces
    try:
        with Image.open(_io.BufferedReader(stream), formats=["PNG"]) as img:
            mode = img.mode
            if mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise DisparityReadError(
                    path, f"PNG mode {mode} is not supported: KITTI disparity must be "
                          f"a 16-bit grayscale PNG")
            img.load()
            stream.close()  # the stored rows go before the array comes
            arr = np.asarray(img)
    except DisparityReadError:
        raise
    except Image.DecompressionBombError as err:
        raise DisparityReadError(path, f"PNG refused as a decompression bomb: {err}") from None
    except (OSError, SyntaxError, ValueError, EOFError, struct.error, zlib.error) as err:
        raise DisparityReadError(path, f"broken PNG: {err}") from None
    if arr.shape != (height, width):
        raise DisparityReadError(path, f"PNG decoded to shape {arr.shape}, header says "
                                       f"{height}x{width}")
    out = arr.astype(np.float32)
    del arr  # the 16-bit copy goes before the mask comes
    np.divide(out, np.float32(256.0), out=out)
    out[out == 0] = np.nan  # 0 / 256 is the only 0
    return out


def _png_raw_size(width: int, height: int, interlace: int) -> int:
    """Bytes the image data of a 16-bit grayscale PNG inflate to: a filter byte and
    two bytes a pixel per row, of each Adam7 pass when interlaced."""
    if not interlace:
        return height * (1 + 2 * width)
    total = 0
    for x0, y0, dx, dy in _ADAM7:
        w, h = (width - x0 + dx - 1) // dx, (height - y0 + dy - 1) // dy
        if w > 0 and h > 0:
            total += h * (1 + 2 * w)
    return total


def _inflate_png_data(data: memoryview, idat: list, raw: int, shape: str,
                      path: str) -> bytearray:
    """The ``raw`` bytes (filtered rows) the IDAT bodies (``idat``: ``(start, end)``
    spans of ``data``) inflate to. They must hold one zlib stream of exactly that
    many bytes that ends with the last IDAT: more rows than the header says, junk
    after them, or bytes after the end of the stream are "trailing data" (as after a
    PFM's or a .npy's data), fewer are "truncated". Inflated a step at a time into
    the result, never more than ``raw + 1`` bytes (a bomb stops there)."""
    rows = bytearray(raw)
    d = zlib.decompressobj()
    got = after = 0
    try:
        for start, end in idat:
            for off in range(start, end, _PNG_INFLATE_IN):
                piece = data[off:min(off + _PNG_INFLATE_IN, end)]
                if d.eof:
                    after += len(piece)
                    continue
                while piece:
                    out = d.decompress(piece, min(raw - got + 1, _PNG_INFLATE_OUT))
                    if got + len(out) > raw:
                        raise DisparityReadError(
                            path, f"trailing data in PNG: the image data inflate to more "
                                  f"than the {raw} bytes that the header's {shape} "
                                  f"pixels need")
                    rows[got:got + len(out)] = out
                    got += len(out)
                    if d.eof:
                        after += len(d.unused_data)
                        break
                    piece = d.unconsumed_tail
    except zlib.error as err:
        raise DisparityReadError(path, f"broken PNG: {err}") from None
    if after:
        raise DisparityReadError(path, f"trailing data in PNG: {after} bytes after the end "
                                       f"of the compressed image data")
    if got < raw or not d.eof:
        how = "end" if d.eof else "stop before the end of their zlib stream"
        raise DisparityReadError(path, f"truncated PNG data: the image data {how} after "
                                       f"{got} of the {raw} bytes that the header's "
                                       f"{shape} pixels need")
    return rows


class _Pieces(_io.RawIOBase):
    """A read-only file whose content is the buffers ``pieces`` one after another,
    read in place (Pillow reads a PNG from it without a copy of the file).
    :meth:`close` lets go of them."""

    def __init__(self, pieces: list):
        super().__init__()
        self._pieces = [memoryview(p).cast("B") for p in pieces]
        self._starts = []
        size = 0
        for p in self._pieces:
            self._starts.append(size)
            size += len(p)
        self._size, self._pos = size, 0

    def close(self) -> None:
        self._pieces = []
        super().close()

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, pos: int, whence: int = 0) -> int:
        pos += (0, self._pos, self._size)[whence]
        if pos < 0:
            raise ValueError(f"negative seek position {pos}")
        self._pos = pos
        return pos

    def readinto(self, b) -> int:
        out = memoryview(b).cast("B")
        n = 0
        while n < len(out) and self._pos < self._size:
            i = bisect.bisect_right(self._starts, self._pos) - 1
            p = self._pieces[i]
            off = self._pos - self._starts[i]
            k = min(len(out) - n, len(p) - off)
            out[n:n + k] = p[off:off + k]
            n += k
            self._pos += k
        return n


def _check_png_chunks(data: memoryview, path: str) -> tuple[int, int, int, list, list]:
    """Walk the chunk list: IHDR first, CRCs right, IEND last, nothing after it.

    Returns ``(width, height, interlace, idat, keep)``: ``idat`` the ``(start, end)``
    spans of the IDAT bodies in ``data`` (consecutive chunks, as PNG requires),
    ``keep`` those of the signature and the other critical chunks, with None where
    the IDATs were (what Pillow is given; ancillary chunks are checked, not decoded).
    Refuses anything but 16-bit grayscale and sizes beyond :data:`MAX_PNG_PIXELS`
    before any decoding. Nothing is copied: the CRCs are computed over views.
    """
    pos = len(_PNG_SIGNATURE)
    n = len(data)
    width = height = interlace = None
    idat: list[tuple[int, int]] = []
    keep = [(0, pos)]
    prev = b""
    first = True
    while True:
        if pos + 8 > n:
            raise DisparityReadError(path, f"truncated PNG: file ends at byte {n} inside "
                                           f"a chunk header (no IEND chunk)")
        length, ctype = struct.unpack_from(">I4s", data, pos)
        if length > 0x7FFFFFFF:
            raise DisparityReadError(path, f"broken PNG: chunk length {length} too large")
        end = pos + 12 + length
        if end > n:
            raise DisparityReadError(path, f"truncated PNG: chunk {_show(ctype)} needs "
                                           f"{length} bytes, the file ends {end - n} bytes "
                                           f"early")
        body = data[pos + 8:pos + 8 + length]  # a view
        (crc,) = struct.unpack_from(">I", data, pos + 8 + length)
        if zlib.crc32(body, zlib.crc32(ctype)) != crc:
            raise DisparityReadError(path, f"broken PNG: CRC mismatch in chunk {_show(ctype)}")
        if first:
            if ctype != b"IHDR" or length != 13:
                raise DisparityReadError(path, "broken PNG: the first chunk is not a "
                                               "13-byte IHDR")
            width, height, depth, color, comp, filt, interlace = struct.unpack(
                ">IIBBBBB", body)
            if width == 0 or height == 0:
                raise DisparityReadError(path, f"PNG size {width}x{height}: sizes must be "
                                               f"positive")
            if color != 0 or depth != 16:
                cname = _PNG_COLOR_TYPES.get(color, f"color type {color}")
                raise DisparityReadError(
                    path, f"PNG is {depth}-bit {cname}: KITTI disparity must be a "
                          f"16-bit grayscale PNG")
            if width * height > max_pixels():
                raise DisparityReadError(
                    path, f"PNG size {width}x{height} exceeds the limit of "
                          f"{max_pixels()} pixels (gtcompile.io.MAX_PNG_PIXELS)")
            if comp != 0 or filt != 0 or interlace not in (0, 1):
                raise DisparityReadError(
                    path, f"broken PNG: IHDR gives compression method {comp}, filter "
                          f"method {filt}, interlace method {interlace} (PNG defines 0, "
                          f"0 and 0 or 1)")
            first = False
        elif ctype == b"IDAT":
            if idat and prev != b"IDAT":  # PNG: IDATs are consecutive
                raise DisparityReadError(path, f"broken PNG: the IDAT chunks are not "
                                               f"consecutive (a {_show(prev)} chunk lies "
                                               f"between them)")
            if not idat:
                keep.append(None)  # their place in the stream Pillow reads
            idat.append((pos + 8, pos + 8 + length))
        elif ctype == b"IEND":
            if end != n:
                raise DisparityReadError(path, f"trailing data in PNG: {n - end} bytes "
                                               f"after the IEND chunk")
            keep.append((pos, end))
            return width, height, interlace, idat, keep
        if not ctype[0] & 0x20 and ctype != b"IDAT":  # critical: Pillow sees it
            keep.append((pos, end))
        prev = ctype
        pos = end


def _read_npy(data, size: int, head: bytes, path: str) -> np.ndarray:
    fmt = np.lib.format
    if not head.startswith(_NPY_MAGIC):
        raise DisparityReadError(path, f"not a .npy file: magic is {head[:6]!r}, expected "
                                       f"{_NPY_MAGIC!r}{_looks_like(head)}")
    f = _io.BytesIO(bytes(data[:_NPY_MAX_HEADER]))  # the header only
    try:
        version = fmt.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = fmt.read_array_header_1_0(f)
        elif version == (2, 0):
            shape, fortran, dtype = fmt.read_array_header_2_0(f)
        else:
            raise DisparityReadError(path, f".npy format version {version[0]}.{version[1]} "
                                           f"is not supported (1.0 and 2.0 are)")
    except DisparityReadError:
        raise
    except (ValueError, EOFError, SyntaxError, TypeError, KeyError,
            tokenize.TokenError) as err:  # numpy parses the header dict with tokenize
        raise DisparityReadError(path, f"bad .npy header: {err}") from None
    if dtype.hasobject:
        raise DisparityReadError(path, f".npy holds an object array (dtype {dtype}); "
                                       f"pickled data are never loaded")
    if dtype.kind not in "iuf":
        raise DisparityReadError(path, f".npy dtype {dtype} is not an integer or floating "
                                       f"type")
    if len(shape) != 2:
        raise DisparityReadError(path, f".npy array is {len(shape)}-D with shape {shape}, "
                                       f"expected 2-D (H, W)")
    if min(shape) <= 0:
        raise DisparityReadError(path, f".npy array has shape {shape}: sizes must be "
                                       f"positive")
    expected = math.prod(shape) * dtype.itemsize
    offset = f.tell()
    have = size - offset
    if have < expected:
        raise DisparityReadError(path, f"truncated .npy data: shape {shape} of {dtype} "
                                       f"needs {expected} bytes, the file has {have}")
    if have > expected:
        raise DisparityReadError(path, f"trailing data in .npy: shape {shape} of {dtype} "
                                       f"needs {expected} bytes, the file has {have}")
    if math.prod(shape) > max_pixels():
        raise DisparityReadError(path, f".npy array of shape {shape} exceeds the limit of "
                                       f"{max_pixels()} pixels (gtcompile.io.MAX_PIXELS)")
    arr = np.frombuffer(data, dtype=dtype, count=math.prod(shape),
                        offset=offset).reshape(shape, order="F" if fortran else "C")
    with np.errstate(over="ignore", invalid="ignore"):  # overflows are refused below
        out = np.ascontiguousarray(arr, dtype=np.float32)
    if out is arr or not out.flags.writeable:
        out = out.copy()
    wider = dtype.kind == "f" and dtype.itemsize > 4  # float64 / longdouble
    return _finite_or_nan(out, arr if wider else None, path)


# --------------------------------------------------------------------------- writing


def write_disparity(path, array) -> None:
    """Write a disparity map in the format its suffix names.

    Parameters
    ----------
    path : str or os.PathLike
        Target file ending in ``.pfm`` (:func:`write_pfm`, little endian),
        ``.png`` (:func:`write_png16`) or ``.npy`` (float32, NaN kept).
    array : array_like, shape (H, W)
        Disparity in pixels; NaN (or any non-finite value) marks invalid pixels.

    Raises
    ------
    ValueError
        Unknown suffix, or an array the format cannot hold.
    """
    suffix = Path(os.fspath(path)).suffix.lower()
    if suffix == ".pfm":
        write_pfm(path, array)
    elif suffix == ".png":
        write_png16(path, array)
    elif suffix == ".npy":
        a = _as_disparity(array, "write_disparity")
        with np.errstate(over="ignore", invalid="ignore"):
            a32 = a.astype(np.float32)
        _check_float32_range(a, a32, "write_disparity")
        buf = _io.BytesIO()
        np.save(buf, a32, allow_pickle=False)
        _atomic_write(path, buf.getvalue())
    else:
        raise ValueError(f"write_disparity: {os.fspath(path)}: unknown suffix "
                         f"{suffix or '(none)'!r}, expected .pfm, .png or .npy")


def write_pfm(path, array, *, little_endian: bool = True) -> None:
    """Write a PFM file (``Pf`` for ``(H, W)``, ``PF`` for ``(H, W, 3)``).

    Parameters
    ----------
    path : str or os.PathLike
        Target file.
    array : array_like, shape (H, W) or (H, W, 3)
        Disparity in pixels, stored as float32. NaN is written as ``+inf``
        (Middlebury's marker of unknown disparity); other values, non-finite
        ones included, are written as they are. :func:`read_disparity` reads
        every non-finite value back as NaN.
    little_endian : bool
        Byte order; written as the sign of the scale (``-1.0`` little endian,
        ``1.0`` big endian).

    Raises
    ------
    ValueError
        Wrong shape or dtype, or a finite value outside the float32 range.
    """
    a = np.asarray(array)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise ValueError(f"write_pfm: array must have shape (H, W) or (H, W, 3), "
                         f"got {a.shape}")
    a = _as_disparity(a, "write_pfm", ndim=a.ndim)
    with np.errstate(over="ignore", invalid="ignore"):
        a32 = a.astype(np.float32)
    _check_float32_range(a, a32, "write_pfm")
    a32[np.isnan(a32)] = np.inf
    height, width = a32.shape[:2]
    magic = b"PF" if a32.ndim == 3 else b"Pf"
    scale = b"-1.0" if little_endian else b"1.0"
    header = magic + b"\n%d %d\n" % (width, height) + scale + b"\n"
    body = np.ascontiguousarray(a32[::-1], dtype="<f4" if little_endian else ">f4")
    _atomic_write(path, header + body.tobytes())


def write_png16(path, array) -> None:
    """Write a KITTI-style 16-bit grayscale PNG: ``round(value * 256)``.

    Parameters
    ----------
    path : str or os.PathLike
        Target file.
    array : array_like, shape (H, W)
        Disparity in pixels. NaN, ``inf`` and values ``<= 0`` are written as
        ``0`` (invalid). A valid value so small that it would round to 0
        (``< 1/512``) is written as ``1`` (1/256 px) so it stays valid.

    Raises
    ------
    ValueError
        Wrong shape or dtype, more than :data:`MAX_PNG_PIXELS` pixels, or a
        finite value above ``65535 / 256`` px (the message names it and where).
    """
    a = _as_disparity(array, "write_png16").astype(np.float64)
    if a.size > MAX_PNG_PIXELS:
        raise ValueError(f"write_png16: {a.shape[0]}x{a.shape[1]} exceeds the limit of "
                         f"{MAX_PNG_PIXELS} pixels")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(a) & (a > 0)
    scaled = np.where(valid, np.rint(np.where(valid, a, 0.0) * 256.0), 0.0)
    over = scaled > 65535
    if over.any():
        r, c = np.argwhere(over)[0]
        raise ValueError(f"write_png16: {os.fspath(path)}: value {a[r, c]!r} at (row {r}, "
                         f"col {c}) exceeds the 16-bit PNG limit 65535/256 = "
                         f"{65535 / 256} px ({int(over.sum())} such values)")
    scaled[valid & (scaled == 0)] = 1
    u16 = scaled.astype(np.uint16)

    from PIL import Image

    buf = _io.BytesIO()
    Image.fromarray(u16).save(buf, format="PNG")
    _atomic_write(path, buf.getvalue())


def _as_disparity(array, who: str, *, ndim: int = 2) -> np.ndarray:
    a = np.asarray(array)
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{who}: array dtype must be integer or floating, got {a.dtype}")
    if a.ndim != ndim:
        raise ValueError(f"{who}: array must be 2-D (H, W), got shape {a.shape}")
    if a.size == 0:
        raise ValueError(f"{who}: array is empty (shape {a.shape})")
    return a


def _check_float32_range(a: np.ndarray, a32: np.ndarray, who: str) -> None:
    bad = np.isfinite(a) & ~np.isfinite(a32)
    if bad.any():
        idx = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(f"{who}: value {a[idx]!r} at {idx} does not fit in float32")


_umask_lock = threading.Lock()
_umask: int | None = None


def _file_mode() -> int:
    global _umask
    with _umask_lock:
        if _umask is None:
            _umask = os.umask(0o022)
            os.umask(_umask)
    return 0o666 & ~_umask


def _atomic_write(path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary sibling and :func:`os.replace`."""
    path = os.fspath(path)
    parent = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(parent):
        raise FileNotFoundError(f"{path}: directory {parent} does not exist")
    fd, tmp = tempfile.mkstemp(dir=parent, prefix=f".{os.path.basename(path)}.",
                               suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, _file_mode())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
