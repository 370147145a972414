"""The store's written interface (``gtcompile/store/_backend.py``) and its locations.

* every backend class provides every member of the :class:`Backend` protocol with a
  compatible signature (``inspect.signature``), and so does each byte layer for
  :class:`Files`;
* one contract, run against every backend (local Zarr, fsspec ``memory://`` Zarr,
  HDF5): what the protocol's docstrings promise of the core operations, checked
  through the backend object itself, below :class:`~gtcompile.store.Store`;
* locations: the one parser (``locations.split_location``) against fsspec's own
  ``get_protocol``, the store's reading of it (``parse_location``), the one rule
  that picks a new store's backend from its name, and the build's existence and
  disk-usage questions (``store_exists``, ``bytes_on_disk``) against a walk written
  here.
"""
from __future__ import annotations

import inspect
import json
import os
import uuid
from pathlib import Path

import numpy as np
import pytest

from gtcompile import TableParams
from gtcompile.errors import StoreError
from gtcompile.locations import split_location, store_format
from gtcompile.store import (HDF5_URL_MESSAGE, bytes_on_disk, open_store, parse_location,
                             store_exists)

fsspec = pytest.importorskip("fsspec")

PARAMS = TableParams(window=(1, 9), eps=3.0)


def _url(name="s"):
    return f"memory://gtc-iface-{uuid.uuid4().hex[:10]}/{name}.zarr"


def _table(seed=0, shape=(12, 20)):
    import gtcompile

    rng = np.random.default_rng(seed)
    d = rng.uniform(1, 60, shape).astype(np.float32)
    d[rng.random(shape) < 0.1] = np.nan
    return gtcompile.window_modes(d, window=PARAMS.window, eps=PARAMS.eps)


# ------------------------------------------------------------------- the parser
URLS = ["s3://a/b", "S3://a", "file::s3://x", "simplecache::s3://x", "a://b::c", "foo::bar",
        "memory://", "File://tmp/x", "local://x", "a::b://c", "a:://b", "gs://b/k.zarr/"]


@pytest.mark.parametrize("url", URLS)
def test_split_location_reads_the_protocol_as_fsspec_does(url):
    from fsspec.utils import get_protocol

    parts = split_location(url)
    assert parts.url
    assert parts.protocol == get_protocol(url)   # the oracle: fsspec's own reading
    assert parts.chained == ("::" in url)


@pytest.mark.parametrize("path", ["a/b.zarr", "/abs/x.h5", "", "C:\\x", Path("p://q")])
def test_split_location_of_a_plain_path(path):
    assert split_location(path) == (False, "", False)


def test_parse_location_keeps_the_store_rules(tmp_path):
    assert parse_location(f"file://{tmp_path}/s.zarr") == (False, f"{tmp_path}/s.zarr")
    assert parse_location(f"local://{tmp_path}/s.zarr") == (False, f"{tmp_path}/s.zarr")
    # the store compares the protocol as written, and a chain is never local
    assert parse_location(f"FILE://{tmp_path}/s.zarr")[0] is True
    assert parse_location(f"simplecache::file://{tmp_path}/s.zarr")[0] is True
    assert parse_location("memory://b/s.zarr/") == (True, "memory://b/s.zarr")
    p = tmp_path / "s.zarr"
    assert parse_location(p) == (False, p)          # a path object is kept as it is
    assert parse_location("rel/s.zarr") == (False, "rel/s.zarr")


def test_an_hdf5_url_is_refused_with_the_public_message():
    with pytest.raises(StoreError) as e:
        open_store("memory://b/x.h5", "a", params=PARAMS)
    assert str(e.value) == HDF5_URL_MESSAGE.format(url="memory://b/x.h5")


# ------------------------------------------------- which backend a new name picks
@pytest.mark.parametrize("name", [".h5", ".hdf5", "x.h5", "x.HDF5", "x.h5/", "x.zarr", "x",
                                  ".zarr", "x.h5.zarr"])
def test_a_new_store_gets_the_backend_the_build_picks(tmp_path, name):
    """One rule (``locations.store_format``) for ``open_store`` and the build. 0.4.0's
    open_store tested ``Path.suffix`` here and its build the name's end; they differed
    for a store named exactly ``.h5`` / ``.hdf5`` (a Zarr folder for open_store, an
    HDF5 file for the build) and for ``x.h5/`` (the other way round). The build's rule
    is the one kept: open_store reads an existing store's backend from the disk, so
    the rule only decides a new store's, whereas the build passes the rule's answer as
    ``format=`` and would refuse an existing store the rule re-classified."""
    where = os.path.join(tmp_path, name)
    want = store_format(where)
    with open_store(where, "a", params=PARAMS) as w:
        assert w.backend == want
        w.put("k", _table())
    on_disk = Path(where)
    assert (on_disk.is_file() if want == "hdf5" else on_disk.is_dir())
    with open_store(where) as r:
        assert r.backend == want and r.keys() == ["k"]


@pytest.mark.parametrize("name,made", [(".h5", "zarr"), ("x.h5/", "hdf5")])
def test_stores_0_4_0_made_under_the_other_rule_still_open(tmp_path, name, made):
    # what 0.4.0's open_store made of these names: opened from what is on disk
    where = os.path.join(tmp_path, name)
    with open_store(where, "a", params=PARAMS, format=made) as w:
        w.put("k", _table())
    with open_store(where, "a") as w:
        assert w.backend == made
        w.put("k2", _table(1))
    with open_store(where) as r:
        assert r.backend == made and r.keys() == ["k", "k2"]


# ------------------------------------------------ existence and disk usage (build)
def _walked_bytes(top) -> int:
    """The oracle: regular files under ``top`` (no link followed or counted)."""
    if os.path.isfile(top):
        return os.path.getsize(top)
    total = 0
    for root, dirs, files in os.walk(top):   # os.walk does not follow folder links
        for f in files:
            p = os.path.join(root, f)
            if not os.path.islink(p):
                total += os.lstat(p).st_size
    return total


@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_store_exists_and_bytes_on_disk_locally(tmp_path, fmt):
    where = str(tmp_path / ("s.zarr" if fmt == "zarr" else "s.h5"))
    assert not store_exists(where) and bytes_on_disk(where) == 0
    with open_store(where, "a", params=PARAMS) as w:
        for i in range(3):
            w.put(f"k{i}", _table(i))
    if fmt == "zarr":
        os.symlink("/etc/hostname", os.path.join(where, "a-link"))   # never counted
    assert store_exists(where) and store_exists(Path(where))
    assert bytes_on_disk(where) == bytes_on_disk(Path(where)) == _walked_bytes(where) > 0


def test_store_exists_and_bytes_on_disk_at_a_url():
    url = _url()
    assert not store_exists(url) and bytes_on_disk(url) == 0
    with open_store(url, "a", params=PARAMS) as w:
        w.put("k", _table())
    fs, root = fsspec.core.url_to_fs(url)
    want = sum(fs.size(p) for p in fs.find(root))
    assert store_exists(url) and bytes_on_disk(url) == want > 0


# --------------------------------------------------------- the written interface
from gtcompile.store._backend import Backend, Files, Lock, PartReader  # noqa: E402
from gtcompile.store._files import LocalFiles  # noqa: E402
from gtcompile.store._hdf5 import Hdf5Backend, Hdf5FramePartReader, Hdf5PartReader  # noqa: E402
from gtcompile.store._lock import WriteLock  # noqa: E402
from gtcompile.store._remote import (FsspecFiles, LeaseLock, RemotePartReader,  # noqa: E402
                                     RemoteZarrBackend)
from gtcompile.store._zarr import ZarrBackend, ZarrPartReader  # noqa: E402


def protocol_members(proto) -> dict[str, object]:
    """``{name: what the protocol's body defines}``: its methods, properties and
    annotated attributes (``__enter__``/``__exit__`` included), read from the class
    body itself, not from typing's internals."""
    out = {n: v for n, v in vars(proto).items()
           if (not n.startswith("_") or n in ("__enter__", "__exit__"))
           and (callable(v) or isinstance(v, (property, staticmethod)))}
    out.update({n: None for n in vars(proto).get("__annotations__", {})})
    return out


def compatible(required: inspect.Signature, got: inspect.Signature) -> str | None:
    """None if a callable of signature ``got`` accepts every call ``required`` allows:
    the same parameters by name and kind in the same order (``self`` included), and
    any extra ones optional; else what is wrong."""
    want = list(required.parameters.values())
    have = list(got.parameters.values())
    star = {p.kind for p in have} & {inspect.Parameter.VAR_POSITIONAL}
    for i, p in enumerate(want):
        if p.kind is inspect.Parameter.VAR_POSITIONAL:
            if not star:
                return f"takes no *{p.name}"
            continue
        match = [q for q in have if q.name == p.name]
        if not match:
            return f"has no parameter {p.name!r}"
        q = match[0]
        if q.kind != p.kind and not (p.kind is inspect.Parameter.KEYWORD_ONLY and
                                     q.kind is inspect.Parameter.POSITIONAL_OR_KEYWORD):
            return f"parameter {p.name!r} is {q.kind.description}, not {p.kind.description}"
        if p.kind is not inspect.Parameter.KEYWORD_ONLY and have.index(q) != i:
            return f"parameter {p.name!r} is not at position {i}"
        if p.default is not inspect.Parameter.empty and q.default is inspect.Parameter.empty:
            return f"parameter {p.name!r} has no default"
    names = {p.name for p in want}
    for q in have:
        if q.name not in names and q.default is inspect.Parameter.empty \
                and q.kind not in (inspect.Parameter.VAR_POSITIONAL,
                                   inspect.Parameter.VAR_KEYWORD):
            return f"needs parameter {q.name!r}, which the protocol does not pass"
    return None


IMPLEMENTATIONS = [(Backend, ZarrBackend), (Backend, RemoteZarrBackend), (Backend, Hdf5Backend),
                   (PartReader, ZarrPartReader), (PartReader, RemotePartReader),
                   (PartReader, Hdf5PartReader), (PartReader, Hdf5FramePartReader),
                   (Lock, WriteLock), (Lock, LeaseLock),
                   (Files, LocalFiles), (Files, FsspecFiles)]


def test_the_signature_check_rejects_incompatible_signatures():
    # guards the test below: a missing, renamed, reordered or newly required
    # parameter, or a lost default, is caught; an extra optional one is fine
    def sig(f):
        return inspect.signature(f)

    def proto(self, name, entry=None): ...

    assert compatible(sig(proto), sig(lambda self, name, entry=None, *, x=1: 0)) is None
    for bad in (lambda self, name: 0, lambda self, entry=None, name=0: 0,
                lambda self, nom, entry=None: 0, lambda self, name, entry: 0,
                lambda self, name, more, entry=None: 0,
                lambda self, name, entry=None, *, more: 0):
        assert compatible(sig(proto), sig(bad)) is not None


@pytest.mark.parametrize("proto,cls", IMPLEMENTATIONS,
                         ids=[f"{c.__name__}" for _, c in IMPLEMENTATIONS])
def test_each_implementation_provides_every_member_of_its_protocol(proto, cls):
    members = protocol_members(proto)
    assert len(members) >= 4
    for name, spec in members.items():
        if spec is None:  # a data member: set by __init__, checked on instances below
            continue
        assert hasattr(cls, name), f"{cls.__name__} lacks {name}"
        got = inspect.getattr_static(cls, name)
        if isinstance(spec, property):
            assert isinstance(got, property), f"{cls.__name__}.{name} is not a property"
            continue
        if isinstance(spec, staticmethod):
            assert isinstance(got, staticmethod), f"{cls.__name__}.{name} is not static"
            spec, got = spec.__func__, got.__func__
        problem = compatible(inspect.signature(spec), inspect.signature(getattr(cls, name)
                                                                        if not isinstance(got, staticmethod) else got))
        assert problem is None, f"{cls.__name__}.{name}{inspect.signature(getattr(cls, name))} {problem}"


# ------------------------------------------------------------------ the contract
@pytest.fixture
def no_settle(monkeypatch):
    import gtcompile.store._remote as remote

    monkeypatch.setattr(remote, "SETTLE_SECONDS", 0.0)


def _make(kind, tmp_path):
    if kind == "local zarr":
        return lambda: ZarrBackend(tmp_path / "s.zarr")
    if kind == "memory zarr":
        url = _url()
        return lambda: RemoteZarrBackend(url)
    return lambda: Hdf5Backend(tmp_path / "s.h5")


def _dumps(m):
    return json.dumps(m, separators=(",", ":")).encode()


def _part(backend, name, seeds):
    from gtcompile.store import chunk_codec, encode_sample
    from gtcompile.store._parts import assemble_part

    codec = chunk_codec(backend.kind)
    samples = [encode_sample(f"k{s}", _table(s), {"seed": s}, PARAMS, codec=codec)
               for s in seeds]
    chunks, meta = assemble_part(name, name, PARAMS, samples, codec)
    return codec, chunks, meta


def _without(state, *fields):
    return {k: v for k, v in state.items() if k not in fields}


@pytest.mark.parametrize("kind", ["local zarr", "memory zarr", "hdf5"])
def test_every_backend_keeps_the_contract(kind, tmp_path, no_settle):
    import zstandard

    from gtcompile.errors import StoreLockedError
    from gtcompile.store._store import _new_manifest

    new = _make(kind, tmp_path)
    b = new()
    assert isinstance(b, Backend) and b.kind in ("zarr", "hdf5")
    assert isinstance(b.path, (Path, str))
    if b.kind == "zarr":  # the Zarr backend's bytes: one of the two byte layers
        assert isinstance(b.files, Files) and b.files.location == b.path
        assert b.files.remote == (kind == "memory zarr") == (not b.files.folders)
    assert not b.exists()
    with pytest.raises(StoreError, match="no such store"):
        b.load_state()

    # one writer: the lock excludes a second one until released
    b.prepare()
    lock = b.lock()
    assert isinstance(lock, Lock) and not lock.held
    lock.acquire()
    assert lock.held
    lock.check()
    other = new()
    with pytest.raises(StoreLockedError):
        other.lock().acquire()

    # create: the first state, read back as written
    m1 = _new_manifest(PARAMS, 1)
    b.create(m1, _dumps)
    b.ensure_layout(m1)
    b.ensure_layout(m1)  # idempotent
    assert b.exists() and new().exists()
    assert _without(new().load_state(), "base_generation") == m1

    # a part is invisible until a commit names it
    codec, chunks, meta = _part(b, "aaaa000011112222", [0, 1])
    extra = b.write_part("aaaa000011112222", chunks, meta, codec)
    assert type(extra["disk"]) is int and extra["disk"] > 0
    entry = {"n": 2, "nbytes": int(meta["nbytes"]), **extra}
    assert b.part_exists("aaaa000011112222", entry)
    assert _without(new().load_state(), "base_generation") == m1

    m2 = dict(m1, generation=2, parts={"aaaa000011112222": entry},
              samples={"k0": ["aaaa000011112222", 0], "k1": ["aaaa000011112222", 1]})
    b.commit(m2, _dumps)
    reader_side = new()
    assert _without(reader_side.load_state(), "base_generation") == m2
    # the part reads back: its metadata as written, its bytes those of the chunks
    assert reader_side.part_meta("aaaa000011112222", entry) == json.loads(json.dumps(meta))
    whole = b"".join(zstandard.ZstdDecompressor().decompress(c) for c in chunks)
    r = reader_side.part_reader("aaaa000011112222", entry)
    assert isinstance(r, PartReader) and r.length == len(whole)
    spans = [(0, r.length), (5, 5), (r.chunk - 3, r.chunk + 4), (r.length - 1, r.length)]
    for (s, e), got in zip(spans, r.read(spans)):
        assert bytes(got) == whole[s:e]
    r.close()
    assert b.raw_chunks("aaaa000011112222", entry, codec, [(0, len(chunks)), (1, 1)]) \
        == [tuple(chunks), ()]

    # gc removes a written part no state names, and nothing a state names
    codec, chunks3, meta3 = _part(b, "bbbb000011112222", [2])
    e3 = {"n": 1, "nbytes": int(meta3["nbytes"]),
          **b.write_part("bbbb000011112222", chunks3, meta3, codec)}
    assert b.part_exists("bbbb000011112222", e3)
    removed = b.gc(m2)
    assert removed and not b.part_exists("bbbb000011112222", e3)
    assert b.part_exists("aaaa000011112222", entry)
    assert b.gc(m2) == []

    # a commit that drops the part, then remove_parts
    codec, chunks4, meta4 = _part(b, "cccc000011112222", [3])
    e4 = {"n": 1, "nbytes": int(meta4["nbytes"]),
          **b.write_part("cccc000011112222", chunks4, meta4, codec)}
    m3 = dict(m2, generation=3, parts={"cccc000011112222": e4},
              samples={"k3": ["cccc000011112222", 0]})
    b.commit(m3, _dumps)
    b.remove_parts({"aaaa000011112222": entry})
    assert not b.part_exists("aaaa000011112222", entry)
    assert _without(new().load_state(), "base_generation") == m3

    # at rest: the state finalize returns is the one a reader then loads
    m4 = b.finalize(m3, _dumps)
    assert _without(new().load_state(), "base_generation") == m4
    assert m4["samples"] == m3["samples"] and set(m4["parts"]) == {"cccc000011112222"}
    r = new()
    r.load_state()
    rd = r.part_reader("cccc000011112222", m4["parts"]["cccc000011112222"])
    whole = b"".join(zstandard.ZstdDecompressor().decompress(c) for c in chunks4)
    assert bytes(rd.read([(0, rd.length)])[0]) == whole
    rd.close()
    r.close()
    assert b.bytes_on_disk() > 0
    b.close()
    lock.release()
    assert not lock.held
    again = new().lock()
    again.acquire()
    again.release()


@pytest.mark.parametrize("where", ["local", "memory"])
def test_publish_writes_a_file_given_as_pieces_back_to_back(where, tmp_path, monkeypatch):
    """A part's shard reaches the byte layer as its pieces (thousands of chunks):
    the file holds them in order, also across writev's 1024-buffer limit and after a
    short write."""
    import gtcompile.store._files as files_mod

    rng = np.random.default_rng(3)
    pieces = [rng.bytes(int(n)) for n in rng.integers(0, 40, 2500)]
    pieces[7] = b""
    if where == "local":
        (tmp_path / "s" / "parts").mkdir(parents=True)
        f = LocalFiles(tmp_path / "s")
        real = os.writev
        calls = []

        def short(fd, bufs):  # the second call writes only part of what it was given
            calls.append(len(bufs))
            if len(calls) == 2:
                head = b"".join(bufs)
                return os.write(fd, head[:len(head) // 3])
            return real(fd, bufs)

        monkeypatch.setattr(files_mod.os, "writev", short)
    else:
        f = FsspecFiles(_url())
        f.make_root()
    f.publish("parts/p1", [("c/0", pieces), ("zarr.json", b"{}")])
    assert f.read("parts/p1/c/0") == b"".join(pieces)
    assert f.read("parts/p1/zarr.json") == b"{}"
    if where == "local":
        assert max(calls) <= 1024 and len(calls) == 3


@pytest.mark.parametrize("kind", ["local zarr", "hdf5"])
def test_a_part_of_many_chunks_reads_back_as_written(kind, tmp_path, monkeypatch):
    """Written in pieces (the HDF5 part in slabs of frames, here 3 at a time; the Zarr
    shard by writev), a part of dozens of frames holds exactly those frames."""
    import zstandard

    import gtcompile.store._hdf5 as hdf5_mod
    from gtcompile.store._store import _new_manifest

    monkeypatch.setattr(hdf5_mod, "_SLAB_CHUNKS", 3)
    b = _make(kind, tmp_path)()
    b.prepare()
    lock = b.lock()
    lock.acquire()
    m1 = _new_manifest(PARAMS, 1)
    b.create(m1, _dumps)
    b.ensure_layout(m1)
    codec, chunks, meta = _part(b, "dddd000011112222", list(range(20)))
    assert len(chunks) >= 20 and len(chunks) % 3
    entry = {"n": 20, "nbytes": int(meta["nbytes"]),
             **b.write_part("dddd000011112222", chunks, meta, codec)}
    r = b.part_reader("dddd000011112222", entry)
    whole = b"".join(zstandard.ZstdDecompressor().decompress(c) for c in chunks)
    assert bytes(r.read([(0, r.length)])[0]) == whole
    r.close()
    assert b.raw_chunks("dddd000011112222", entry, codec, [(0, len(chunks))]) == [tuple(chunks)]
    b.close()
    lock.release()
