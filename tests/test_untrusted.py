"""Stores and sources from someone else (issue 10): nothing in a store or a dataset tree
makes gtcompile delete, write or read outside it, allocate more than its bytes
justify, hang, or print a traceback. Each bad store is made from a good one by
``tests/hostile.py``; each test names the finding it covers."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tracemalloc
from pathlib import Path

import numpy as np
import pytest

import gtcompile.io as gio
from gtcompile.errors import DisparityReadError, StoreCorruptError, StoreError
from gtcompile.store import open_store

import hostile as H
from fake_trees import make_sceneflow
from hostile import assert_one_line_error, run

FORMATS = ["zarr", "hdf5"]


# ---------------------------------------------------------------------- helpers


def build(tree, store):
    r = run("build", tree.root, "-o", store, "--dataset", "sceneflow", "--workers", 1,
            "--quiet")
    assert r.exit_code == 0, r.output
    return store


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    """``{fmt: (tree, store)}``: one good store of each backend (copied per test)."""
    base = tmp_path_factory.mktemp("good")
    tree = make_sceneflow(base / "sf", n=3, size=(24, 48), with_images=False)
    return {fmt: (tree, build(tree, base / f"s{H.SUFFIX[fmt]}")) for fmt in FORMATS}


@pytest.fixture(params=FORMATS)
def fmt(request):
    return request.param


@pytest.fixture
def store(good, fmt, tmp_path):
    """A fresh copy of the good store of ``fmt``."""
    return H.copy_store(good[fmt][1], tmp_path / f"s{H.SUFFIX[fmt]}")


def keys_of(store):
    return sorted(H.manifest(store)["samples"])


# ----------------------------------------- 1. a build deletes any path a manifest names
@pytest.mark.parametrize("how", ["absolute", "relative"])
def test_1_orphan_part_named_outside_is_never_deleted(store, fmt, tmp_path, how):
    victim = H.victim_dir(tmp_path / "victim")
    if fmt == "zarr":
        name = str(victim) if how == "absolute" else os.path.relpath(victim, store / "parts")
        entry = {"n": 1, "nbytes": 10, "disk": 10}
    else:  # a sidecar entry: store.h5.parts/<name>.h5
        victim_file = tmp_path / "victim3.h5"
        victim_file.write_text("precious")
        name = (str(tmp_path / "victim3") if how == "absolute" else "../victim3")
        entry = {"n": 1, "nbytes": 10, "disk": 10, "loc": "side"}
    H.edit_manifest(store, lambda s: s["parts"].__setitem__(name, entry))
    key = keys_of(store)[0]
    with pytest.raises(StoreCorruptError, match=re.escape(repr(name))):
        with open_store(store, "a") as w:  # a commit removes parts holding no sample
            w.delete(key)
    assert H.victim_intact(victim)
    if fmt == "hdf5":
        assert victim_file.read_text() == "precious"
    assert key in H.manifest(store)["samples"]  # nothing built is lost


def test_1_build_refuses_a_manifest_naming_outside(good, fmt, tmp_path):
    tree = make_sceneflow(tmp_path / "sf", n=3, size=(24, 48), with_images=False)
    store = build(tree, tmp_path / f"s{H.SUFFIX[fmt]}")
    victim = H.victim_dir(tmp_path / "victim")
    loc = {"loc": "side"} if fmt == "hdf5" else {}
    H.edit_manifest(store, lambda s: s["parts"].__setitem__(
        str(victim), {"n": 1, "nbytes": 1, "disk": 1, **loc}))
    first = sorted(Path(tree.root).rglob("*.pfm"))[0]
    first.write_bytes(first.read_bytes())  # touched: the build has work to commit
    os.utime(first, ns=(1, 1))
    r = run("build", tree.root, "-o", store, "--dataset", "sceneflow", "--workers", 1,
            "--quiet")
    assert_one_line_error(r, str(victim))
    assert H.victim_intact(victim)


# ---------------------------------------------- 2. writers follow links in or beside
@pytest.mark.parametrize("folder", [".staging", "parts"])
def test_2_zarr_internal_folder_link_is_refused(good, tmp_path, folder):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    victim = H.victim_dir(tmp_path / "victim")
    if folder == "parts":  # the parts are there too, so a reader would find them
        for p in (store / "parts").iterdir():
            (shutil.copytree if p.is_dir() else shutil.copy2)(p, victim / p.name)
    H.plant_link(store / folder, victim)
    with pytest.raises(StoreError, match=re.escape(str(store / folder))):
        with open_store(store, "a"):
            pass
    assert H.victim_intact(victim)
    with pytest.raises(StoreError, match="symbolic link"):
        open_store(store)  # readers refuse it too
    tree = good["zarr"][0]
    r = run("build", tree.root, "-o", store, "--dataset", "sceneflow", "--workers", 1,
            "--quiet")
    assert_one_line_error(r, str(store / folder), "symbolic link")
    assert H.victim_intact(victim)


def test_2_hdf5_sidecar_link_is_refused(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    victim = H.victim_dir(tmp_path / "victim")
    H.plant_link(tmp_path / "s.h5.parts", victim)
    with pytest.raises(StoreError, match=re.escape(str(tmp_path / "s.h5.parts"))):
        with open_store(store, "a"):
            pass
    assert H.victim_intact(victim)


def test_2_lock_link_is_never_written_through(store, fmt, tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("precious")
    lock = store / ".lock" if fmt == "zarr" else tmp_path / "s.h5.lock"
    H.plant_link(lock, target)
    with pytest.raises(StoreError, match=re.escape(str(lock))):
        with open_store(store, "a"):
            pass
    assert target.read_text() == "precious"


def test_2_lock_fifo_is_refused(store, fmt, tmp_path):
    lock = store / ".lock" if fmt == "zarr" else tmp_path / "s.h5.lock"
    if lock.exists():
        lock.unlink()
    os.mkfifo(lock)
    with pytest.raises(StoreError, match="not a regular file"):
        with open_store(store, "a"):
            pass


def test_2_lock_hard_link_is_never_written_through(store, fmt, tmp_path):
    target = tmp_path / "precious.txt"
    target.write_text("precious")
    lock = store / ".lock" if fmt == "zarr" else tmp_path / "s.h5.lock"
    if lock.exists():
        lock.unlink()
    os.link(target, lock)
    with pytest.raises(StoreError, match="names"):
        with open_store(store, "a"):
            pass
    assert target.read_text() == "precious"


# ---------------------------------------------------- 3. reads follow paths out
def test_3_manifest_part_name_outside_is_not_read(good, tmp_path):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    key = H.key_in_part(store, name)
    outside = tmp_path / "elsewhere" / "part"
    shutil.copytree(store / "parts" / name, outside)

    def move(s):
        s["parts"][str(outside)] = s["parts"].pop(name)
        for v in s["samples"].values():
            if v[0] == name:
                v[0] = str(outside)
    H.edit_manifest(store, move)
    with pytest.raises(StoreCorruptError, match="not a part name"):
        open_store(store).read(key)
    assert_one_line_error(run("verify", store), "not a part name")


def test_3_zarr_part_folder_link_is_not_followed(good, tmp_path):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    outside = tmp_path / "elsewhere"
    shutil.copytree(store / "parts" / name, outside)
    H.plant_link(store / "parts" / name, outside)
    key = H.key_in_part(store, name)
    with open_store(store) as s, pytest.raises(StoreError, match="symbolic link"):
        s.read(key)
    r = run("verify", store)
    assert r.exit_code == 1 and "symbolic link" in r.output and "Traceback" not in r.output


def test_3_zarr_shard_file_link_is_not_followed(good, tmp_path):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    outside = tmp_path / "shard"
    shutil.copy2(store / "parts" / name / "c" / "0", outside)
    H.plant_link(store / "parts" / name / "c" / "0", outside)
    key = H.key_in_part(store, name)
    with open_store(store) as s, pytest.raises(StoreError, match="symbolic link"):
        s.read(key)


def test_3_hdf5_external_link_is_not_followed(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    H.h5_part_to_external_link(store, name, tmp_path / "elsewhere.h5")
    key = H.key_in_part(store, name)
    with open_store(store) as s, pytest.raises(StoreCorruptError, match="ExternalLink"):
        s.read(key)
    r = run("verify", store)
    assert r.exit_code == 1 and "ExternalLink" in r.output and "Traceback" not in r.output


def test_3_hdf5_external_storage_is_not_read(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    H.h5_part_data_to_external_storage(store, name, tmp_path / "victim.bin")
    key = H.key_in_part(store, name)
    msg = "keeps its data in external files"
    with open_store(store) as s, pytest.raises(StoreCorruptError, match=msg):
        s.read(key)
    r = run("verify", store)
    assert r.exit_code == 1 and msg in r.output and "Traceback" not in r.output


def test_3_hdf5_sidecar_part_file_link_is_not_followed(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    name = H.first_part(store)
    outside = tmp_path / "elsewhere.h5"
    H.h5_part_to_external_link(store, name, outside)  # a copy of the part, outside
    (tmp_path / "s.h5.parts").mkdir()
    os.symlink(outside, tmp_path / "s.h5.parts" / f"{name}.h5")

    def side(s):
        s["parts"][name]["loc"] = "side"
    H.edit_manifest(store, side)
    key = H.key_in_part(store, name)
    with open_store(store) as s, pytest.raises(StoreError, match="symbolic link"):
        s.read(key)


# ------------------------------------------- 4. corrupt metadata: tracebacks, huge allocations
@pytest.mark.parametrize("command", ["verify", "info", "stats", "build"])
def test_4_slot_past_the_part_is_a_one_line_error(good, fmt, tmp_path, command):
    tree, src = good[fmt]
    store = H.copy_store(src, tmp_path / f"s{H.SUFFIX[fmt]}")
    key = keys_of(store)[0]
    H.edit_manifest(store, lambda s: s["samples"][key].__setitem__(1, 999))
    args = {"verify": ("verify", store), "info": ("info", store), "stats": ("stats", store),
            "build": ("build", tree.root, "-o", store, "--dataset", "sceneflow",
                      "--workers", 1, "--quiet")}[command]
    r = run(*args)
    if command == "verify" and r.exit_code == 1 and "Error:" not in r.output:
        assert "999" in r.output and "Traceback" not in r.output  # reported as a problem
        return
    assert_one_line_error(r, "999")


@pytest.mark.parametrize("bad", [["samples", "part", 0], "not a list", [None, 0],
                                 ["PART", -1], ["PART", 1.5], ["PART", True]])
def test_4_malformed_sample_entries_are_refused(store, bad):
    key = keys_of(store)[0]

    def edit(s):
        part = s["samples"][key][0]
        s["samples"][key] = [part if v == "PART" else v for v in bad] \
            if isinstance(bad, list) else bad
    H.edit_manifest(store, edit)
    with pytest.raises(StoreCorruptError, match=re.escape(f"samples[{key!r}]")):
        open_store(store)


@pytest.mark.parametrize("key", ["../../etc/passwd", "/etc/passwd", "a//b", "a\\b"])
def test_4_invalid_keys_in_a_manifest_are_refused(store, key):
    def edit(s):
        k = sorted(s["samples"])[0]
        s["samples"][key] = s["samples"].pop(k)
    H.edit_manifest(store, edit)
    with pytest.raises(StoreCorruptError, match="invalid key"):
        open_store(store)


@pytest.mark.parametrize("where", ["inner", "grid"])
def test_4_huge_chunk_shape_allocates_nothing(good, tmp_path, where):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)

    def edit(doc):
        if where == "inner":
            doc["codecs"][0]["configuration"]["chunk_shape"] = [2 ** 40]
        else:
            doc["chunk_grid"]["configuration"]["chunk_shape"] = [2 ** 40]
    H.edit_part_json(store, name, edit)
    key = H.key_in_part(store, name)
    tracemalloc.start()
    try:
        with open_store(store) as s, pytest.raises(StoreCorruptError, match="chunk_shape"):
            s.read(key)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 << 20
    for cmd in ("verify", "stats"):
        r = run(cmd, store)
        assert r.exit_code == 1 and "Traceback" not in r.output
        assert isinstance(r.exception, SystemExit) and "chunk" in r.output


def test_4_part_metadata_sizes_are_checked_before_decoding(good, tmp_path):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)

    def edit(doc):  # a shape of 2**40 pixels: num_modes would allocate H*W bytes
        doc["attributes"]["gtcompile_part"]["samples"]["shape"][0] = [2 ** 20, 2 ** 20]
    H.edit_part_json(store, name, edit)
    meta = json.loads((store / "parts" / name / "zarr.json").read_text())
    key = meta["attributes"]["gtcompile_part"]["samples"]["key"][0]
    with open_store(store) as s, pytest.raises(StoreCorruptError, match="shape"):
        s.num_modes(key)
    assert_one_line_error(run("stats", store), "shape")


def test_4_shard_index_that_lies_is_refused_before_allocating(good, tmp_path):
    store = H.copy_store(good["zarr"][1], tmp_path / "s.zarr")
    name = H.first_part(store)
    shard = store / "parts" / name / "c" / "0"
    import google_crc32c
    raw = bytearray(shard.read_bytes())
    # every chunk claims 0 stored bytes: no zstd frame decompresses from nothing
    doc = json.loads((store / "parts" / name / "zarr.json").read_text())
    chunk = doc["codecs"][0]["configuration"]["chunk_shape"][0]
    n_chunks = doc["chunk_grid"]["configuration"]["chunk_shape"][0] // chunk
    index = np.frombuffer(bytes(raw[-(16 * n_chunks + 4):-4]), "<u8").reshape(-1, 2).copy()
    index[:, 1] = 0
    new = index.astype("<u8").tobytes()
    raw[-(16 * n_chunks + 4):] = new + google_crc32c.value(new).to_bytes(4, "little")
    shard.write_bytes(bytes(raw))
    key = H.key_in_part(store, name)
    with open_store(store) as s, pytest.raises(StoreCorruptError, match="cannot decompress"):
        s.read(key)


# ------------------------------------------------------------------ 5. PFM headers
def _pfm(path, header: bytes, data: bytes = b"\0" * 64) -> Path:
    path.write_bytes(header + data)
    return path


def test_5_pfm_width_of_5000_digits(tmp_path):
    p = _pfm(tmp_path / "d.pfm", b"Pf\n" + b"9" * 5000 + b" 2\n-1.0\n")
    with pytest.raises(DisparityReadError) as e:
        gio.read_disparity(p)
    assert e.value.path == str(p) and "digits" in e.value.reason
    with pytest.raises(DisparityReadError, match="digits"):
        gio.decode_disparity(p.read_bytes(), name=str(p))
    assert_one_line_error(run("modes", p), "digits")


@pytest.mark.parametrize("name", ["MAX_PIXELS", "MAX_PNG_PIXELS"])
def test_5_pfm_obeys_the_pixel_cap(tmp_path, monkeypatch, name):
    p = tmp_path / "d.pfm"
    gio.write_pfm(p, np.ones((20, 20), np.float32))
    assert gio.read_disparity(p).shape == (20, 20)
    monkeypatch.setattr(gio, name, 399)
    with pytest.raises(DisparityReadError, match="20x20.*limit"):
        gio.read_disparity(p)
    with pytest.raises(DisparityReadError, match="limit"):
        gio.decode_disparity(p.read_bytes(), name=str(p))
    q = tmp_path / "d.npy"
    np.save(q, np.ones((20, 20), np.float32))
    with pytest.raises(DisparityReadError, match="limit"):
        gio.read_disparity(q)


def test_5_the_cap_names_agree():
    assert gio.MAX_PNG_PIXELS == gio.MAX_PIXELS == 1 << 26


def _sparse_pfm(path, h, w) -> Path:
    header = f"Pf\n{w} {h}\n-1.0\n".encode()
    with open(path, "wb") as f:
        f.write(header)
        f.truncate(len(header) + 4 * w * h)  # a hole: a few KB on disk
    return path


def test_5_decoding_peaks_at_twice_the_map(tmp_path):
    h, w = 1024, 1536
    p = _sparse_pfm(tmp_path / "sparse.pfm", h, w)
    tracemalloc.start()
    try:
        d = gio.read_disparity(p)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert d.shape == (h, w) and d.dtype == np.float32 and (d == 0).all()
    assert peak <= 2.1 * d.nbytes, peak / d.nbytes


def test_5_decode_disparity_does_not_copy_its_input(tmp_path):
    h, w = 1024, 1536
    rng = np.random.default_rng(0)
    a = rng.random((h, w), dtype=np.float32)
    a[0, 0], a[5, 7] = np.inf, -np.inf
    p = tmp_path / "d.pfm"
    gio.write_pfm(p, a, little_endian=False)  # a byteswap on the way
    data = p.read_bytes()
    tracemalloc.start()
    try:
        d = gio.decode_disparity(data, name=str(p))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    want = a.copy()
    want[0, 0] = want[5, 7] = np.nan
    np.testing.assert_array_equal(d, want)
    assert peak <= 1.1 * d.nbytes, peak / d.nbytes  # the map, nothing else of its size


# ------------------------------------------------------------ 6. FIFOs never hang
def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-c", "from gtcompile_cli.main import main; main()",
                           *map(str, args)], capture_output=True, text=True, timeout=timeout)


def test_6_fifo_as_a_source_does_not_hang_modes(tmp_path):
    fifo = tmp_path / "d.pfm"
    os.mkfifo(fifo)
    r = _cli("modes", fifo)
    assert r.returncode == 1 and "FIFO" in r.stderr and "Traceback" not in r.stderr
    with pytest.raises(DisparityReadError, match="FIFO"):
        gio.read_disparity(fifo)


def test_6_fifo_as_a_source_does_not_hang_verify_sources(tmp_path, fmt):
    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)
    store = build(tree, tmp_path / f"s{H.SUFFIX[fmt]}")
    src = sorted(Path(tree.root).rglob("*.pfm"))[0]
    src.unlink()
    os.mkfifo(src)
    r = _cli("verify", store, "--sources", tree.root)
    assert r.returncode == 1 and "FIFO" in r.stdout + r.stderr
    assert "Traceback" not in r.stderr


def test_6_broken_link_as_a_source_is_reported_not_skipped(tmp_path):
    """A dataset tree's broken link where a disparity file belongs stops the build
    with a one-line error naming the link and its target (the samples before it
    kept), and with --keep-going is recorded as a failure while the rest is built:
    it is never silently left out of the store."""
    tree = make_sceneflow(tmp_path / "sf", n=3, size=(24, 48), with_images=False)
    srcs = sorted(Path(tree.root).rglob("*.pfm"))
    bad = srcs[len(srcs) // 2]
    key = str(bad.relative_to(tree.root))
    bad.unlink()
    bad.symlink_to(tmp_path / "elsewhere" / "gone.pfm")
    r = run("build", tree.root, "-o", tmp_path / "a.zarr", "--dataset", "sceneflow",
            "--views", "left,right", "--workers", 1, "--quiet")
    assert_one_line_error(r, str(bad), "is a symbolic link to",
                          str(tmp_path / "elsewhere" / "gone.pfm"))
    with open_store(tmp_path / "a.zarr") as st:
        assert sorted(st.keys()) == sorted(str(p.relative_to(tree.root))
                                           for p in srcs if p < bad)
    r = run("build", tree.root, "-o", tmp_path / "b.zarr", "--dataset", "sceneflow",
            "--views", "left,right", "--keep-going", "--quiet")
    assert r.exit_code == 1 and "Traceback" not in r.output
    with open_store(tmp_path / "b.zarr") as st:
        assert sorted(st.keys()) == sorted(str(p.relative_to(tree.root))
                                           for p in srcs if p != bad)
        assert key in st.failures()


def test_6_provenance_source_outside_the_root_is_not_read(good, tmp_path):
    tree, src = good["zarr"]
    store = H.copy_store(src, tmp_path / "s.zarr")
    name = H.first_part(store)
    outside = Path(tree.root).parent / "outside.pfm"  # a file beside the root
    gio.write_pfm(outside, np.ones((24, 48), np.float32))

    def edit(doc):
        doc["attributes"]["gtcompile_part"]["samples"]["provenance"][0]["source"] = \
            "../outside.pfm"
    H.edit_part_json(store, name, edit)
    r = run("verify", store, "--sources", tree.root, "--recluster", 0)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert "not a path under the root" in r.output, r.output


def test_6_provenance_source_outside_the_root_is_not_looked_for_by_a_build(tmp_path):
    """A stored sample whose source is not in the tree any more is "missing" (pruned
    by --prune), not "other": the planner never stats a source the store names
    outside ROOT, even where such a file exists."""
    from gtcompile.pipeline.plan import plan_build

    tree = make_sceneflow(tmp_path / "sf", n=3, size=(24, 48), with_images=False)
    store = build(tree, tmp_path / "s.zarr")
    gone = keys_of(store)[0]
    outside = Path(tree.root).parent / "outside.pfm"  # exists, beside the root
    gio.write_pfm(outside, np.ones((24, 48), np.float32))
    name = H.first_part(store)

    def edit(doc):
        s = doc["attributes"]["gtcompile_part"]["samples"]
        s["provenance"][s["key"].index(gone)]["source"] = "../outside.pfm"
    H.edit_part_json(store, name, edit)
    os.remove(Path(tree.root) / gone)
    plan = plan_build(tree.root, store, dataset="sceneflow")
    assert plan.missing == [gone] and plan.other == 0
    r = run("build", tree.root, "-o", store, "--dataset", "sceneflow", "--prune", "--quiet")
    assert r.exit_code == 0, r.output
    assert gone not in keys_of(store) and outside.exists()


def test_6_show_reads_no_source_the_store_names(good, tmp_path):
    """``gtcompile show --pixel`` plots mode 1 from the ground truth only under a root
    the user names (--sources): never under the root the store's provenance records,
    and never a source the provenance names outside that root."""
    tree, src = good["zarr"]
    store = H.copy_store(src, tmp_path / "s.zarr")
    name = H.first_part(store)
    planted = tmp_path / "planted"  # where the edited store says it was built
    key = keys_of(store)[0]
    (planted / key).parent.mkdir(parents=True)
    gio.write_pfm(planted / key, np.full((24, 48), 77.0, np.float32))
    outside = Path(tree.root).parent / "outside.pfm"
    gio.write_pfm(outside, np.full((24, 48), 55.0, np.float32))

    def root_is_planted(doc):
        for p in doc["attributes"]["gtcompile_part"]["samples"]["provenance"]:
            p["root"] = str(planted)
    H.edit_part_json(store, name, root_is_planted)
    r = run("show", store, key, "-o", tmp_path / "m.png", "--pixel", "0,0", "--json")
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["ground_truth"] is None and d["pixels"][0]["mu"] == [None]  # 77 never read
    assert d["recorded_root"] == str(planted)  # reported, for the user to judge

    def source_is_outside(doc):
        s = doc["attributes"]["gtcompile_part"]["samples"]
        s["provenance"][s["key"].index(key)]["source"] = "../outside.pfm"
    H.edit_part_json(store, name, source_is_outside)
    r = run("show", store, key, "-o", tmp_path / "m.png", "--pixel", "0,0", "--sources",
            tree.root)
    assert_one_line_error(r, "not a path under the root")


# ---------------------------------------------------- 7. stale HDF5 sidecar
def test_7_sidecar_newer_than_the_h5_says_what_to_do(good, tmp_path):
    store = H.copy_store(good["hdf5"][1], tmp_path / "s.h5")
    state = H.manifest(store)
    state["base_generation"] = state["generation"] + 3
    (tmp_path / "s.h5.parts").mkdir()
    (tmp_path / "s.h5.parts" / "manifest.json").write_text(json.dumps(state))
    with pytest.raises(StoreCorruptError) as e:
        open_store(store)
    msg = str(e.value)
    assert "keeps changing" not in msg
    assert "sidecar" in msg and str(tmp_path / "s.h5.parts") in msg and "move" in msg
    assert_one_line_error(run("info", store), "sidecar")


# ------------------------------------------- 8. augmentation differs per epoch in workers
def _epoch_crops(ds, ctx, persistent, epochs=3):
    import torch

    loader = torch.utils.data.DataLoader(ds, batch_size=None, num_workers=2,
                                         persistent_workers=persistent,
                                         multiprocessing_context=ctx, shuffle=False)
    out = []
    for e in range(epochs):
        ds.set_epoch(e)
        out.append([tuple(item["crop"].tolist()) + (bool(item["flipped"]),)
                    for item in loader])
    return out


@pytest.mark.parametrize("ctx", ["fork", "spawn"])
@pytest.mark.parametrize("persistent", [True, False], ids=["persistent", "fresh"])
def test_8_epochs_differ_in_dataloader_workers(tmp_path_factory, ctx, persistent):
    pytest.importorskip("torch")
    from gtcompile.torch.data import StereoModesDataset

    base = tmp_path_factory.mktemp("sf8")
    tree = make_sceneflow(base / "sf", n=6, size=(40, 64))
    ds = StereoModesDataset(tree.root, None, "sceneflow", crop=(13, 30), hflip=0.5, seed=7,
                            with_modes=False)
    # fresh spawn-context workers are started anew for every epoch (each re-imports
    # torch, seconds apiece): two epochs there show that the epoch reaches workers
    # unpickled afresh; the other combinations start their workers once (or fork them)
    # and run three
    epochs = 2 if (ctx == "spawn" and not persistent) else 3
    got = _epoch_crops(ds, ctx, persistent, epochs)
    assert len(got) == epochs
    assert all(got[a] != got[b] for a in range(epochs) for b in range(a + 1, epochs))
    for e, crops in enumerate(got):  # reproducible: what the dataset draws for seed+epoch
        ds.set_epoch(e)
        assert crops == [tuple(ds[i]["crop"].tolist()) + (bool(ds[i]["flipped"]),)
                         for i in range(len(ds))]


# ---------------------------------------------------------- 9. integer crops only
def test_9_fractional_crops_are_refused(store):
    key = keys_of(store)[0]
    with open_store(store) as s:
        t = s.read(key)
        assert s.read(key, crop=(np.int64(0), 5, 0, 7)) == t.crop(0, 5, 0, 7)
        for crop in [(0.5, 5, 0, 7), (0, 5.0, 0, 7), (0, 5, "1", 7)]:
            with pytest.raises(ValueError, match="integers"):
                s.read(key, crop=crop)
    with pytest.raises(ValueError, match="integers"):
        t.crop(0.5, 5, 0, 7)


def test_9_dataset_crop_must_be_integers(tmp_path):
    pytest.importorskip("torch")
    from gtcompile.errors import DatasetOptionError
    from gtcompile.torch.data import StereoModesDataset

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(40, 64))
    with pytest.raises(DatasetOptionError, match="integers"):
        StereoModesDataset(tree.root, None, "sceneflow", crop=(12.5, 30), with_modes=False)
    ds = StereoModesDataset(tree.root, None, "sceneflow", crop=(np.int64(12), 30),
                            with_modes=False)
    assert ds.crop == (12, 30)


# --------------------------------------------------------- the good stores still read
def test_good_stores_still_verify(good, fmt):
    tree, store = good[fmt]
    r = run("verify", store, "--sources", tree.root)
    assert r.exit_code == 0, r.output


# ------------------------------------------------ the manifest's fast key check
from hypothesis import given, settings, strategies as st  # noqa: E402

_PIECES = st.sampled_from(["a", "b.pfm", ".", "..", "...", ".x", "", "\\", "\x00", "é", "/"])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.lists(_PIECES, min_size=0, max_size=4).map("/".join), min_size=1,
                max_size=4))
def test_fast_key_check_agrees_with_validate_key(keys):
    """The whole-manifest key scan (store open) against the key rules, key by key."""
    from gtcompile.store._keys import validate_key
    from gtcompile.store._store import _keys_ok

    def valid(k):
        try:
            validate_key(k)
            return True
        except ValueError:
            return False
    assert _keys_ok(keys) == all(valid(k) for k in keys)


def test_11_a_widened_table_is_refused_by_the_dataset_and_export(tmp_path):
    # The checksum covers a segment and its band directory, not the shape in the part
    # metadata; a table of dense bands decodes at any larger width. Whatever reads a
    # table beside its ground truth compares the two shapes first.
    torch = pytest.importorskip("torch")
    from gtcompile.torch import StereoModesDataset

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48))
    store = build(tree, tmp_path / "s.zarr")
    name = H.first_part(store)

    def widen(doc):
        samples = doc["attributes"]["gtcompile_part"]["samples"]
        samples["shape"] = [[h, w + 8] for h, w in samples["shape"]]
    H.edit_part_json(store, name, widen)
    key = H.key_in_part(store, name)
    ds = StereoModesDataset(tree.root, store, "sceneflow", crop=(16, 16))
    index = [s.key for s in ds.samples].index(key)
    with pytest.raises(StoreError, match=re.escape(f"the table of {key!r} is 24x56 but its "
                                                   f"ground truth ") + ".* is 24x48"):
        ds[index]
    r = run("export", store, tmp_path / "out", "--sources", tree.root)
    assert_one_line_error(r, f"the source of {key!r} is 24x48", "is 24x56", "rebuild")
