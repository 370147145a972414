"""The ``gtcompile`` CLI through click's CliRunner: exit codes, one-line errors, JSON
outputs checked against the store's own tables, and docs/cli.md against --help."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner
from PIL import Image

import gtcompile
from gtcompile.io import write_pfm
from gtcompile.report import COLOURS, mixture, recluster_keys
from gtcompile.store import open_store
from gtcompile.table import TableParams, mode_weights
from gtcompile_cli import docgen
from gtcompile_cli.main import main

from fake_trees import fake_disparity, make_kitti2015, make_sceneflow, write_list

FORMATS = ["zarr", "hdf5"]
SUFFIX = {"zarr": ".zarr", "hdf5": ".h5"}


def run(*args, ok=True):
    r = CliRunner().invoke(main, [str(a) for a in args])
    if ok:
        assert r.exit_code == 0, r.output
    return r


def tables(path):
    s = open_store(path, mode="r")
    try:
        return {k: s[k] for k in s.keys()}
    finally:
        getattr(s, "close", lambda: None)()


@pytest.fixture
def sf(tmp_path):
    return make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)


@pytest.fixture(params=FORMATS)
def built(request, sf, tmp_path):
    store = tmp_path / f"s{SUFFIX[request.param]}"
    run("build", sf.root, "-o", store, "--dataset", "sceneflow", "--workers", 1, "--quiet")
    return sf, store


# ----------------------------------------------------------------------- build
def test_build_json_then_noop(sf, tmp_path):
    store = tmp_path / "s.zarr"
    r = run("build", sf.root, "-o", store, "--workers", 1, "--json")  # layout detected
    d = json.loads(r.stdout)
    assert d["samples"]["built"] == 8 and d["dataset"] == "sceneflow"
    assert d["format"] == "zarr" and d["bytes_on_disk"] > 0
    assert sum(d["k_hist"].values()) == d["valid_pixels"]
    t = tables(store)
    nm = np.concatenate([x.num_modes().ravel() for x in t.values()])
    assert d["k_hist"]["2"] == int((nm == 2).sum())
    assert d["multimodal_share"] == pytest.approx((nm >= 2).sum() / (nm > 0).sum())
    assert "[build]" in r.stderr  # progress goes to stderr, not into the JSON
    r = run("build", sf.root, "-o", store, "--json")
    d = json.loads(r.stdout)
    assert d["samples"]["built"] == 0 and d["samples"]["up_to_date"] == 8
    r = run("build", sf.root, "-o", store)
    assert "up to date" in r.stdout


def test_build_dry_run_and_split(sf, tmp_path):
    store = tmp_path / "s.h5"
    r = run("build", sf.root, "-o", store, "--dry-run", "--json", "--split", "test")
    d = json.loads(r.stdout)
    assert d["dry_run"] and d["plan"]["new"] == sf.keys(view="left", split="test")
    assert not store.exists()
    run("build", sf.root, "-o", store, "--split", "test", "--workers", 1, "--quiet")
    assert sorted(tables(store)) == sf.keys(view="left", split="test")


def test_build_list_and_glob_layouts(sf, tmp_path):
    keys = sf.keys(view="left")[:3]
    lst = write_list(sf, tmp_path / "train.txt", keys=keys)  # "left right disparity"
    d = json.loads(run("build", sf.root, "-o", tmp_path / "l.zarr", "--dataset", "list",
                       "--list", lst, "--column", -1, "--workers", 1, "--json").stdout)
    assert d["samples"]["built"] == 3 and sorted(tables(tmp_path / "l.zarr")) == keys
    d = json.loads(run("build", sf.root, "-o", tmp_path / "g.h5", "--dataset", "glob",
                       "--pattern", "Monkaa/**/*.pfm", "--views", "left", "--workers", 1,
                       "--json").stdout)
    assert sorted(tables(tmp_path / "g.h5")) == sf.keys()[-4:] == [
        k for k in sf.keys() if k.startswith("Monkaa/")]
    r = run("build", sf.root, "-o", tmp_path / "x.zarr", "--dataset", "glob", ok=False)
    assert r.exit_code == 1 and "pattern" in r.output


@pytest.mark.parametrize("args,needle", [
    (["--window", "2x9"], "odd"),
    (["--window", "19"], "should be of format MxN, e.g. 1x9"),
    (["--window", "99999x99999"], "at most 65535 pixels in all"),  # no 37 GiB allocation
    (["--views", "up"], "left, right or left,right"),
    (["--max-disp", "-3"], "positive number or 'none'"),
    (["--workers", "0"], "--workers"),
    (["--dataset", "nyu"], "--dataset"),
])
def test_bad_usage_exits_2(sf, tmp_path, args, needle):
    r = run("build", sf.root, "-o", tmp_path / "s.zarr", *args, ok=False)
    assert r.exit_code == 2, r.output
    assert needle in r.output


def test_errors_are_one_line_without_traceback(sf, tmp_path):
    bad = sf.path(sf.keys(view="left")[3])
    bad.write_bytes(bad.read_bytes()[:40])
    r = run("build", sf.root, "-o", tmp_path / "s.zarr", "--workers", 1, "-q", ok=False)
    assert r.exit_code == 1
    assert "Traceback" not in r.output
    err = [line for line in r.output.splitlines() if line.startswith("Error:")]
    assert len(err) == 1 and str(bad) in err[0]
    assert len(tables(tmp_path / "s.zarr")) == 3  # the samples before it are kept

    r = run("build", sf.root, "-o", tmp_path / "k.zarr", "--workers", 1, "--keep-going",
            "--json", ok=False)
    assert r.exit_code == 1
    d = json.loads(r.stdout)
    assert d["samples"]["failed"] == 1 and d["samples"]["built"] == 7
    assert d["failures"][0]["key"] == sf.keys(view="left")[3]
    assert "1 sample(s) failed" in r.stderr and str(bad) in r.stderr

    r = run("build", tmp_path / "nowhere", "-o", tmp_path / "n.zarr", "--dataset",
            "sceneflow", ok=False)
    assert r.exit_code == 1 and "does not exist" in r.output and "Traceback" not in r.output
    r = run("build", sf.root, "-o", tmp_path / "s.zarr", "--eps", 2, ok=False)
    assert r.exit_code == 1 and "--overwrite" in r.output
    assert len([line for line in r.output.splitlines() if line.startswith("Error:")]) == 1


def test_warnings_go_to_stderr(tmp_path):
    k = make_kitti2015(tmp_path / "k", n=1, views=("left",))
    r = run("build", k.root, "-o", tmp_path / "k.zarr", "--workers", 1)
    assert "Warning:" in r.stderr and "3x9" in r.stderr
    assert "Warning" not in r.stdout


def test_locked_store_refused(sf, tmp_path):
    store = tmp_path / "s.zarr"
    code = textwrap.dedent("""
        import sys, time
        from gtcompile.store import open_store
        from gtcompile.table import TableParams
        w = open_store(sys.argv[1], mode="a", params=TableParams(), format="zarr")
        print("locked", flush=True)
        time.sleep(120)
    """)
    p = subprocess.Popen([sys.executable, "-c", code, str(store)], stdout=subprocess.PIPE,
                         text=True)
    try:
        assert p.stdout.readline().strip() == "locked"
        r = run("build", sf.root, "-o", store, "--workers", 1, ok=False)
        assert r.exit_code == 1 and "Traceback" not in r.output
        assert "another live" in r.output or "locked" in r.output.lower()
    finally:
        p.kill()
        p.wait()
    run("build", sf.root, "-o", store, "--workers", 1, "-q")


# ---------------------------------------------------------------- inspection
def test_info(built):
    sf, store = built
    d = json.loads(run("info", store, "--json").stdout)
    assert d["samples"] == 8 and d["params"] == TableParams().to_dict()
    assert d["failures"] == [] and d["bytes_on_disk"] > 0
    assert d["provenance"]["datasets"] == {"sceneflow": 8}
    assert d["provenance"]["subsets"] == {"Driving": 2, "FlyingThings3D": 4, "Monkaa": 2}
    assert d["source_bytes"] == sum(os.path.getsize(sf.path(k)) for k in sf.keys("left"))
    text = run("info", store).stdout
    assert "window 1x9" in text and "samples    : 8" in text


def test_verify_ok_then_catches_problems(built):
    sf, store = built
    d = json.loads(run("verify", store, "--sources", sf.root, "--json").stdout)
    assert d["ok"] and d["checked"] == 8 and d["sources_checked"] == 8
    assert d["reclustered"] == recluster_keys(sf.keys("left"), 3) and len(d["reclustered"]) == 3
    assert "OK" in run("verify", store).stdout

    keys = sf.keys("left")
    # same size and mtime, other content: only re-clustering can notice
    victim = keys[0]
    st = os.stat(sf.path(victim))
    gtcompile.io.write_pfm(sf.path(victim), fake_disparity((24, 48), seed=1234))
    os.utime(sf.path(victim), ns=(st.st_atime_ns, st.st_mtime_ns))
    # touched but unchanged: fine
    st = os.stat(sf.path(keys[1]))
    os.utime(sf.path(keys[1]), ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    # changed content and mtime; a removed source
    gtcompile.io.write_pfm(sf.path(keys[2]), fake_disparity((24, 48), seed=4321))
    os.remove(sf.path(keys[5]))
    r = run("verify", store, "--sources", sf.root, "--recluster", 8, "--json", ok=False)
    assert r.exit_code == 1
    d = json.loads(r.stdout)
    probs = "\n".join(d["problems"])
    assert d["sources_touched"] == 1
    assert f"{victim}: re-clustered table differs" in probs
    assert f"{keys[2]}: source" in probs and "changed" in probs
    assert f"{keys[5]}: source" in probs and "missing" in probs
    assert keys[1] not in probs
    r = run("verify", store, "--sources", sf.root, ok=False)
    assert r.exit_code == 1 and "problem(s)" in r.output


def test_verify_catches_corrupt_data(built):
    sf, store = built
    files = [store] if store.is_file() else [
        p for p in store.rglob("*") if p.is_file() and p.suffix != ".json"]  # data, not metadata
    victim = max(files, key=lambda p: p.stat().st_size)
    data = bytearray(victim.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(b ^ 0xFF for b in data[mid:mid + 64])
    victim.write_bytes(bytes(data))
    r = run("verify", store, ok=False)
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output
    assert "corrupt" in r.output.lower()
    assert "0/8 samples intact" in r.output or "Error:" in r.output


def test_verify_reports_failures_and_unbuilt_sources(sf, tmp_path):
    store = tmp_path / "s.zarr"
    keys = sf.keys("left")
    run("build", sf.root, "-o", store, "--split", "train", "-q", "--workers", 1)
    r = run("verify", store, "--sources", sf.root, ok=False)
    assert r.exit_code == 0  # built with --split train: the test samples are not expected
    bad = sf.path(keys[0])
    bad.write_bytes(b"Pf\n")
    run("build", sf.root, "-o", store, "-q", "--workers", 1, "--keep-going", ok=False)
    d = json.loads(run("verify", store, "--json", ok=False).stdout)
    assert not d["ok"] and any(keys[0] in p and "failed at build" in p for p in d["problems"])
    # with --sources, the failed one is that failure, not also a source "not in the
    # store (incomplete build? rerun gtcompile build)": a rerun would not help
    d = json.loads(run("verify", store, "--sources", sf.root, "--json", ok=False).stdout)
    assert [p for p in d["problems"] if keys[0] in p] == [
        p for p in d["problems"] if "failed at build" in p]
    assert not any("not in the store" in p for p in d["problems"]), d["problems"]


def test_stats_against_tables(built):
    sf, store = built
    d = json.loads(run("stats", store, "--json").stdout)
    t = tables(store)

    def shares(keys):
        nm = np.concatenate([t[k].num_modes().ravel() for k in keys])
        v = (nm > 0).sum()
        return [(nm == 1).sum() / v, (nm == 2).sum() / v, (nm >= 3).sum() / v], int(v)

    rows = {(r["group"], r["name"]): r for r in d["rows"]}
    groups = {("all", "all"): list(t),
              ("subset", "FlyingThings3D"): [k for k in t if k.startswith("FlyingThings3D")],
              ("split", "test"): [k for k in t if "/TEST/" in k],
              ("split", "train"): [k for k in t if "/TEST/" not in k],
              ("view", "left"): list(t)}
    for g, keys in groups.items():
        (k1, k2, k3), v = shares(keys)
        r = rows[g]
        assert r["maps"] == len(keys) and r["valid"] == v
        assert (r["k1"], r["k2"], r["k3plus"]) == pytest.approx((k1, k2, k3))
    assert rows[("all", "all")]["k2"] > 0
    text = run("stats", store).stdout
    assert "subset=FlyingThings3D" in text and "split=test" in text and "K>=3" in text


def test_show_picture_and_mixture(built, tmp_path):
    sf, store = built
    t = tables(store)
    key = sorted(t)[0]
    tb = t[key].with_disparity(sf.arrays[key])  # mode 1 from the source, as show does
    kept = tb.index[np.argmax(tb.k)]  # a multi-modal pixel
    y, x = divmod(int(kept), tb.shape[1])
    out = tmp_path / "m.png"
    d = json.loads(run("show", store, "--first", "-o", out, "--pixel", f"{y},{x}",
                       "--pixel", "0,0", "--sources", sf.root, "--json").stdout)
    assert d["key"] == key and d["ground_truth"] == str(Path(sf.root) / key)
    img = np.asarray(Image.open(out).convert("RGB"))
    H, W = tb.shape
    assert img.shape[0] > H and img.shape[1] >= W
    expect = np.array(COLOURS, np.uint8)[np.minimum(tb.num_modes(), 4)]
    assert np.array_equal(img[:H, :W], expect)
    pix = d["pixels"][0]
    mu, cnt = tb.modes(y, x)
    w = mode_weights(cnt, np.array([0, cnt.size]), "dbscan", 0.8)
    assert pix["mu"] == pytest.approx(mu.tolist()) and pix["weights"] == pytest.approx(w.tolist())
    p = mixture(mu, w, b=0.8, num_disp=192)
    assert pix["argmax"] == int(np.argmax(p))
    # the plain pixel's target is plotted from the source's own disparity
    assert d["pixels"][1]["mu"] == pytest.approx([float(sf.arrays[key][0, 0])])
    # without --sources nothing outside the store is read: mode 1 is not plotted, and
    # the note names the root the store recorded (for the user to pass, or not)
    r = run("show", store, "--first", "-o", out, "--pixel", f"{y},{x}", "--pixel", "0,0")
    assert f"--sources ROOT plots it (the store says it was built from {sf.root})" in r.stderr
    d = json.loads(run("show", store, "--first", "-o", out, "--pixel", f"{y},{x}",
                       "--pixel", "0,0", "--json").stdout)
    assert d["ground_truth"] is None and d["recorded_root"] == str(sf.root)
    assert d["pixels"][0]["mu"][0] is None and d["pixels"][1]["mu"] == [None]  # JSON null
    assert d["pixels"][0]["mu"][1:] == pytest.approx(mu[1:].tolist())
    # a source that changed shape since the build is a one-line error naming it
    src = Path(sf.root) / key
    write_pfm(src, np.ones((8, 8), np.float32))
    r = run("show", store, "--first", "-o", out, "--pixel", "0,0", "--sources", sf.root,
            ok=False)
    assert r.exit_code == 1 and f"{src}: the source is 8x8, the stored table 24x48" in r.output
    src.unlink()
    r = run("show", store, "--first", "-o", out, "--pixel", "0,0", "--sources", sf.root,
            ok=False)
    assert r.exit_code == 1 and str(src) in r.output and "Traceback" not in r.output

    r = run("show", store, "nope/x.pfm", "-o", out, ok=False)
    assert r.exit_code == 1 and "no sample" in r.output
    r = run("show", store, "-o", out, ok=False)
    assert r.exit_code == 2
    r = run("show", store, "--first", "-o", out, "--pixel", "999,0", ok=False)
    assert r.exit_code == 1 and "outside" in r.output


def test_mixture_is_laplacian_softmax():
    p = mixture([10.0, 30.0], [0.75, 0.25], b=0.8, num_disp=64)
    d = np.arange(64)
    for_loop = np.zeros(64)
    for m, w in ((10.0, 0.75), (30.0, 0.25)):
        e = np.array([np.exp(-abs(k - m) / 0.8) for k in d])
        for_loop += w * e / e.sum()
    assert p == pytest.approx(for_loop, rel=1e-12)
    assert p.sum() == pytest.approx(1.0)


# --------------------------------------------------------- sample and modes
def test_sample_then_demo_pipeline(tmp_path):
    out = tmp_path / "sample"
    d = json.loads(run("sample", out, "--json").stdout)
    files = d["files"]
    assert "kitti2015/training/disp_occ_0/000000_10.png" in files
    assert "sceneflow/FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm" in files
    assert all((out / f).is_file() for f in files)
    again = tmp_path / "again"
    run("sample", again)
    for f in files:  # deterministic
        assert (out / f).read_bytes() == (again / f).read_bytes(), f
    # the Makefile's demo, end to end
    run("build", out / "sceneflow", "-o", tmp_path / "sf.zarr", "--dataset", "sceneflow",
        "--window", "1x9", "--eps", 3, "-q")
    run("build", out / "kitti2015", "-o", tmp_path / "k.h5", "--dataset", "kitti2015",
        "--window", "3x9", "--eps", 3, "-q")
    run("verify", tmp_path / "sf.zarr", "--sources", out / "sceneflow")
    run("verify", tmp_path / "k.h5", "--sources", out / "kitti2015")
    st = json.loads(run("stats", tmp_path / "sf.zarr", "--json").stdout)
    assert 0.03 < st["rows"][0]["k2"] + st["rows"][0]["k3plus"] < 0.3
    run("show", tmp_path / "sf.zarr", "--first", "-o", tmp_path / "modes.png")
    assert tables(tmp_path / "k.h5")["training/disp_occ_0/000000_10.png"].shape == (375, 1242)


def test_modes_command(tmp_path):
    d = fake_disparity((24, 48), seed=5)
    path = tmp_path / "d.pfm"
    gtcompile.io.write_pfm(path, d)
    t = gtcompile.window_modes(d, window=(3, 9), eps=2.0)
    y, x = divmod(int(t.index[0]), 48)
    r = run("modes", path, "--window", "3x9", "--eps", 2, "--pixel", f"{y},{x}", "--json")
    out = json.loads(r.stdout)
    nm = t.num_modes()
    assert out["kept"] == t.num_kept and out["k_hist"]["2"] == int((nm == 2).sum())
    mu, cnt = t.modes(y, x)
    assert out["pixels"][0]["mu"] == pytest.approx(mu.tolist())
    assert out["pixels"][0]["count"] == cnt.tolist()
    assert "K=" in run("modes", path).stdout
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P7\n1 1\n-1\n")
    r = run("modes", bad, ok=False)
    assert r.exit_code == 1 and str(bad) in r.output and "Traceback" not in r.output
    # an invalid pixel's disparity is null: strict JSON has no NaN
    d[0, 0] = np.nan
    gtcompile.io.write_pfm(path, d)
    text = run("modes", path, "--pixel", "0,0", "--json").stdout
    out = json.loads(text, parse_constant=lambda c: pytest.fail(f"{c} in {text}"))
    assert out["pixels"][0]["disparity"] is None and out["pixels"][0]["mu"] == []


# -------------------------------------------------------------- CLI hygiene
def _commands():
    ctx = click.Context(main)
    return [(n, main.get_command(ctx, n)) for n in main.list_commands(ctx)]


def test_every_option_has_help():
    for name, cmd in _commands():
        assert cmd.help and cmd.short_help, name
        for p in cmd.params:
            if isinstance(p, click.Option):
                assert p.help, f"{name} {p.opts}"


def test_docs_cli_md_is_generated_from_help():
    path = docgen.doc_path()
    with open(path, encoding="utf-8") as f:
        text = f.read()
    assert text == docgen.render(), \
        "docs/cli.md is out of date: run python -m gtcompile_cli.docgen --write"
    for name, cmd in _commands():
        assert f"## gtcompile {name}" in text
        for p in cmd.params:
            if isinstance(p, click.Option):
                assert p.opts[-1] in text, (name, p.opts)


def test_version():
    r = run("--version")
    assert gtcompile.__version__ in r.output


@pytest.mark.parametrize("user", [None, "3"])
def test_cli_runs_with_one_blas_thread_unless_told(monkeypatch, tmp_path, user):
    """No command does linear algebra: the CLI asks OpenBLAS for one thread (before a
    command imports numpy) where the user set nothing, and keeps the user's setting."""
    if user is None:
        monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", user)
    r = CliRunner().invoke(main, ["info", str(tmp_path)])
    assert r.exit_code == 1 and "no store there yet" in r.output  # the command ran
    assert os.environ["OPENBLAS_NUM_THREADS"] == (user or "1")


@pytest.mark.parametrize("have,asked", [("zarr", "hdf5"), ("hdf5", "zarr")])
def test_build_refuses_a_format_other_than_the_stores(sf, tmp_path, have, asked):
    # the existing store decides its backend; --format naming the other one used to
    # be ignored ("nothing to build", exit 0), leaving the user believing otherwise
    store = tmp_path / "s.any"
    run("build", sf.root, "-o", store, "--format", have, "-q")
    r = run("build", sf.root, "-o", store, "--format", asked, "-q", ok=False)
    assert r.exit_code == 1 and "Traceback" not in r.output
    assert f"is a {have} store, but the build asks for format {asked!r}" in r.output
    run("build", sf.root, "-o", store, "--format", have, "-q")  # its own format: fine
    run("build", sf.root, "-o", store, "-q")


def test_build_refuses_to_mix_two_dataset_roots_in_one_store(sf, tmp_path):
    # a store of one tree, then a build of another tree into it: the first tree's
    # samples are not "gone", they belong to another root. Exit 0 with both in one
    # store (and a hint to --prune them) is what 0.4.0 did.
    import shutil

    store = tmp_path / "s.zarr"
    run("build", sf.root, "-o", store, "-q")
    first = sorted(open_store(store).keys())
    k = make_kitti2015(tmp_path / "k", n=1, views=("left",))
    r = run("build", k.root, "-o", store, "-q", ok=False)
    assert r.exit_code == 1 and "Traceback" not in r.output
    line = r.output.strip().splitlines()[-1]
    assert (f"holds {len(first)} sample(s) built from another dataset root "
            f"({os.path.abspath(sf.root)!r}") in line and "--prune" in line
    assert sorted(open_store(store).keys()) == first  # nothing lost, nothing added
    # the same tree moved elsewhere is the same dataset: every source is found
    moved = tmp_path / "moved"
    shutil.copytree(sf.root, moved)  # copy2: the stamps come along
    run("build", moved, "-o", store, "-q")
    run("build", k.root, "-o", store, "--prune", "-q")  # asked for: the old root's go
    assert all(key.startswith("training/") for key in open_store(store).keys())
