"""Stores from someone else, continued (see ``tests/test_untrusted.py``): HDF5 datasets
whose declared sizes lie, special files in a Zarr part read through zarr-python,
JSON nested too deeply to parse, failure messages that would print lines of their
own, and part metadata whose params disagree with the manifest's. Every bad store
is a good one with one edit (``tests/hostile.py``, or plain h5py / JSON calls); no
test allocates what the lie declares: each checks that the error comes first."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import threading

import h5py
import numpy as np
import pytest

from gtcompile.errors import StoreCorruptError, StoreError
from gtcompile.store import open_store

import hostile as H
from fake_trees import make_sceneflow
from hostile import assert_one_line_error, run

FORMATS = ["zarr", "hdf5"]
#: Far beyond any machine's memory: a read of it fails at once (MemoryError) rather
#: than using RAM, so a missing check shows as a wrong exception, not as swapping.
HUGE = 1 << 40


# ---------------------------------------------------------------------- helpers
def _cli(*args, timeout=30):
    return subprocess.run([sys.executable, "-c", "from gtcompile_cli.main import main; main()",
                           *map(str, args)], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """``{fmt: (tree, store)}``: one good store of each backend (copied per test)."""
    base = tmp_path_factory.mktemp("good")
    tree = make_sceneflow(base / "sf", n=3, size=(24, 48), with_images=False)
    out = {}
    for fmt in FORMATS:
        store = base / f"s{H.SUFFIX[fmt]}"
        r = run("build", tree.root, "-o", store, "--dataset", "sceneflow", "--workers", 1,
                "--quiet")
        assert r.exit_code == 0, r.output
        out[fmt] = (tree, store)
    return out


@pytest.fixture(params=FORMATS)
def fmt(request):
    return request.param


@pytest.fixture
def store(good, fmt, tmp_path):
    """A fresh copy of the good store of ``fmt``."""
    return H.copy_store(good[fmt][1], tmp_path / f"s{H.SUFFIX[fmt]}")


def _h5_lying_uint8(store, path, n):
    """HDF5: the uint8 dataset at ``path`` becomes a chunked, gzip'ed one declaring
    ``n`` bytes: its own bytes first, the rest never written (the fill value, a
    space, which JSON would parse as whitespace): a few KB on disk."""
    with h5py.File(store, "a") as f:
        orig = np.asarray(f[path][()])
        del f[path]
        d = f.create_dataset(path, shape=(n,), dtype=np.uint8, chunks=(1 << 20,),
                             compression="gzip", fillvalue=32)
        d[:orig.size] = orig


def _h5_replace(store, path, data, **kw):
    with h5py.File(store, "a") as f:
        del f[path]
        f.create_dataset(path, data=data, **kw)


def _h5_part_meta(store, name):
    with h5py.File(store, "r") as f:
        return json.loads(np.asarray(f[f"parts/{name}/meta"][()]).tobytes())


def _edit_part_meta(store, name, fn):
    """``fn(meta)`` edits the part metadata of part ``name`` in place (either backend)."""
    if H.is_zarr(store):
        H.edit_part_json(store, name, lambda doc: fn(doc["attributes"]["gtcompile_part"]))
        return
    meta = _h5_part_meta(store, name)
    fn(meta)
    _h5_replace(store, f"parts/{name}/meta", np.frombuffer(json.dumps(meta).encode(), np.uint8))


# ----------------------------- 1. HDF5 datasets read whole, whatever size they declare
@pytest.mark.parametrize("which", ["manifest", "meta"])
def test_h5_json_dataset_declaring_more_than_is_stored_is_refused(good, tmp_path, which):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    key = H.key_in_part(store, name)
    path = "manifest" if which == "manifest" else f"parts/{name}/meta"
    _h5_lying_uint8(store, path, HUGE)
    with pytest.raises(StoreCorruptError, match=rf"/{path} claims {HUGE} bytes"):
        with open_store(store) as s:
            s.read(key)
    assert_one_line_error(run("info", store), f"/{path}", str(HUGE))


@pytest.mark.parametrize("data", [np.zeros((4, 8), np.uint8), np.zeros(16, np.float64)],
                         ids=["2-D", "float64"])
def test_h5_json_dataset_of_another_shape_or_dtype_is_refused(good, tmp_path, data):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    _h5_replace(store, "manifest", data)
    with pytest.raises(StoreCorruptError, match="not 1-D uint8"):
        open_store(store)


def test_h5_manifest_stored_contiguously_but_never_written_is_refused(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    with h5py.File(store, "a") as f:  # contiguous, no storage allocated: all fill value
        del f["manifest"]
        f.create_dataset("manifest", shape=(HUGE,), dtype=np.uint8)
    with pytest.raises(StoreCorruptError, match=rf"claims {HUGE} bytes .*, but only 0 are"):
        open_store(store)


def _h5_lying_index(store, name, rows, *, cols=2, length=True, keep=True):
    """HDF5: ``/parts/<name>/index`` becomes a chunked, gzip'ed ``(rows, cols)`` uint64
    dataset of zeros beyond its own rows (``keep``; never written), and the data's
    ``length`` attribute (with ``length``) claims ``rows`` chunks."""
    with h5py.File(store, "a") as f:
        g = f[f"parts/{name}"]
        orig = np.asarray(g["index"][()])
        del g["index"]
        d = g.create_dataset("index", shape=(rows, cols) if cols else (rows,), dtype="<u8",
                             chunks=(min(rows, 1 << 16), cols) if cols else (1 << 16,),
                             compression="gzip", fillvalue=0)
        if cols == 2 and keep:
            d[:orig.shape[0]] = orig
        if length:
            g["data"].attrs["length"] = rows * int(g["data"].attrs["chunk_bytes"])


def test_h5_frame_index_larger_than_the_data_is_refused_before_reading(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    key = H.key_in_part(store, name)
    _h5_lying_index(store, name, HUGE >> 4)  # 1 TiB of index rows
    msg = "field data.attrs length is malformed"
    with open_store(store) as s, pytest.raises(StoreCorruptError, match=msg):
        s.read(key)
    r = run("verify", store)
    assert r.exit_code == 1 and msg in r.output and "Traceback" not in r.output


def test_h5_frame_index_not_stored_is_refused(good, tmp_path):
    """Chunks of 1 byte: as many index rows as the data has bytes (which the frames'
    sizes allow), but the index's own rows were never written."""
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    key = H.key_in_part(store, name)
    with h5py.File(store, "r") as f:
        n = int(f[f"parts/{name}/data"].shape[0])
    _h5_lying_index(store, name, n, keep=False)
    with h5py.File(store, "a") as f:
        f[f"parts/{name}/data"].attrs["chunk_bytes"] = 1
        f[f"parts/{name}/data"].attrs["length"] = n
    with open_store(store) as s, pytest.raises(StoreCorruptError, match="/index claims"):
        s.read(key)


@pytest.mark.parametrize("cols", [0, 3], ids=["1-D", "3 columns"])
def test_h5_raw_chunks_checks_the_index_before_reading_it(good, tmp_path, cols):
    from gtcompile.store._codec import CorruptData
    from gtcompile.store._hdf5 import Hdf5Backend
    from gtcompile.store._store import chunk_codec

    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    _h5_lying_index(store, name, HUGE >> 5, cols=cols, length=False)
    backend = Hdf5Backend(store)
    try:
        state = backend.load_state()
        with pytest.raises(CorruptData, match="index"):
            backend.raw_chunks(name, state["parts"][name], chunk_codec("hdf5"), [(0, 1)])
    finally:
        backend.close()


def test_h5_good_store_still_copies_raw_chunks(good):
    from gtcompile.store._hdf5 import Hdf5Backend
    from gtcompile.store._store import chunk_codec

    backend = Hdf5Backend(good["hdf5"][1])
    try:
        state = backend.load_state()
        name = sorted(state["parts"])[0]
        got = backend.raw_chunks(name, state["parts"][name], chunk_codec("hdf5"), [(0, 2)])
        assert len(got) == 1 and len(got[0]) == 2 and all(got[0])
    finally:
        backend.close()


# --------------------------------- 2. special files in a part read through zarr-python
def _no_hang(fn, fifo, seconds=20):
    """``fn()``'s exception (None if it returned); a ``fn`` still blocked on ``fifo``
    after ``seconds`` is released (a writer opens and closes the FIFO) and the test
    fails."""
    out = {}

    def target():
        try:
            fn()
        except BaseException as e:
            out["e"] = e
    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
        t.join(seconds)
        pytest.fail(f"blocked on the FIFO {fifo} for {seconds} s")
    return out.get("e")


def _zarr_generic_part_with_fifo(good, tmp_path, where="c/0"):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    # a data type gtcompile does not write: the part is read by zarr-python
    H.edit_part_json(store, name, lambda doc: doc.__setitem__("data_type", "int8"))
    fifo = store / "parts" / name / where
    if fifo.exists():
        fifo.unlink()
    os.mkfifo(fifo)
    return store, name, fifo


@pytest.mark.parametrize("where", ["c/0", ".zarray"])
def test_zarr_fifo_in_a_generic_part_does_not_hang_a_read(good, tmp_path, where):
    store, name, fifo = _zarr_generic_part_with_fifo(good, tmp_path, where)
    key = H.key_in_part(store, name)

    def read():
        with open_store(store) as s:
            s.read(key)
    e = _no_hang(read, fifo)
    assert isinstance(e, StoreCorruptError), repr(e)
    assert str(fifo) in str(e) and "FIFO" in str(e)


@pytest.mark.parametrize("command", ["verify", "stats"])
def test_zarr_fifo_in_a_generic_part_does_not_hang_the_cli(good, tmp_path, command):
    store, _name, fifo = _zarr_generic_part_with_fifo(good, tmp_path)
    r = _cli(command, store)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "FIFO" in r.stdout + r.stderr and str(fifo) in r.stdout + r.stderr


def test_zarr_generic_part_of_regular_files_is_still_read(good, tmp_path):
    """The check refuses special files only: the same part, as plain files, reads (as
    int8 now, which the decoder takes as bytes or refuses, but never hangs on)."""
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    doc = json.loads((store / "parts" / name / "zarr.json").read_text())
    from gtcompile.store._zarr import ZarrPartReader

    reader = ZarrPartReader(store / "parts" / name, {**doc, "data_type": "int8"})
    try:
        assert not reader.fast
        (got,) = reader.read([(0, 16)])
        assert got.shape == (16,)
    finally:
        reader.close()


# ------------------------------------------------------- 3. JSON nested too deeply
DEEP = "[" * 100000 + "]" * 100000


@pytest.mark.parametrize("where", ["manifest", "part", "sidecar", "h5-manifest", "h5-meta"])
def test_deeply_nested_json_is_a_one_line_error(good, tmp_path, where):
    fmt = "hdf5" if where.startswith(("h5", "sidecar")) else "zarr"
    store = H.copy_store(good[fmt][1], tmp_path / f"s{H.SUFFIX[fmt]}")
    name = H.first_part(store)
    key = H.key_in_part(store, name)
    deep = np.frombuffer(DEEP.encode(), np.uint8)
    if where == "manifest":
        (store / "manifest.json").write_text(DEEP)
    elif where == "part":
        (store / "parts" / name / "zarr.json").write_text(DEEP)
    elif where == "sidecar":  # a sidecar extending the .h5, as a killed writer leaves
        (tmp_path / "s.h5.parts").mkdir()
        (tmp_path / "s.h5.parts" / "manifest.json").write_text(DEEP)
    elif where == "h5-manifest":
        _h5_replace(store, "manifest", deep)
    else:
        _h5_replace(store, f"parts/{name}/meta", deep)
    with pytest.raises(StoreError, match="nested too deeply"):
        with open_store(store) as s:
            s.read(key)
    for cmd in ("info", "verify", "stats"):
        r = run(cmd, store)
        assert r.exit_code == 1 and "Traceback" not in r.output, r.output
        assert isinstance(r.exception, SystemExit), repr(r.exception)
        assert "nested too deeply" in r.output


def test_provenance_nested_as_deep_as_the_parser_takes_is_read(good, tmp_path):
    """JSON that parses (900 levels) but is deeper than Python's recursion takes twice
    over: the copies the store hands out are made without recursing."""
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    deep = "[" * 900 + "1" + "]" * 900

    def edit(doc):
        doc["attributes"]["gtcompile_part"]["samples"]["provenance"][0]["deep"] = "DEEP"
    H.edit_part_json(store, name, edit)
    p = store / "parts" / name / "zarr.json"
    p.write_text(p.read_text().replace('"DEEP"', deep))
    with open_store(store) as s:
        got = s.provenance_all()
    assert sum("deep" in v for v in got.values()) == 1
    for cmd in ("info", "verify", "stats"):
        r = run(cmd, store)
        assert r.exit_code == 0 and "Traceback" not in r.output, (cmd, r.output)


def test_deeply_nested_lock_holder_is_no_error(good, tmp_path):
    """A ``.lock`` holding deep JSON (the holder's description) is just unreadable."""
    from gtcompile.store._lock import _read_holder

    p = tmp_path / "lock"
    p.write_text("[" * 4000 + "]" * 4000)
    fd = os.open(p, os.O_RDONLY)
    try:
        assert _read_holder(fd) == {}
    finally:
        os.close(fd)


# ------------------------------------------- 4. failure messages print lines of their own
FAKE = "line1\n  PROBLEM TRAIN/x.pfm: forged\rOK\x1b[31mRED\u2028end"


def test_failure_messages_are_shown_on_one_line(store):
    H.edit_manifest(store, lambda s: s["failures"].__setitem__("a/b.pfm", {"message": FAKE}))
    want = r"line1\n  PROBLEM TRAIN/x.pfm: forged\rOK\x1b[31mRED\u2028end"
    r = run("info", store)
    assert r.exit_code == 0, r.output
    failed = [ln for ln in r.output.splitlines() if "FAILED" in ln]
    assert failed == [f"  FAILED a/b.pfm: {want}"], r.output
    assert not any(c in r.output for c in "\r\x1b\u2028")
    r = run("verify", store)
    assert r.exit_code == 1, r.output
    assert f"  PROBLEM a/b.pfm: failed at build time: {want}" in r.output.splitlines()
    assert not any(ln.startswith("  PROBLEM TRAIN/x.pfm") for ln in r.output.splitlines())
    assert not any(c in r.output for c in "\r\x1b\u2028")


def test_failed_keys_with_control_characters_are_shown_on_one_line(store):
    H.edit_manifest(store, lambda s: s["failures"].__setitem__("a/b\nOK.pfm", "boom"))
    r = run("info", store)
    assert r.exit_code == 0, r.output
    assert r"  FAILED a/b\nOK.pfm: boom" in r.output.splitlines()
    assert "OK.pfm" not in [ln.strip() for ln in r.output.splitlines()]


def test_failures_keep_their_text_in_the_api_and_json(store):
    H.edit_manifest(store, lambda s: s["failures"].__setitem__("a/b.pfm", {"message": FAKE}))
    with open_store(store) as s:
        assert s.failures() == {"a/b.pfm": FAKE}
    r = run("info", store, "--json")
    assert json.loads(r.output)["failures"] == [{"key": "a/b.pfm", "error": FAKE}]


# --------------------------------------- 5. part params that disagree with the manifest
@pytest.mark.parametrize("change", [{"eps": 1.0}, {"window": [3, 9]}], ids=["eps", "window"])
def test_part_params_differing_from_the_manifest_are_refused(store, change):
    name = H.first_part(store)
    key = H.key_in_part(store, name)
    _edit_part_meta(store, name, lambda m: m["params"].update(change))
    with open_store(store) as s, pytest.raises(StoreCorruptError, match="params") as e:
        s.read(key)
    assert f"part {name}" in str(e.value)
    # as a [part, slot] the part does not hold: the part's metadata, which verify
    # reads first for every sample's provenance, does not match the manifest
    text = "window 3x9" if "window" in change else "eps 1 "
    for cmd in ("verify", "info", "stats"):
        assert_one_line_error(run(cmd, store), f"part {name}", "params", text)


def test_build_refuses_part_params_differing_from_the_manifest(good, fmt, tmp_path):
    tree, src = good[fmt]
    store = H.copy_store(src, tmp_path / f"s{H.SUFFIX[fmt]}")
    name = H.first_part(store)
    _edit_part_meta(store, name, lambda m: m["params"].update(eps=1.0))
    r = run("build", tree.root, "-o", store, "--dataset", "sceneflow", "--workers", 1,
            "--quiet")
    assert_one_line_error(r, "params", name)


def test_good_stores_still_verify(good, fmt):
    tree, store = good[fmt]
    r = run("verify", store, "--sources", tree.root)
    assert r.exit_code == 0, r.output
