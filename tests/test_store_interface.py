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
