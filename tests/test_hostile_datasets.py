"""Dataset trees, list files and disparity files from someone else: nothing in them
makes discovery or a reader do work or allocate memory out of proportion to their
bytes, hang, guess, or answer with a number for input of the wrong shape. Every bad
input is refused with a one-line error naming the file and what is wrong.

1. symbolic links that fan out (each level links the next twice): bounded walks;
2. list files that are FIFOs, devices, huge, start with a BOM or name a directory;
3. PNGs whose compressed data hold more than the IHDR says;
4. ``.npy`` float64 values beyond the float32 range;
5. decoding a PNG does not copy the file (a large ancillary chunk costs nothing).
"""
from __future__ import annotations

import os
import shlex
import shutil
import struct
import subprocess
import sys
import threading
import tracemalloc
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

import gtcompile.datasets.tree as gtree
import gtcompile.io as gio
import gtcompile.sources as gsrc
from gtcompile.datasets import discover
from gtcompile.errors import DatasetLayoutError, DisparityReadError

from hostile import assert_one_line_error, run


# ---------------------------------------------------------------------- helpers
def _cli(*args, timeout=60, **kw):
    return subprocess.run([sys.executable, "-c", "from gtcompile_cli.main import main; main()",
                           *map(str, args)], capture_output=True, text=True, timeout=timeout,
                          **kw)


def _pfm(path: Path, h: int = 3, w: int = 4) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    gio.write_pfm(path, np.ones((h, w), np.float32))
    return path


# ---------------------------------------------------- 1. symbolic link fan-out
def _fanout(base: Path, depth: int, leaf: str = "x.pfm") -> Path:
    """``base/l0 .. l<depth-1>``, each ``l<i>`` holding two links ``a`` and ``b`` to
    ``../l<i+1>``; ``leaf`` (a path) in the last one. No link leaves ``base`` or
    points to an ancestor: the walk reaches ``l<i>`` by 2**i paths."""
    base.mkdir(parents=True)
    for i in range(depth):
        (base / f"l{i}").mkdir()
    for i in range(depth - 1):
        for name in ("a", "b"):
            (base / f"l{i}" / name).symlink_to(f"../l{i + 1}")
    _pfm(base / f"l{depth - 1}" / leaf)
    return base


@pytest.mark.parametrize("pattern", ["**/*.pfm", "**", "*/*/*/*/*/*/*/*/*/*/*/*/*.pfm",
                                     "**/x.pfm", "l0/**/*.pfm"])
def test_1_glob_over_links_that_fan_out_is_refused(tmp_path, pattern):
    root = _fanout(tmp_path / "r", 14)
    with pytest.raises(DatasetLayoutError, match="paths") as e:
        discover(root, "glob", pattern=pattern)
    msg = str(e.value)
    assert "\n" not in msg and "MAX_LINK_PATHS" in msg and str(root) in msg


def test_1_sceneflow_over_links_that_fan_out_is_refused(tmp_path):
    _fanout(tmp_path / "r" / "Monkaa" / "disparity", 14, leaf="left/0001.pfm")
    with pytest.raises(DatasetLayoutError, match="MAX_LINK_PATHS"):
        discover(tmp_path / "r", "sceneflow")


def test_1_fanout_cli_is_a_one_line_error(tmp_path):
    root = _fanout(tmp_path / "r", 14)
    r = run("build", root, "-o", tmp_path / "s.zarr", "--dataset", "glob", "--pattern",
            "**/*.pfm", "--dry-run")
    assert_one_line_error(r, "symbolic links", "MAX_LINK_PATHS")
    _fanout(tmp_path / "sf" / "Monkaa" / "disparity", 14, leaf="left/0001.pfm")
    r = run("build", tmp_path / "sf", "-o", tmp_path / "s2.zarr", "--dry-run")
    assert_one_line_error(r, "symbolic links", "MAX_LINK_PATHS")


def test_1_deep_fanout_is_refused_quickly(tmp_path):
    """The reviewer's tree (19 levels: 2**18 paths to the last folder; > 60 s and 558 MB
    before) is refused after a few dozen folders."""
    import time

    root = _fanout(tmp_path / "r", 19)
    t0 = time.perf_counter()
    for pattern in ("**/*.pfm", "**"):
        with pytest.raises(DatasetLayoutError, match="MAX_LINK_PATHS"):
            discover(root, "glob", pattern=pattern)
    assert time.perf_counter() - t0 < 5


def _linked_subsets(tmp_path: Path, names: int) -> Path:
    """A SceneFlow Monkaa tree whose one real scene is linked in under ``names - 1``
    more names (and a second level: each scene holds a link to a shared folder)."""
    disp = tmp_path / "r" / "Monkaa" / "disparity"
    for f in ("0001.pfm", "0002.pfm"):
        _pfm(disp / "scene" / "left" / f)
    for i in range(1, names):
        (disp / f"alias{i}").symlink_to("scene")
    return tmp_path / "r"


@pytest.mark.parametrize("names", [2, 3])
def test_1_a_folder_linked_in_under_a_few_names_keeps_all_samples(tmp_path, names):
    root = _linked_subsets(tmp_path, names)
    keys = [s.key for s in discover(root, "sceneflow")]
    dirs = ["scene"] + [f"alias{i}" for i in range(1, names)]
    assert keys == sorted(f"Monkaa/disparity/{d}/left/{f}" for d in dirs
                          for f in ("0001.pfm", "0002.pfm"))
    for pattern in ("**/*.pfm", "**", "*/*/*/left/*.pfm"):
        got = [s.key for s in discover(root, "glob", pattern=pattern)]
        assert got == keys, pattern


def test_1_nested_links_within_the_limit_keep_all_samples(tmp_path):
    """Two levels of links, each reaching a folder by 2 names: 4 paths to the leaf
    (under the default limit): every path gives its samples, as before."""
    root = tmp_path / "r"
    _pfm(root / "shared" / "leaf" / "x.pfm")
    for top in ("a", "b"):
        (root / top).mkdir()
        (root / top / "s1").symlink_to(root / "shared")
        (root / top / "s2").symlink_to(root / "shared")
    keys = [s.key for s in discover(root, "glob", pattern="**/*.pfm")]
    assert keys == sorted(["shared/leaf/x.pfm"] + [f"{t}/{s}/leaf/x.pfm" for t in "ab"
                                                    for s in ("s1", "s2")])


def test_1_the_limit_is_a_named_constant(tmp_path, monkeypatch):
    root = _linked_subsets(tmp_path, 3)  # the scene folder by 3 paths
    monkeypatch.setattr(gtree, "MAX_LINK_PATHS", 3)
    assert len(discover(root, "sceneflow")) == 6
    assert len(discover(root, "glob", pattern="**/*.pfm")) == 6
    monkeypatch.setattr(gtree, "MAX_LINK_PATHS", 2)
    for args in (("sceneflow",), ("glob",)):
        kw = {"pattern": "**/*.pfm"} if args[0] == "glob" else {}
        with pytest.raises(DatasetLayoutError, match=r"more than 2 paths") as e:
            discover(root, *args, **kw)
        assert "scene" in str(e.value)


def test_1_links_to_an_ancestor_are_still_skipped(tmp_path):
    root = tmp_path / "r"
    _pfm(root / "a" / "x.pfm")
    for i in range(12):  # many links back up: each is a loop, none is entered
        (root / "a" / f"up{i}").symlink_to(root)
    assert [s.key for s in discover(root, "glob", pattern="**/*.pfm")] == ["a/x.pfm"]
    assert [s.key for s in discover(root, "glob", pattern="**")] == ["a/x.pfm"]


# ---------------------------------------------------------------- 2. list files
def _list_root(tmp_path: Path) -> Path:
    root = tmp_path / "r"
    _pfm(root / "a.pfm")
    _pfm(root / "sub" / "b.pfm")
    return root


def test_2_fifo_list_without_a_writer_does_not_hang(tmp_path):
    root = _list_root(tmp_path)
    fifo = tmp_path / "fifo.txt"
    os.mkfifo(fifo)
    r = _cli("build", root, "--dataset", "list", "--list", fifo, "-o", tmp_path / "s.zarr",
             timeout=30)
    assert r.returncode == 1, r
    assert "Traceback" not in r.stderr and "lists no files" in r.stderr, r.stderr
    with pytest.raises(DatasetLayoutError, match="lists no files"):
        discover(root, "list", list_file=fifo)


def test_2_list_from_a_pipe_with_a_writer_is_read(tmp_path):
    root = _list_root(tmp_path)
    rfd, wfd = os.pipe()

    def write():
        with os.fdopen(wfd, "w") as f:
            f.write("a.pfm\nsub/b.pfm\n")

    t = threading.Thread(target=write)
    t.start()
    try:
        samples = discover(root, "list", list_file=f"/dev/fd/{rfd}")
    finally:
        t.join()
        os.close(rfd)
    assert [s.key for s in samples] == ["a.pfm", "sub/b.pfm"]


@pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")
def test_2_list_by_process_substitution_is_read(tmp_path):
    root = _list_root(tmp_path)
    cmd = (f"{shlex.quote(sys.executable)} -c 'from gtcompile_cli.main import main; main()' "
           f"build {shlex.quote(str(root))} --dataset list "
           f"--list <(printf 'a.pfm\\nsub/b.pfm\\n') -o {shlex.quote(str(tmp_path / 's.zarr'))} "
           f"--dry-run")
    r = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert "a.pfm" in r.stdout and "sub/b.pfm" in r.stdout and "new       : 2" in r.stdout, \
        r.stdout


def _limited_memory():
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (3 << 30, 3 << 30))


@pytest.mark.parametrize("how", ["device", "link"])
def test_2_list_that_is_a_device_is_refused(tmp_path, how):
    if not os.path.exists("/dev/zero"):
        pytest.skip("no /dev/zero")
    root = _list_root(tmp_path)
    lst = Path("/dev/zero")
    if how == "link":
        lst = tmp_path / "zero.txt"
        lst.symlink_to("/dev/zero")
    # the CLI first, its memory capped so that reading /dev/zero cannot take the
    # machine down (it read until MemoryError)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    r = _cli("build", root, "--dataset", "list", "--list", lst, "-o", tmp_path / "s.zarr",
             timeout=60, preexec_fn=_limited_memory, env=env)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "character device" in r.stderr and str(lst) in r.stderr
    with pytest.raises(DatasetLayoutError, match="character device") as e:
        discover(root, "list", list_file=lst)
    assert str(lst) in str(e.value)


def test_2_list_larger_than_the_cap_is_refused(tmp_path, monkeypatch):
    root = _list_root(tmp_path)
    monkeypatch.setattr(gsrc, "MAX_TEXT_BYTES", 100)
    lst = tmp_path / "l.txt"
    lst.write_text("a.pfm\n" * 20)  # 120 bytes
    with pytest.raises(DatasetLayoutError, match=r"more than 100 bytes.*MAX_TEXT_BYTES") as e:
        discover(root, "list", list_file=lst)
    assert str(lst) in str(e.value) and "\n" not in str(e.value)
    lst.write_text("a.pfm\n")
    assert [s.key for s in discover(root, "list", list_file=lst)] == ["a.pfm"]
    # a pipe that never stops is cut off at the cap too
    rfd, wfd = os.pipe()
    stop = threading.Event()

    def write():
        try:
            with os.fdopen(wfd, "wb") as f:
                while not stop.is_set():
                    f.write(b"a.pfm\n" * 100)
        except (BrokenPipeError, OSError):
            pass

    t = threading.Thread(target=write)
    t.start()
    try:
        with pytest.raises(DatasetLayoutError, match="more than 100 bytes"):
            discover(root, "list", list_file=f"/dev/fd/{rfd}")
    finally:
        stop.set()
        os.close(rfd)
        t.join()


def test_2_the_text_cap_is_generous():
    assert gsrc.MAX_TEXT_BYTES >= 64 << 20


def test_2_utf8_bom_is_not_part_of_the_first_path(tmp_path):
    root = _list_root(tmp_path)
    lst = tmp_path / "l.txt"
    lst.write_bytes(b"\xef\xbb\xbfa.pfm\nsub/b.pfm\n")
    assert [s.key for s in discover(root, "list", list_file=lst)] == ["a.pfm", "sub/b.pfm"]


def test_2_utf8_bom_at_a_url(mem, tmp_path):
    root = _list_root(tmp_path)
    mem.pipe("/hostile/l.txt", b"\xef\xbb\xbf" + f"{root}/a.pfm\n".encode())
    assert [s.key for s in discover(root, "list", list_file="memory:///hostile/l.txt")] == \
        ["a.pfm"]


def test_2_list_at_a_url_larger_than_the_cap_is_refused(mem, tmp_path, monkeypatch):
    root = _list_root(tmp_path)
    monkeypatch.setattr(gsrc, "MAX_TEXT_BYTES", 100)
    mem.pipe("/hostile/big.txt", b"a.pfm\n" * 20)
    with pytest.raises(DatasetLayoutError, match="more than 100 bytes"):
        discover(root, "list", list_file="memory:///hostile/big.txt")


def test_2_listed_directory_is_called_a_directory(tmp_path):
    root = _list_root(tmp_path)
    lst = tmp_path / "l.txt"
    lst.write_text("a.pfm\nsub\n")
    with pytest.raises(DatasetLayoutError, match=r"l.txt:2: listed disparity file .*sub is "
                                                 r"a directory"):
        discover(root, "list", list_file=lst)
    lst.write_text("sub sub/b.pfm a.pfm\n")
    with pytest.raises(DatasetLayoutError, match=r"l.txt:1: listed left image .*sub is a "
                                                 r"directory"):
        discover(root, "list", list_file=lst, column=-1, image_columns=(0, 1))
    lst.write_text("a.pfm\nnope.pfm\n")  # a missing one is still "does not exist"
    with pytest.raises(DatasetLayoutError, match=r"l.txt:2: listed disparity file .* does "
                                                 r"not exist"):
        discover(root, "list", list_file=lst)


# ------------------------------------------------------------------- 3. PNG data
def _chunk(ctype: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + ctype + body + struct.pack(">I", zlib.crc32(ctype + body))


def _png(w: int, h: int, idat: bytes | list, *, interlace: int = 0, extra: bytes = b"") -> bytes:
    idats = idat if isinstance(idat, list) else [idat]
    return (gio._PNG_SIGNATURE
            + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 16, 0, 0, 0, interlace))
            + extra + b"".join(_chunk(b"IDAT", d) for d in idats) + _chunk(b"IEND", b""))


def _rows(a: np.ndarray) -> bytes:
    """Unfiltered (filter 0) scanlines of the uint16 image ``a``."""
    return b"".join(b"\0" + r.astype(">u2").tobytes() for r in a)


def _img(h=20, w=30):
    return (np.arange(h * w, dtype=np.uint16).reshape(h, w) % 700 + 1) * 3


def test_3_png_with_more_rows_than_its_header_is_refused(tmp_path):
    a = _img(40, 30)
    p = tmp_path / "d.png"
    p.write_bytes(_png(30, 20, zlib.compress(_rows(a))))  # 40 rows, IHDR says 20
    with pytest.raises(DisparityReadError, match="trailing data in PNG") as e:
        gio.read_disparity(p)
    assert str(p) in str(e.value)
    r = run("modes", p)
    assert_one_line_error(r, "trailing data in PNG")


def test_3_png_with_junk_bytes_in_its_image_data_is_refused(tmp_path):
    data = _rows(_img()) + b"\0" * 1000
    with pytest.raises(DisparityReadError, match="trailing data in PNG"):
        gio.decode_disparity(_png(30, 20, zlib.compress(data)), name="d.png")


def test_3_png_with_bytes_after_the_zlib_stream_is_refused():
    z = zlib.compress(_rows(_img()))
    for junk in (b"x" * 10, zlib.compress(b"more")):
        with pytest.raises(DisparityReadError, match="trailing data in PNG"):
            gio.decode_disparity(_png(30, 20, z + junk), name="d.png")
        with pytest.raises(DisparityReadError, match="trailing data in PNG"):  # own IDAT
            gio.decode_disparity(_png(30, 20, [z, junk]), name="d.png")


def test_3_good_pngs_still_decode():
    a = _img()
    want = a.astype(np.float32) / 256
    z = zlib.compress(_rows(a), 9)
    for png in (_png(30, 20, z), _png(30, 20, [z[:5], z[5:40], b"", z[40:]])):
        np.testing.assert_array_equal(gio.decode_disparity(png, name="d.png"), want)
    import io as _io

    from PIL import Image

    buf = _io.BytesIO()
    Image.fromarray(a).save(buf, format="PNG")  # Pillow's own: several filters
    np.testing.assert_array_equal(gio.decode_disparity(buf.getvalue(), name="d.png"), want)


def _adam7(a: np.ndarray) -> bytes:
    passes = [(0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4),
              (1, 0, 2, 2), (0, 1, 1, 2)]
    out = b""
    for x0, y0, dx, dy in passes:
        sub = a[y0::dy, x0::dx]
        if sub.size:
            out += _rows(sub)
    return out


def test_3_interlaced_png_decodes_and_its_extra_data_is_refused():
    a = _img(13, 11)
    want = a.astype(np.float32) / 256
    good = _png(11, 13, zlib.compress(_adam7(a)), interlace=1)
    np.testing.assert_array_equal(gio.decode_disparity(good, name="d.png"), want)
    bad = _png(11, 13, zlib.compress(_adam7(a) + b"\0" * 30), interlace=1)
    with pytest.raises(DisparityReadError, match="trailing data in PNG"):
        gio.decode_disparity(bad, name="d.png")


def test_3_png_with_too_little_image_data_is_still_refused():
    z = zlib.compress(_rows(_img())[:-100])
    with pytest.raises(DisparityReadError, match="truncated"):
        gio.decode_disparity(_png(30, 20, z), name="d.png")


# --------------------------------------------------------------------- 4. .npy
@pytest.mark.parametrize("value", [3.5e38, -3.5e38, 1e300, -1e300])
@pytest.mark.parametrize("order", ["C", "F"])
def test_4_npy_float64_beyond_float32_is_refused(tmp_path, value, order):
    a = np.ones((20, 30), np.float64, order=order)
    a[3, 7] = value
    p = tmp_path / "d.npy"
    np.save(p, a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no raw numpy RuntimeWarning either
        with pytest.raises(DisparityReadError, match="does not fit in float32") as e:
            gio.read_disparity(p)
    msg = str(e.value)
    assert str(p) in msg and "(row 3, col 7)" in msg and "\n" not in msg


def test_4_npy_float64_invalid_markers_and_the_float32_maximum_are_kept(tmp_path):
    a = np.ones((4, 5), np.float64)
    a[0, 0], a[0, 1], a[0, 2] = np.inf, -np.inf, np.nan
    a[1, 0], a[1, 1] = float(np.finfo(np.float32).max), -float(np.finfo(np.float32).max)
    p = tmp_path / "d.npy"
    np.save(p, a)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        d = gio.read_disparity(p)
    assert np.isnan(d[0, :3]).all() and d[1, 0] == np.finfo(np.float32).max
    assert d[1, 1] == -np.finfo(np.float32).max and (d[2:] == 1).all()


def test_4_the_rule_is_documented():
    assert "float32 range" in gio.__doc__
    doc = (Path(__file__).parent.parent / "docs" / "datasets.md").read_text()
    assert "MAX_LINK_PATHS" in doc and "MAX_TEXT_BYTES" in doc


# ---------------------------------------------------------- 5. PNG memory peak
def _peak(fn):
    tracemalloc.start()
    try:
        try:
            fn()
        except DisparityReadError:
            pass
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_5_a_large_chunk_with_a_bad_crc_copies_nothing():
    body = b"k\0" + b"\0" * (16 << 20)
    chunk = struct.pack(">I", len(body)) + b"tEXt" + body + b"\0\0\0\0"  # bad CRC
    png = _png(30, 20, zlib.compress(_rows(_img())), extra=chunk)
    with pytest.raises(DisparityReadError, match="CRC mismatch"):
        gio.decode_disparity(png, name="d.png")
    peak = _peak(lambda: gio.decode_disparity(png, name="d.png"))
    assert peak < 1 << 20, peak


def test_5_a_large_valid_ancillary_chunk_is_not_copied():
    png = _png(30, 20, zlib.compress(_rows(_img())),
               extra=_chunk(b"tEXt", b"k\0" + b"a" * (16 << 20)))
    want = _img().astype(np.float32) / 256
    np.testing.assert_array_equal(gio.decode_disparity(png, name="d.png"), want)
    peak = _peak(lambda: gio.decode_disparity(png, name="d.png"))
    assert peak < 2 << 20, peak


def test_5_decoding_a_png_peaks_at_about_the_map(tmp_path):
    rng = np.random.default_rng(0)
    a = rng.integers(1, 65535, (512, 768), dtype=np.uint16)  # incompressible
    from PIL import Image

    p = tmp_path / "d.png"
    Image.fromarray(a).save(p, format="PNG")
    data = p.read_bytes()
    d = gio.decode_disparity(data, name=str(p))
    np.testing.assert_array_equal(d, a.astype(np.float32) / 256)
    peak = _peak(lambda: gio.decode_disparity(data, name=str(p)))
    # the map (4 B/px) plus what Pillow holds (2 B/px) and a mask (1 B/px), never a
    # copy of the file (2 B/px here)
    assert peak < 2.0 * d.nbytes, peak / d.nbytes


def test_3_idat_chunks_with_a_chunk_between_them_are_refused():
    """Pillow is given the critical chunks only; IDATs split by an ancillary chunk (not
    PNG) must not be joined into one stream by that."""
    z = zlib.compress(_rows(_img()))
    png = _png(30, 20, z[:10], extra=b"")
    png = png.replace(_chunk(b"IEND", b""), _chunk(b"tEXt", b"a\0b") + _chunk(b"IDAT", z[10:])
                      + _chunk(b"IEND", b""))
    with pytest.raises(DisparityReadError, match="IDAT chunks are not consecutive"):
        gio.decode_disparity(png, name="d.png")
