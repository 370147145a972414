"""``gtcompile export``: dense arrays that zarr-python / numpy alone read.

The oracle is :func:`gtcompile.window_modes` run on the source maps, expanded into
dense arrays by a plain loop over its kept pixels (not the export's own code); the
export is read back in a subprocess that imports only zarr / numpy and asserts that
gtcompile never got imported there.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
from click.testing import CliRunner

import gtcompile
from gtcompile.build import build
from gtcompile.export import ExportError, ExportInterrupted, _ZarrOut, export
from gtcompile.store import open_store
from gtcompile.table import TableParams
from gtcompile_cli.main import main

from fake_trees import make_kitti2015, make_sceneflow

READER = textwrap.dedent('''
    import json, os, sys
    import numpy as np
    out, fmt, dump = sys.argv[1], sys.argv[2], sys.argv[3]
    arrays, info = {}, {}
    if fmt == "zarr":
        import zarr
        root = zarr.open_group(out, mode="r")
        meta = dict(root.attrs)["gtcompile_export"]
        for i, key in enumerate(meta["keys"]):
            g = root[key]
            info[key] = {"attrs": dict(g.attrs)["gtcompile_export_sample"]}
            for name in ("num_modes", "mu", "count"):
                a = g[name]
                info[key][name] = {"dims": list(a.metadata.dimension_names),
                                   "dtype": str(a.dtype)}
                arrays[f"{i}/{name}"] = a[...]
    else:
        with open(os.path.join(out, "export.json")) as f:
            meta = json.load(f)
        for i, key in enumerate(meta["keys"]):
            with np.load(os.path.join(out, *key.split("/")) + ".npz", allow_pickle=False) as z:
                info[key] = {"attrs": json.loads(str(z["meta"][()]))}
                for name in ("num_modes", "mu", "count"):
                    info[key][name] = {"dtype": str(z[name].dtype)}
                    arrays[f"{i}/{name}"] = z[name]
    assert "gtcompile" not in sys.modules, sorted(m for m in sys.modules if "gtcompile" in m)
    np.savez(dump, **arrays)
    with open(dump + ".json", "w") as f:
        json.dump({"meta": meta, "info": info}, f)
''')


def read_back(out, fmt, tmp_path):
    """The export as a plain zarr / numpy reader in a fresh interpreter sees it."""
    dump = str(tmp_path / f"dump-{fmt}-{len(os.listdir(tmp_path))}.npz")
    script = tmp_path / "reader.py"
    script.write_text(READER)
    r = subprocess.run([sys.executable, "-I", str(script), str(out), fmt, dump],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr
    with open(dump + ".json") as f:
        d = json.load(f)
    z = np.load(dump)
    arrays = {key: {n: z[f"{i}/{n}"] for n in ("num_modes", "mu", "count")}
              for i, key in enumerate(d["meta"]["keys"])}
    return d["meta"], d["info"], arrays


def fresh(d: np.ndarray, params: TableParams):
    return gtcompile.window_modes(d, window=params.window, eps=params.eps,
                                  min_pts=params.min_pts, max_disp=params.max_disp,
                                  semantics=params.semantics)


def expected(d: np.ndarray, params: TableParams, kmax: int) -> dict[str, np.ndarray]:
    """Dense arrays of ``window_modes(d)``, by a loop over the kept pixels."""
    t = fresh(d, params)
    H, W = d.shape
    nm = t.valid.astype(np.uint8)
    mu = np.full((kmax, H, W), np.nan, np.float32)
    count = np.zeros((kmax, H, W), np.uint16)
    mu[0][t.valid] = d[t.valid]
    for i, flat in enumerate(t.index.tolist()):
        y, x = divmod(flat, W)
        a, b = int(t.offsets[i]), int(t.offsets[i + 1])
        nm[y, x] = b - a
        for r in range(b - a):
            mu[r, y, x] = t.mu[a + r]
            count[r, y, x] = t.count[a + r]
    return {"num_modes": nm, "mu": mu, "count": count}


def assert_same(got: dict, want: dict, key: str) -> None:
    for name in ("num_modes", "count"):
        assert got[name].dtype == want[name].dtype, (key, name)
        np.testing.assert_array_equal(got[name], want[name], err_msg=f"{key} {name}")
    assert got["mu"].dtype == np.float32
    # bit for bit, NaN padding included
    np.testing.assert_array_equal(got["mu"].view(np.uint32), want["mu"].view(np.uint32),
                                  err_msg=f"{key} mu")


@pytest.fixture(scope="module")
def stores(tmp_path_factory, motorcycle):
    """Three stores: SceneFlow 1x9 (Zarr), KITTI 3x9 (HDF5, sparse), Motorcycle 1x9
    with no disparity bound (Zarr: real Middlebury ground truth with inf holes)."""
    base = tmp_path_factory.mktemp("export")
    sf = make_sceneflow(base / "sf", n=2, size=(24, 48), with_images=False)
    kt = make_kitti2015(base / "kitti", n=2, size=(24, 64), with_images=False)
    mb = base / "mb"
    (mb / "Motorcycle-imperfect").mkdir(parents=True)
    gtcompile.io.write_pfm(mb / "Motorcycle-imperfect" / "disp0.pfm", motorcycle)
    out = {}
    for name, root, store, kw in (
            ("sceneflow", sf.root, base / "sf.zarr", dict(dataset="sceneflow", window=(1, 9))),
            ("kitti", kt.root, base / "kt.h5", dict(dataset="kitti2015", window=(3, 9))),
            ("motorcycle", mb, base / "mb.zarr", dict(dataset="middlebury", window=(1, 9),
                                                      max_disp=None))):
        build(root, store, workers=1, **kw)
        arrays = (sf.arrays if name == "sceneflow" else kt.arrays if name == "kitti"
                  else {"Motorcycle-imperfect/disp0.pfm": motorcycle})
        out[name] = (root, store, arrays)
    return out


@pytest.mark.parametrize("name", ["sceneflow", "kitti", "motorcycle"])
@pytest.mark.parametrize("fmt", ["zarr", "npz"])
def test_export_read_back_without_gtcompile(stores, name, fmt, tmp_path):
    root, store, arrays = stores[name]
    out = tmp_path / "out"
    summary = export(store, out, sources=root, format=fmt)
    with open_store(store) as s:
        params, keys = s.params, s.keys()
    kmax = max(int(np.diff(fresh(arrays[k], params).offsets).max(initial=1)) for k in keys)
    assert summary.exported == len(keys) and summary.kmax == kmax
    meta, info, got = read_back(out, fmt, tmp_path)
    assert meta["complete"] is True and meta["keys"] == keys and meta["kmax"] == kmax
    assert meta["params"] == params.to_dict() and meta["layout"] == fmt
    assert meta["store"] == str(store) and meta["sources"] == str(root)
    assert not (out / ".gtcompile-tmp").exists()
    for k in keys:
        want = expected(arrays[k], params, kmax)
        assert_same(got[k], want, k)
        assert info[k]["mu"]["dtype"] == "float32" and info[k]["count"]["dtype"] == "uint16"
        assert info[k]["num_modes"]["dtype"] == "uint8"
        if fmt == "zarr":
            assert info[k]["mu"]["dims"] == ["mode", "y", "x"]
            assert info[k]["count"]["dims"] == ["mode", "y", "x"]
            assert info[k]["num_modes"]["dims"] == ["y", "x"]
        assert info[k]["attrs"]["complete"] is True and info[k]["attrs"]["key"] == k
    if name == "kitti":  # sparse ground truth: holes are NaN / 0 on every mode
        k = keys[0]
        hole = got[k]["num_modes"] == 0
        assert hole.any() and np.isnan(got[k]["mu"][:, hole]).all()
        assert (got[k]["count"][:, hole] == 0).all()
    if name == "motorcycle":
        k = keys[0]
        assert (got[k]["num_modes"] >= 2).any()
        assert np.isinf(arrays[k]).any() and (got[k]["num_modes"][np.isinf(arrays[k])] == 0).all()


def test_export_resumes_after_interrupt_and_half_written_sample(stores, tmp_path, monkeypatch):
    root, store, arrays = stores["sceneflow"]
    out = tmp_path / "out"
    with open_store(store) as s:
        keys, params = s.keys(), s.params
    assert len(keys) >= 6
    seen = []

    def stop_after_two(ev):
        seen.append(ev.done)
        if ev.done == 2:
            raise KeyboardInterrupt

    with pytest.raises(ExportInterrupted) as ei:
        export(store, out, sources=root, progress=stop_after_two)
    assert ei.value.saved == 2 and ei.value.total == len(keys)
    assert isinstance(ei.value, KeyboardInterrupt)

    # the next sample dies half-way: one array moved into place, no completion mark
    real = _ZarrOut.write_sample
    calls = []

    def half(self, key, arrays_, meta):
        calls.append(key)
        import zarr
        d = os.path.join(self.out, *key.split("/"))
        os.makedirs(d, exist_ok=True)
        zarr.create_array(store=zarr.storage.LocalStore(os.path.join(d, "mu")),
                          shape=(1, 2, 2), dtype="float32", zarr_format=3)[...] = 7.0
        with open(os.path.join(d, "zarr.json"), "w") as f:
            f.write('{"zarr_format": 3, "node_type": "gro')  # torn metadata
        raise KeyboardInterrupt

    monkeypatch.setattr(_ZarrOut, "write_sample", half)
    with pytest.raises(ExportInterrupted) as ei:
        export(store, out, sources=root)
    assert ei.value.saved == 2 and calls == [keys[2]]
    monkeypatch.setattr(_ZarrOut, "write_sample", real)

    s = export(store, out, sources=root)
    assert (s.skipped, s.exported) == (2, len(keys) - 2)
    _, _, got = read_back(out, "zarr", tmp_path)
    kmax = s.kmax
    for k in keys:
        assert_same(got[k], expected(arrays[k], params, kmax), k)
    s = export(store, out, sources=root)  # complete: nothing to do
    assert (s.skipped, s.exported) == (len(keys), 0)


def test_export_npz_resume_and_changed_source(tmp_path):
    sf = make_sceneflow(tmp_path / "sf", n=1, size=(16, 40), with_images=False,
                        views=("left",))
    store = tmp_path / "s.h5"
    build(sf.root, store, dataset="sceneflow", workers=1)
    out = tmp_path / "out"
    keys = sorted(sf.arrays)
    assert export(store, out, sources=sf.root, format="npz").exported == len(keys)
    # a torn file (killed while... or damaged) is redone, the others skipped
    victim = out.joinpath(*keys[1].split("/")).with_name(keys[1].split("/")[-1] + ".npz")
    victim.write_bytes(victim.read_bytes()[:100])
    s = export(store, out, sources=sf.root, format="npz")
    assert (s.skipped, s.exported) == (len(keys) - 1, 1)

    # the source changes but the store was not rebuilt: refused, naming the file
    from fake_trees import fake_disparity
    new = fake_disparity((16, 40), seed=99)
    gtcompile.io.write_pfm(sf.path(keys[0]), new)
    with pytest.raises(ExportError, match="changed since"):
        export(store, tmp_path / "fresh", sources=sf.root, format="npz")
    # rebuilt: only that sample is exported again
    build(sf.root, store, dataset="sceneflow", workers=1)
    s = export(store, out, sources=sf.root, format="npz")
    assert s.exported == 1 and s.skipped == len(keys) - 1
    with open_store(store) as st:
        params = st.params
    _, _, got = read_back(out, "npz", tmp_path)
    assert_same(got[keys[0]], expected(new, params, s.kmax), keys[0])


def _table(shape=(4, 6)):
    d = np.full(shape, 5.0, np.float32)
    return gtcompile.window_modes(d, window=(1, 3), eps=3.0), d


@pytest.mark.parametrize("keys,why", [
    ([".hidden/a.pfm"], "hidden"),
    (["a/zarr.json"], "reserves"),
    (["a/__x.pfm"], "reserves"),
    (["a.pfm", "a.pfm/mu"], "both"),
    (["x/num_modes/b.pfm", "x"], "both"),
])
def test_export_refuses_keys_that_would_collide_or_escape(tmp_path, keys, why):
    store, src = tmp_path / "s.zarr", tmp_path / "src"
    t, d = _table()
    with open_store(store, "w", params=t.params) as w:
        for k in keys:
            w.put(k, t, {"sha256": None})
    out = tmp_path / "out"
    src.mkdir()
    with pytest.raises(ExportError, match=why):
        export(store, out, sources=src, format="zarr")
    assert not out.exists() or not any(p.is_file() for p in out.rglob("*") if
                                       ".gtcompile-tmp" not in p.parts)


def test_export_never_writes_through_links_or_reads_outside_sources(tmp_path):
    src = tmp_path / "src"
    (src / "a").mkdir(parents=True)
    t, d = _table()
    gtcompile.io.write_pfm(src / "a" / "x.pfm", d)
    outside = tmp_path / "outside"
    outside.mkdir()
    gtcompile.io.write_pfm(outside / "y.pfm", d)
    os.symlink(outside / "y.pfm", src / "a" / "y.pfm")
    store = tmp_path / "s.zarr"
    with open_store(store, "w", params=t.params) as w:
        w.put("a/x.pfm", t, {"sha256": None})
    out = tmp_path / "out"
    export(store, out, sources=src)
    # someone replaces a folder of the export by a link out of it
    import shutil
    shutil.rmtree(out / "a")
    os.symlink(outside, out / "a")
    with pytest.raises(ExportError, match="symbolic link"):
        export(store, out, sources=src)
    assert sorted(p.name for p in outside.iterdir()) == ["y.pfm"]
    # a source that is a link out of the root
    store2 = tmp_path / "s2.zarr"
    with open_store(store2, "w", params=t.params) as w:
        w.put("a/y.pfm", t, {"sha256": None})
    with pytest.raises(ExportError, match="outside the dataset root"):
        export(store2, tmp_path / "out2", sources=src)


def test_export_refuses_foreign_or_overlapping_out(stores, tmp_path):
    root, store, _ = stores["sceneflow"]
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ExportError, match="not a gtcompile export"):
        export(store, foreign, sources=root)
    with pytest.raises(ExportError, match="not a gtcompile export"):
        export(store, foreign, sources=root, overwrite=True)  # never deletes it
    assert (foreign / "notes.txt").read_text() == "mine"
    with pytest.raises(ExportError, match="must not be"):
        export(store, store / "inside", sources=root)
    with pytest.raises(ExportError, match="must not be"):
        export(store, root / "inside", sources=root)
    out = tmp_path / "o"
    export(store, out, sources=root, format="npz")
    with pytest.raises(ExportError, match="holds a npz export"):
        export(store, out, sources=root, format="zarr")


def test_cli_export_json_and_progress(stores, tmp_path):
    root, store, _ = stores["kitti"]
    out = tmp_path / "out"
    r = CliRunner().invoke(main, ["export", str(store), str(out), "--sources", str(root),
                                  "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["exported"] == d["samples"] > 0 and d["format"] == "zarr"
    assert "[export]" in r.stderr
    r = CliRunner().invoke(main, ["export", str(store), str(out), "--sources", str(root),
                                  "--format", "npz", "--json"])
    assert r.exit_code == 1
    d = json.loads(r.stdout)
    assert d["kind"] == "export" and "holds a zarr export" in d["error"]


def test_xarray_names_the_axes(stores, tmp_path):
    """Where xarray is installed (not a dependency), open_zarr names the axes."""
    xr = pytest.importorskip("xarray")
    root, store, arrays = stores["sceneflow"]
    out = tmp_path / "out"
    s = export(store, out, sources=root)
    with open_store(store) as st:
        key, params = st.keys()[-1], st.params
    ds = xr.open_zarr(out, group=key, consolidated=False)
    assert ds["mu"].dims == ("mode", "y", "x") and ds["count"].dims == ("mode", "y", "x")
    assert ds["num_modes"].dims == ("y", "x") and ds.sizes["mode"] == s.kmax
    want = expected(arrays[key], params, s.kmax)
    assert ds["count"].dtype == np.uint16 and ds["num_modes"].dtype == np.uint8
    for name in ("num_modes", "count"):
        np.testing.assert_array_equal(ds[name].values, want[name])
    np.testing.assert_array_equal(ds["mu"].values.view(np.uint32), want["mu"].view(np.uint32))


def test_mode_axis_change_is_refused_and_unchanged_store_is_not_rescanned(tmp_path,
                                                                          monkeypatch):
    src = tmp_path / "src"
    src.mkdir()
    d = np.full((3, 9), 5.0, np.float32)
    gtcompile.io.write_pfm(src / "a.pfm", d)
    t = gtcompile.window_modes(d, window=(1, 9), eps=3.0)
    store, out = tmp_path / "s.zarr", tmp_path / "out"
    with open_store(store, "w", params=t.params) as w:
        w.put("a.pfm", t, {"sha256": None})
    assert export(store, out, sources=src).kmax == 1

    from gtcompile.store._store import Store

    def no_scan(self, key):
        raise AssertionError("rescanned an unchanged store")

    with monkeypatch.context() as m:
        m.setattr(Store, "num_modes", no_scan)
        assert export(store, out, sources=src).skipped == 1

    # a new sample with three modes: the mode axis of the export would change
    d2 = np.array([[1, 1, 1, 9, 9, 9, 20, 20, 20]] * 2, np.float32)
    gtcompile.io.write_pfm(src / "b.pfm", d2)
    t2 = gtcompile.window_modes(d2, window=(1, 9), eps=3.0)
    assert t2.kmax == 3
    with open_store(store, "a", params=t.params) as w:
        w.put("b.pfm", t2, {"sha256": None})
    with pytest.raises(ExportError, match="mode axis of 1"):
        export(store, out, sources=src)
    s = export(store, out, sources=src, overwrite=True)
    assert (s.kmax, s.exported, s.skipped) == (3, 2, 0)


@pytest.mark.parametrize("fmt", ["zarr", "npz"])
def test_an_export_rerun_removes_what_the_store_no_longer_holds(tmp_path, fmt):
    # build, export, delete a source, build --prune, export again: the pruned sample
    # stayed in OUT (only the root's key list changed), so readers of OUT still saw it
    import zarr

    sf = make_sceneflow(tmp_path / "sf", n=2, size=(16, 40), with_images=False,
                        views=("left",))
    store = tmp_path / "s.zarr"
    build(sf.root, store, dataset="sceneflow", workers=1)
    out = tmp_path / "out"
    keys = sorted(sf.arrays)
    export(store, out, sources=sf.root, format=fmt)
    gone = keys[-1]
    os.unlink(sf.path(gone))
    build(sf.root, store, dataset="sceneflow", workers=1, prune=True)
    s = export(store, out, sources=sf.root, format=fmt)
    assert (s.removed, s.skipped, s.exported) == (1, len(keys) - 1, 0)
    assert "1 no longer in the store removed" in s.as_text()
    if fmt == "zarr":
        root = zarr.open_group(str(out), mode="r")
        assert gone not in root and all(k in root for k in keys[:-1])
        assert not out.joinpath(*gone.split("/")).exists()
        assert not out.joinpath(*gone.split("/")[:-1]).exists() or any(
            k.startswith(gone.rsplit("/", 1)[0] + "/") for k in keys[:-1])
    else:
        assert not out.joinpath(*gone.split("/")).with_suffix(".pfm.npz").exists()
        assert len(list(out.rglob("*.npz"))) == len(keys) - 1
    assert export(store, out, sources=sf.root, format=fmt).removed == 0


def test_export_removes_only_store_keys_that_a_tampered_out_lists(tmp_path):
    # OUT's root metadata may come from someone else: a listed name that is not a key
    # (an absolute path, '..') is never a path to delete
    sf = make_sceneflow(tmp_path / "sf", n=1, size=(16, 40), with_images=False,
                        views=("left",))
    store = tmp_path / "s.zarr"
    build(sf.root, store, dataset="sceneflow", workers=1)
    out = tmp_path / "out"
    export(store, out, sources=sf.root, format="npz")
    victim = tmp_path / "victim.npz"
    victim.write_bytes(b"keep me")
    meta_path = out / "export.json"
    meta = json.loads(meta_path.read_text())
    meta["keys"] += [str(tmp_path / "victim"), "../victim", "../victim.npz"]
    meta_path.write_text(json.dumps(meta))
    assert export(store, out, sources=sf.root, format="npz").removed == 0
    assert victim.read_bytes() == b"keep me"
