"""The CLI for scripts and CI: with ``--json`` every failure prints exactly one JSON
object on stdout (``error``, ``kind``, ``exit_code``) and exits non-zero, usage errors
included; Ctrl-C (a real SIGINT to a real build / export process) exits 130 saying
how many samples were saved, and a rerun resumes; a root of another layout is named;
shell completion works through click's ``_GTCOMPILE_COMPLETE``."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from gtcompile.store import open_store
from gtcompile_cli.main import main

from fake_trees import make_kitti2015, make_sceneflow

EXE = shutil.which("gtcompile", path=os.path.dirname(sys.executable)) or "gtcompile"


def run(*args):
    return CliRunner().invoke(main, [str(a) for a in args], prog_name="gtcompile")


def one_object(stdout: str) -> dict:
    """stdout holds exactly one JSON object (json.loads refuses two)."""
    obj = json.loads(stdout)
    assert isinstance(obj, dict)
    return obj


@pytest.fixture(scope="module")
def trees(tmp_path_factory):
    base = tmp_path_factory.mktemp("clijson")
    sf = make_sceneflow(base / "sf", n=1, size=(16, 40), with_images=False)
    kt = make_kitti2015(base / "kitti", n=2, size=(16, 40), with_images=False)
    return sf, kt


@pytest.mark.parametrize("args,word", [
    (["bogus", "--json"], "No such command"),
    (["build", "ROOT", "-o", "x.zarr", "--window", "2x2", "--json"], "--window"),
    (["build", "--json"], "Missing argument"),
    (["info", "--no-such-option", "--json"], "No such option"),
    (["export", "nowhere.zarr", "out", "--json"], "does not exist"),
    (["show", "STORE_EXISTS", "-o", "x.png", "--json"], "give either KEY or --first"),
])
def test_usage_errors_print_one_json_object(args, word, trees, tmp_path):
    sf, _ = trees
    store = tmp_path / "s.zarr"
    if "STORE_EXISTS" in args:
        assert run("build", sf.root, "-o", store, "-q", "--workers", 1).exit_code == 0
    args = [str(store) if a == "STORE_EXISTS" else str(sf.root) if a == "ROOT" else a
            for a in args]
    r = run(*args)
    assert r.exit_code == 2, r.output
    d = one_object(r.stdout)
    assert d["kind"] == "usage" and d["exit_code"] == 2 and word in d["error"]
    assert d["command"].startswith("gtcompile")
    assert "Usage:" in r.stderr and word in r.stderr  # humans still get click's text
    r = run(*[a for a in args if a != "--json"])
    assert r.exit_code == 2 and r.stdout == ""  # no JSON without --json


def test_usage_error_json_through_the_real_entry_point(tmp_path):
    r = subprocess.run([EXE, "build", str(tmp_path), "-o", str(tmp_path / "x.zarr"),
                        "--eps", "-1", "--json"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    d = one_object(r.stdout)
    assert d["kind"] == "usage" and "--eps" in d["error"]


def test_domain_and_check_failures_print_one_json_object(trees, tmp_path):
    sf, kt = trees
    r = run("build", tmp_path / "nowhere", "-o", tmp_path / "n.zarr", "--dataset",
            "sceneflow", "--json")
    assert r.exit_code == 1
    d = one_object(r.stdout)
    assert d["kind"] == "dataset_layout" and "nowhere" in d["error"]
    assert r.stderr.startswith("Error: ")

    # a failed verify: the report's fields ride along in the same object
    sf = make_sceneflow(tmp_path / "own", n=1, size=(16, 40), with_images=False)
    store = tmp_path / "s.zarr"
    assert run("build", sf.root, "-o", store, "-q", "--workers", 1).exit_code == 0
    victim = sf.keys(view="left")[0]
    os.remove(sf.path(victim))
    r = run("verify", store, "--sources", sf.root, "--json")
    assert r.exit_code == 1
    d = one_object(r.stdout)
    assert d["kind"] == "verify_failed" and "problem(s)" in d["error"]
    assert any(victim in p and "missing" in p for p in d["problems"]) and d["ok"] is False

    # a store that is not a store
    bogus = tmp_path / "bogus.zarr"
    bogus.mkdir()
    (bogus / "zarr.json").write_text("{")
    r = run("info", bogus, "--json")
    assert r.exit_code == 1
    d = one_object(r.stdout)
    assert d["kind"].startswith("store") and str(bogus) in d["error"]


def test_keep_going_failure_is_one_object_with_the_summary(tmp_path):
    sf = make_sceneflow(tmp_path / "sf", n=1, size=(16, 40), with_images=False)
    bad = sf.path(sf.keys(view="left")[1])
    bad.write_bytes(b"Pf\n")
    r = run("build", sf.root, "-o", tmp_path / "k.zarr", "--workers", 1, "--keep-going",
            "--json")
    assert r.exit_code == 1
    d = one_object(r.stdout)
    assert d["kind"] == "samples_failed" and d["samples"]["failed"] == 1
    assert str(bad) in d["error"] and d["failures"][0]["key"] == sf.keys(view="left")[1]


def test_a_bug_still_prints_json_and_its_traceback(monkeypatch, tmp_path, trees):
    sf, _ = trees
    store = tmp_path / "s.zarr"
    assert run("build", sf.root, "-o", store, "-q", "--workers", 1).exit_code == 0
    import gtcompile.inspect

    def broken(path):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(gtcompile.inspect, "store_info", broken)
    r = run("info", store, "--json")
    assert r.exit_code == 1
    d = one_object(r.stdout)
    assert d["kind"] == "internal" and "simulated bug" in d["error"]
    assert "Traceback" in r.stderr


def test_another_layout_is_named(trees, tmp_path):
    sf, kt = trees
    r = run("build", kt.root, "-o", tmp_path / "a.zarr", "--dataset", "sceneflow", "--json")
    assert r.exit_code == 1
    d = one_object(r.stdout)
    assert "this looks like kitti2015" in d["error"] and d["detected"] == "kitti2015"
    r = run("build", sf.root, "-o", tmp_path / "b.zarr", "--dataset", "kitti2015")
    assert r.exit_code == 1 and "this looks like sceneflow" in r.stderr
    assert not (tmp_path / "a.zarr").exists() and not (tmp_path / "b.zarr").exists()
    # a root that looks like nothing gets no guess
    empty = tmp_path / "empty"
    empty.mkdir()
    r = run("build", empty, "-o", tmp_path / "c.zarr", "--dataset", "sceneflow")
    assert r.exit_code == 1 and "looks like" not in r.stderr


def test_shell_completion():
    env = dict(os.environ, _GTCOMPILE_COMPLETE="bash_complete", COMP_WORDS="gtcompile ex",
               COMP_CWORD="1")
    r = subprocess.run([EXE], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "export" in r.stdout.split()[0] + r.stdout
    env.update(COMP_WORDS="gtcompile export --fo", COMP_CWORD="2")
    r = subprocess.run([EXE], env=env, capture_output=True, text=True, timeout=120)
    assert "--format" in r.stdout
    env.update(_GTCOMPILE_COMPLETE="bash_source")
    r = subprocess.run([EXE], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0 and "_GTCOMPILE_COMPLETE=bash_complete" in r.stdout
    doc = (Path(__file__).resolve().parent.parent / "docs" / "cli.md").read_text()
    assert "_GTCOMPILE_COMPLETE=bash_source gtcompile" in doc


# ------------------------------------------------------------------- Ctrl-C
def _committed(store: Path) -> int:
    try:
        with open(store / "manifest.json") as f:
            return len(json.load(f)["samples"])
    except (OSError, ValueError, KeyError):
        return 0


def _with_sigint():
    """For ``preexec_fn``: SIGINT back to its default in the child. A suite started
    in the background (``cmd &`` from a script, nohup) hands its children SIGINT
    ignored, and Python then installs no KeyboardInterrupt handler: the Ctrl-C below
    would not reach the build."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _sigint_when(proc, ready, what: str, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while not ready():
        assert proc.poll() is None, f"{what} ended before it could be interrupted"
        assert time.monotonic() - t0 < timeout, f"{what}: nothing saved after {timeout}s"
        time.sleep(0.02)
    assert proc.poll() is None, f"{what} finished before the SIGINT: make the tree bigger"
    proc.send_signal(signal.SIGINT)


@pytest.fixture(scope="module")
def big(tmp_path_factory):
    """160 small left-view maps: committed one by one (--commit-interval 0) they take seconds."""
    base = tmp_path_factory.mktemp("sigint")
    return make_sceneflow(base / "sf", n=40, size=(64, 128), with_images=False)


@pytest.mark.slow
@pytest.mark.parametrize("as_json", [False, True])
def test_ctrl_c_during_build_exits_130_and_a_rerun_resumes(big, tmp_path, as_json):
    store = tmp_path / "s.zarr"
    cmd = [EXE, "build", str(big.root), "-o", str(store), "--workers", "1",
           "--commit-interval", "0"] + (["--json"] if as_json else [])
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_with_sigint)
    try:
        _sigint_when(proc, lambda: _committed(store) >= 3, "build")
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    with open_store(store) as s:
        saved = len(s)
    assert 3 <= saved < len(big.keys(view="left"))
    assert f"holds {saved} sample(s)" in err and "rerun the same command to resume" in err
    assert "Traceback" not in err
    if as_json:
        d = one_object(out)
        assert d["kind"] == "interrupted" and d["exit_code"] == 130
        assert d["saved"] == saved and d["saved_this_run"] == saved
    else:
        assert out == ""
    r = subprocess.run([EXE, "build", str(big.root), "-o", str(store), "--workers", "1",
                        "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["samples"]["built"] == len(big.keys(view="left")) - saved
    assert d["samples"]["up_to_date"] == saved


@pytest.mark.slow
def test_ctrl_c_during_export_exits_130_and_a_rerun_resumes(big, tmp_path):
    store = tmp_path / "s.zarr"
    r = subprocess.run([EXE, "build", str(big.root), "-o", str(store), "-q"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"

    def some_done():
        # completed samples only (not the staging folder). os.walk skips a folder the
        # export renames while the walk is inside it; a glob raised there, and once the
        # tree grew, nearly every look raised, so the signal came after the last sample
        done = 0
        for top, dirs, files in os.walk(out):
            dirs[:] = [d for d in dirs if d != ".gtcompile-tmp"]
            done += os.path.basename(top) == "count" and "zarr.json" in files
        return done >= 3

    proc = subprocess.Popen([EXE, "export", str(store), str(out), "--sources", str(big.root),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, preexec_fn=_with_sigint)
    try:
        _sigint_when(proc, some_done, "export")
        stdout, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    d = one_object(stdout)
    assert d["kind"] == "interrupted" and d["total"] == len(big.keys(view="left"))
    assert 3 <= d["saved"] < d["total"] and f"{d['saved']} of {d['total']}" in err
    r = subprocess.run([EXE, "export", str(store), str(out), "--sources", str(big.root),
                        "--json"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["skipped"] == d["saved"] and s["exported"] == d["total"] - d["saved"]
