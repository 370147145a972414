"""Content hashes and segment checksums (format 4.0: XXH3-128, named), and the
format 3.0 stores that gtcompile 0.3.0 wrote (tests/fixtures/store30, SHA-256
provenance and BLAKE2b segment checksums), which this version must still open,
read, verify, resume and refresh without re-clustering.

Oracles: the hashes are recomputed here with ``hashlib``/``xxhash`` from the bytes
as docs/format.md §4/§5 describe them (never through gtcompile's helpers), and the
fixture's tables are what 0.3.0's window_modes produced (tables.npz)."""
from __future__ import annotations

import base64
import hashlib
import json
import os
import shutil

import numpy as np
import pytest
import xxhash

import gtcompile
from gtcompile.build import build
from gtcompile.errors import StoreCorruptError, StoreFormatError
from gtcompile.report import verify_store
from gtcompile.store import open_store
from gtcompile.table import ModeTable, TableParams

FIXTURE = os.path.join(os.path.dirname(__file__), "fixtures", "store30")
KEYS = [f"FlyingThings3D/disparity/TRAIN/A/0000/left/000{i}.pfm" for i in (6, 7)]
STORES = ["sceneflow.zarr", "sceneflow.h5"]


@pytest.fixture(params=STORES)
def old(tmp_path, request):
    """A copy of a 3.0 fixture store and its sources: ``(store, src root)``. The copy
    has new mtimes, so every source looks touched to a build or a verify."""
    shutil.copytree(os.path.join(FIXTURE, "src"), tmp_path / "src")
    for key in KEYS:  # as a checkout gives them: same bytes, another mtime
        os.utime(tmp_path / "src" / key, ns=(1_700_000_000_000_000_000,) * 2)
    dst = tmp_path / request.param
    if os.path.isdir(os.path.join(FIXTURE, request.param)):
        shutil.copytree(os.path.join(FIXTURE, request.param), dst)
    else:
        shutil.copy(os.path.join(FIXTURE, request.param), dst)
    return str(dst), str(tmp_path / "src")


def fixture_tables() -> list[ModeTable]:
    z = np.load(os.path.join(FIXTURE, "tables.npz"))
    return [ModeTable(z[f"{i}_valid"], z[f"{i}_index"], z[f"{i}_offsets"], z[f"{i}_mu"],
                      z[f"{i}_count"], TableParams(window=(1, 9), eps=3.0), None)
            for i in range(2)]


def src_map(root, key):
    return gtcompile.io.read_disparity(os.path.join(root, key))


def part_columns(store: str) -> list[dict]:
    """Every part's ``samples`` columns, read straight from the files (§4)."""
    out = []
    if store.endswith(".zarr"):
        for name in sorted(os.listdir(os.path.join(store, "parts"))):
            zj = os.path.join(store, "parts", name, "zarr.json")
            if os.path.isfile(zj):
                with open(zj) as f:
                    doc = json.load(f)
                if "gtcompile_part" in doc.get("attributes", {}):
                    out.append(doc["attributes"]["gtcompile_part"])
    else:
        import h5py

        with h5py.File(store, "r") as f:
            for name in f["parts"]:
                out.append(json.loads(np.asarray(f["parts"][name]["meta"][()]).tobytes()))
    return out


def test_fixture_is_format_30_with_sha256_and_blake2b():
    for name in STORES:
        cols = part_columns(os.path.join(FIXTURE, name))
        assert cols and all(c["format_version"] == "3.0" for c in cols)
        for c in cols:
            for ck, prov in zip(c["samples"]["checksum"], c["samples"]["provenance"]):
                assert len(ck) == 32 and ":" not in ck  # bare BLAKE2b-128 hex
                assert len(prov["sha256"]) == 64 and "hash" not in prov


def test_30_store_opens_reads_and_verifies(old):
    store, src = old
    want = fixture_tables()
    with open_store(store) as s:
        assert s.format_version == "3.0"
        assert sorted(s.keys()) == KEYS
        for key, t in zip(KEYS, want):
            d = src_map(src, key)
            got = s.read(key, disparity=d)
            assert got == t.with_disparity(d)  # bit for bit what 0.3.0 computed
            s.verify(key)                      # BLAKE2b checksum checked as BLAKE2b
    rep = verify_store(store, sources=src)
    assert rep.ok, rep.problems
    assert rep.sources_checked == 2 and rep.sources_touched == 2  # sha256 matched


def test_30_checksums_are_really_checked(old):
    """A wrong BLAKE2b checksum in a 3.0 part is caught (the old algorithm runs)."""
    store, _src = old
    if not store.endswith(".zarr"):
        return  # the Zarr copy's part metadata is plain JSON to edit
    zj = next(p for p in (os.path.join(store, "parts", n, "zarr.json")
                          for n in os.listdir(os.path.join(store, "parts")))
              if os.path.isfile(p))
    doc = json.load(open(zj))
    cks = doc["attributes"]["gtcompile_part"]["samples"]["checksum"]
    cks[0] = ("0" if cks[0][0] != "0" else "1") + cks[0][1:]
    json.dump(doc, open(zj, "w"))
    with open_store(store) as s:
        key = doc["attributes"]["gtcompile_part"]["samples"]["key"][0]
        with pytest.raises(StoreCorruptError, match="checksum mismatch"):
            s.verify(key)


def test_30_sources_checked_with_sha256(old):
    store, src = old
    path = os.path.join(src, KEYS[1])
    with open(path, "r+b") as f:  # same size, one byte of the data changed
        f.seek(-3, os.SEEK_END)
        b = f.read(1)
        f.seek(-3, os.SEEK_END)
        f.write(bytes([b[0] ^ 1]))
    rep = verify_store(store, sources=src)
    assert not rep.ok and any(KEYS[1] in p and "content hash differs" in p for p in rep.problems)
    assert not any(KEYS[0] in p for p in rep.problems)


def test_rebuild_refreshes_30_samples_without_reclustering(old, monkeypatch):
    store, src = old
    import gtcompile.cluster as cl

    calls = []
    real = cl.window_modes_rows  # what a build calls
    monkeypatch.setattr(cl, "window_modes_rows",
                        lambda *a, **k: calls.append(1) or real(*a, **k))
    s = build(src, store, dataset="sceneflow", window=(1, 9), eps=3.0, workers=1)
    assert (s.built, s.rebuilt, s.refreshed) == (0, 0, 2) and not calls
    want = fixture_tables()
    with open_store(store) as r:
        assert r.format_version == gtcompile.FORMAT_VERSION == "4.0"
        for key, t in zip(KEYS, want):
            p = r.provenance(key)
            data = open(os.path.join(src, key), "rb").read()
            assert p["hash_algorithm"] == "xxh3-128"
            assert p["hash"] == xxhash.xxh3_128_hexdigest(data)
            assert p["mtime_ns"] == os.stat(os.path.join(src, key)).st_mtime_ns
            d = src_map(src, key)
            assert r.read(key, disparity=d) == t.with_disparity(d)
            r.verify(key)
    # and the next build has nothing to do
    s = build(src, store, dataset="sceneflow", window=(1, 9), eps=3.0, workers=1)
    assert (s.built, s.rebuilt, s.refreshed, s.skipped) == (0, 0, 0, 2)


def test_resume_a_30_store_mixes_checksums_and_verifies(old):
    """A new map built into a 3.0 store: its part records XXH3-128 (named), the old
    parts keep BLAKE2b, and everything verifies with its own algorithm."""
    store, src = old
    new_key = "FlyingThings3D/disparity/TRAIN/A/0000/left/0008.pfm"
    d = np.linspace(1, 60, 12 * 20, dtype=np.float32).reshape(12, 20)
    d[:, 10:] += 20
    gtcompile.io.write_pfm(os.path.join(src, new_key), d)
    s = build(src, store, dataset="sceneflow", window=(1, 9), eps=3.0, workers=2)
    assert (s.built, s.refreshed) == (1, 2)
    with open_store(store) as r:
        assert r.read(new_key, disparity=d) == gtcompile.window_modes(d, window=(1, 9), eps=3.0)
        for k in KEYS + [new_key]:
            r.verify(k)
    seen = {}
    for part in part_columns(store):
        for key, ck in zip(part["samples"]["key"], part["samples"]["checksum"]):
            seen.setdefault(key, []).append((part["format_version"], ck))
    assert any(v == "4.0" and ck.startswith("xxh3-128:") for v, ck in seen[new_key])
    rep = verify_store(store, sources=src)
    assert rep.ok, rep.problems


def _segment_oracle_checksum(segment: bytes, bh: int, band_off, band_rest) -> str:
    """§5: XXH3-128 over b"gtcompile-segment-v4", bh, band_off, band_rest (<i8) and
    the segment's bytes, written "xxh3-128:<hex>"."""
    h = xxhash.xxh3_128()
    h.update(b"gtcompile-segment-v4")
    h.update(np.asarray([bh], "<i8").tobytes())
    h.update(np.asarray(band_off, "<i8").tobytes())
    h.update(np.asarray(band_rest, "<i8").tobytes())
    h.update(segment)
    return "xxh3-128:" + h.hexdigest()


def test_new_store_checksums_are_xxh3_of_the_segment(tmp_path, motorcycle):
    """The recorded checksum is XXH3-128 (§5 rule, recomputed here with xxhash) of the
    segment the encoder makes and of its band directory as the part records it."""
    from gtcompile.store._codec import encode_table

    store = str(tmp_path / "m.zarr")
    t = gtcompile.window_modes(motorcycle, window=(1, 9))
    with open_store(store, "a", params=t.params) as w:
        w.put("m", t, {})
    (part,) = part_columns(store)
    cols = part["samples"]
    assert part["format_version"] == "4.0"
    seg, _meta = encode_table(t)
    assert cols["nbytes"][0] == seg.size
    bh, bo, br = cols["bands"][0]
    unb = lambda s: np.frombuffer(base64.b64decode(s), "<i8")  # noqa: E731
    assert cols["checksum"][0] == _segment_oracle_checksum(seg.tobytes(), bh, unb(bo), unb(br))
    with open_store(store) as r:
        r.verify("m")


def test_blake2b_30_rule_matches_the_fixture():
    """The 3.0 checksum as docs/format.md §5 (3.0) defined it, recomputed with hashlib
    over a fixture segment that 0.3.0 wrote, equals what 0.3.0 recorded."""
    import zstandard

    store = os.path.join(FIXTURE, "sceneflow.zarr")
    part = part_columns(store)[0]
    cols = part["samples"]
    dec = zstandard.ZstdDecompressor()
    raw = dec.decompress(open(os.path.join(store, "parts", part["name"], "c", "0"), "rb").read())
    off, nb = cols["offset"][0], cols["nbytes"][0]
    bh, bo, br = cols["bands"][0]
    h = hashlib.blake2b(b"gtcompile-segment-v3", digest_size=16)
    h.update(np.asarray([bh], "<i8").tobytes())
    h.update(base64.b64decode(bo))
    h.update(base64.b64decode(br))
    h.update(raw[off:off + nb])
    assert h.hexdigest() == cols["checksum"][0]


@pytest.mark.parametrize("version,read,write", [
    ("3.0", True, True), ("3.1", True, False), ("2.0", False, False),
    ("4.0", True, True), ("4.3", True, False), ("5.0", False, False)])
def test_which_versions_are_read_and_written(version, read, write):
    from gtcompile.store._parts import check_version

    for for_writing, ok in ((False, read), (True, write)):
        if ok:
            check_version(version, "s", for_writing=for_writing)
        else:
            with pytest.raises(StoreFormatError):
                check_version(version, "s", for_writing=for_writing)


def test_unknown_hash_algorithm_never_matches(tmp_path):
    from gtcompile.sources import recorded_hash, same_content

    p = tmp_path / "f"
    p.write_bytes(b"abc")
    assert recorded_hash({"hash_algorithm": "md5", "hash": "x"}) is None
    assert same_content(str(p), {"hash_algorithm": "md5", "hash": "x"}) is None
    assert same_content(str(p), {"sha256": hashlib.sha256(b"abc").hexdigest()}) is True
    assert same_content(str(p), {"hash_algorithm": "xxh3-128",
                                 "hash": xxhash.xxh3_128_hexdigest(b"abd")}) is False
