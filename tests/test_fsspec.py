"""Stores behind fsspec URLs: ``memory://`` (in-process object-store stand-in: no
rename, no flock) and ``file://`` (mapped to the local backend). Every read is
compared with the same data written to a local-path store (the oracle), builds
into URLs with the local build, and the lease lock that replaces flock on object
storage is checked for exclusion, expiry and take-over."""
from __future__ import annotations

import os
import uuid

import numpy as np
import pytest
import xxhash

fsspec = pytest.importorskip("fsspec")

import gtcompile  # noqa: E402
from gtcompile.build import build  # noqa: E402
from gtcompile.errors import BuildError, StoreError, StoreLockedError  # noqa: E402
from gtcompile.store import open_store, write_part  # noqa: E402
from gtcompile.table import TableParams  # noqa: E402

from fake_trees import fake_disparity, make_sceneflow  # noqa: E402
from stored import same_table as _same

PARAMS = TableParams()


def _url(name: str = "s") -> str:
    """A fresh memory:// store URL (memory:// is one global, per-process file system)."""
    return f"memory://gtc-test-{uuid.uuid4().hex[:10]}/{name}.zarr"


def _tables(n=5, seed=0, size=(20, 40)):
    return {f"a/{i:03d}.pfm": gtcompile.window_modes(fake_disparity(size, seed + i))
            for i in range(n)}


@pytest.fixture(autouse=True)
def _no_settle(monkeypatch):
    """No read-back delay when taking a remote lock (one process: no race to wait for)."""
    import gtcompile.store._remote as remote

    monkeypatch.setattr(remote, "SETTLE_SECONDS", 0.0)


def _write(path, tables, **kw):
    with open_store(path, "a", params=PARAMS, **kw) as w:
        for k, t in tables.items():
            w.put(k, t, {"source": k, "n": len(k)})


# ------------------------------------------------------------------ round trips
def test_memory_store_reads_like_a_local_one(mem, tmp_path):
    tables = _tables(6)
    url, local = _url(), tmp_path / "s.zarr"
    for where in (url, local):
        _write(where, tables, part_samples=4)   # two parts
    rng = np.random.default_rng(0)
    with open_store(url) as r, open_store(local) as ref:
        assert r.path == url and r.backend == "zarr" and len(r) == 6
        assert r.keys() == ref.keys() == sorted(tables)
        for k in r.keys():
            assert _same(r[k], ref[k]) and _same(r[k], tables[k])
            assert np.array_equal(r.num_modes(k), ref.num_modes(k))
            assert r.shape(k) == ref.shape(k) and r.provenance(k) == ref.provenance(k)
            for _ in range(3):
                y0, x0 = (int(v) for v in rng.integers(0, 15, 2))
                box = (y0, y0 + int(rng.integers(1, 10)), x0, x0 + int(rng.integers(1, 30)))
                assert _same(r.read(k, crop=box), tables[k].crop(*box))
        assert r.verify_all() == {} and r.failures() == {}
        info, ref_info = r.info(), ref.info()
        for field in ("samples", "parts", "stored_bytes", "params", "format_version"):
            assert info[field] == ref_info[field], field
        assert info["bytes_on_disk"] > 0
    # the same files, byte for byte, as the local store (lock and temporary files aside)
    root = url.split("://", 1)[1]
    remote_files = {p[len(root) + 2:] for p in mem.find("/" + root)}
    local_files = {str(p.relative_to(local)).replace(os.sep, "/")
                   for p in local.rglob("*") if p.is_file()} - {".lock"}
    assert {f.split("/")[0] for f in remote_files} == {f.split("/")[0] for f in local_files}
    assert len(remote_files) == len(local_files)
    # a pickled reader reopens the URL (DataLoader workers, dask)
    import pickle

    with open_store(url) as r:
        again = pickle.loads(pickle.dumps(r))
        assert again.path == url and _same(again[sorted(tables)[0]], r[sorted(tables)[0]])
        again.close()


def test_reader_follows_commits_and_replaced_parts(mem):
    tables = _tables(4)
    url = _url()
    _write(url, tables)
    r = open_store(url)
    key = sorted(tables)[1]
    new = gtcompile.window_modes(fake_disparity((20, 40), 99))
    with open_store(url, "a") as w:
        w.put(key, new, {})
        w.flush()
        w.compact()  # rewrites the old part and deletes it
    # the reader's snapshot names a deleted part: it reloads the manifest and retries
    assert _same(r[key], new)
    assert _same(r[sorted(tables)[0]], tables[sorted(tables)[0]])
    r.close()


def test_write_part_commit_part_and_garbage(mem):
    tables = _tables(5)
    url = _url()
    items = [(k, t, {}) for k, t in tables.items()]
    w = open_store(url, "a", params=PARAMS)
    info = write_part(url, "task-0", items[:3], PARAMS)
    orphan = write_part(url, "task-1", items[3:], PARAMS)   # never committed
    w.commit_part(info)
    root = "/" + url.split("://", 1)[1]
    assert mem.exists(f"{root}/parts/{orphan.name}/zarr.json")
    with open_store(url) as r:
        assert r.keys() == sorted(k for k, _, _ in items[:3])
    assert f"{url}/parts/{orphan.name}" in w.discard_orphans()
    assert not mem.exists(f"{root}/parts/{orphan.name}")
    w.close()
    # a part whose writer died after the shard, before its zarr.json: removed by the
    # next writer, never visible
    mem.pipe_file(f"{root}/parts/deadbeef-00000000/c/0", b"partial")
    with open_store(url, "a") as w2:
        assert not mem.exists(f"{root}/parts/deadbeef-00000000")
        with pytest.raises(StoreError, match="not in"):
            w2.commit_part({**info.to_dict(), "name": "deadbeef-00000000"})
    with open_store(url) as r:
        assert len(r) == 3 and r.verify_all() == {}
    # write_part into a URL where no store is
    with pytest.raises(StoreError, match="no store there"):
        write_part(_url("none"), "p", items[:1], PARAMS)


@pytest.mark.parametrize("where", ["memory", "local"])
def test_write_part_takes_samples_encoded_in_advance(mem, tmp_path, where):
    """What a Dask task does: compress each table as it is computed, write the part
    from the compressed chunks; the part reads back like one written from tables."""
    from gtcompile.store import chunk_codec, encode_sample
    from gtcompile.store._parts import ChunkCodec

    tables = _tables(4)
    path = _url() if where == "memory" else str(tmp_path / "s.zarr")
    w = open_store(path, "a", params=PARAMS)
    codec = chunk_codec("zarr")
    enc = [encode_sample(k, t, {"k": k}, PARAMS, codec=codec) for k, t in tables.items()]
    assert all(e.segment is None and e.chunks for e in enc)  # only the chunks are kept
    w.commit_part(write_part(path, "enc", enc, PARAMS))
    w.close()
    with open_store(path) as r:
        assert r.keys() == sorted(tables) and r.verify_all() == {}
        assert all(_same(r[k], tables[k]) and r.provenance(k) == {"k": k} for k in tables)
    wrong = [encode_sample("x", tables[sorted(tables)[0]], {}, PARAMS,
                           codec=ChunkCodec("zstd", 1, 4096))]
    with pytest.raises(ValueError, match="compressed for zstd/4096"):
        write_part(path, "bad", wrong, PARAMS)
    with pytest.raises(ValueError, match="appears twice"):
        write_part(path, "dup", enc[:1] + [(enc[0].key, tables[enc[0].key], {})], PARAMS)


def test_hdf5_at_a_url_is_refused(mem, tmp_path):
    for kw in ({}, {"format": "hdf5"}):
        url = _url("s").replace(".zarr", ".h5") if not kw else _url()
        with pytest.raises(StoreError, match=r"HDF5 stores are local files; use a \.zarr "
                                             r"store for memory://"):
            open_store(url, "a", params=PARAMS, **kw)
    tree = make_sceneflow(tmp_path / "sf", n=1, size=(16, 32), with_images=False)
    url = _url("b").replace(".zarr", ".hdf5")
    with pytest.raises(BuildError, match="HDF5 stores are local files"):
        build(tree.root, url, dataset="sceneflow", workers=1)
    assert not [p for p in mem.store if "gtc-test-" in p]


def test_file_urls_are_local_stores(tmp_path):
    tables = _tables(3)
    local = tmp_path / "s.zarr"
    url = local.as_uri()  # file:///...
    _write(url, tables)
    with open_store(local) as r:
        assert sorted(r.keys()) == sorted(tables)
    with open_store(url) as r:
        assert str(r.path) == str(local) and all(_same(r[k], tables[k]) for k in tables)
    # the writer lock of a file:// store is the local flock (names the holder's pid)
    w = open_store(url, "a")
    try:
        with pytest.raises(StoreLockedError, match=f"pid {os.getpid()}"):
            open_store(local, "a")
        assert (local / ".lock").exists()
    finally:
        w.close()


# -------------------------------------------------------------------- the lock
def test_remote_lock_refuses_a_second_writer_and_is_released(mem):
    url = _url()
    w = open_store(url, "a", params=PARAMS)
    lock = "/" + url.split("://", 1)[1] + "/.lock"
    assert mem.exists(lock)
    with pytest.raises(StoreLockedError, match=r"another live writer \(pid \d+ on host"):
        open_store(url, "a")
    with pytest.raises(StoreLockedError, match="lease to expire"):
        open_store(url, "a", params=PARAMS)
    # readers never lock and are not refused
    with open_store(url) as r:
        assert len(r) == 0
    w.close()
    assert not mem.exists(lock)
    open_store(url, "a").close()


def test_stale_lease_is_taken_over(mem):
    import json
    import time

    url = _url()
    _write(url, _tables(2))
    lock = "/" + url.split("://", 1)[1] + "/.lock"
    dead = {"owner": "f" * 32, "pid": 1, "host": "elsewhere", "since": time.time() - 900,
            "renewed": time.time() - 500, "lease": 120.0}
    mem.pipe_file(lock, json.dumps(dead).encode())
    with open_store(url, "a") as w:                   # 500 s > 120 s: stale
        w.put("new.pfm", gtcompile.window_modes(fake_disparity((8, 16), 1)), {})
    with open_store(url) as r:
        assert "new.pfm" in r and len(r) == 3
    fresh = dict(dead, renewed=time.time() - 5)
    mem.pipe_file(lock, json.dumps(fresh).encode())
    with pytest.raises(StoreLockedError, match="host elsewhere.*renewed 5 s ago"):
        open_store(url, "a")
    mem.rm_file(lock)


def test_writer_that_lost_its_lease_commits_nothing(mem):
    import json
    import time

    url = _url()
    tables = _tables(3)
    _write(url, {k: tables[k] for k in sorted(tables)[:1]})
    w = open_store(url, "a")
    lock = "/" + url.split("://", 1)[1] + "/.lock"
    # another writer took the lease over (this one was stalled past its lease)
    other = {"owner": "e" * 32, "pid": 2, "host": "other", "since": time.time(),
             "renewed": time.time(), "lease": 120.0}
    mem.pipe_file(lock, json.dumps(other).encode())
    for k in sorted(tables)[1:]:
        w.put(k, tables[k], {})
    with pytest.raises(StoreLockedError, match="lost its write lock .*host other"):
        w.flush()
    with pytest.raises(StoreLockedError):
        w.close()
    assert json.loads(mem.cat_file(lock))["owner"] == "e" * 32  # not removed by the loser
    with open_store(url) as r:
        assert r.keys() == sorted(tables)[:1]  # the manifest was not rewritten
    mem.rm_file(lock)


def test_lease_is_renewed_while_held(mem, monkeypatch):
    import json
    import time

    import gtcompile.store._remote as remote

    monkeypatch.setattr(remote, "RENEW_SECONDS", 0.05)
    url = _url()
    w = open_store(url, "a", params=PARAMS)
    lock = "/" + url.split("://", 1)[1] + "/.lock"
    first = json.loads(mem.cat_file(lock))["renewed"]
    deadline = time.time() + 5
    while json.loads(mem.cat_file(lock))["renewed"] == first and time.time() < deadline:
        time.sleep(0.02)
    assert json.loads(mem.cat_file(lock))["renewed"] > first
    w.close()
    assert not mem.exists(lock)


def test_lock_without_exclusive_create(mem):
    """A file system whose open() has no "xb" mode: check-then-write, then the
    read-back."""
    from fsspec.implementations.memory import MemoryFileSystem

    class NoExclusive(MemoryFileSystem):
        protocol = ("gtcnox",)

        def _open(self, path, mode="rb", **kw):
            if "x" in mode:
                raise ValueError(f"unsupported mode {mode!r}")
            return super()._open(path, mode, **kw)

    fsspec.register_implementation("gtcnox", NoExclusive, clobber=True)
    url = _url().replace("memory://", "gtcnox://")
    tables = _tables(2)
    w = open_store(url, "a", params=PARAMS)
    with pytest.raises(StoreLockedError, match="another live writer"):
        open_store(url, "a")
    for k, t in tables.items():
        w.put(k, t, {})
    w.close()
    with open_store(url) as r:
        assert all(_same(r[k], tables[k]) for k in tables)


# ------------------------------------------------------------------------ builds
def _oracle_store(tree, tmp_path):
    local = tmp_path / "local.zarr"
    build(tree.root, local, dataset=tree.dataset, workers=1)
    with open_store(local) as r:
        return {k: r[k] for k in r.keys()}


def _assert_store(url, expected):
    with open_store(url) as r:
        assert r.keys() == sorted(expected)
        for k in expected:
            assert _same(r[k], expected[k]), k
        assert r.verify_all() == {}


def test_local_build_into_a_memory_store_and_resume(mem, tmp_path):
    from gtcompile.report import store_info, verify_store

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)
    expected = _oracle_store(tree, tmp_path)
    url = _url()
    s = build(tree.root, url, dataset="sceneflow", workers=2)
    assert s.built == 8 and s.store == url and s.bytes_on_disk > 0
    _assert_store(url, expected)
    assert verify_store(url, sources=tree.root).ok
    assert store_info(url)["samples"] == 8
    s = build(tree.root, url, dataset="sceneflow")                      # up to date
    assert s.built == 0 and s.skipped == 8
    key = tree.keys(view="left")[3]
    gtcompile.io.write_pfm(tree.path(key), tree.arrays[key] + 7.0)     # changed
    s = build(tree.root, url, dataset="sceneflow", workers=1)
    assert s.rebuilt == 1 and s.skipped == 7
    with open_store(url) as r:  # rebuilt: the new map's table and file hash
        new = gtcompile.io.read_disparity(tree.path(key))
        assert r.read(key, disparity=new) == gtcompile.window_modes(new)
        assert r.provenance(key)["hash"] == xxhash.xxh3_128_hexdigest(
            tree.path(key).read_bytes())
        old_parts = set(r._state["parts"])
    # --overwrite with other parameters: a new store in place, the old parts deleted
    s = build(tree.root, url, dataset="sceneflow", workers=1, window=(1, 5), overwrite=True)
    assert s.built == 8
    with open_store(url) as r:
        assert r.params.window == (1, 5) and len(r) == 8 and r.verify_all() == {}
        assert not old_parts & set(r._state["parts"])
    root = "/" + url.split("://", 1)[1]
    assert not any(mem.exists(f"{root}/parts/{p}") for p in old_parts)
    # a file:// root is the local one; a missing remote root is a clear error (remote
    # roots themselves: tests/test_remote_roots.py)
    s = build(tree.root.as_uri(), tmp_path / "f.zarr", dataset="sceneflow", workers=1)
    assert s.built == 8
    from gtcompile.errors import DatasetLayoutError

    with pytest.raises(DatasetLayoutError, match="memory://somewhere/sf' does not exist"):
        build("memory://somewhere/sf", tmp_path / "g.zarr", dataset="sceneflow")


def test_dask_build_into_a_memory_store(mem, tmp_path):
    """memory:// is per process: the Dask workers are threads of this process."""
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    from gtcompile.distributed import build_dask

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)
    expected = _oracle_store(tree, tmp_path)
    url = _url()
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None, silence_logs=40) as cluster:
        s = build_dask(tree.root, url, dataset="sceneflow", scheduler=cluster.scheduler_address,
                       batch_size=3)
        assert s.built == 8 and s.executor == "dask"
        _assert_store(url, expected)
        with open_store(url) as r:
            assert r.info()["parts"] == 3
        s = build(tree.root, url, dataset="sceneflow", executor="dask",
                  scheduler=cluster.scheduler_address)
        assert s.built == 0 and s.skipped == 8
    root = "/" + url.split("://", 1)[1]
    assert not mem.exists(root + "/.lock")


def test_cli_with_a_store_url(mem, tmp_path):
    import json

    from click.testing import CliRunner

    from gtcompile_cli.main import main

    tree = make_sceneflow(tmp_path / "sf", n=1, size=(16, 32), with_images=False)
    url = _url()
    r = CliRunner().invoke(main, ["build", str(tree.root), "-o", url, "--workers", "1",
                                  "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"]["built"] == 4
    r = CliRunner().invoke(main, ["info", url, "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"] == 4
    r = CliRunner().invoke(main, ["verify", url, "--sources", str(tree.root)])
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(main, ["info", _url("absent")])
    assert r.exit_code == 1 and "no such store" in r.output
    r = CliRunner().invoke(main, ["build", str(tree.root), "-o", url.replace(".zarr", ".h5")])
    assert r.exit_code == 1 and "HDF5 stores are local files" in r.output


def test_training_dataset_reads_a_remote_store(mem, tmp_path):
    """StereoModesDataset takes a store URL like a path: same items, same tables."""
    pytest.importorskip("torch")
    from gtcompile.torch.data import StereoModesDataset

    tree = make_sceneflow(tmp_path / "sf", n=1, size=(24, 48), with_images=True)
    url, local = _url(), tmp_path / "l.zarr"
    build(tree.root, url, dataset="sceneflow", workers=1)
    build(tree.root, local, dataset="sceneflow", workers=1)
    a = StereoModesDataset(tree.root, url, "sceneflow", crop=(16, 32), seed=3)
    b = StereoModesDataset(tree.root, local, "sceneflow", crop=(16, 32), seed=3)
    assert len(a) == len(b) == 4
    for i in range(len(a)):
        x, y = a[i], b[i]
        assert x["key"] == y["key"] and np.array_equal(x["crop"], y["crop"])
        assert _same(x["modes"], y["modes"])
