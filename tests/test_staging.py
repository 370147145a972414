"""A local Zarr writer stages each part's shard as it buffers the samples (#12).

The oracle is the writer without staging (the backend's ``stage_part`` taken away):
every part it writes is the one path the rest of the suite checks against zarr-python
and the tables put. A staged build must leave the same shards, byte for byte, and the
same tables; every way out of staging (a buffered sample replaced or deleted, a failed
write, a collection of orphans) must store exactly what the plain writer stores and
leave nothing in the staging area.
"""
from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from gtcompile import ModeTable, TableParams
from gtcompile.store import _files, _zarr, open_store
from stored import same_table

PARAMS = TableParams(window=(1, 9), eps=3.0)


def table_of(i: int) -> ModeTable:
    """A small random table (any content the format allows)."""
    rng = np.random.default_rng(500 + i)
    H, W = 30 + i % 7, 60 + i % 11
    valid = rng.random((H, W)) < 0.95
    vidx = np.flatnonzero(valid)
    P = int(rng.integers(1, vidx.shape[0] + 1))
    index = np.sort(rng.choice(vidx, P, replace=False))
    k = rng.integers(1, 4, P)
    offsets = np.concatenate([[0], np.cumsum(k)]).astype(np.int64)
    mu = rng.uniform(0, 190, int(offsets[-1])).astype(np.float32)
    count = rng.integers(1, 10, int(offsets[-1])).astype(np.uint16)
    return ModeTable(valid, index, offsets, mu, count, PARAMS)


def key_of(i: int) -> str:
    return f"s/{i:03d}"


class Calls:
    """Counts the byte layer's part writes: whole (``publish``) and staged."""

    def __init__(self, monkeypatch):
        self.whole = self.staged = 0
        publish, publish_staged = _files.LocalFiles.publish, _files.LocalFiles.publish_staged

        def whole(files, rel, *a, **k):
            if rel.startswith("parts/"):
                self.whole += 1
            return publish(files, rel, *a, **k)

        def staged(files, *a, **k):
            self.staged += 1
            return publish_staged(files, *a, **k)

        monkeypatch.setattr(_files.LocalFiles, "publish", whole)
        monkeypatch.setattr(_files.LocalFiles, "publish_staged", staged)


def shards(path: Path) -> dict:
    """``{tuple of keys: shard bytes}`` of every committed part of a Zarr store."""
    manifest = json.loads((path / "manifest.json").read_text())
    keys: dict = {}
    for key, (name, slot) in manifest["samples"].items():
        keys.setdefault(name, []).append((slot, key))
    return {tuple(k for _, k in sorted(v)): (path / "parts" / name / "c" / "0").read_bytes()
            for name, v in keys.items()}


def staging_left(path: Path) -> list:
    d = path / ".staging"
    return sorted(os.listdir(d)) if d.is_dir() else []


def write(path, script, **kw):
    """Run ``script(writer)`` on a new Zarr store at ``path``, then close it."""
    w = open_store(path, "a", params=PARAMS, format="zarr", **kw)
    script(w)
    w.close(compact=False)


def plain(monkeypatch, path, script, **kw):
    """The same without staging: the oracle."""
    with monkeypatch.context() as m:
        m.setattr(_zarr.ZarrBackend, "stage_part", None)
        write(path, script, **kw)


def staged_and_plain(tmp_path, monkeypatch, script, **kw) -> tuple[int, int]:
    """Run ``script`` on a staging writer and on the plain one, check that they stored
    the same, and return the staging writer's (staged, whole) part writes."""
    calls = Calls(monkeypatch)
    write(tmp_path / "staged.zarr", script, **kw)
    got = calls.staged, calls.whole
    plain(monkeypatch, tmp_path / "plain.zarr", script, **kw)
    check_same(tmp_path / "staged.zarr", tmp_path / "plain.zarr")
    return got


def check_same(a: Path, b: Path):
    assert shards(a) == shards(b)
    with open_store(a) as sa, open_store(b) as sb:
        assert sa.keys() == sb.keys()
        assert sa.provenance_all() == sb.provenance_all()
        assert sa.verify_all() == {}
        for k in sa.keys():
            assert same_table(sa[k], sb[k]), k
    assert staging_left(a) == []


def test_every_part_of_a_build_is_its_staged_shard(tmp_path, monkeypatch):
    tables = {key_of(i): table_of(i) for i in range(23)}

    def script(w):
        for i, (k, t) in enumerate(tables.items()):
            w.put(k, t, {"i": i})
            if i == 12:
                w.flush()  # a flush before the part is full: staging starts again after

    calls = Calls(monkeypatch)
    write(tmp_path / "staged.zarr", script, part_samples=5)
    # parts of 5, 5, 3 (the flush), 5, 5 (full), then 0 left: every one staged
    assert (calls.staged, calls.whole) == (5, 0)
    plain(monkeypatch, tmp_path / "plain.zarr", script, part_samples=5)
    assert calls.whole == 5
    check_same(tmp_path / "staged.zarr", tmp_path / "plain.zarr")
    with open_store(tmp_path / "staged.zarr") as s:
        for k, t in tables.items():
            assert same_table(s[k], t), k


def test_parts_cut_by_bytes_are_staged_as_the_flush_cuts_them(tmp_path, monkeypatch):
    tables = [table_of(i) for i in range(14)]
    from gtcompile.store._codec import encode_table
    sizes = [encode_table(t)[1].nbytes for t in tables]
    limit = int(np.median(sizes) * 2.5)  # two or three samples a part, by bytes

    def script(w):
        for i, t in enumerate(tables):
            w.put(key_of(i), t)
            if i == 9:
                w.flush()

    staged, whole = staged_and_plain(tmp_path, monkeypatch, script, part_samples=100,
                                     part_bytes=limit)
    assert staged >= 5 and whole == 0


@pytest.mark.parametrize("change", ["replace", "replace last", "delete"])
def test_changing_a_buffered_sample_writes_the_flush_whole(tmp_path, monkeypatch, change):
    # "replace last": the buffer's order is unchanged, only the staged chunks are stale
    changed = 6 if change == "replace last" else 2

    def script(w):
        for i in range(7):
            w.put(key_of(i), table_of(i), {"i": i})
        if change.startswith("replace"):  # the later put wins
            w.put(key_of(changed), table_of(40), {"i": 40})
        else:
            w.delete(key_of(changed))
        w.put(key_of(7), table_of(7))  # not staged either: the flush writes it whole
        w.flush()
        for i in range(8, 11):  # staged again after the flush
            w.put(key_of(i), table_of(i))

    assert staged_and_plain(tmp_path, monkeypatch, script, part_samples=100) == (1, 1)
    with open_store(tmp_path / "staged.zarr") as s:
        if change.startswith("replace"):
            assert same_table(s[key_of(changed)], table_of(40))
            assert s.provenance(key_of(changed)) == {"i": 40}
        else:
            assert key_of(changed) not in s.keys()


def test_new_provenance_keeps_the_staged_shard(tmp_path, monkeypatch):
    def script(w):
        for i in range(4):
            w.put(key_of(i), table_of(i), {"i": i})
        w.flush()
        w.put(key_of(4), table_of(4), {"i": 4})
        w.set_provenance(key_of(4), {"i": 4, "touched": True})  # buffered: same shard
        w.set_provenance(key_of(1), {"i": 1, "touched": True})  # stored: staged now
        w.put(key_of(5), table_of(5), {"i": 5})
        w.flush()

    assert staged_and_plain(tmp_path, monkeypatch, script, part_samples=100) == (2, 0)
    with open_store(tmp_path / "staged.zarr") as s:
        assert s.provenance(key_of(4)) == {"i": 4, "touched": True}
        assert s.provenance(key_of(1)) == {"i": 1, "touched": True}


def test_a_failed_staging_write_loses_nothing(tmp_path, monkeypatch):
    append = _files.StagedFile.append
    n = [0]

    def failing(self, blobs):
        n[0] += 1
        if n[0] == 3:
            raise OSError(errno.ENOSPC, "No space left on device")
        return append(self, blobs)

    def script(w):
        for i in range(9):
            w.put(key_of(i), table_of(i))
        w.flush()
        for i in range(9, 12):
            w.put(key_of(i), table_of(i))

    calls = Calls(monkeypatch)
    monkeypatch.setattr(_files.StagedFile, "append", failing)
    write(tmp_path / "staged.zarr", script, part_samples=100)
    assert (calls.staged, calls.whole) == (1, 1)  # the first flush whole, the close staged
    monkeypatch.setattr(_files.StagedFile, "append", append)
    plain(monkeypatch, tmp_path / "plain.zarr", script, part_samples=100)
    check_same(tmp_path / "staged.zarr", tmp_path / "plain.zarr")


def test_a_failed_staged_commit_keeps_the_buffer_for_the_next_flush(tmp_path, monkeypatch):
    path = tmp_path / "s.zarr"
    w = open_store(path, "a", params=PARAMS, format="zarr", part_samples=100)
    for i in range(6):
        w.put(key_of(i), table_of(i))
    w.flush()
    for i in range(6, 10):
        w.put(key_of(i), table_of(i))
    finish = _files.StagedFile.finish

    def failing(self, tail):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(_files.StagedFile, "finish", failing)
    with pytest.raises(OSError):
        w.flush()
    assert staging_left(path) == []
    with open_store(path) as r:  # the first flush only
        assert r.keys() == sorted(key_of(i) for i in range(6))
    monkeypatch.setattr(_files.StagedFile, "finish", finish)
    w.flush()  # the same buffer, written whole
    w.close()
    with open_store(path) as r:
        assert r.keys() == sorted(key_of(i) for i in range(10))
        for i in range(10):
            assert same_table(r[key_of(i)], table_of(i))
    assert staging_left(path) == []


def test_collecting_orphans_drops_the_staged_shard_not_the_buffer(tmp_path, monkeypatch):
    path = tmp_path / "s.zarr"
    calls = Calls(monkeypatch)
    w = open_store(path, "a", params=PARAMS, format="zarr", part_samples=100)
    for i in range(5):
        w.put(key_of(i), table_of(i))
    assert len(staging_left(path)) == 1
    w.discard_orphans()
    assert staging_left(path) == []
    w.put(key_of(5), table_of(5))
    w.close()
    assert (calls.staged, calls.whole) == (0, 1)
    with open_store(path) as r:
        assert r.keys() == sorted(key_of(i) for i in range(6))
    assert staging_left(path) == []


def test_a_staged_shard_is_synced_as_it_grows(tmp_path, monkeypatch):
    """Most of a part reaches the disk before its commit (fdatasync every
    SYNC_EVERY bytes), not all in the commit's fsync."""
    synced = []
    real = getattr(os, "fdatasync", os.fsync)
    monkeypatch.setattr(_files, "SYNC_EVERY", 1000)
    monkeypatch.setattr(os, "fdatasync", lambda fd: (synced.append(fd), real(fd))[1],
                        raising=False)
    monkeypatch.setattr(os, "fsync", lambda fd: (synced.append(("fsync", fd)), real(fd))[1])
    path = tmp_path / "s.zarr"
    w = open_store(path, "a", params=PARAMS, format="zarr", part_samples=100)
    before = len(synced)
    for i in range(6):
        w.put(key_of(i), table_of(i))
    during = [s for s in synced[before:] if not isinstance(s, tuple)]
    assert len(during) >= 5  # each sample's chunks are well over 1000 bytes
    w.close()
    with open_store(path) as r:
        assert len(r.keys()) == 6


KILLED = textwrap.dedent("""
    import sys
    sys.path.insert(0, sys.argv[2])
    from test_staging import PARAMS, key_of, table_of
    from gtcompile.store import open_store
    w = open_store(sys.argv[1], "a", params=PARAMS, format="zarr", part_samples=100)
    for i in range(3):
        w.put(key_of(i), table_of(i))
    w.flush()
    for i in range(3, 8):
        w.put(key_of(i), table_of(i))
    print("staged", flush=True)
    sys.stdin.read()
""")


def test_a_writer_killed_while_staging_leaves_the_last_commit(tmp_path):
    path = tmp_path / "s.zarr"
    p = subprocess.Popen([sys.executable, "-c", KILLED, str(path), os.path.dirname(__file__)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "staged"
        assert len(staging_left(path)) == 1
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    with open_store(path) as r:
        assert r.keys() == sorted(key_of(i) for i in range(3))
        assert r.verify_all() == {}
    w = open_store(path, "a", params=PARAMS)  # collects the leftover
    assert staging_left(path) == []
    w.put(key_of(3), table_of(3))
    w.close()
    with open_store(path) as r:
        assert r.keys() == sorted(key_of(i) for i in range(4))
        for i in range(4):
            assert same_table(r[key_of(i)], table_of(i))


def test_a_failed_manifest_commit_after_staged_parts_keeps_the_buffer(tmp_path, monkeypatch):
    """The parts were published (renamed out of the staging area) when the manifest
    write failed: the buffer's chunks are read back from them for the retry."""
    from gtcompile.store._codec import encode_table
    sizes = [encode_table(table_of(i))[1].nbytes for i in range(4)]
    path = tmp_path / "s.zarr"
    # parts of samples 1-2 and 3 in one flush, which the put of 3 makes
    w = open_store(path, "a", params=PARAMS, format="zarr", part_samples=100,
                   part_bytes=sizes[1] + sizes[2] + 1)
    w.put(key_of(0), table_of(0))
    w.flush()
    w.put(key_of(1), table_of(1))
    w.put(key_of(2), table_of(2))
    commit = _zarr.ZarrBackend.commit
    published = []
    publish_staged = _files.LocalFiles.publish_staged

    def counting(files, rel, *a, **k):
        published.append(rel)
        return publish_staged(files, rel, *a, **k)

    def failing(self, manifest, dumps):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(_files.LocalFiles, "publish_staged", counting)
    monkeypatch.setattr(_zarr.ZarrBackend, "commit", failing)
    with pytest.raises(OSError):
        w.put(key_of(3), table_of(3))
    assert len(published) == 2  # both parts were renamed into parts/ before the commit
    monkeypatch.setattr(_zarr.ZarrBackend, "commit", commit)
    assert staging_left(path) == []
    w.flush()
    w.close()
    kept = [0, 1, 2, 3]
    with open_store(path) as r:
        assert r.keys() == sorted(key_of(i) for i in kept)
        assert r.verify_all() == {}
        for i in kept:
            assert same_table(r[key_of(i)], table_of(i))


def big_table(i: int) -> ModeTable:
    rng = np.random.default_rng(900 + i)
    H, W = 200, 300
    valid = np.ones((H, W), bool)
    index = np.sort(rng.choice(H * W, H * W // 2, replace=False))
    offsets = np.arange(index.shape[0] + 1, dtype=np.int64) * 2
    mu = rng.uniform(0, 190, int(offsets[-1])).astype(np.float32)  # noise: ~raw size
    count = rng.integers(1, 10, int(offsets[-1])).astype(np.uint16)
    return ModeTable(valid, index, offsets, mu, count, PARAMS)


@pytest.mark.parametrize("staging", [True, False])
def test_a_staging_writer_buffers_no_part_bytes(tmp_path, monkeypatch, staging):
    """Once staged, a sample's compressed chunks are on disk only: what the writer
    keeps alive of 12 samples' ~1.8 MB of chunks (traced allocations) is a few KB; the
    writer without staging holds all of them until its flush."""
    import tracemalloc

    from gtcompile.store import chunk_codec, encode_sample

    if not staging:
        monkeypatch.setattr(_zarr.ZarrBackend, "stage_part", None)
    w = open_store(tmp_path / "s.zarr", "a", params=PARAMS, format="zarr", part_samples=100)
    codec = chunk_codec("zarr")
    tables = [big_table(i) for i in range(12)]
    encode_sample(key_of(0), tables[0], {}, PARAMS, codec=codec)  # kernels loaded first
    tracemalloc.start()
    try:
        compressed = 0
        for i, t in enumerate(tables):
            enc = encode_sample(key_of(i), t, {}, PARAMS, codec=codec)
            compressed += sum(map(len, enc.chunks))
            w.put_encoded(enc)
            del enc
        held = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert compressed > 1_500_000
    if staging:
        assert held < compressed / 20
    else:
        assert held > compressed * 0.9
    w.close()
    with open_store(tmp_path / "s.zarr") as r:
        assert r.keys() == sorted(key_of(i) for i in range(12))
        for i, t in enumerate(tables):
            assert same_table(r[key_of(i)], t)
