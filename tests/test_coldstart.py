"""First run with an empty kernel cache (issue 12): the CLI says it is compiling,
a build compiles only the kernels (and specialisations) its parameters use, once
per machine however many processes start at the same time, and a warm cache is
detected as warm. Timings are benchmarks (benchmarks/bench_build.py), not tests."""
from __future__ import annotations

import os
import pickle
import subprocess
import sys
import textwrap

import pytest

from fake_helpers import FakeHelper

MESSAGE = "compiling kernels, first run only"
#: The start of a subprocess's code: ``compiled`` lists the functions numba compiles
#: in it (its compile events).
LISTEN = textwrap.dedent("""
    from numba.core import event
    compiled = []
    class L(event.Listener):
        def on_start(self, ev):
            compiled.append(ev.data["dispatcher"].py_func.__name__)
        def on_end(self, ev):
            pass
    event.register("numba:compile", L())
""")


def _cli(args, cache, **kw):
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    return subprocess.run([sys.executable, "-m", "gtcompile_cli.main"] + list(args),
                          capture_output=True, text=True, env=env, timeout=600, **kw)


def _cache_files(cache) -> dict[str, list[str]]:
    """{kernel qualname: its cache files}, from the numba cache folder."""
    out: dict[str, list[str]] = {}
    for dirpath, _dirs, files in os.walk(cache):
        for f in files:
            if f.endswith((".nbi", ".nbc")):
                out.setdefault(f.split("-")[0], []).append(os.path.join(dirpath, f))
    return out


def _index_entries(nbi: str) -> int:
    """Compiled versions a numba index file lists (numba's format: a pickled
    version, then a pickle of (source stamp, {key: file name}))."""
    with open(nbi, "rb") as f:
        pickle.load(f)
        _stamp, overloads = pickle.loads(f.read())
    return len(overloads)


@pytest.fixture(scope="module")
def cold_build(tmp_path_factory):
    """The README's SceneFlow build of the bundled sample, into an empty cache, then
    the same build again (warm)."""
    tmp = tmp_path_factory.mktemp("cold")
    cache = tmp / "numba-cache"
    cache.mkdir()
    r = _cli(["sample", str(tmp / "sample")], cache)
    assert r.returncode == 0, r.stderr
    args = ["build", str(tmp / "sample" / "sceneflow"), "-o", str(tmp / "s.zarr"),
            "--dataset", "sceneflow", "--window", "1x9", "--eps", "3"]
    first = _cli(args, cache)
    assert first.returncode == 0, first.stderr
    files = _cache_files(cache)
    (tmp / "s.zarr").rename(tmp / "first.zarr")
    second = _cli(args, cache)
    assert second.returncode == 0, second.stderr
    return first, second, files, cache


def test_cold_build_says_so_once_warm_build_does_not(cold_build):
    first, second, _files, _cache = cold_build
    assert first.stderr.count(MESSAGE) == 1
    assert first.stderr.splitlines()[0] == MESSAGE  # before any progress line
    assert MESSAGE not in second.stderr and MESSAGE not in second.stdout


def test_cold_build_compiles_only_what_a_1x9_build_uses(cold_build):
    _first, _second, files, _cache = cold_build
    names = {k.split(".")[-1] for k in files}
    # a build encodes the row pass's buffers: the tally and the row encoder, not the
    # compaction into a table and the table encoder
    assert {"_rows_1d", "_row_spans", "_span_modes", "_row_tally", "_fill_rows"} <= names
    # the other row kinds, the general DBSCAN and the decoders are never compiled
    assert not names & {"_rows_steps", "_rows_general", "_row_general", "_row_steps",
                        "_cluster_window", "_prep_rows", "_block_rows", "_decode_bands",
                        "_compact", "_fill_bands"}
    for k, paths in files.items():  # one specialisation each
        (nbi,) = [p for p in paths if p.endswith(".nbi")]
        assert _index_entries(nbi) == 1, k


def test_warm_cache_is_detected_cheaply(cold_build):
    _first, _second, _files, cache = cold_build
    code = textwrap.dedent("""
        from gtcompile import jit
        from gtcompile.cluster import warmup as cw
        from gtcompile.pipeline.kernels import _sets
        from gtcompile.store import warmup as sw
        from gtcompile.table import TableParams
        def cold(p):  # a build's sets
            return jit.kernels_cold(*_sets(p))
        p19 = TableParams(window=(1, 9), eps=3.0)
        print(cold(p19), cold(TableParams(window=(3, 9), eps=3.0)),
              cold(TableParams(window=(1, 9), eps=3.0, min_pts=2)),
              jit.kernels_cold(cw.kernel_set(p19)), jit.kernels_cold(sw.kernel_set()))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         env=dict(os.environ, NUMBA_CACHE_DIR=str(cache)), timeout=300)
    assert out.returncode == 0, out.stderr
    # warm for the build it ran, cold for others, and for window_modes' tables (a build
    # compiles neither the compaction nor the table encoder)
    assert out.stdout.split()[:5] == ["False", "True", "True", "True", "True"]


def test_processes_of_one_machine_compile_once(tmp_path):
    """Three processes start at once on an empty cache: one compiles the clustering
    kernels, the others wait for it and load them (numba's compile events count
    what each process compiled)."""
    code = LISTEN + textwrap.dedent("""
        import sys
        from gtcompile import jit
        from gtcompile.cluster import warmup as cw
        from gtcompile.table import TableParams
        did = jit.ensure_kernels(cw.kernel_set(TableParams(window=(1, 5), eps=2.0)))
        print(int("_rows_1d" in compiled), int(did))
    """)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    procs = [subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(3)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [o[1][-500:] for o in outs]
    got = [tuple(int(v) for v in o[0].split()) for o in outs]
    assert sum(c for c, _ in got) == 1, got  # compiled in exactly one process
    assert all(did == 1 for _c, did in got)  # every one found the cache cold and waited


#: window -> (kernels this process compiles, kernels it leaves to the helper);
#: ``_compact`` goes to whichever finishes its part first (test below)
SPLITS = {
    (1, 9): ({"_rows_1d", "_span_modes"}, {"_row_spans"}),
    (3, 9): ({"_rows_steps", "_row_steps"},
             {"_prep_rows", "_prep_row", "_mark_row", "_link_row", "_clean_rows"}),
}


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="the helper needs 2 cores")
@pytest.mark.parametrize("window", sorted(SPLITS))
def test_first_window_modes_compiles_in_two_processes(tmp_path, window):
    """A first window_modes on an empty cache leaves part of its kernels to a helper
    process (this one never compiles them, only loads them: for 1x9 _row_spans
    while it compiles _span_modes and then the row driver; for 3x9 the prepare pass
    while it compiles the row pass; _compact in one of the two), and returns the
    same table as a call on the warm cache; the cache then holds one specialisation
    each."""
    code = LISTEN + textwrap.dedent("""
        import numpy as np
        import gtcompile
        from gtcompile.synthetic import sceneflow_like
        t = gtcompile.window_modes(sceneflow_like(60, 200, seed=4), window=WINDOW, eps=3,
                                   num_threads=1)
        np.save(__import__("sys").argv[1], np.concatenate([t.index, t.offsets,
                t.mu.view(np.int32), t.count]).astype(np.int64))
        print(" ".join(sorted(set(compiled))))
    """)
    # (helpers forced on: by default none starts on a machine without an idle core)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"),
               GTCOMPILE_COMPILE_HELPERS="1")
    runs = []
    for i in range(2):
        out = subprocess.run([sys.executable, "-c", code.replace("WINDOW", repr(window)),
                              str(tmp_path / f"{i}.npy")],
                             capture_output=True, text=True, env=env, timeout=600)
        assert out.returncode == 0, out.stderr
        runs.append(out.stdout.split())
    import numpy as np

    here, helper = SPLITS[window]
    assert here <= set(runs[0]), runs[0]
    assert not helper & set(runs[0]), runs[0]
    assert runs[1] == []  # warm: nothing compiled
    assert np.array_equal(np.load(tmp_path / "0.npy"), np.load(tmp_path / "1.npy"))
    files = _cache_files(tmp_path / "cache")
    assert "_compact" in {k.split(".")[-1] for k in files}
    for k, paths in files.items():
        (nbi,) = [p for p in paths if p.endswith(".nbi")]
        assert _index_entries(nbi) == 1, k


@pytest.mark.parametrize("here, kernel", [("_compact_here", "_compact"),
                                          ("_tally_here", "_row_tally")])
def test_a_kernel_both_processes_may_compile_is_compiled_once(tmp_path, here, kernel):
    """``_compact`` (``_row_tally`` in a build), which this process and the helper both
    compile after their own part unless it is cached, is compiled by one of two
    processes that get there at the same moment; the other waits on its lock and
    finds it cached."""
    code = LISTEN + textwrap.dedent(f"""
        import sys, time
        from gtcompile.cluster import warmup
        while time.time() < float(sys.argv[1]):  # both start together
            time.sleep(0.005)
        warmup.{here}()
        print(int({kernel!r} in compiled))
    """)
    import time

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"))
    start = str(time.time() + 5)  # after both have imported numba
    procs = [subprocess.Popen([sys.executable, "-c", code, start], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=env) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    assert all(p.returncode == 0 for p in procs), [e for _o, e in outs]
    assert sorted(int(o) for o, _e in outs) == [0, 1]


def test_threads_do_not_change_tables_and_start_no_numba_pool():
    """Any thread count gives the same table; none starts numba's thread pool (so a
    forked DataLoader worker can cluster with any count)."""
    code = textwrap.dedent("""
        import numpy as np, gtcompile
        from numba.np.ufunc import parallel
        from gtcompile.synthetic import sceneflow_like
        d = sceneflow_like(300, 480, seed=3)
        ts = [gtcompile.window_modes(d, window=w, num_threads=t)
              for w in [(1, 9), (3, 9)] for t in (1, 2, 3, None)]
        assert all(a == b for a, b in zip(ts[:4], ts[1:4])) and all(
            a == b for a, b in zip(ts[4:], ts[5:]))
        print(parallel._is_initialized)
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_helper_processes_only_where_a_core_is_idle(monkeypatch):
    from gtcompile import jit

    monkeypatch.setattr(jit.os, "sched_getaffinity", lambda _pid: {0, 1}, raising=False)
    monkeypatch.delenv(jit.HELPERS_ENV, raising=False)
    monkeypatch.setattr(jit, "idle_cores", lambda: 1.9)
    assert jit.helper_slots() == 1 and jit.helpers_help()
    monkeypatch.setattr(jit, "idle_cores", lambda: 1.1)
    assert jit.helper_slots() == 0  # one core busy elsewhere: this process takes the other
    assert not jit.helpers_help()
    monkeypatch.setenv(jit.HELPERS_ENV, "1")
    assert jit.helper_slots() == 1
    monkeypatch.setenv(jit.HELPERS_ENV, "0")
    monkeypatch.setattr(jit, "idle_cores", lambda: 2.0)
    assert jit.helper_slots() == 0
    assert jit.start_helper("print(1)") is None
    monkeypatch.setenv(jit.HELPERS_ENV, "1")
    monkeypatch.setattr(jit.os, "sched_getaffinity", lambda _pid: {0}, raising=False)
    assert jit.helper_slots() == 0  # one core: never
    monkeypatch.delenv(jit.HELPERS_ENV)
    monkeypatch.setattr(jit.os, "sched_getaffinity", lambda _pid: set(range(8)), raising=False)
    monkeypatch.setattr(jit, "idle_cores", lambda: 3.8)
    assert jit.helper_slots() == 3  # never more than the idle cores beside this one


def test_idle_cores_are_measured_not_the_load_average(monkeypatch):
    """Idle cores come from two readings of /proc/stat's CPU ticks (idle + iowait over
    all ticks, times the cores); where there is no /proc/stat, the load average."""
    from gtcompile import jit

    monkeypatch.setattr(jit.os, "sched_getaffinity", lambda _pid: {0, 1}, raising=False)
    readings = iter([(1000, 5000), (1150, 5200)])
    monkeypatch.setattr(jit, "_cpu_times", lambda: next(readings))
    monkeypatch.setattr(jit.os, "getloadavg", lambda: (2.0, 2.0, 2.0))  # not used
    assert jit.idle_cores(window=0) == pytest.approx(2 * 150 / 200)
    monkeypatch.setattr(jit, "_cpu_times", lambda: None)
    assert jit.idle_cores(window=0) == 0.0
    monkeypatch.setattr(jit.os, "getloadavg", lambda: (0.5, 1.0, 1.0))
    assert jit.idle_cores(window=0) == pytest.approx(1.5)


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="Linux /proc/stat")
def test_cpu_times_read_proc_stat():
    from gtcompile import jit

    idle, total = jit._cpu_times()
    assert 0 <= idle <= total and total > 0


def test_a_helper_imports_what_this_process_imports(tmp_path, monkeypatch):
    """``python -c`` puts the working directory first on sys.path: a helper started
    from a folder holding another ``gtcompile`` would compile that one's kernels,
    into cache entries the build never looks up (it then waits for the helper to
    end and compiles them itself). The helper gets this process's sys.path."""
    from gtcompile import jit

    fake = tmp_path / "gtcompile"
    fake.mkdir()
    (fake / "__init__.py").write_text("raise SystemExit('the cwd copy was imported')\n")
    out = tmp_path / "where.txt"
    monkeypatch.chdir(tmp_path)
    h = jit.start_helper("import gtcompile, pathlib\n"
                         f"pathlib.Path({str(out)!r}).write_text(gtcompile.__file__)\n",
                         check=False)
    assert h is not None and h.wait(timeout=120) == 0
    assert out.read_text() == jit.__file__.replace("jit.py", "__init__.py")


#: Prints the threads of this process after numpy (OpenBLAS) is loaded and the
#: OPENBLAS_NUM_THREADS it saw.
_THREADS = ("import os, pathlib, numpy\n"
            "n = len(os.listdir('/proc/self/task'))\n"
            "pathlib.Path({out!r}).write_text(f\"{{n}} {{os.environ.get('OPENBLAS_NUM_THREADS')}}\")\n")


@pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")
def test_a_helper_starts_no_blas_threads(tmp_path, monkeypatch):
    """A compile helper does no linear algebra: it runs with one OpenBLAS thread, even
    where the user asked for more, instead of starting a pool whose threads spin at
    start-up beside the compile."""
    from gtcompile import jit

    monkeypatch.setenv("OPENBLAS_NUM_THREADS", "4")
    out = tmp_path / "threads.txt"
    h = jit.start_helper(_THREADS.format(out=str(out)), check=False)
    assert h is not None and h.wait(timeout=120) == 0
    threads, env = out.read_text().split()
    assert env == "1" and int(threads) == 1
    # and what that saves: the same code with the user's setting has a BLAS pool
    # (where this machine has cores for one)
    code = _THREADS.format(out=str(out))
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    threads, env = out.read_text().split()
    assert env == "4"
    if (os.cpu_count() or 1) > 1:
        assert int(threads) > 1


class _FakeKernel:
    """Stands for a dispatcher: cached once ``state["cached"]`` is true (what
    ``jit.is_cached`` reads: its cache index)."""

    def __init__(self, state):
        index = type("Index", (), {"_load_index": lambda _self: state["cached"]})()
        self._cache = type("Cache", (), {"_cache_file": index, "_cache_path": None})()


def _fake_set(jit, state, key):
    def exercise():
        state["exercised"] += 1
        state["cached"] = True

    return jit.KernelSet(key=key, kernels=lambda: [_FakeKernel(state)], exercise=exercise,
                         helper_code=lambda: "late", compile_here=lambda: None,
                         early_code="early", early_last="last")


@pytest.fixture
def fake_helpers(monkeypatch, tmp_path):
    """jit with helper processes recorded (each a FakeHelper that has ended by
    itself), one helper slot, and its warm stamps in ``tmp_path``."""
    from gtcompile import jit

    started = []

    def fake_start(code, check=True):
        started.append(code)
        h = FakeHelper(done=code.startswith("early"))  # an adopted early one finishes
        started.append(h)
        return h

    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(jit, "start_helper", fake_start)
    monkeypatch.setattr(jit, "helper_slots", lambda: 1)
    monkeypatch.setattr(jit, "_ready", set())
    monkeypatch.setattr(jit, "_early", {})
    return jit, started


def test_early_helpers_start_only_without_a_warm_stamp(fake_helpers):
    """A first run starts its helper before this process can ask numba what is cold:
    where the cache holds no warm stamp. stop_early stops one never adopted."""
    jit, started = fake_helpers
    state = {"cached": False, "exercised": 0}
    s = _fake_set(jit, state, ("fake", 1))
    jit.start_early(s)
    assert started[0] == "early\nlast" and set(jit._early) == {("fake", 1)}
    jit.start_early(s)  # one early start per process
    assert len(started) == 2
    h = started[1]
    h.done = False  # still compiling
    jit.stop_early()
    assert h.killed and jit._early == {}
    jit._mark_warm([s])  # what ensure_kernels leaves behind
    started.clear()
    jit.start_early(s)
    assert started == [] and jit._early == {}


def test_ensure_kernels_adopts_an_early_helper(fake_helpers):
    """ensure_kernels uses the early helper of a cold set instead of starting another,
    then stamps the set warm."""
    jit, started = fake_helpers
    state = {"cached": False, "exercised": 0}
    s = _fake_set(jit, state, ("fake", 2))
    jit.start_early(s)
    early = started[1]
    assert jit.ensure_kernels(s) is True
    assert started == ["early\nlast", early]  # no "late" helper
    assert state["exercised"] == 1 and not early.killed and jit._early == {}
    assert os.path.exists(jit._stamp_path(("fake", 2)))


def test_ensure_kernels_stops_an_early_helper_of_a_warm_set(fake_helpers):
    """A wrong stamp (the cache was warm after all, or was filled by another process
    meanwhile): the early helper is stopped, nothing compiles, the set is stamped."""
    jit, started = fake_helpers
    state = {"cached": False, "exercised": 0}
    s = _fake_set(jit, state, ("fake", 3))
    jit.start_early(s)
    early = started[1]
    early.done = False  # still running
    state["cached"] = True
    assert jit.ensure_kernels(s) is False
    assert early.killed and state["exercised"] == 0 and len(started) == 2
    assert os.path.exists(jit._stamp_path(("fake", 3)))


def test_a_first_build_starts_its_helper_before_importing_numba(tmp_path):
    """The local executor starts a first run's helpers before it opens the store and
    imports numba (they then compile while it starts up), and a second build with
    the stamps its first wrote starts none early."""
    code = textwrap.dedent("""
        import sys
        from gtcompile import jit
        seen = []
        real = jit.start_early
        def spy(*sets):
            seen.append(("numba" in sys.modules, [s.early_code is not None for s in sets]))
            real(*sets)
            seen.append(len(jit._early))
        jit.start_early = spy
        import gtcompile
        from gtcompile.sample import write_sample
        write_sample(sys.argv[1] + "/sample")
        for out in ("a.zarr", "b.zarr"):
            gtcompile.build(sys.argv[1] + "/sample/sceneflow", f"{sys.argv[1]}/{out}",
                            dataset="sceneflow")
        print(seen)
    """)
    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "cache"),
               GTCOMPILE_COMPILE_HELPERS="1")
    r = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True,
                       text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    (first_imported, early_codes), n_early, _second, n_second = eval(r.stdout)
    assert first_imported is False and all(early_codes)
    assert n_early == 2  # both sets (one helper process) started early
    assert n_second == 0  # stamped warm: no early helper


def test_helper_codes_share_the_slots(monkeypatch):
    """Fewer idle cores than sets with helper code: one helper process runs several
    codes in turn (in the sets' order, then their last codes); none start without a
    slot."""
    from gtcompile import jit

    started = []

    def fake_start(code, check=True):
        started.append(code)
        return object()

    monkeypatch.setattr(jit, "start_helper", fake_start)
    monkeypatch.setattr(jit, "helper_slots", lambda: 1)
    got = jit._start_helpers(["a", None, "b"])
    assert started == ["a\nb"] and set(got) == {0, 2} and got[0] is got[2]
    started.clear()
    monkeypatch.setattr(jit, "helper_slots", lambda: 2)
    got = jit._start_helpers(["a", None, "b"])
    assert started == ["a", "b"] and got[0] is not got[2]
    started.clear()
    monkeypatch.setattr(jit, "helper_slots", lambda: 0)
    assert jit._start_helpers(["a", "b"]) == {} and started == []
    monkeypatch.setattr(jit, "helper_slots", lambda: 3)
    assert jit._start_helpers([None, None]) == {} and started == []
    # each set's last code runs after every set's code of that helper
    monkeypatch.setattr(jit, "helper_slots", lambda: 1)
    got = jit._start_helpers(["a", None, "b"], ["a2", "x", None])
    assert started == ["a\nb\na2"] and set(got) == {0, 2}
    started.clear()
    monkeypatch.setattr(jit, "helper_slots", lambda: 2)
    jit._start_helpers(["a", None, "b"], ["a2", "x", "b2"])
    assert started == ["a\na2", "b\nb2"]


def test_a_stuck_helper_does_not_hold_the_build():
    """A helper that never caches its part (nor exits) is killed after the timeout;
    the caller then compiles the part itself (here: returns to do so)."""
    import time

    from gtcompile import jit

    h = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    s = jit.KernelSet(key=("stuck",), kernels=lambda: [], exercise=lambda: None,
                      helper_kernels=lambda: [])
    t0 = time.monotonic()
    jit._wait_for_part(s, h, poll=0.01, timeout=0.5)
    assert time.monotonic() - t0 < 10
    assert h.poll() is not None  # killed, not left behind
