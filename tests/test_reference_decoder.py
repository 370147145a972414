"""docs/reference_decoder.py (a decoder written from docs/format.md alone) against the
fast kernels (``Store.read``) on every kind of store the tests make: both backends,
1x9 / 3x9 / 3x5 windows, dense SceneFlow-like, sparse KITTI-like and the real
Middlebury Motorcycle maps, hand-made tables that need every field width (4-bit,
1-, 2- and 4-byte fields, W > 65536), an HDF5 store read from its sidecar while a
writer holds it, a compacted Zarr store, and crops. The reference decoder runs in
a subprocess that never imports gtcompile."""
from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

import gtcompile
from gtcompile import ModeTable, TableParams
from gtcompile.build import build
from gtcompile.store import open_store

from fake_trees import make_kitti2015, make_sceneflow

DOCS = Path(__file__).resolve().parent.parent / "docs"
sys.path.insert(0, str(DOCS))
import reference_decoder as ref  # noqa: E402

FIELDS = ("valid", "index", "offsets", "count")


def same(t: dict, f: ModeTable, where: str) -> None:
    assert tuple(t["valid"].shape) == f.shape, where
    for name in FIELDS:
        a, b = t[name], getattr(f, name)
        assert a.dtype == b.dtype, (where, name, a.dtype, b.dtype)
        np.testing.assert_array_equal(a, b, err_msg=f"{where}: {name}")
    np.testing.assert_array_equal(t["mu"].view(np.uint32), f.mu.view(np.uint32),
                                  err_msg=f"{where}: mu bits")


def rand_table(rng, H, W, *, kept, kmax, cmax, valid, params):
    vmask = rng.random((H, W)) < valid
    vidx = np.flatnonzero(vmask)
    P = int(rng.binomial(vidx.shape[0], kept)) if vidx.shape[0] else 0
    index = np.sort(rng.choice(vidx, P, replace=False)) if P else np.zeros(0, np.int64)
    k = rng.integers(1, kmax + 1, P)
    offsets = np.zeros(P + 1, np.int64)
    np.cumsum(k, out=offsets[1:])
    M = int(offsets[-1])
    mu = rng.uniform(-5, 300, M).astype(np.float32)
    mu[rng.integers(0, max(M, 1), min(M, 4))] = np.array([np.nan, -0.0, np.inf, 1e-38],
                                                         np.float32)[:min(M, 4)]
    count = rng.integers(1, cmax + 1, M).astype(np.uint16)
    return ModeTable(vmask, index, offsets, mu, count, params)


@pytest.fixture(scope="module")
def stores(tmp_path_factory, motorcycle):
    """{name: (store path, {key: disparity or None})}."""
    base = tmp_path_factory.mktemp("ref")
    out = {}
    sf = make_sceneflow(base / "sf", n=2, size=(37, 50), with_images=False)
    kt = make_kitti2015(base / "kt", n=2, size=(40, 70), with_images=False)
    mb = base / "mb"
    (mb / "Motorcycle-imperfect").mkdir(parents=True)
    gtcompile.io.write_pfm(mb / "Motorcycle-imperfect" / "disp0.pfm", motorcycle)
    mdisp = {"Motorcycle-imperfect/disp0.pfm": motorcycle}
    for name, root, arrays, kw in (
            ("sf-1x9", sf.root, sf.arrays, dict(dataset="sceneflow", window=(1, 9))),
            ("sf-3x5-ref", sf.root, sf.arrays, dict(dataset="sceneflow", window=(3, 5),
                                                    semantics="reference")),
            ("kitti-3x9", kt.root, kt.arrays, dict(dataset="kitti2015", window=(3, 9))),
            ("moto-1x9", mb, mdisp, dict(dataset="middlebury", window=(1, 9), max_disp=None)),
            ("moto-3x9", mb, mdisp, dict(dataset="middlebury", window=(3, 9))),
    ):
        for fmt, suf in (("zarr", ".zarr"), ("hdf5", ".h5")):
            path = base / f"{name}{suf}"
            build(root, path, workers=1, **kw)
            out[f"{name}-{fmt}"] = (path, arrays)
    # hand-made tables: every field width, a 4-byte column field, an empty table
    rng = np.random.default_rng(7)
    params = TableParams(window=(1, 9))
    hand = {
        "narrow.pfm": rand_table(rng, 33, 40, kept=0.3, kmax=4, cmax=9, valid=0.8, params=params),
        "wide-k.pfm": rand_table(rng, 20, 31, kept=0.5, kmax=40, cmax=300, valid=1.0,
                                 params=params),
        "big-count.pfm": rand_table(rng, 17, 9, kept=0.9, kmax=3, cmax=70000 % 65536, valid=0.5,
                                    params=params),
        "wide/W70000.pfm": rand_table(rng, 2, 70000, kept=0.01, kmax=3, cmax=9, valid=0.9,
                                      params=params),
        "k300.pfm": rand_table(rng, 6, 7, kept=0.3, kmax=300, cmax=9, valid=1.0, params=params),
        "empty.pfm": ModeTable.empty(np.zeros((5, 7), bool), params),
        "plain.pfm": ModeTable.empty(np.ones((18, 7), bool), params),
    }
    for fmt, suf in (("zarr", ".zarr"), ("hdf5", ".h5")):
        path = base / f"hand{suf}"
        with open_store(path, "w", params=params) as w:
            for k, t in hand.items():
                w.put(k, t, {})
        out[f"hand-{fmt}"] = (path, {k: None for k in hand})
    # a Zarr store of many small commits, compacted at close
    path = base / "compacted.zarr"
    with open_store(path, "w", params=params, part_samples=2) as w:
        for i in range(7):
            w.put(f"c/{i}.pfm", rand_table(rng, 16 + i, 24, kept=0.2, kmax=5, cmax=9,
                                           valid=0.9, params=params), {})
            w.flush()
    out["compacted-zarr"] = (path, {f"c/{i}.pfm": None for i in range(7)})
    return out


def test_reference_decoder_never_imports_gtcompile():
    tree = ast.parse((DOCS / "reference_decoder.py").read_text())
    mods = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not any(m and m.split(".")[0] in ("gtcompile", "gtcompile_cli") for m in mods)


def test_matches_fast_kernels_on_every_store(stores):
    for name, (path, arrays) in stores.items():
        with ref.open_store(path) as r, open_store(path) as s:
            assert r.keys() == s.keys(), name
            assert r.params == s.params.to_dict(), name
            for key in s.keys():
                t = r.read(key)
                same(t, s.read(key), f"{name} {key}")
                d = arrays[key]
                if d is not None:  # mode 1 from the ground truth, as Store.read(disparity=)
                    same(r.read(key, disparity=d), s.read(key, disparity=d), f"{name} {key} +d")


def test_kernels_crops_equal_reference_tables_cropped(stores):
    rng = np.random.default_rng(3)
    for name in ("sf-1x9-zarr", "kitti-3x9-hdf5", "moto-3x9-zarr", "hand-hdf5"):
        path, _ = stores[name]
        with ref.open_store(path) as r, open_store(path) as s:
            for key in s.keys():
                t = r.read(key)
                full = ModeTable(t["valid"], t["index"], t["offsets"], t["mu"], t["count"],
                                 s.params)
                H, W = full.shape
                for _ in range(4):
                    y0, x0 = int(rng.integers(0, H + 1)), int(rng.integers(0, W + 1))
                    c = (y0, int(rng.integers(y0, H + 2)), x0, int(rng.integers(x0, W + 2)))
                    same_crop = full.crop(*c)
                    got = s.read(key, crop=c)
                    same({f: getattr(same_crop, f) for f in FIELDS + ("mu",)}, got,
                         f"{name} {key} crop {c}")


def test_hand_made_stores_use_every_width(stores):
    with ref.open_store(stores["hand-zarr"][0]) as r:
        widths = {k: tuple(r.sample_columns(k)["widths"]) for k in r.keys()}
    assert widths["wide/W70000.pfm"][0] == 4 and widths["narrow.pfm"][0] == 2
    assert {w[1] for w in widths.values()} >= {0, 1, 2}
    assert {w[2] for w in widths.values()} >= {0, 2}


def test_hdf5_sidecar_state_while_a_writer_holds_the_store(tmp_path):
    rng = np.random.default_rng(11)
    params = TableParams(window=(1, 9))
    path = tmp_path / "s.h5"
    with open_store(path, "w", params=params) as w:
        w.put("a.pfm", rand_table(rng, 20, 30, kept=0.3, kmax=4, cmax=9, valid=0.9,
                                  params=params), {})
    w = open_store(path, "a", params=params)
    try:
        w.put("b.pfm", rand_table(rng, 21, 30, kept=0.3, kmax=4, cmax=9, valid=0.9,
                                  params=params), {})
        w.flush()
        assert os.path.exists(str(path) + ".parts/manifest.json")
        with ref.open_store(path) as r, open_store(path) as s:
            assert r.keys() == s.keys() == ["a.pfm", "b.pfm"]
            for key in s.keys():
                same(r.read(key), s.read(key), key)
    finally:
        w.close()


def test_checksum_mismatch_is_detected(stores, tmp_path):
    import shutil

    src, _ = stores["hand-zarr"]
    path = tmp_path / "copy.zarr"
    shutil.copytree(src, path)
    with ref.open_store(path) as r:
        key = "narrow.pfm"
        name, slot = r.locate(key)
        meta_path = path / "parts" / name / "zarr.json"
    doc = json.loads(meta_path.read_text())
    doc["attributes"]["gtcompile_part"]["samples"]["checksum"][slot] = "0" * 32
    meta_path.write_text(json.dumps(doc))
    with ref.open_store(path) as r:
        with pytest.raises(ref.FormatError, match="checksum"):
            r.read(key)
        r.read(key, verify=False)  # the data themselves are intact


def test_command_line_in_a_fresh_interpreter(stores, tmp_path):
    path, _ = stores["moto-1x9-hdf5"]
    script = textwrap.dedent(f'''
        import sys
        sys.path.insert(0, {str(DOCS)!r})
        sys.argv = ["reference_decoder.py", {str(path)!r}, "Motorcycle-imperfect/disp0.pfm"]
        import runpy
        runpy.run_path({str(DOCS / "reference_decoder.py")!r}, run_name="__main__")
        assert "gtcompile" not in sys.modules
    ''')
    r = subprocess.run([sys.executable, "-I", "-c", script], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    with open_store(path) as s:
        t = s.read("Motorcycle-imperfect/disp0.pfm")
    assert f"{t.num_kept} kept pixels" in r.stdout and f"largest K {t.kmax}" in r.stdout
