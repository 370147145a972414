"""Disparity I/O: round trips, hand-made files as the oracle, and rejection of broken
or hostile files (every error names the path and the problem)."""
from __future__ import annotations

import os
import struct
import time
import tracemalloc
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from PIL import Image

import gtcompile
from gtcompile import io as gio
from gtcompile.errors import DisparityReadError


def _nan_where_nonfinite(a) -> np.ndarray:
    a = np.array(a, dtype=np.float32)
    a[~np.isfinite(a)] = np.nan
    return a


def _pfm_bytes(rows_top_to_bottom, *, header: bytes | None = None, little=True,
               channels=1) -> bytes:
    """A PFM written by hand (no gtcompile code): rows stored bottom-to-top."""
    a = np.asarray(rows_top_to_bottom, dtype=np.float32)
    h, w = a.shape[:2]
    if header is None:
        magic = b"PF" if channels == 3 else b"Pf"
        header = magic + b"\n%d %d\n%s\n" % (w, h, b"-1.0" if little else b"1.0")
    fmt = ("<" if little else ">") + "f"
    body = b"".join(struct.pack(fmt, float(v)) for v in a[::-1].reshape(-1))
    return header + body


def _png_chunk(ctype: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + ctype + data
            + struct.pack(">I", zlib.crc32(ctype + data)))


def _png16_bytes(u16: np.ndarray) -> bytes:
    """A 16-bit grayscale PNG assembled by hand (filter 0 on every row)."""
    h, w = u16.shape
    raw = b"".join(b"\0" + u16[r].astype(">u2").tobytes() for r in range(h))
    ihdr = struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
            + _png_chunk(b"IDAT", zlib.compress(raw)) + _png_chunk(b"IEND", b""))


def _expect_error(path, *keywords):
    with pytest.raises(DisparityReadError) as info:
        gio.read_disparity(path)
    err = info.value
    msg = str(err)
    assert str(path) in msg and err.path == str(path)
    assert err.reason and msg == f"{path}: {err.reason}"
    for k in keywords:
        assert k.lower() in err.reason.lower(), (k, err.reason)
    return err


def test_io_is_reachable_from_the_package():
    assert gtcompile.io.read_disparity is gio.read_disparity
    assert issubclass(DisparityReadError, ValueError)


# --------------------------------------------------------------------------- PFM


@pytest.mark.parametrize("little", [True, False])
def test_pfm_hand_written_rows_are_bottom_to_top(tmp_path, little):
    top_to_bottom = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)
    p = tmp_path / "a.pfm"
    p.write_bytes(_pfm_bytes(top_to_bottom, little=little))
    got = gio.read_disparity(p)
    assert got.dtype == np.float32 and got.shape == (2, 3)
    np.testing.assert_array_equal(got, top_to_bottom)
    assert got.flags.writeable and got.flags.c_contiguous and got.dtype.isnative


@pytest.mark.parametrize("little", [True, False])
def test_write_pfm_bytes_exactly(tmp_path, little):
    a = np.array([[1.5, np.nan, -2.0], [0.0, 7.25, np.inf]], dtype=np.float32)
    p = tmp_path / "a.pfm"
    gio.write_pfm(p, a, little_endian=little)
    expected = _pfm_bytes(np.where(np.isnan(a), np.inf, a), little=little)
    assert p.read_bytes() == expected


@pytest.mark.parametrize("header", [
    b"Pf\n3 2\n-1.0\n",
    b"Pf\n3\n2\n-1\n",
    b"Pf   3   2   -1.0 ",
    b"Pf \t\n# made by hand\n  3\n\n# width above, height below\n2   \r\n-1.000e0\n",
    b"Pf\r\n3 2\r\n-0.5\r\n",
    b"Pf\n# comment\n#another one\n3 2\n# scale next\n-1.0\t",
])
def test_pfm_header_whitespace_and_comments(tmp_path, header):
    a = np.array([[1, 2, 3], [4, 5, np.inf]], dtype=np.float32)
    p = tmp_path / "odd.pfm"
    p.write_bytes(_pfm_bytes(a, header=header))
    np.testing.assert_array_equal(gio.read_disparity(p), _nan_where_nonfinite(a))


def test_pfm_big_endian_positive_scale(tmp_path):
    a = np.arange(6, dtype=np.float32).reshape(2, 3) + 0.25
    p = tmp_path / "be.pfm"
    p.write_bytes(_pfm_bytes(a, header=b"Pf\n3 2\n1.0\n", little=False))
    np.testing.assert_array_equal(gio.read_disparity(p), a)
    # the same bytes read as little endian would be garbage: the sign matters
    p.write_bytes(_pfm_bytes(a, header=b"Pf\n3 2\n-1.0\n", little=False))
    assert not np.array_equal(gio.read_disparity(p), a, equal_nan=True)


@pytest.mark.parametrize("little", [True, False])
def test_pfm_three_channels_returns_the_first(tmp_path, little):
    rng = np.random.default_rng(1)
    rgb = rng.uniform(0, 100, (4, 5, 3)).astype(np.float32)
    rgb[1, 2, 0] = np.inf
    p = tmp_path / "rgb.pfm"
    p.write_bytes(_pfm_bytes(rgb, channels=3, little=little))
    np.testing.assert_array_equal(gio.read_disparity(p), _nan_where_nonfinite(rgb[..., 0]))
    gio.write_pfm(tmp_path / "rgb2.pfm", rgb, little_endian=little)
    assert (tmp_path / "rgb2.pfm").read_bytes() == p.read_bytes()


_finite_or_holes = st.one_of(
    st.floats(-1e6, 1e6, width=32),
    # each special value exactly representable in float32 (hypothesis refuses a Python
    # float that float32 would round, e.g. 191.99998)
    st.sampled_from([np.nan, np.inf, -np.inf, 0.0, -0.0, float(np.float32(191.99998))]),
)


@settings(max_examples=40, deadline=None)
@given(a=hnp.arrays(np.float32, hnp.array_shapes(min_dims=2, max_dims=2, max_side=9),
                    elements=_finite_or_holes),
       little=st.booleans(), three=st.booleans())
def test_pfm_roundtrip_property(tmp_path_factory, a, little, three):
    p = tmp_path_factory.mktemp("pfm") / "x.pfm"
    data = np.stack([a, a + 1, a * 2], axis=-1) if three else a
    gio.write_pfm(p, data, little_endian=little)
    got = gio.read_disparity(p)
    np.testing.assert_array_equal(got, _nan_where_nonfinite(a))


def test_motorcycle_roundtrip(tmp_path, motorcycle):
    disp = motorcycle
    holes = ~np.isfinite(disp)
    assert holes.any() and (~holes).any()
    p = tmp_path / "disp0GT.pfm"
    gio.write_pfm(p, disp)
    got = gio.read_disparity(p)
    assert got.shape == disp.shape and got.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(got), holes)
    np.testing.assert_array_equal(got[~holes], disp[~holes])
    # the file itself stores the holes as +inf, as Middlebury does
    raw = np.frombuffer(p.read_bytes()[-disp.size * 4:], "<f4").reshape(disp.shape)[::-1]
    assert np.isposinf(raw[holes]).all()


# --------------------------------------------------------------------------- PNG


def test_kitti_png_written_by_pillow(tmp_path):
    rng = np.random.default_rng(2)
    u16 = rng.integers(0, 65536, (7, 11), dtype=np.uint16)
    u16[0, :4] = 0
    u16[3, 3] = 1
    u16[4, 4] = 65535
    p = tmp_path / "000000_10.png"
    im = Image.fromarray(u16)
    assert im.mode == "I;16"
    im.save(p)
    got = gio.read_disparity(p)
    expected = u16.astype(np.float64) / 256
    expected[u16 == 0] = np.nan
    np.testing.assert_array_equal(got, expected.astype(np.float32))
    assert got.dtype == np.float32


def test_png_hand_assembled(tmp_path):
    u16 = np.array([[0, 256, 512], [1, 65535, 300]], dtype=np.uint16)
    p = tmp_path / "hand.png"
    p.write_bytes(_png16_bytes(u16))
    got = gio.read_disparity(p)
    np.testing.assert_array_equal(
        got, np.array([[np.nan, 1, 2], [1 / 256, 65535 / 256, 300 / 256]], np.float32))


def test_png16_roundtrip(tmp_path):
    rng = np.random.default_rng(3)
    q = rng.integers(1, 65536, (20, 30)) / 256.0  # exactly representable
    q[rng.random(q.shape) < 0.3] = np.nan
    q[0, 0], q[0, 1], q[0, 2], q[0, 3] = np.inf, -np.inf, 0.0, -5.0
    p = tmp_path / "q.png"
    gio.write_png16(p, q)
    got = gio.read_disparity(p)
    invalid = ~np.isfinite(q) | (q <= 0)
    np.testing.assert_array_equal(np.isnan(got), invalid)
    np.testing.assert_array_equal(got[~invalid], q[~invalid].astype(np.float32))
    with Image.open(p) as im:
        assert im.mode == "I;16"


def test_png16_rounds_to_nearest_256th(tmp_path):
    rng = np.random.default_rng(4)
    a = rng.uniform(0.01, 255.0, (16, 16))
    a[0, 0] = 0.001  # would round to 0: kept valid as 1/256
    p = tmp_path / "r.png"
    gio.write_png16(p, a)
    got = gio.read_disparity(p).astype(np.float64)
    assert np.isfinite(got).all()
    assert got[0, 0] == 1 / 256
    err = np.abs(got - a)
    err[0, 0] = 0
    assert err.max() <= 1 / 512 + 1e-12
    np.testing.assert_array_equal(got, np.maximum(np.rint(a * 256), 1) / 256)


def test_png16_overflow_names_the_value(tmp_path):
    a = np.full((3, 4), 10.0)
    a[2, 1] = 300.5
    p = tmp_path / "o.png"
    with pytest.raises(ValueError, match=r"300\.5.*row 2, col 1"):
        gio.write_png16(p, a)
    assert not p.exists()
    gio.write_png16(p, np.full((2, 2), 65535 / 256))  # the largest value is fine
    assert (gio.read_disparity(p) == 65535 / 256).all()


# --------------------------------------------------------------------------- npy


@pytest.mark.parametrize("dtype", ["<f4", ">f4", "<f8", "f2", "u2", "<i4", ">i8", "u1"])
@pytest.mark.parametrize("order", ["C", "F"])
def test_npy_roundtrip_dtypes(tmp_path, dtype, order):
    rng = np.random.default_rng(5)
    a = np.asarray(rng.uniform(0, 120, (5, 7)), order=order).astype(dtype, order=order)
    if a.dtype.kind == "f":
        a[1, 1], a[2, 3] = np.nan, np.inf
    p = tmp_path / "a.npy"
    np.save(p, a)
    got = gio.read_disparity(p)
    assert got.dtype == np.float32 and got.shape == (5, 7) and got.flags.writeable
    np.testing.assert_array_equal(got, _nan_where_nonfinite(a.astype(np.float32)))



@pytest.mark.parametrize("block", [1, 7, 64, 10 ** 6])
def test_pfm_infinities_become_nan_in_every_block(tmp_path, monkeypatch, block):
    """The infinities are set to NaN a block of values at a time: those of every
    block, the last (partial) one included, whatever the block size."""
    monkeypatch.setattr(gio, "_INF_BLOCK", block)
    rng = np.random.default_rng(11)
    a = rng.uniform(0, 100, (23, 31)).astype(np.float32)
    flat = a.reshape(-1)
    flat[rng.choice(flat.size, 40, replace=False)] = np.inf
    flat[rng.choice(flat.size, 10, replace=False)] = -np.inf
    flat[[0, flat.size - 1]] = np.inf
    flat[rng.choice(flat.size, 10, replace=False)] = np.nan
    p = tmp_path / "a.pfm"
    p.write_bytes(_pfm_bytes(a, little=True))
    np.testing.assert_array_equal(gio.read_disparity(p), _nan_where_nonfinite(a))

def test_write_disparity_dispatch(tmp_path):
    a = np.array([[1.0, np.nan], [2.5, 64.0]])
    for name in ("x.pfm", "x.PFM", "x.png", "x.npy"):
        p = tmp_path / name
        gio.write_disparity(p, a)
        np.testing.assert_array_equal(gio.read_disparity(p), a.astype(np.float32))
    assert (tmp_path / "x.png").read_bytes().startswith(b"\x89PNG")
    assert (tmp_path / "x.pfm").read_bytes().startswith(b"Pf\n2 2\n-1.0\n")
    assert np.load(tmp_path / "x.npy").dtype == np.float32
    with pytest.raises(ValueError, match=r"x\.tiff.*suffix"):
        gio.write_disparity(tmp_path / "x.tiff", a)


@pytest.mark.parametrize("writer", [gio.write_pfm, gio.write_png16, gio.write_disparity])
@pytest.mark.parametrize("bad,what", [
    (np.zeros((2, 2, 2)), "shape"), (np.zeros(5), "shape"), (np.zeros((0, 3)), "empty"),
    (np.array([["a", "b"]]), "dtype"), (np.ones((2, 2), bool), "dtype"),
])
def test_writers_reject_bad_arrays(tmp_path, writer, bad, what):
    p = tmp_path / "w.pfm"
    with pytest.raises(ValueError, match=what):
        writer(p, bad)
    assert list(tmp_path.iterdir()) == []


def test_write_pfm_rejects_values_beyond_float32(tmp_path):
    with pytest.raises(ValueError, match="float32"):
        gio.write_pfm(tmp_path / "big.pfm", np.array([[1.0, 1e40]]))


def test_sniffing_without_a_known_suffix(tmp_path):
    a = np.array([[1.0, 2.0], [3.0, 4.0]], np.float32)
    (tmp_path / "a.bin").write_bytes(_pfm_bytes(a))
    (tmp_path / "b.dat").write_bytes(_png16_bytes((a * 256).astype(np.uint16)))
    np.save(tmp_path / "c.npy", a)
    os.replace(tmp_path / "c.npy", tmp_path / "c")
    for name in ("a.bin", "b.dat", "c"):
        np.testing.assert_array_equal(gio.read_disparity(tmp_path / name), a)
    (tmp_path / "d.txt").write_bytes(b"hello world")
    _expect_error(tmp_path / "d.txt", "unknown")


# --------------------------------------------------------------------------- atomic writes


@pytest.mark.parametrize("name", ["a.pfm", "a.png", "a.npy"])
def test_writer_killed_before_replace_leaves_nothing(tmp_path, monkeypatch, name):
    p = tmp_path / name
    gio.write_disparity(p, np.ones((3, 3)))
    before = p.read_bytes()

    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(gio.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        gio.write_disparity(p, np.full((30, 30), 2.0))
    assert p.read_bytes() == before  # the old file is untouched
    assert sorted(x.name for x in tmp_path.iterdir()) == [name]  # no temp file left
    monkeypatch.undo()
    gio.write_disparity(tmp_path / "new.pfm", np.ones((2, 2)))
    mode = (tmp_path / "new.pfm").stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask


def test_writer_into_missing_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope"):
        gio.write_pfm(tmp_path / "nope" / "a.pfm", np.ones((2, 2)))


# --------------------------------------------------------------------------- rejection


def test_missing_file_and_directory(tmp_path):
    _expect_error(tmp_path / "missing.pfm", "no such file")
    _expect_error(tmp_path / "missing.png", "no such file")
    d = tmp_path / "dir.pfm"
    d.mkdir()
    _expect_error(d, "directory")


_GOOD = _pfm_bytes(np.arange(6, dtype=np.float32).reshape(2, 3))


@pytest.mark.parametrize("content,keywords", [
    (b"", ["magic"]),
    (b"P6\n3 2\n255\n" + b"\0" * 18, ["magic"]),
    (b"PX" + _GOOD[2:], ["magic"]),
    (b"\x89PNG\r\n\x1a\n" + b"\0" * 40, ["magic", "PNG"]),
    (b"Pf3 2\n-1.0\n" + _GOOD[12:], ["whitespace"]),
    (b"Pf\n3 ", ["truncated", "header"]),
    (b"Pf\n3 2\n-1.0", ["truncated", "header"]),
    (_GOOD[:-1], ["truncated", "24 bytes", "23"]),
    (_GOOD[:12], ["truncated"]),
    (_GOOD + b"\0\0\0\0", ["trailing", "4 too many"]),
    (b"Pf\n4 2\n-1.0\n" + _GOOD[12:] + b"\0" * 4, ["truncated", "4x2"]),
    (b"Pf\n2 2\n-1.0\n" + _GOOD[12:], ["trailing", "2x2"]),
    (b"PF\n3 2\n-1.0\n" + _GOOD[12:], ["truncated", "3 channels"]),
    (b"Pf\nabc 2\n-1.0\n" + _GOOD[12:], ["width", "abc"]),
    (b"Pf\n3 2.0\n-1.0\n" + _GOOD[12:], ["height", "2.0"]),
    (b"Pf\n0 2\n-1.0\n" + _GOOD[12:], ["width", "positive"]),
    (b"Pf\n3 -2\n-1.0\n" + _GOOD[12:], ["height", "-2"]),
    (b"Pf\n3 2\nabc\n" + _GOOD[12:], ["scale", "abc"]),
    (b"Pf\n3 2\n0.0\n" + _GOOD[12:], ["scale", "non-zero"]),
    (b"Pf\n3 2\nnan\n" + _GOOD[12:], ["scale"]),
    (b"Pf\n3 2\ninf\n" + _GOOD[12:], ["scale"]),
    (b"Pf\n#" + b"x" * 70000 + b"\n3 2\n-1.0\n" + _GOOD[12:], ["longer"]),
])
def test_broken_pfm(tmp_path, content, keywords):
    p = tmp_path / "broken.pfm"
    p.write_bytes(content)
    _expect_error(p, *keywords)


def _assert_small_and_quick(path, *keywords, limit=4 << 20):
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        _expect_error(path, *keywords)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - t0 < 5.0
    assert peak < limit, f"reading {path} allocated {peak} bytes"


@pytest.mark.parametrize("magic", [b"Pf", b"PF"])
def test_hostile_pfm_header_allocates_nothing_big(tmp_path, magic):
    p = tmp_path / "hostile.pfm"
    p.write_bytes(magic + b"\n100000 100000\n-1.0\n" + b"\0" * 1000)
    _assert_small_and_quick(p, "truncated", "100000x100000")
    p.write_bytes(magic + b"\n" + b"9" * 40 + b" 9\n-1.0\n" + b"\0" * 1000)
    _assert_small_and_quick(p, "truncated")


def test_hostile_png_header_allocates_nothing_big(tmp_path):
    ihdr = struct.pack(">IIBBBBB", 100000, 100000, 16, 0, 0, 0, 0)
    idat = zlib.compress(b"\0" * 1000)
    p = tmp_path / "hostile.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", idat)
                  + _png_chunk(b"IEND", b""))
    _assert_small_and_quick(p, "100000x100000")


def test_png_header_larger_than_its_data_could_hold(tmp_path):
    # within MAX_PNG_PIXELS, but 1 KB of deflate cannot expand to 8000x8000x2 bytes
    ihdr = struct.pack(">IIBBBBB", 8000, 8000, 16, 0, 0, 0, 0)
    p = tmp_path / "liar.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
                  + _png_chunk(b"IDAT", zlib.compress(b"\0" * 100000)[:1000])
                  + _png_chunk(b"IEND", b""))
    assert 8000 * 8000 <= gio.MAX_PNG_PIXELS
    _assert_small_and_quick(p, "8000x8000", "cannot hold")


def test_png_over_the_pixel_limit(tmp_path, monkeypatch):
    p = tmp_path / "big.png"
    p.write_bytes(_png16_bytes(np.ones((20, 20), np.uint16)))
    monkeypatch.setattr(gio, "MAX_PNG_PIXELS", 399)
    _expect_error(p, "20x20", "limit")


@pytest.mark.parametrize("limit", [10, 200])  # Pillow: 2x over its limit error, 1x warning
def test_pillow_decompression_bomb_limit_is_honoured(tmp_path, monkeypatch, limit):
    p = tmp_path / "bomb.png"
    p.write_bytes(_png16_bytes(np.ones((16, 16), np.uint16)))
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", limit)
    _expect_error(p, "decompression bomb", "16x16")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 256)
    assert (gio.read_disparity(p) == 1 / 256).all()


def test_pillow_decompression_bomb_error_becomes_read_error(tmp_path, monkeypatch):
    p = tmp_path / "bomb.png"
    p.write_bytes(_png16_bytes(np.ones((4, 4), np.uint16)))

    def bomb(*args, **kwargs):
        raise Image.DecompressionBombError("Image size (16 pixels) exceeds limit")

    monkeypatch.setattr(Image, "open", bomb)
    _expect_error(p, "decompression bomb", "exceeds limit")


def test_hostile_npy_header_allocates_nothing_big(tmp_path):
    import io as pyio

    buf = pyio.BytesIO()
    np.lib.format.write_array_header_1_0(
        buf, {"descr": "<f4", "fortran_order": False, "shape": (100000, 100000)})
    p = tmp_path / "hostile.npy"
    p.write_bytes(buf.getvalue() + b"\0" * 1000)
    _assert_small_and_quick(p, "truncated", "(100000, 100000)")


def _png_via_pillow(mode, size=(6, 4)):
    def make(path):
        Image.new(mode, size).save(path)
    return make


def _png_bytes_factory(data):
    def make(path):
        path.write_bytes(data)
    return make


_PNG_OK = _png16_bytes(np.arange(1, 13, dtype=np.uint16).reshape(3, 4) * 100)


def _png_16bit_rgb(path):
    ihdr = struct.pack(">IIBBBBB", 2, 2, 16, 2, 0, 0, 0)
    raw = (b"\0" + b"\1" * 12) * 2
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
                     + _png_chunk(b"IDAT", zlib.compress(raw)) + _png_chunk(b"IEND", b""))


def _corrupt_idat(path):
    raw = b"".join(b"\0" + (np.full(4, 300, ">u2")).tobytes() for _ in range(3))
    z = bytearray(zlib.compress(raw))
    z[2:6] = b"\xff\xff\xff\xff"  # garbage inside the deflate stream, CRC still right
    ihdr = struct.pack(">IIBBBBB", 4, 3, 16, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr)
                     + _png_chunk(b"IDAT", bytes(z)) + _png_chunk(b"IEND", b""))


def _bad_crc(data):
    b = bytearray(data)
    b[30] ^= 0xFF  # inside IHDR's CRC
    return bytes(b)


@pytest.mark.parametrize("make,keywords", [
    (_png_via_pillow("L"), ["8-bit grayscale", "16-bit"]),
    (_png_via_pillow("RGB"), ["RGB"]),
    (_png_via_pillow("RGBA"), ["RGBA"]),
    (_png_via_pillow("P"), ["palette"]),
    (_png_via_pillow("LA"), ["grayscale+alpha"]),
    (_png_via_pillow("1"), ["1-bit"]),
    (_png_16bit_rgb, ["16-bit RGB"]),
    (_png_bytes_factory(b"this is not a png at all" * 10), ["signature"]),
    (_png_bytes_factory(b"Pf\n1 1\n-1.0\n\0\0\0\0"), ["signature", "PFM"]),
    (_png_bytes_factory(_PNG_OK[:len(_PNG_OK) // 2]), ["truncated"]),
    (_png_bytes_factory(_PNG_OK[:-12]), ["truncated"]),
    (_png_bytes_factory(_PNG_OK + b"junk"), ["trailing", "4 bytes"]),
    (_png_bytes_factory(_bad_crc(_PNG_OK)), ["CRC", "IHDR"]),
    (_png_bytes_factory(_PNG_OK[:8] + _PNG_OK[33:]), ["IHDR"]),
    (_corrupt_idat, ["broken PNG"]),
])
def test_broken_png(tmp_path, make, keywords):
    p = tmp_path / "000000_10.png"
    make(p)
    _expect_error(p, *keywords)


def _npy_of(a, **kw):
    def make(path):
        with open(path, "wb") as f:
            np.save(f, a, **kw)
    return make


def _npy_raw(data):
    def make(path):
        path.write_bytes(data)
    return make


def _npy_bytes(a):
    import io as pyio

    b = pyio.BytesIO()
    np.save(b, a)
    return b.getvalue()


@pytest.mark.parametrize("make,keywords", [
    (_npy_of(np.zeros((2, 3, 4), np.float32)), ["3-D", "(2, 3, 4)"]),
    (_npy_of(np.zeros(5, np.float32)), ["1-D"]),
    (_npy_of(np.array([[1, None]], dtype=object), allow_pickle=True), ["object"]),
    (_npy_of(np.zeros((2, 2), complex)), ["complex"]),
    (_npy_of(np.zeros((2, 2), bool)), ["bool"]),
    (_npy_of(np.zeros((2, 2), [("a", "f4"), ("b", "i4")])), ["dtype"]),
    (_npy_of(np.zeros((2, 2), "U3")), ["dtype"]),
    (_npy_of(np.zeros((0, 3), np.float32)), ["positive"]),
    (_npy_raw(_npy_bytes(np.ones((4, 4), np.float32))[:-3]), ["truncated", "64 bytes"]),
    (_npy_raw(_npy_bytes(np.ones((4, 4), np.float32)) + b"\0"), ["trailing"]),
    (_npy_raw(b"\x93NUMPY\x01\x00\x10\x00{'descr': '<f4'  \n"), ["header"]),
    (_npy_raw(b"\x93NUMPY\x01\x00"), ["header"]),
    (_npy_raw(b"not an npy file"), ["magic"]),
])
def test_broken_npy(tmp_path, make, keywords):
    p = tmp_path / "d.npy"
    make(p)
    _expect_error(p, *keywords)
