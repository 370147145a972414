"""The mode store, both backends: round trips, crops, keys, params, versions,
corruption, the file budget, concurrent readers, the writer lock, failures and
distributed parts. The oracle of every read is the in-memory table it was written
from (``table == store[key]``, ``table.crop(...) == store.read(key, crop=...)``)."""
from __future__ import annotations

import json
import os
import pickle
import re
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from gtcompile import ModeTable, TableParams
from gtcompile.errors import StoreCorruptError, StoreError, StoreFormatError, StoreLockedError
from gtcompile.store import PartInfo, chunk_codec, open_store, sample_checksum, write_part
from gtcompile.store._codec import BAND_ROWS, decode_table, encode_table
from gtcompile.table import FORMAT_VERSION

from conftest import start_early
from naive_segment import oracle_segment
from stored import as_stored, lacks_mode1, same_table

PARAMS = TableParams(window=(1, 9), eps=3.0)
SPECIAL = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-38, 3.4e38], np.float32)


def random_table(rng, H, W, *, kept=0.2, kmax=4, cmax=9, valid=0.9, params=PARAMS):
    """A hand-made table from random flat arrays (any semantics-free content)."""
    vmask = rng.random((H, W)) < valid
    vidx = np.flatnonzero(vmask)
    P = int(rng.binomial(vidx.shape[0], kept)) if vidx.shape[0] else 0
    index = np.sort(rng.choice(vidx, P, replace=False)) if P else np.zeros(0, np.int64)
    k = rng.integers(1, kmax + 1, P)
    offsets = np.zeros(P + 1, np.int64)
    np.cumsum(k, out=offsets[1:])
    M = int(offsets[-1])
    mu = rng.uniform(-5, 300, M).astype(np.float32)
    if M:
        pos = rng.integers(0, M, min(M, 5))
        mu[pos] = rng.choice(SPECIAL, pos.shape[0])
        # runs of equal and near-equal values, as real tables have
        mu[: M // 3] = np.float32(rng.uniform(0, 100)) + np.arange(M // 3, dtype=np.float32) * 0.01
    count = rng.integers(1, cmax + 1, M).astype(np.uint16)
    return ModeTable(vmask, index, offsets, mu, count, params)


def mode1_map(table):
    """A float32 (H, W) map holding each kept pixel's mode-1 mean (1.0 elsewhere): the
    ground truth such a table is consistent with."""
    d = np.ones(table.shape, np.float32)
    d.reshape(-1)[table.index] = table.mu[table.offsets[:-1]]
    return d


def random_crop(rng, H, W):
    y0 = int(rng.integers(-3, H + 1))
    x0 = int(rng.integers(-3, W + 1))
    y1 = int(rng.integers(max(y0, 0), H + 4))
    x1 = int(rng.integers(max(x0, 0), W + 4))
    return y0, y1, x0, x1


def mem_fetch(seg):
    return lambda ranges: [seg[s:e] for s, e in ranges]


@pytest.fixture(params=["zarr", "hdf5"])
def fmt(request):
    return request.param


@pytest.fixture
def spath(tmp_path, fmt):
    return tmp_path / ("s.zarr" if fmt == "zarr" else "s.h5")


def _tables(seed=0):
    """Tables covering the edge cases: shapes, empty, no valid pixel, wide counts."""
    rng = np.random.default_rng(seed)
    big_k = random_table(rng, 3, 40, kept=0.5, kmax=300, cmax=70000 // 300)
    out = {
        "a/b/c.pfm": random_table(rng, 37, 53),
        "dense": random_table(rng, 20, 31, kept=1.0, valid=1.0),
        "one_pixel": random_table(rng, 1, 1, kept=1.0, valid=1.0),
        "one_row": random_table(rng, 1, 300, kept=0.5),
        "one_col": random_table(rng, 200, 1, kept=0.5),
        "no_kept": ModeTable.empty(rng.random((9, 17)) < 0.5, PARAMS),
        "no_valid": ModeTable.empty(np.zeros((6, 7), bool), PARAMS),
        "wide_counts": random_table(rng, 11, 13, kept=0.6, cmax=60000),
        "many_modes": big_k,
        "wider_than_u16": random_table(rng, 2, 70000, kept=0.001, valid=0.5),
    }
    assert int(out["wide_counts"].count.max()) > 255
    assert out["many_modes"].kmax > 255
    return out


# ------------------------------------------------------------------------ codec
@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 32 - 1), H=st.integers(0, 24), W=st.integers(0, 40),
       kept=st.floats(0, 1), kmax=st.sampled_from([1, 2, 5, 300]),
       cmax=st.sampled_from([1, 9, 255, 256, 65535]))
def test_codec_roundtrip_and_crops(seed, H, W, kept, kmax, cmax):
    rng = np.random.default_rng(seed)
    t = random_table(rng, H, W, kept=kept, kmax=kmax, cmax=cmax)
    seg, meta = encode_table(t)
    assert seg.shape == (meta.nbytes,)
    got = decode_table(mem_fetch(seg), 0, meta, PARAMS, None, check=True)
    assert got == as_stored(t) and (lacks_mode1(got) or not t.num_kept)
    gt = mode1_map(t)
    assert decode_table(mem_fetch(seg), 0, meta, PARAMS, None, disparity=gt) == t
    for _ in range(8):
        c = random_crop(rng, H, W)
        y0, y1, x0, x1 = c
        if min(H, y1) < max(0, y0) or min(W, x1) < max(0, x0):
            with pytest.raises(ValueError, match="inverted crop"):
                decode_table(mem_fetch(seg), 0, meta, PARAMS, c)
            continue
        assert decode_table(mem_fetch(seg), 0, meta, PARAMS, c) == as_stored(t.crop(*c)), c
        assert decode_table(mem_fetch(seg), 0, meta, PARAMS, c, disparity=gt) == t.crop(*c), c


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2 ** 32 - 1), flips=st.integers(1, 6),
       bh=st.sampled_from([1, 3, BAND_ROWS]))
def test_decoder_survives_corrupt_segments(seed, flips, bh):
    """The numba decoders index without bounds checks, so every offset they follow
    must be checked: random byte damage to a segment (or its band directory) gives
    CorruptData or some table, never a crash or a read past the buffers."""
    from gtcompile.store._codec import CorruptData, decode_num_modes

    rng = np.random.default_rng(seed)
    t = random_table(rng, int(rng.integers(1, 40)), int(rng.integers(1, 30)), kept=0.6,
                     kmax=int(rng.choice([2, 5])))
    seg, meta = encode_table(t, bh)
    bad = seg.copy()
    for _ in range(flips):
        if bad.shape[0]:
            bad[int(rng.integers(bad.shape[0]))] ^= np.uint8(1 << int(rng.integers(8)))
    metas = [meta]
    if meta.band_off.shape[0] > 2:  # a damaged directory (the part metadata)
        off = meta.band_off.copy()
        off[int(rng.integers(1, off.shape[0] - 1))] += int(rng.integers(-50, 50))
        metas.append(meta._replace(band_off=off))
        rest = meta.band_rest.copy()
        rest[int(rng.integers(1, rest.shape[0] - 1))] += int(rng.integers(-20, 20))
        metas.append(meta._replace(band_rest=rest))
    for m in metas:
        for crop in (None, random_crop(rng, *t.shape)):
            try:
                got = decode_table(mem_fetch(bad), 0, m, PARAMS, crop)
            except (CorruptData, ValueError):
                continue
            assert isinstance(got, ModeTable)
        try:
            decode_num_modes(mem_fetch(bad), 0, m)
        except (CorruptData, ValueError):
            pass


_BOUNDS_SCRIPT = textwrap.dedent("""
    import numpy as np
    from gtcompile import ModeTable, TableParams
    from gtcompile.store._codec import (CorruptData, decode_num_modes, decode_table,
                                        encode_table)
    fetch = lambda seg: (lambda ranges: [seg[a:b] for a, b in ranges])
    rng = np.random.default_rng(0)
    params = TableParams()
    done = 0
    for case in range(150):
        H, W = int(rng.integers(1, 50)), int(rng.integers(1, 60))
        valid = rng.random((H, W)) < (1.0 if case % 3 == 0 else 0.9)  # all-valid bands
        cand = np.flatnonzero(valid)
        index = np.sort(rng.choice(cand, int(0.5 * cand.shape[0]), replace=False))
        k = rng.integers(1, 5, index.shape[0])
        offsets = np.concatenate(([0], np.cumsum(k)))
        mu = rng.uniform(0, 100, int(offsets[-1])).astype(np.float32)
        count = rng.integers(1, (10, 300)[case % 2], mu.shape[0]).astype(np.uint16)
        t = ModeTable(valid, index, offsets, mu, count, params)
        seg, meta = encode_table(t, int(rng.choice([1, 4, 64])))
        for trial in range(6):
            bad = seg.copy()
            for _ in range(int(rng.integers(1, 5))):
                if bad.shape[0]:
                    bad[int(rng.integers(bad.shape[0]))] ^= np.uint8(1 << int(rng.integers(8)))
            m = meta
            if trial % 3 == 1 and meta.band_off.shape[0] > 2:
                off = meta.band_off.copy()
                off[int(rng.integers(1, off.shape[0]))] += int(rng.integers(-40, 40))
                m = meta._replace(band_off=off)
            if trial % 3 == 2 and meta.band_rest.shape[0] > 2:
                rest = meta.band_rest.copy()
                rest[int(rng.integers(1, rest.shape[0]))] += int(rng.integers(-20, 20))
                m = meta._replace(band_rest=rest)
            y0 = int(rng.integers(0, H)); x0 = int(rng.integers(0, W))
            for crop in (None, (y0, int(rng.integers(y0, H + 1)), x0, int(rng.integers(x0, W + 1)))):
                try:
                    decode_table(fetch(bad), 0, m, t.params, crop)
                except (CorruptData, ValueError):
                    pass
                done += 1
            try:
                decode_num_modes(fetch(bad), 0, m)
            except (CorruptData, ValueError):
                pass
    print("decoded", done)
""")


def _bounds_checked_run(tmp, params):
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=os.path.join(tmp, "nb"))
    return [sys.executable, "-c", _BOUNDS_SCRIPT], {"env": env}


@start_early(_bounds_checked_run)  # ~30 s of cold compiling, overlapped (conftest.py)
def test_decoders_stay_in_bounds_on_corrupt_segments(early_process):
    """The same damage as above with the kernels compiled *with* bounds checks (a fresh
    numba cache, NUMBA_BOUNDSCHECK=1): an index past any buffer raises IndexError
    there, where the production build would read stray memory."""
    rc, out, err = early_process.wait(timeout=600)
    assert rc == 0, err[-3000:]
    assert "decoded" in out


def test_encoder_matches_numpy_oracle():
    tables = list(_tables(5).values())
    rng = np.random.default_rng(6)
    tables += [random_table(rng, int(rng.integers(0, 30)), int(rng.integers(0, 50)),
                            kept=float(rng.random()), kmax=int(rng.choice([1, 3, 300])),
                            cmax=int(rng.choice([1, 300, 65535]))) for _ in range(40)]
    assert BAND_ROWS == 16  # the writers' band height that docs/format.md §5 states
    for t in tables:
        for bh in (BAND_ROWS, 1, 7):
            seg, meta = encode_table(t, bh)
            want, widths, band_off, band_rest = oracle_segment(t, bh)
            assert (meta.cs, meta.ks, meta.ns) == widths
            assert seg.shape == want.shape and np.array_equal(seg, want), (t.shape, bh)
            assert meta.band_off.tolist() == band_off and meta.band_rest.tolist() == band_rest


def test_encoder_refuses_tables_it_would_read_past():
    """The encoder's kernel reads counts and means at the table's offsets without
    bounds checks: a table made with check=False that breaks them is refused, not
    read past (or written as a segment a reader would then refuse)."""
    v = np.ones((3, 4), bool)
    good = dict(index=np.array([1, 5], np.int64), offsets=np.array([0, 2, 3], np.int64),
                mu=np.array([1, 9, 4], np.float32), count=np.array([2, 1, 3], np.uint16))
    encode_table(ModeTable(v, params=PARAMS, check=False, **good))  # the baseline encodes
    bad = [("offsets", np.array([0, 3, 2], np.int64), "offsets"),
           ("offsets", np.array([0, 2, 9], np.int64), "offsets"),
           ("offsets", np.array([1, 2, 3], np.int64), "offsets"),
           ("offsets", np.array([0, -1, 3], np.int64), "offsets"),
           ("count", np.array([2, 1], np.uint16), "counts"),
           ("index", np.array([5, 1], np.int64), "not ascending"),
           ("index", np.array([1, 12], np.int64), "not ascending")]
    for field, value, words in bad:
        t = ModeTable(v, params=PARAMS, check=False, **dict(good, **{field: value}))
        with pytest.raises(ValueError, match=words):
            encode_table(t)


def test_field_bytes_partition_the_segment():
    from gtcompile.store._codec import field_bytes

    rng = np.random.default_rng(4)
    for H, W, bh in ((0, 5, BAND_ROWS), (37, 53, 7), (130, 20, BAND_ROWS)):
        t = random_table(rng, H, W, kept=0.5)
        seg, meta = encode_table(t, bh)
        f = field_bytes(seg, meta)
        R = meta.M - meta.P
        assert sum(v.shape[0] for v in f.values()) == meta.nbytes
        assert f["col"].shape[0] == meta.cs * meta.P
        if meta.ks and meta.ns:  # (4-bit fields round up per band)
            assert (f["k"].shape[0], f["count"].shape[0]) == (meta.ks * meta.P,
                                                              meta.ns * meta.M)
        assert f["mhi"].shape[0] == f["lo"].shape[0] == 2 * R
        if not t.valid.all():
            assert f["valid"].shape[0] > 0
        assert f["flags"].shape[0] == meta.band_off.shape[0] - 1


def test_codec_reads_only_the_crop_rows():
    """A crop fetches the bands holding its rows and their part of the low mean
    planes: O(crop rows + one band), not O(image)."""
    rng = np.random.default_rng(1)
    t = random_table(rng, 10 * BAND_ROWS, 50, kept=0.5)
    seg, meta = encode_table(t)
    bh = BAND_ROWS
    for crop, share in (((3 * bh + 1, 3 * bh + bh // 2, 0, 50), 0.1),
                        ((4 * bh - 3, 4 * bh + 3, 10, 20), 0.2)):
        asked = []

        def fetch(ranges):
            asked.extend(ranges)
            return [seg[s:e] for s, e in ranges]

        assert decode_table(fetch, 0, meta, PARAMS, crop) == as_stored(t.crop(*crop))
        total = sum(e - s for s, e in asked)
        assert total < meta.nbytes * share * 1.2, (crop, total, meta.nbytes)


def test_sample_checksum_is_sensitive_and_stable():
    rng = np.random.default_rng(2)
    t = random_table(rng, 10, 12, kept=0.5)
    c = sample_checksum(t)
    assert c == sample_checksum(ModeTable(t.valid, t.index, t.offsets, t.mu, t.count, PARAMS))
    rest = np.flatnonzero(np.diff(t.offsets) > 1)
    assert rest.size
    mu = t.mu.copy()
    mu[t.offsets[rest[0]] + 1] = np.nextafter(mu[t.offsets[rest[0]] + 1], np.float32(np.inf))
    assert sample_checksum(ModeTable(t.valid, t.index, t.offsets, mu, t.count, PARAMS)) != c
    # mode-1 means are the ground truth, not stored, so not part of the checksum
    mu = t.mu.copy()
    mu[t.offsets[:-1]] = np.float32(7.0)
    assert sample_checksum(ModeTable(t.valid, t.index, t.offsets, mu, t.count, PARAMS)) == c
    cnt = t.count.copy()
    cnt[-1] += 1
    assert sample_checksum(ModeTable(t.valid, t.index, t.offsets, t.mu, cnt, PARAMS)) != c


# ------------------------------------------------------------------ round trips
def test_roundtrip_and_random_crops(spath, fmt):
    tables = _tables()
    with open_store(spath, "a", params=PARAMS) as w:
        assert w.backend == fmt
        for key, t in tables.items():
            w.put(key, t, {"source": key, "size": 1})
    rng = np.random.default_rng(3)
    with open_store(spath) as s:
        assert s.backend == fmt
        assert s.keys() == sorted(tables)
        assert len(s) == len(tables) and "a/b/c.pfm" in s and "nope" not in s
        assert s.params == PARAMS
        for key, t in tables.items():
            got = s[key]
            assert same_table(got, t), key
            assert got.disparity is None
            np.testing.assert_array_equal(s.num_modes(key), t.num_modes())
            assert s.shape(key) == t.shape
            s.verify(key)
            H, W = t.shape
            for _ in range(25):
                c = random_crop(rng, H, W)
                if min(H, c[1]) < max(0, c[0]) or min(W, c[3]) < max(0, c[2]):
                    continue
                assert same_table(s.read(key, crop=c), t.crop(*c)), (key, c)
            for c in [(0, H, 0, W), (0, 1, 0, 1), (H - 1, H, W - 1, W), (0, H, W - 1, W),
                      (H - 1, H, 0, W), (0, 0, 0, W), (-10, H + 10, -10, W + 10)]:
                assert same_table(s.read(key, crop=c), t.crop(*c)), (key, c)
        assert s.provenance("one_row") == {"source": "one_row", "size": 1}
        assert s.provenance_all() == {k: {"source": k, "size": 1} for k in sorted(tables)}
        with pytest.raises(KeyError, match="nope"):
            s["nope"]
        with pytest.raises(ValueError, match="crop"):
            s.read("dense", crop=(5, 2, 0, 3))


def test_motorcycle_roundtrip(spath, motorcycle):
    pytest.importorskip("gtcompile.cluster._dbscan",
                        reason="the dbscan kernel (gtcompile/cluster/_dbscan.py) is not written yet")
    import gtcompile

    t = gtcompile.window_modes(motorcycle, window=(1, 9), eps=3.0)
    assert t.num_kept > 1000 and t.kmax >= 3
    with open_store(spath, "a", params=t.params) as w:
        w.put("Motorcycle/disp0.pfm", t, {"source": "skimage"})
    rng = np.random.default_rng(4)
    with open_store(spath) as s:
        assert same_table(s["Motorcycle/disp0.pfm"], t)
        s.verify("Motorcycle/disp0.pfm")
        H, W = t.shape
        for _ in range(30):
            y0, x0 = int(rng.integers(0, H - 64)), int(rng.integers(0, W - 64))
            c = (y0, y0 + int(rng.integers(1, 300)), x0, x0 + int(rng.integers(1, 600)))
            assert same_table(s.read("Motorcycle/disp0.pfm", crop=c), t.crop(*c)), c
            # with the ground truth, the read is the whole table, mode-1 means included
            assert s.read("Motorcycle/disp0.pfm", crop=c, disparity=motorcycle) == t.crop(*c)
        assert lacks_mode1(s["Motorcycle/disp0.pfm"])
        full = s.read("Motorcycle/disp0.pfm", disparity=motorcycle)
        assert full == t and np.array_equal(full.mu[full.offsets[:-1]],
                                            motorcycle.reshape(-1)[t.index])
        other = motorcycle.copy()
        y, x = divmod(int(t.index[0]), W)
        other[y, x] = np.inf  # a kept pixel made invalid: not this table's ground truth
        with pytest.raises(StoreError, match="not the one its table was built from"):
            s.read("Motorcycle/disp0.pfm", crop=(y, y + 1, 0, W), disparity=other)
        with pytest.raises(ValueError, match="whole map of shape"):
            s.read("Motorcycle/disp0.pfm", crop=(0, 5, 0, 5), disparity=motorcycle[:5, :5])
        with pytest.raises(ValueError, match="real numbers"):  # not cast, imaginary part lost
            s.read("Motorcycle/disp0.pfm", disparity=motorcycle.astype(np.complex64))
        info = s.info()
    assert info["bytes_on_disk"] < t.valid.size * 1.0  # compressed well under 1 B/px


def test_zarr_fast_reader_matches_zarr_python(tmp_path):
    import zarr

    from gtcompile.store._zarr import ZarrBackend

    path = tmp_path / "s.zarr"
    rng = np.random.default_rng(5)
    with open_store(path, "a", params=PARAMS) as w:
        for i in range(6):
            w.put(f"k{i}", random_table(rng, 120, 200, kept=0.4), {})
    b = ZarrBackend(path)
    state = b.load_state()
    (name, entry), = state["parts"].items()
    reader = b.part_reader(name, entry)
    assert reader.fast
    whole = np.asarray(zarr.open_array(str(path / "parts" / name), mode="r")[:])
    assert whole.shape[0] == entry["nbytes"] > 3 * 65536
    ranges = [(0, 0), (0, 1), (65535, 65537), (whole.shape[0] - 5, whole.shape[0])]
    for _ in range(30):
        s = int(rng.integers(0, whole.shape[0]))
        ranges.append((s, int(rng.integers(s, min(whole.shape[0], s + 200000) + 1))))
    for (s, e), got in zip(ranges, reader.read(ranges)):
        np.testing.assert_array_equal(got, whole[s:e])
    reader.close()


# ------------------------------------------------------------------------- keys
@pytest.mark.parametrize("key", ["../x.pfm", "a/../../x", "/abs/x.pfm", "a\\b.pfm", "a//b",
                                 "a/", "", "a/./b", "nul\x00.pfm", ".."])
def test_key_escape_rejected(spath, key):
    t = random_table(np.random.default_rng(0), 4, 4)
    with open_store(spath, "a", params=PARAMS) as w:
        with pytest.raises(ValueError, match=re.escape(f"invalid sample key {key!r}")):
            w.put(key, t, {})
        with pytest.raises(ValueError):
            w.delete(key)
        with pytest.raises(ValueError):
            w.record_failure(key, "x")
        with pytest.raises(ValueError, match="sample key must be a str"):
            w.put(123, t, {})


def test_keys_with_slashes_and_unicode(spath):
    rng = np.random.default_rng(6)
    keys = ["TRAIN/A/0000/left/0006.pfm", "x/y/z/w/v.png", "ünï cödé/ß.pfm", ".hidden/a"]
    tables = {k: random_table(rng, 5, 6) for k in keys}
    with open_store(spath, "a", params=PARAMS) as w:
        for k, t in tables.items():
            w.put(k, t, {"k": k})
    with open_store(spath) as s:
        assert s.keys() == sorted(keys)
        for k, t in tables.items():
            assert same_table(s[k], t) and s.provenance(k) == {"k": k}


# ------------------------------------------------------- params and overwriting
def test_params_mismatch_refused_and_overwrite(spath):
    rng = np.random.default_rng(7)
    t = random_table(rng, 5, 6)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t, {})
    other = TableParams(window=(3, 9), eps=3.0)
    with pytest.raises(StoreError, match=r"built with window 1x9 eps 3 .*you asked for window 3x9"
                                         r".*overwrite=True"):
        open_store(spath, "a", params=other)
    with pytest.raises(StoreError, match="built with window 1x9"):
        open_store(spath, "r", params=other)
    # appending without params uses the stored ones
    with open_store(spath, "a") as w:
        assert w.params == PARAMS
        with pytest.raises(ValueError, match="built with"):
            w.put("b", random_table(rng, 5, 6, params=other), {})
    t3 = random_table(rng, 7, 8, params=other)
    with open_store(spath, "a", params=other, overwrite=True) as w:
        assert len(w) == 0 and w.params == other
        w.put("c", t3, {})
    with open_store(spath) as s:
        assert s.keys() == ["c"] and same_table(s["c"], t3) and s.params == other


def test_create_needs_params(spath):
    with pytest.raises(StoreError, match="pass params"):
        open_store(spath, "a")


def test_mode_w_empties(spath):
    t = random_table(np.random.default_rng(8), 5, 6)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t, {})
    with open_store(spath, "w", params=PARAMS) as w:
        assert len(w) == 0
    with open_store(spath) as s:
        assert len(s) == 0


# --------------------------------------------------------------------- versions
def _rewrite_manifest(path: Path, fmt: str, edit) -> None:
    """Test helper: change the committed manifest in place (readers never do this)."""
    if fmt == "zarr":
        m = json.loads((path / "manifest.json").read_text())
        edit(m)
        (path / "manifest.json").write_text(json.dumps(m))
    else:
        import h5py

        with h5py.File(path, "r+") as f:
            m = json.loads(np.asarray(f["manifest"][()]).tobytes())
            edit(m)
            del f["manifest"]
            f["manifest"] = np.frombuffer(json.dumps(m).encode(), np.uint8)


def test_newer_major_refused_newer_minor_read(spath, fmt):
    major = int(FORMAT_VERSION.split(".")[0])
    # 3.x is still read (tests/test_hashing.py); 2.0 is older than this gtcompile reads
    minor7, older, newer = f"{major}.7", f"{major - 2}.0", f"{major + 1}.0"
    t = random_table(np.random.default_rng(9), 5, 6)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t, {})
    _rewrite_manifest(spath, fmt, lambda m: m.update(format_version=minor7, new_field=[1]))
    with open_store(spath) as s:
        assert same_table(s["a"], t) and s.format_version == minor7
    with pytest.raises(StoreFormatError, match=f"{minor7}; this gtcompile writes {FORMAT_VERSION}"):
        open_store(spath, "a")
    _rewrite_manifest(spath, fmt, lambda m: m.update(format_version=older))
    with pytest.raises(StoreFormatError, match=rf"has format {older}, older than this gtcompile "
                                               rf"reads \({major}\.x\); rebuild it"):
        open_store(spath)
    _rewrite_manifest(spath, fmt, lambda m: m.update(format_version=newer))
    with pytest.raises(StoreFormatError,
                       match=rf"has format {newer}; this gtcompile reads {major}\.x; upgrade "
                             rf"gtcompile"):
        open_store(spath)
    with pytest.raises(StoreFormatError, match="upgrade gtcompile"):
        open_store(spath, "a", params=PARAMS, overwrite=True)


def test_open_errors(tmp_path):
    with pytest.raises(StoreError, match="no such store"):
        open_store(tmp_path / "missing.zarr")
    with pytest.raises(StoreError, match="no such store"):
        open_store(tmp_path / "missing.h5")
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / "data.txt").write_text("hello")
    with pytest.raises(StoreFormatError, match="not a gtcompile store"):
        open_store(tmp_path / "plain")
    with pytest.raises(StoreFormatError, match="not a gtcompile store"):
        open_store(tmp_path / "plain", "a", params=PARAMS)
    assert sorted(os.listdir(tmp_path / "plain")) == ["data.txt"]  # untouched
    (tmp_path / "notes.h5").write_text("not hdf5")
    with pytest.raises(StoreFormatError, match="notes.h5"):
        open_store(tmp_path / "notes.h5")
    import h5py

    with h5py.File(tmp_path / "other.h5", "w") as f:
        f["x"] = 1
    with pytest.raises(StoreFormatError, match="not a gtcompile store"):
        open_store(tmp_path / "other.h5", "a", params=PARAMS, overwrite=True)
    with pytest.raises(ValueError, match="mode"):
        open_store(tmp_path / "x.zarr", "x")
    with pytest.raises(ValueError, match="format"):
        open_store(tmp_path / "x.zarr", "a", params=PARAMS, format="tiff")
    with open_store(tmp_path / "z.zarr", "a", params=PARAMS):
        pass
    with pytest.raises(StoreError, match="holds a zarr store"):
        open_store(tmp_path / "z.zarr", format="hdf5")


def test_format_from_suffix_or_argument(tmp_path):
    with open_store(tmp_path / "a.h5", "a", params=PARAMS) as w:
        assert w.backend == "hdf5"
    with open_store(tmp_path / "b.HDF5", "a", params=PARAMS) as w:
        assert w.backend == "hdf5"
    with open_store(tmp_path / "c", "a", params=PARAMS) as w:
        assert w.backend == "zarr"
    with open_store(tmp_path / "d.store", "a", params=PARAMS, format="hdf5") as w:
        assert w.backend == "hdf5"
    with open_store(tmp_path / "d.store") as s:  # detected from what is on disk
        assert s.backend == "hdf5"


# ------------------------------------------------------------------- corruption
def _flip(path: Path, offset: int) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)
        f.seek(offset)
        f.write(bytes([b[0] ^ 0x5A]))


def _data_chunk(spath: Path, fmt: str):
    """(file, byte offset) inside the stored compressed data of the only part."""
    if fmt == "zarr":
        shard = next((spath / "parts").glob("*/c/0"))
        raw = shard.read_bytes()
        b = json.loads((shard.parent.parent / "zarr.json").read_text())
        inner = b["codecs"][0]["configuration"]["chunk_shape"][0]
        n = b["chunk_grid"]["configuration"]["chunk_shape"][0] // inner
        index = np.frombuffer(raw[-(16 * n + 4):-4], "<u8").reshape(n, 2)  # at the end
        return shard, int(index[0, 0] + index[0, 1] // 2), len(raw) - 10
    import h5py

    with h5py.File(spath, "r") as f:  # zstd frames in a contiguous dataset
        part = next(iter(f["parts"]))
        base = f[f"parts/{part}/data"].id.get_offset()
        o, n = f[f"parts/{part}/index"][0]
        return spath, int(base + o + n // 2), None


def test_verify_detects_flipped_bytes(spath, fmt):
    rng = np.random.default_rng(10)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", random_table(rng, 60, 80, kept=0.5), {})
        w.put("b", random_table(rng, 60, 80, kept=0.5), {})
    with open_store(spath) as s:
        s.verify("a")
        assert s.verify_all() == {}
    path, off, index_off = _data_chunk(spath, fmt)
    _flip(path, off)
    with open_store(spath) as s:
        with pytest.raises(StoreCorruptError, match="'a'.*corrupt"):
            s.verify("a")
        with pytest.raises(StoreCorruptError):
            s["a"]
        assert "a" in s.verify_all()
    if index_off is not None:  # Zarr: the shard index is protected by its crc32c
        _flip(path, off)
        _flip(path, index_off)
        with open_store(spath) as s:
            with pytest.raises(StoreCorruptError, match="crc32c"):
                s.verify("b")


def _store_with_edited_part(path, seed: int, shape, edit):
    """A one-sample Zarr store ("a") whose part metadata columns went through
    ``edit(samples)`` after the commit."""
    with open_store(path, "a", params=PARAMS) as w:
        w.put("a", random_table(np.random.default_rng(seed), *shape, kept=0.5), {})
    zj = next((path / "parts").glob("*/zarr.json"))
    doc = json.loads(zj.read_text())
    edit(doc["attributes"]["gtcompile_part"]["samples"])
    zj.write_text(json.dumps(doc))


@pytest.mark.parametrize("bad", ["not base64!", "AAAA", 7, "//////////8="])
def test_malformed_band_directory_is_corrupt_not_a_crash(tmp_path, bad):
    path = tmp_path / "s.zarr"
    _store_with_edited_part(path, 12, (40, 9), lambda cols: cols["bands"][0].__setitem__(1, bad))
    with open_store(path) as s:
        with pytest.raises(StoreCorruptError, match="slot 0 is malformed"):
            s.read("a", crop=(0, 5, 0, 5))


def test_verify_detects_checksum_mismatch(tmp_path):
    """Bytes that decode fine but are not what was committed: the checksum catches it."""
    path = tmp_path / "s.zarr"
    _store_with_edited_part(path, 11, (8, 9),
                            lambda cols: cols["checksum"].__setitem__(0, "0" * 32))
    with open_store(path) as s:
        s["a"]  # decodes
        with pytest.raises(StoreCorruptError, match="checksum mismatch"):
            s.verify("a")


# ------------------------------------------------------------------ file budget
def test_zarr_file_budget(tmp_path):
    path = tmp_path / "s.zarr"
    rng = np.random.default_rng(12)
    tables = [random_table(rng, 4, 5) for _ in range(25)]
    with open_store(path, "a", params=PARAMS) as w:
        for i in range(500):
            w.put(f"seq{i // 50}/{i:04d}.pfm", tables[i % 25], {"i": i})
            if i % 7 == 6:
                w.flush()
        n_files = sum(len(f) for _, _, f in os.walk(path))
        assert n_files <= 2 * 16 + 2 * 4 + 10, n_files  # compaction keeps a live build small
    files = [os.path.join(r, f) for r, _, fs in os.walk(path) for f in fs]
    assert len(files) <= 500 / 50 + 40, files
    with open_store(path) as s:
        assert len(s) == 500
        for i in range(0, 500, 37):
            assert same_table(s[f"seq{i // 50}/{i:04d}.pfm"], tables[i % 25])
            assert s.provenance(f"seq{i // 50}/{i:04d}.pfm") == {"i": i}


def test_hdf5_is_one_file_at_rest(tmp_path):
    path = tmp_path / "s.h5"
    rng = np.random.default_rng(13)
    tables = {f"k{i}": random_table(rng, 6, 7) for i in range(40)}
    w = open_store(path, "a", params=PARAMS)
    for i, (k, t) in enumerate(tables.items()):
        w.put(k, t, {})
        if i % 5 == 4:
            w.flush()
    # while the build runs: committed parts live in the sidecar, and readers see them
    assert (tmp_path / "s.h5.parts").is_dir()
    with open_store(path) as s:
        assert len(s) == 40 and same_table(s["k3"], tables["k3"])
    w.close()
    assert os.listdir(tmp_path) == ["s.h5"]
    with open_store(path) as s:
        assert len(s) == 40 and all(same_table(s[k], t) for k, t in tables.items())


# --------------------------------------------------------- readers and writers
def _snapshot(root: Path) -> dict:
    out = {}
    for r, _, fs in os.walk(root):
        for f in fs:
            st_ = os.stat(os.path.join(r, f))
            out[os.path.join(r, f)] = (st_.st_size, st_.st_mtime_ns)
    return out


def test_readers_never_write(spath):
    rng = np.random.default_rng(14)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", random_table(rng, 30, 40), {"x": 1})
    before = _snapshot(spath.parent)
    with open_store(spath) as s1, open_store(spath) as s2:
        s1["a"], s2.read("a", crop=(1, 5, 2, 9)), s1.verify("a"), s2.info()
        s1.provenance_all(), s2.failures(), s1.num_modes("a")
        s1.refresh()
    assert _snapshot(spath.parent) == before


def test_concurrent_reader_sees_committed_snapshots(spath):
    rng = np.random.default_rng(15)
    old = {f"k{i}": random_table(rng, 10, 12) for i in range(10)}
    new = {f"k{i}": random_table(rng, 10, 12) for i in range(0, 10, 2)}
    with open_store(spath, "a", params=PARAMS) as w:
        for i, (k, t) in enumerate(old.items()):
            w.put(k, t, {"v": 1})
            w.flush()  # ten small parts
    r_old = open_store(spath)
    r_old["k1"]  # this reader has opened some parts already
    w = open_store(spath, "a")  # a reader does not block the writer
    for k, t in new.items():
        w.put(k, t, {"v": 2})
    w.put("extra", random_table(rng, 3, 3), {})
    assert "extra" not in open_store(spath)  # buffered, not committed
    w.flush()
    r_mid = open_store(spath)
    assert len(r_mid) == 11 and same_table(r_mid["k0"], new["k0"])
    w.close()  # compacts: the old parts are deleted
    assert len(r_old) == 10 and "extra" not in r_old and same_table(r_old["k1"], old["k1"])
    for k in old:  # still readable: from parts it holds open, or from the newer state
        got = r_old[k]
        assert same_table(got, old[k]) or same_table(got, new.get(k, old[k])), k
    for k in old:
        assert same_table(r_mid[k], new.get(k, old[k]))
    r_old.refresh()
    assert len(r_old) == 11 and all(same_table(r_old[k], new.get(k, old[k])) for k in old)
    r_old.close()
    r_mid.close()


_HOLDER = textwrap.dedent("""
    import sys, time
    from gtcompile import TableParams
    from gtcompile.store import open_store
    w = open_store(sys.argv[1], "a", params=TableParams(window=(1, 9), eps=3.0))
    print("locked", flush=True)
    time.sleep(120)
""")


def test_second_writer_refused_and_stale_lock_ignored(spath):
    p = subprocess.Popen([sys.executable, "-c", _HOLDER, str(spath)], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        with pytest.raises(StoreLockedError) as e:
            open_store(spath, "a", params=PARAMS)
        msg = str(e.value)
        assert str(spath) in msg and f"pid {p.pid}" in msg and socket.gethostname() in msg
        with open_store(spath) as s:  # readers are not blocked
            assert len(s) == 0
    finally:
        os.kill(p.pid, signal.SIGKILL)
        p.wait()
    # the killed holder's lock file is still there, but its flock died with it
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", random_table(np.random.default_rng(16), 3, 3), {})
        with pytest.raises(StoreLockedError, match=f"pid {os.getpid()}"):
            open_store(spath, "a")  # also within one process
    with open_store(spath) as s:
        assert s.keys() == ["a"]


def test_forked_child_does_not_keep_the_lock(spath):
    w = open_store(spath, "a", params=PARAMS)
    r, wr = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: outlives the parent's lock
        os.write(wr, b"x")  # the at-fork hooks have run once fork() returns here
        time.sleep(3)
        os._exit(0)
    os.read(r, 1)
    os.close(r)
    os.close(wr)
    try:
        w.close()
        with open_store(spath, "a") as w2:
            assert len(w2) == 0
    finally:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)


def test_reader_used_in_a_forked_child(spath):
    """DataLoader workers fork with the store open: the child reopens its files."""
    rng = np.random.default_rng(25)
    tables = {f"k{i}": random_table(rng, 30, 40) for i in range(3)}
    with open_store(spath, "a", params=PARAMS) as w:
        for k, t in tables.items():
            w.put(k, t, {})
    s = open_store(spath)
    assert same_table(s["k0"], tables["k0"])  # parent has parts open
    pid = os.fork()
    if pid == 0:
        ok = all(same_table(s[k], t) for k, t in tables.items()) and same_table(
            s.read("k1", crop=(2, 9, 3, 30)), tables["k1"].crop(2, 9, 3, 30))
        os._exit(0 if ok else 1)
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == 0
    assert all(same_table(s[k], t) for k, t in tables.items())  # the parent's handles still work
    s.close()


def test_exception_in_with_block_still_commits(spath):
    t = random_table(np.random.default_rng(17), 5, 5)
    with pytest.raises(RuntimeError):
        with open_store(spath, "a", params=PARAMS) as w:
            w.put("a", t, {})
            raise RuntimeError("boom")
    with open_store(spath, "a") as w:  # lock released
        assert same_table(w["a"], t)


# --------------------------------------------------------- failures and deletes
def test_failures_deletes_and_replacement(spath):
    rng = np.random.default_rng(18)
    t1, t2, t3 = (random_table(rng, 5, 6) for _ in range(3))
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t1, {"v": 1})
        w.put("b", t2, {"v": 1})
        w.record_failure("c", "disp0.pfm: truncated data")
        w.flush()
        w.record_failure("a", "later failure")  # keeps the old sample
        w.delete("b")
    with open_store(spath) as s:
        assert s.failures() == {"a": "later failure", "c": "disp0.pfm: truncated data"}
        assert s.keys() == ["a"] and same_table(s["a"], t1)
        assert s.info()["failures"] == 2
    with open_store(spath, "a") as w:
        w.put("c", t3, {"v": 2})  # success clears the failure
        w.put("a", t2, {"v": 2})
        w.put("a", t3, {"v": 3})  # the later put of the same key wins
        w.delete("zzz")  # deleting a missing key is fine
    with open_store(spath) as s:
        assert s.failures() == {}
        assert same_table(s["c"], t3) and same_table(s["a"], t3) and s.provenance("a") == {"v": 3}


def test_set_provenance_keeps_the_table(spath):
    t = random_table(np.random.default_rng(19), 9, 9)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t, {"v": 1})
    with open_store(spath, "a") as w:
        w.set_provenance("a", {"v": 2})
    with open_store(spath) as s:
        assert same_table(s["a"], t) and s.provenance("a") == {"v": 2}
        s.verify("a")


def test_bad_puts(spath):
    t = random_table(np.random.default_rng(20), 4, 4)
    with open_store(spath, "a", params=PARAMS) as w:
        with pytest.raises(ValueError, match="provenance must be plain JSON"):
            w.put("a", t, {"x": float("nan")})
        with pytest.raises(ValueError, match="provenance must be plain JSON"):
            w.put("a", t, {"x": object()})
        with pytest.raises(ValueError, match="expected a ModeTable"):
            w.put("a", t.valid, {})
    with open_store(spath) as s:
        assert len(s) == 0


def test_info(spath, fmt):
    t = random_table(np.random.default_rng(21), 20, 20)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t, {})
        w.record_failure("b", "bad")
    with open_store(spath) as s:
        info = s.info()
    assert info["backend"] == fmt and info["format_version"] == FORMAT_VERSION == "4.0"
    assert info["params"] == PARAMS.to_dict() and info["samples"] == 1 and info["failures"] == 1
    assert info["bytes_on_disk"] > 0 and info["created"] <= info["updated"]
    import gtcompile

    assert info["gtcompile_version"] == gtcompile.__version__


def test_reader_pickles_as_reopen(spath):
    t = random_table(np.random.default_rng(22), 4, 4)
    with open_store(spath, "a", params=PARAMS) as w:
        w.put("a", t, {})
        with pytest.raises(TypeError, match="cannot be pickled"):
            pickle.dumps(w)
    with open_store(spath) as s:
        s2 = pickle.loads(pickle.dumps(s))
        assert same_table(s2["a"], t)
        s2.close()


def test_compaction_merges_small_and_dead_parts(spath, fmt):
    rng = np.random.default_rng(23)
    tables = {f"k{i}": random_table(rng, 5, 5) for i in range(30)}
    w = open_store(spath, "a", params=PARAMS)
    for k, t in tables.items():
        w.put(k, t, {})
        w.flush()
    assert w.info()["parts"] <= 16
    w.close()
    with open_store(spath) as s:
        assert s.info()["parts"] == 1
        assert all(same_table(s[k], t) for k, t in tables.items())
    with open_store(spath, "a") as w:  # replace most samples: the old part is mostly dead
        for k in list(tables)[:20]:
            tables[k] = random_table(rng, 5, 5)
            w.put(k, tables[k], {})
    with open_store(spath) as s:
        assert s.info()["parts"] == 1
        assert all(same_table(s[k], t) for k, t in tables.items())
        assert s.verify_all() == {}


# ------------------------------------------------------------ distributed parts
_PART_WORKER = textwrap.dedent("""
    import json, sys
    import numpy as np
    from gtcompile import ModeTable, TableParams
    from gtcompile.store import write_part
    P = TableParams(window=(1, 9), eps=3.0)
    rng = np.random.default_rng(int(sys.argv[3]))
    valid = rng.random((6, 8)) < 0.8
    t = ModeTable.empty(valid, P)
    info = write_part(sys.argv[1], sys.argv[2], [(f"w/{sys.argv[2]}/{i}", t, {"i": i})
                                                  for i in range(3)], P)
    print(json.dumps(info.to_dict()))
""")


def test_write_part_in_other_process_then_commit(spath):
    rng = np.random.default_rng(24)
    t = random_table(rng, 6, 8)
    w = open_store(spath, "a", params=PARAMS)
    w.put("own", t, {})
    out = subprocess.run([sys.executable, "-c", _PART_WORKER, str(spath), "task1", "7"],
                         capture_output=True, text=True, check=True).stdout
    info = PartInfo.from_dict(json.loads(out))
    assert info.keys == ("w/task1/0", "w/task1/1", "w/task1/2")
    assert "w/task1/0" not in open_store(spath)  # invisible until committed
    local = write_part(spath, "task2", [("w/task2/0", t, {"j": 0})], PARAMS)
    orphan = write_part(spath, "never-committed", [("w/orphan", t, {})], PARAMS)
    w.commit_part(info)
    w.commit_part(local.to_dict())
    with pytest.raises(StoreError, match="already committed"):
        w.commit_part(local)
    w.close()
    with open_store(spath) as s:
        assert s.keys() == ["own", "w/task1/0", "w/task1/1", "w/task1/2", "w/task2/0"]
        assert same_table(s["w/task2/0"], t) and s.provenance("w/task1/2") == {"i": 2}
        assert s.verify_all() == {}
    # the orphan is garbage collected by the next writer
    with open_store(spath, "a") as w:
        with pytest.raises(StoreError, match="not in"):
            w.commit_part(orphan)
    with pytest.raises(StoreError, match="built with window 1x9"):
        write_part(spath, "x", [], TableParams(window=(3, 9)))
    with pytest.raises(ValueError, match="part_id"):
        write_part(spath, "../x", [], PARAMS)
    with pytest.raises(ValueError, match="twice"):
        write_part(spath, "dup", [("a", t, {}), ("a", t, {})], PARAMS)


def test_close_auto_compacts_only_over_the_file_budget(tmp_path):
    rng = np.random.default_rng(31)
    for n, merged in ((10, False), (30, True)):  # 2*n + 4 files vs the budget n/50 + 40
        path = tmp_path / f"s{n}.zarr"
        tables = {f"k{i}": random_table(rng, 4, 6) for i in range(n)}
        w = open_store(path, "a", params=PARAMS)
        w.compact_small_parts = 0  # no compaction at flush time either
        for k, t in tables.items():
            w.put(k, t, {})
            w.flush()  # one part per sample
        assert w.info()["parts"] == n and w.over_file_budget() == merged
        w.close(compact="auto")
        with open_store(path) as s:
            assert s.info()["parts"] == (1 if merged else n)
            assert all(same_table(s[k], t) for k, t in tables.items()) and s.verify_all() == {}
            files = sum(len(f) for _, _, f in os.walk(path))
            assert files <= n / 50 + 40
    # mostly dead parts are merged whatever the budget
    path = tmp_path / "dead.zarr"
    with open_store(path, "a", params=PARAMS) as w:
        for i in range(6):
            w.put(f"k{i}", random_table(rng, 4, 6), {})
    w = open_store(path, "a", params=PARAMS)
    for i in range(4):
        w.put(f"k{i}", random_table(rng, 4, 6), {})
    w.flush()
    assert w.info()["parts"] == 2
    w.close(compact="auto")
    m = json.loads((path / "manifest.json").read_text())
    assert len(m["samples"]) == 6 and sum(e["n"] for e in m["parts"].values()) == 6, m["parts"]
    with open_store(path) as s:
        assert s.verify_all() == {}
    w = open_store(path, "a")
    with pytest.raises(ValueError, match="compact"):
        w.close(compact="yes")
    w.close()


def test_parts_are_aligned_plain_readable_and_compaction_copies_chunks(spath, fmt):
    """Direct-written chunks read back through plain zarr-python (or h5py plus any zstd
    decoder) as the samples
    segments (each on a chunk boundary, zero padded); compaction moves the stored
    chunks unchanged (no re-encoding) and the result still decodes to the tables."""
    import h5py
    import zarr

    rng = np.random.default_rng(32)
    tables = {f"k{i}": random_table(rng, 50, 90, kept=0.5) for i in range(5)}
    w = open_store(spath, "a", params=PARAMS)
    for k, t in tables.items():
        w.put(k, t, {"k": k})
        w.flush()
    raw_before = {}
    for k in tables:
        name, slot = w._state["samples"][k]
        meta = w._meta(name)
        raw_before[k] = w._stored_samples(name, meta, w._reader(name), [(slot, k)])[0].chunks
        assert raw_before[k] is not None  # the raw-copy path is taken
    w.close()  # compacts the five one-sample parts into one
    b = open_store(spath)
    (name, entry), = b._state["parts"].items()
    meta = b._meta(name)
    if fmt == "zarr":
        whole = np.asarray(zarr.open_array(str(spath / "parts" / name), mode="r")[:])
    else:
        from numcodecs import Zstd

        with h5py.File(spath, "r", locking=False) as f:  # the store has it open too
            frames, index = f[f"parts/{name}/data"][:], f[f"parts/{name}/index"][:]
            whole = np.concatenate([np.frombuffer(Zstd().decode(frames[o:o + n]), np.uint8)
                                    for o, n in index])
    assert meta.aligned and whole.shape[0] == meta.nbytes == entry["nbytes"]
    c = meta.chunk_bytes
    for slot, k in enumerate(meta.keys):
        off, sm = meta.offset[slot], meta.samples[slot]
        seg, _ = encode_table(tables[k])
        assert off % c == 0
        np.testing.assert_array_equal(whole[off:off + sm.nbytes], seg)
        pad_end = -(-(off + sm.nbytes) // c) * c
        assert not whole[off + sm.nbytes:pad_end].any()
        got = b._backend.raw_chunks(name, entry, chunk_codec(fmt),
                                    [(off // c, pad_end // c)])[0]
        assert got == raw_before[k]  # byte-identical compressed chunks
        assert same_table(b[k], tables[k]) and b.provenance(k) == {"k": k}
    assert b.verify_all() == {}
    b.close()


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow,
          HealthCheck.function_scoped_fixture])
@given(st.integers(0, 2 ** 32 - 1), st.sampled_from(["zarr", "h5"]))
def test_the_writers_part_counts_follow_every_commit(tmp_path_factory, seed, fmt):
    """A writer keeps how many samples each part holds across its commits instead of
    recounting the manifest each time: after any mix of new samples, replaced ones,
    deletions, provenance refreshes, flushes and compactions, it equals a recount, and
    the parts it dropped are exactly the emptied ones."""
    import collections

    import gtcompile

    rng = np.random.default_rng(seed)
    d = np.full((6, 20), 10.0, np.float32)
    d[:, 10:] = 30.0
    table = gtcompile.window_modes(d, num_threads=1)
    path = tmp_path_factory.mktemp("live") / f"s.{fmt}"
    w = open_store(path, mode="a", params=table.params, part_samples=int(rng.integers(2, 6)))
    w.compact_small_parts = int(rng.integers(0, 4))
    keys = [f"k{i}" for i in range(12)]

    def recount():
        return collections.Counter(v[0] for v in w._state["samples"].values())

    for _ in range(int(rng.integers(10, 40))):
        op = rng.integers(0, 10)
        key = keys[int(rng.integers(0, len(keys)))]
        # a provenance refresh needs the sample stored or buffered, and not deleted
        refreshable = (key in w._state["samples"] or key in w._buf) and key not in w._deletes
        if op < 5:
            w.put(key, table, {"n": int(rng.integers(0, 100))})
        elif op < 7:
            w.delete(key)
        elif op == 7 and refreshable:
            w.set_provenance(key, {"refreshed": True})
        elif op == 8:
            w.flush()
        else:
            w.compact()
        live = w._live()
        assert +live == recount()  # (+: without zero counts)
        assert set(w._state["parts"]) == set(recount())  # no part kept empty
    w.close()
    with open_store(path) as r:
        assert set(r.keys()) <= set(keys)


def test_read_with_the_disparity_carries_it_like_window_modes(tmp_path):
    # modes(y, x) of a plain pixel was ([nan], [0]) after read(key, disparity=d),
    # though the disparity was given; window_modes' table says ([d], [0])
    import gtcompile
    from gtcompile.synthetic import sceneflow_like

    d = sceneflow_like(24, 40, seed=3)
    t = gtcompile.window_modes(d)
    with open_store(tmp_path / "s.zarr", mode="a", params=t.params) as w:
        w.put("k", t)
    box = (4, 20, 8, 30)
    with open_store(tmp_path / "s.zarr") as r:
        got = r.read("k", disparity=d)
        part = r.read("k", crop=box, disparity=d)
    kept = np.zeros(d.shape, bool)
    kept.reshape(-1)[t.index] = True
    inside = np.zeros(d.shape, bool)
    inside[box[0]:box[1], box[2]:box[3]] = True
    plain = np.argwhere(t.valid & ~kept & inside)
    assert len(plain)
    for y, x in plain[:: max(1, len(plain) // 7)]:
        for table, (oy, ox) in ((got, (0, 0)), (part, (box[0], box[2]))):
            mu, cnt = table.modes(y - oy, x - ox)
            assert mu.tolist() == t.modes(y, x)[0].tolist() == [d[y, x]], (y, x)
            assert cnt.tolist() == [0]
    np.testing.assert_array_equal(got.to_dense()["mu"], t.to_dense()["mu"])
