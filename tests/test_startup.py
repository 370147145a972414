"""What ``gtcompile build`` loads and does on an up-to-date store (issue 12: start-up
<= 0.5 s CPU). No timing here: the modules a no-op rebuild imports, the stand-in
that defers numpy, the public names that load on first use, and the planning fast
paths checked against the standard library's own functions."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, strategies as st

import gtcompile
from gtcompile.io import write_pfm

#: What an up-to-date rebuild of a local Zarr store has no use for: numpy alone cost
#: ~0.2 s CPU of the ~0.6 s it took; numba, zarr, h5py and fsspec are heavier still;
#: the HDF5 backend, the fsspec side of the store, the Dask executor and the
#: disparity readers are code it would only compile.
NOT_ON_A_NO_OP = ["numpy", "numba", "zarr", "h5py", "fsspec", "gtcompile.io",
                  "gtcompile.store._hdf5", "gtcompile.store._remote",
                  "gtcompile.pipeline.dask"]


def _dataset(root: Path, n: int = 5) -> Path:
    rng = np.random.default_rng(12)
    for i in range(n):
        d = root / f"seq{i % 2}"
        d.mkdir(parents=True, exist_ok=True)
        write_pfm(d / f"{i:04d}.pfm", (rng.random((12, 20)) * 40 + 1).astype(np.float32))
    return root


def _cli(*args: str, probe: str = "") -> subprocess.CompletedProcess:
    """``gtcompile ARGS`` in a fresh interpreter; afterwards the code ``probe`` runs
    there and prints what it finds on stderr (the command's JSON is on stdout)."""
    code = (f"import sys\nfrom gtcompile_cli.main import main\ntry:\n"
            f"    main({list(args)!r}, prog_name='gtcompile')\n"
            f"except SystemExit as e:\n    if e.code:\n        raise\n"
            + textwrap.dedent(probe))
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=300)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    root = _dataset(tmp_path_factory.mktemp("ds"))
    store = tmp_path_factory.mktemp("out") / "s.zarr"
    gtcompile.build(str(root), str(store), dataset="glob", pattern="**/*.pfm", workers=1)
    return root, store


def test_an_up_to_date_rebuild_imports_no_numpy_and_loads_it_when_asked(built):
    root, store = built
    probe = f"""
        gone = {NOT_ON_A_NO_OP!r}
        print("LOADED", [m for m in gone if m in sys.modules], file=sys.stderr)
        # the stand-ins become numpy itself on first use, and reading works
        import gtcompile, numpy
        from gtcompile.store import _store
        with gtcompile.open_store({str(store)!r}) as s:
            t = s.read(s.keys()[0])
        print("READ", type(t.mu).__name__, _store.np is numpy, file=sys.stderr)
    """
    out = _cli("build", str(root), "-o", str(store), "--dataset", "glob",
               "--pattern", "**/*.pfm", "--json", probe=probe)
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert (summary["samples"]["built"], summary["samples"]["up_to_date"]) == (0, 5), summary
    lines = dict(line.split(" ", 1) for line in out.stderr.splitlines()
                 if line.startswith(("LOADED", "READ")))
    assert lines["LOADED"] == "[]"
    assert lines["READ"] == "ndarray True"


def test_a_rebuild_with_work_still_builds_through_the_stand_ins(built, tmp_path):
    # one new source: the same command now clusters, encodes and commits it
    import shutil

    root, store = tmp_path / "ds", tmp_path / "s.zarr"
    shutil.copytree(built[0], root)
    shutil.copytree(built[1], store)
    (root / "seq9").mkdir()
    write_pfm(root / "seq9" / "new.pfm", np.full((12, 20), 7.5, np.float32))
    out = _cli("build", str(root), "-o", str(store), "--dataset", "glob",
               "--pattern", "**/*.pfm", "--json", "--workers", "1")
    assert out.returncode == 0, out.stderr
    summary = json.loads(out.stdout)
    assert (summary["samples"]["built"], summary["samples"]["up_to_date"]) == (1, 5), summary
    with gtcompile.open_store(store) as s:
        t = s.read("seq9/new.pfm")
        assert t.num_kept == 0 and t.valid.all()  # a constant map: every pixel plain


# ------------------------------------------------------------------ the stand-in
def test_on_first_use_imports_once_then_is_the_module(tmp_path, monkeypatch):
    from gtcompile.lazy import on_first_use

    (tmp_path / "gtc_probe_mod.py").write_text("LOADS = []\nLOADS.append(1)\nVALUE = 42\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, "gtc_probe_mod", raising=False)
    ns: dict = {}
    ns["pm"] = stand_in = on_first_use("gtc_probe_mod", ns, "pm")
    assert "gtc_probe_mod" not in sys.modules  # nothing imported yet
    assert stand_in.VALUE == 42
    module = sys.modules["gtc_probe_mod"]
    assert ns["pm"] is module and module.LOADS == [1]
    assert stand_in.LOADS is module.LOADS  # an old reference still answers
    # an imported module is handed back as itself
    assert on_first_use("gtc_probe_mod", {}, "x") is module
    with pytest.raises(AttributeError):
        stand_in.no_such_name
    monkeypatch.delitem(sys.modules, "gtc_probe_mod")


@pytest.mark.parametrize("module", ["gtcompile", "gtcompile.pipeline", "gtcompile.store"])
def test_every_public_name_resolves_and_is_listed(module):
    import importlib

    code = (f"import importlib, sys; m = importlib.import_module({module!r}); "
            f"print(sorted(n for n in m.__all__ if n not in dir(m) or "
            f"getattr(m, n) is None))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "[]"
    m = importlib.import_module(module)
    for name in m.__all__:
        assert getattr(m, name) is not None
    with pytest.raises(AttributeError):
        getattr(m, "no_such_name")


def test_the_lazy_names_are_the_objects_of_their_homes():
    from gtcompile import FORMAT_VERSION, ModeTable, TableParams, io, window_modes
    from gtcompile.cluster import window_modes as wm
    from gtcompile.params import TableParams as TP
    from gtcompile.pipeline.api import build
    from gtcompile.store import HDF5_URL_MESSAGE, open_store, parse_location
    from gtcompile.store._remote import HDF5_URL_MESSAGE as M, parse_location as pl
    from gtcompile.table import FORMAT_VERSION as FV, ModeTable as MT

    assert (window_modes, ModeTable, FORMAT_VERSION, TableParams) == (wm, MT, FV, TP)
    assert io is sys.modules["gtcompile.io"] and gtcompile.build is build
    assert gtcompile.open_store is open_store
    assert (HDF5_URL_MESSAGE, parse_location) == (M, pl)


# ------------------------------------------------------------ planning fast paths
_parts = st.lists(st.sampled_from(["a", "b", "seq0", "0001.pfm", ".", "..", "", "x y"]),
                  min_size=0, max_size=5)


@given(root_parts=st.lists(st.sampled_from(["data", "sf", "x", ".", ".."]), max_size=3),
       absolute=st.booleans(), trailing=st.booleans(), under=st.booleans(),
       rest=_parts)
def test_relpath_under_a_root_is_os_path_relpath(root_parts, absolute, trailing, under, rest):
    from gtcompile.pipeline.paths import _relpath_under

    root = "/".join(root_parts) or "."
    root = ("/tmp/gtc/" + root) if absolute else root
    root = root + "/" if trailing else root
    base = os.path.abspath(root) if under else "/tmp/elsewhere"
    path = base + "/" + "/".join(rest) if rest else base
    want = os.path.relpath(path, root).replace(os.sep, "/")  # the oracle
    assert _relpath_under(root)(path) == want
    assert _relpath_under(root)(Path(path)) == os.path.relpath(Path(path), root)


def test_relpath_under_a_url_root_is_the_key():
    from gtcompile.pipeline.paths import _relpath_under

    rel = _relpath_under("s3://bucket/sf/")
    assert rel("s3://bucket/sf/a/b.pfm") == "a/b.pfm"
    assert rel("s3://other/a.pfm") == "s3://other/a.pfm"


def test_discovered_paths_are_the_root_joined_with_the_key(built):
    from gtcompile.datasets import discover

    root, _ = built
    for pattern in ("**/*.pfm", "seq1/*.pfm", "*/0003.pfm"):
        samples = discover(str(root), "glob", pattern=pattern)
        assert samples
        for s in samples:
            assert type(s.path) is type(Path(root)) and s.path == Path(root, s.key)
            assert s.root == Path(root) and s.path.is_file()


def test_provenance_all_copies_unless_asked_not_to(built):
    _, store = built
    with gtcompile.open_store(store) as s:
        key = s.keys()[0]
        p = s.provenance_all()
        p[key]["source"] = "changed by the caller"
        assert s.provenance_all()[key]["source"] == key
        assert s.provenance_all(copy=False) == s.provenance_all()


# ------------------------------------------------- a store whose creation was killed
@pytest.mark.parametrize("leftovers", [(), (".lock",), (".lock", ".staging/")])
def test_a_build_completes_a_store_whose_creation_was_killed(built, tmp_path, leftovers):
    # a writer killed before its first commit leaves a folder with its lock and
    # staging area (or nothing): the next build creates the store there, as if new
    root, _ = built
    store = tmp_path / "s.zarr"
    store.mkdir()
    for name in leftovers:
        (store / name).mkdir() if name.endswith("/") else (store / name).write_text("")
    from gtcompile.store import store_exists

    assert not store_exists(store)
    s = gtcompile.build(str(root), str(store), dataset="glob", pattern="**/*.pfm", workers=1)
    assert (s.built, s.skipped) == (5, 0)
    assert store_exists(store)
    with gtcompile.open_store(store) as r:
        assert len(r) == 5


def test_a_folder_that_is_not_a_store_is_still_refused(built, tmp_path):
    from gtcompile.errors import GtcompileError

    root, _ = built
    store = tmp_path / "s.zarr"
    store.mkdir()
    (store / "notes.txt").write_text("mine")
    with pytest.raises(GtcompileError, match="not a gtcompile store"):
        gtcompile.build(str(root), str(store), dataset="glob", pattern="**/*.pfm", workers=1)
    assert (store / "notes.txt").read_text() == "mine"
