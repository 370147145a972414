"""gtcompile.distributed: a build on a Dask cluster (2 worker processes) must equal a
local build sample for sample, survive a worker killed mid-task, resume after an
interruption and record broken sources with keep_going, exactly like a local build.

The oracle is the local executor (itself tested against direct clustering in
test_build.py) plus direct clustering of every sample (``_oracle``)."""
from __future__ import annotations

import os
import signal

import pytest

pytest.importorskip("distributed")

import gtcompile  # noqa: E402
from gtcompile.build import build  # noqa: E402
from gtcompile.datasets import discover, load_disparity  # noqa: E402
from gtcompile.distributed import build_dask, default_batch_size  # noqa: E402
from gtcompile.errors import BuildError  # noqa: E402
from gtcompile.report import verify_store  # noqa: E402
from gtcompile.store import open_store, write_part  # noqa: E402
from gtcompile.table import TableParams  # noqa: E402

from fake_trees import make_sceneflow  # noqa: E402
from stored import same_table as _same

pytestmark = pytest.mark.timeout(180)


@pytest.fixture(scope="module")
def cluster():
    """One LocalCluster for the module: 2 one-thread worker processes."""
    from distributed import LocalCluster

    c = LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                     dashboard_address=None, silence_logs=40)
    try:
        yield c
    finally:
        c.close()


@pytest.fixture
def sf(tmp_path):
    """8 left maps (FT3D TRAIN/TEST, Driving, Monkaa), multi-modal at the block edges."""
    return make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)


# ----------------------------------------------------------------------- helpers
def _oracle(root, params=TableParams()):
    out = {}
    for s in discover(root, "sceneflow"):
        try:
            d = load_disparity(s)
        except gtcompile.DisparityReadError:
            continue
        out[s.key] = gtcompile.window_modes(d, window=params.window, eps=params.eps,
                                            min_pts=params.min_pts, max_disp=params.max_disp)
    return out


def _tables(path) -> dict:
    with open_store(path) as s:
        return {k: s[k] for k in s.keys()}


def _assert_equal_stores(a, b) -> None:
    ta, tb = _tables(a), _tables(b)
    assert sorted(ta) == sorted(tb)
    for k in ta:
        assert _same(ta[k], tb[k]), k


def _assert_matches(path, expected: dict) -> None:
    got = _tables(path)
    assert sorted(got) == sorted(expected)
    for k in expected:
        assert _same(got[k], expected[k]), k


def _provenance(path) -> dict:
    with open_store(path) as s:
        return s.provenance_all()


def _checksums(path) -> dict:
    with open_store(path) as s:
        out = {}
        for k in s.keys():
            name, slot = s._locate(k)
            out[k] = s._meta(name).checksum[slot]
        return out


def _corrupt(path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated PFM


def _dask(tree, store, cluster, **kw):
    kw.setdefault("dataset", tree.dataset)
    return build_dask(tree.root, store, scheduler=cluster.scheduler_address, **kw)


# ---------------------------------------------------------------------- equality
@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_dask_build_equals_local_build(sf, tmp_path, cluster, fmt):
    suffix = ".zarr" if fmt == "zarr" else ".h5"
    local, dist = tmp_path / f"local{suffix}", tmp_path / f"dask{suffix}"
    build(sf.root, local, dataset="sceneflow", workers=1)
    notes, events = [], []
    s = _dask(sf, dist, cluster, batch_size=3, notify=notes.append, progress=events.append)
    assert s.built == 8 and s.failed == [] and s.workers == 2 and s.format == fmt
    _assert_equal_stores(dist, local)
    _assert_matches(dist, _oracle(sf.root))
    assert _checksums(dist) == _checksums(local)
    # provenance identical up to the build time
    pd, pl = _provenance(dist), _provenance(local)
    for k in pl:
        assert {**pd[k], "built_at": None} == {**pl[k], "built_at": None}, k
    # one part per batch of 3 consecutive keys: 3 parts
    with open_store(dist) as st:
        assert st.info()["parts"] == 3
    assert any("2 worker(s)" in n and "3 task(s)" in n for n in notes)
    assert [e.done for e in events] == sorted(e.done for e in events)
    assert events[-1].final and events[-1].done == 8 and events[-1].total == 8
    assert "8 built" in s.as_text()
    assert verify_store(dist, sources=sf.root).ok
    # up to date: a rerun submits nothing
    again = _dask(sf, dist, cluster)
    assert again.built == 0 and again.skipped == 8


def test_dask_build_into_a_file_url(sf, tmp_path, cluster):
    """Worker processes write parts to a file:// URL (the local backend underneath)."""
    local = tmp_path / "local.zarr"
    build(sf.root, local, dataset="sceneflow", workers=1)
    url = (tmp_path / "u.zarr").as_uri()
    s = build(sf.root.as_uri(), url, dataset="sceneflow", executor="dask",
              scheduler=cluster.scheduler_address, batch_size=4)
    assert s.built == 8 and s.executor == "dask" and s.store == str(tmp_path / "u.zarr")
    _assert_equal_stores(tmp_path / "u.zarr", local)
    with open_store(url) as st:
        assert st.info()["parts"] == 2


def test_changed_and_touched_sources_on_dask(sf, tmp_path, cluster):
    store = tmp_path / "s.zarr"
    _dask(sf, store, cluster)
    keys = sf.keys(view="left")
    changed, touched = keys[2], keys[5]
    d = sf.arrays[changed].copy()
    d[:, :10] += 40.0
    gtcompile.io.write_pfm(sf.path(changed), d)
    st = os.stat(sf.path(touched))
    os.utime(sf.path(touched), ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    s = _dask(sf, store, cluster, batch_size=2)
    assert (s.built, s.rebuilt, s.refreshed, s.skipped) == (0, 1, 1, 6)
    _assert_matches(store, _oracle(sf.root))
    assert _provenance(store)[touched]["mtime_ns"] == os.stat(sf.path(touched)).st_mtime_ns
    assert verify_store(store, sources=sf.root).ok


# ------------------------------------------------------------------ worker death
def test_worker_killed_mid_task_is_survived(sf, tmp_path, cluster):
    """The first worker to finish writing a part is SIGKILLed before its task
    returns: that attempt's part is written but never committed. dask reruns the
    task; the build completes, equals the oracle, verifies, and the dead attempt's
    part is garbage-collected."""
    from distributed import Client

    marker = tmp_path / "killed-once"

    def install(marker=str(marker)):  # runs in each worker process
        import os as _os
        import signal as _signal

        import gtcompile.store as gs

        real = getattr(gs, "_gt_real_write_part", gs.write_part)
        gs._gt_real_write_part = real

        def write_then_die(*a, **k):
            info = real(*a, **k)
            try:
                fd = _os.open(marker, _os.O_CREAT | _os.O_EXCL | _os.O_WRONLY)
            except FileExistsError:
                return info
            _os.write(fd, info.name.encode())
            _os.close(fd)
            _os.kill(_os.getpid(), _signal.SIGKILL)

        gs.write_part = write_then_die

    def uninstall():
        import gtcompile.store as gs

        real = getattr(gs, "_gt_real_write_part", None)
        if real is not None:
            gs.write_part = real

    store = tmp_path / "s.zarr"
    with Client(cluster.scheduler_address) as client:
        client.run(install)
        try:
            s = _dask(sf, store, cluster, batch_size=1)
        finally:
            client.wait_for_workers(2, timeout=60)
            client.run(uninstall)
    assert marker.exists(), "no worker was killed: the test did not test anything"
    dead_part = marker.read_text()
    assert s.built == 8 and not s.failed
    _assert_matches(store, _oracle(sf.root))
    assert verify_store(store, sources=sf.root).ok
    with open_store(store) as st:
        live = set(st._state["parts"])
    on_disk = {p.name for p in (store / "parts").iterdir() if p.is_dir()}
    assert dead_part not in live and dead_part not in on_disk
    assert on_disk == live
    assert not any((store / ".staging").iterdir()) if (store / ".staging").exists() else True


def test_killed_worker_process_is_survived(sf, tmp_path, cluster):
    """A worker process killed from outside while the build runs (tasks queued on it
    are rescheduled)."""
    from distributed import Client

    killed = []

    def kill_busy_worker(ev):
        if killed:
            return
        with Client(cluster.scheduler_address) as c:
            busy = [w for w, tasks in c.processing().items() if tasks]
            if busy:
                pid = c.run(os.getpid, workers=[busy[0]])[busy[0]]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

    store = tmp_path / "s.zarr"
    try:
        s = _dask(sf, store, cluster, batch_size=1, progress=kill_busy_worker)
    finally:
        with Client(cluster.scheduler_address) as c:
            c.wait_for_workers(2, timeout=60)
    assert s.built == 8
    _assert_matches(store, _oracle(sf.root))
    assert verify_store(store).ok


# ------------------------------------------------------------------- resumability
class _Interrupt(Exception):
    pass


def test_interrupted_dask_build_resumes(sf, tmp_path, cluster):
    store = tmp_path / "s.zarr"

    def stop_after_first(ev):
        if ev.done >= 2 and not ev.final:
            raise _Interrupt()

    with pytest.raises(_Interrupt):
        _dask(sf, store, cluster, batch_size=2, progress=stop_after_first)
    with open_store(store) as st:
        committed = st.keys()
    assert 2 <= len(committed) < 8  # the first part is committed, not everything
    expected = _oracle(sf.root)
    got = _tables(store)
    for k in committed:
        assert _same(got[k], expected[k])
    s = _dask(sf, store, cluster, batch_size=2)  # the lock was released
    assert s.skipped == len(committed) and s.built == 8 - len(committed)
    _assert_matches(store, expected)
    assert verify_store(store, sources=sf.root).ok
    on_disk = {p.name for p in (store / "parts").iterdir() if p.is_dir()}
    with open_store(store) as st:
        assert on_disk == set(st._state["parts"])


def test_interrupted_local_build_resumes_on_dask_and_back(sf, tmp_path, cluster):
    store = tmp_path / "s.zarr"
    keys = sf.keys(view="left")
    p = TableParams()
    with open_store(store, "a", params=p) as w:  # a "local build" that saved 3 samples
        for k in keys[:3]:
            s = [x for x in discover(sf.root, "sceneflow") if x.key == k][0]
            from gtcompile.build import process_sample
            r = process_sample(s, p, root=sf.root)
            w.put(k, r.table, r.provenance)
    s = _dask(sf, store, cluster)
    assert s.skipped == 3 and s.built == 5
    _assert_matches(store, _oracle(sf.root))
    s = build(sf.root, store, dataset="sceneflow", workers=1)
    assert s.skipped == 8 and s.built == 0


# ---------------------------------------------------------------------- failures
def test_keep_going_records_corrupt_file_on_dask(sf, tmp_path, cluster):
    store = tmp_path / "s.zarr"
    keys = sf.keys(view="left")
    bad = [keys[1], keys[6]]
    for k in bad:
        _corrupt(sf.path(k))
    s = _dask(sf, store, cluster, keep_going=True, batch_size=3)
    assert sorted(k for k, _ in s.failed) == bad
    assert all(str(sf.path(k)) in m for k, m in s.failed)
    assert s.built == 6
    with open_store(store) as st:
        f = st.failures()
    assert sorted(f) == bad and all(str(sf.path(k)) in f[k] for k in bad)
    _assert_matches(store, _oracle(sf.root))
    # the local executor records the same
    local = tmp_path / "local.zarr"
    sl = build(sf.root, local, dataset="sceneflow", workers=1, keep_going=True)
    assert sorted(sl.failed) == sorted(s.failed)
    _assert_equal_stores(store, local)
    # fixed sources are built by the next run, and their failure records go
    for k in bad:
        gtcompile.io.write_pfm(sf.path(k), sf.arrays[k])
    s = _dask(sf, store, cluster)
    assert s.built == 2 and s.skipped == 6
    with open_store(store) as st:
        assert st.failures() == {}
    _assert_matches(store, _oracle(sf.root))


@pytest.mark.parametrize("batch_size", [1, 3])
def test_corrupt_file_without_keep_going_stops_the_dask_build(sf, tmp_path, cluster,
                                                              batch_size):
    """Exactly the samples before the broken one (in key order) are saved, as by a
    local build, whatever the batches (3: the broken one is in the middle of one)."""
    store = tmp_path / "s.zarr"
    keys = sf.keys(view="left")
    bad = keys[4]
    _corrupt(sf.path(bad))
    with pytest.raises(BuildError) as e:
        _dask(sf, store, cluster, batch_size=batch_size)
    assert str(sf.path(bad)) in str(e.value) and "--keep-going" in str(e.value)
    assert "the 4 samples built before it are saved" in str(e.value)
    got = _tables(store)
    assert sorted(got) == keys[:4]
    local = tmp_path / "local.zarr"
    with pytest.raises(BuildError):
        build(sf.root, local, dataset="sceneflow", workers=2)
    assert sorted(_tables(local)) == sorted(got)
    expected = _oracle(sf.root)
    for k in got:
        assert _same(got[k], expected[k])
    # the store is usable: the next writer opens it and cleans cancelled attempts
    gtcompile.io.write_pfm(sf.path(bad), sf.arrays[bad])
    s = _dask(sf, store, cluster)
    assert s.skipped == len(got) and s.built == 8 - len(got)
    _assert_matches(store, _oracle(sf.root))
    on_disk = {p.name for p in (store / "parts").iterdir() if p.is_dir()}
    with open_store(store) as st:
        assert on_disk == set(st._state["parts"])


def test_orphan_part_written_during_build_is_discarded(sf, tmp_path, cluster):
    """A part written (by a 'zombie' attempt) but never committed is removed at the
    end of the build and never becomes visible."""
    store = tmp_path / "s.zarr"
    zombie = []

    def write_zombie(ev):
        if not zombie:
            t = gtcompile.window_modes(sf.arrays[sf.keys()[0]])
            zombie.append(write_part(str(store), "zombie", [("zombie.pfm", t, {})],
                                     TableParams()).name)

    s = _dask(sf, store, cluster, batch_size=2, progress=write_zombie)
    assert s.built == 8
    with open_store(store) as st:
        assert "zombie.pfm" not in st and zombie[0] not in st._state["parts"]
    assert not (store / "parts" / zombie[0]).exists()


def test_bad_arguments(sf, tmp_path, cluster):
    with pytest.raises(BuildError, match="batch_size"):
        _dask(sf, tmp_path / "s.zarr", cluster, batch_size=0)
    with pytest.raises(BuildError, match="scheduler"):
        build_dask(sf.root, tmp_path / "s.zarr", dataset="sceneflow", scheduler=3.5)
    with pytest.raises(BuildError, match="scheduler"):
        build_dask(sf.root, tmp_path / "s.zarr", dataset="sceneflow", scheduler="  ")
    assert not (tmp_path / "s.zarr").exists()
    # dry run: plans, starts nothing, writes nothing
    s = _dask(sf, tmp_path / "s.zarr", cluster, dry_run=True)
    assert s.dry_run and len(s.plan["new"]) == 8 and not (tmp_path / "s.zarr").exists()


def test_default_batch_size():
    assert default_batch_size(0, 4) == 1
    assert default_batch_size(200, 2) == 25      # 4 tasks per thread
    assert default_batch_size(7, 2) == 1
    assert default_batch_size(40000, 8) == 256   # capped at a full part
    assert default_batch_size(40000, 1000) == 96  # the file budget: 417 parts at most
    for n in (1, 9, 100, 1001, 40000):
        for t in (1, 2, 3, 16, 500):
            b = default_batch_size(n, t)
            parts = -(-n // b)
            assert 1 <= b <= 256
            assert 2 * parts + 4 <= n / 50 + 40 or b == 256, (n, t, b)  # file budget
            # the smallest batch within the budget that cuts n samples into at most
            # 4 tasks per thread
            assert b == 256 or b * 4 * t >= n, (n, t, b)
            assert b == 1 or (b - 1) * 4 * t < n or 2 * -(-n // (b - 1)) + 4 > n / 50 + 40


# --------------------------------------------------------------------------- CLI
def test_cli_build_with_dask_executor(sf, tmp_path, cluster):
    import json

    from click.testing import CliRunner

    from gtcompile_cli.main import main

    store = tmp_path / "cli.zarr"
    r = CliRunner().invoke(main, ["build", str(sf.root), "-o", str(store), "--executor",
                                  "dask", "--scheduler", cluster.scheduler_address,
                                  "--batch-size", "4", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.stdout)
    assert d["samples"]["built"] == 8 and d["workers"] == 2
    assert "Dask: 2 worker(s)" in r.stderr and "2 task(s)" in r.stderr
    assert "[build]" in r.stderr and "8/8 maps" in r.stderr
    _assert_matches(store, _oracle(sf.root))
    # keep-going over the CLI: exit 1, the failure named, the rest built
    bad = sf.keys(view="left")[3]
    _corrupt(sf.path(bad))
    r = CliRunner().invoke(main, ["build", str(sf.root), "-o", str(tmp_path / "k.zarr"),
                                  "--executor", "dask", "--scheduler",
                                  cluster.scheduler_address, "--keep-going", "-q"])
    assert r.exit_code == 1 and str(sf.path(bad)) in r.output
    with open_store(tmp_path / "k.zarr") as st:
        assert len(st) == 7 and list(st.failures()) == [bad]


@pytest.mark.parametrize("args, message", [
    (["--scheduler", "tcp://127.0.0.1:1"], "--scheduler needs --executor dask"),
    (["--batch-size", "4"], "--batch-size needs --executor dask"),
    (["--executor", "dask", "--scheduler", "tcp://127.0.0.1:1", "--workers", "2"],
     "--workers"),
    (["--executor", "spark"], "'spark' is not one of"),
])
def test_cli_executor_usage_errors(sf, tmp_path, args, message):
    from click.testing import CliRunner

    from gtcompile_cli.main import main

    r = CliRunner().invoke(main, ["build", str(sf.root), "-o", str(tmp_path / "s.zarr"),
                                  *args])
    assert r.exit_code == 2 and message in r.output, r.output
    assert not (tmp_path / "s.zarr").exists()


def test_unreachable_or_malformed_scheduler(sf, tmp_path, monkeypatch):
    import gtcompile.distributed as gd

    monkeypatch.setattr(gd, "CONNECT_TIMEOUT", 1.0)
    with pytest.raises(BuildError, match=r"cannot connect to the Dask scheduler "
                                         r"'tcp://127.0.0.1:1' within 1 s"):
        build_dask(sf.root, tmp_path / "s.zarr", dataset="sceneflow",
                   scheduler="tcp://127.0.0.1:1")
    with pytest.raises(BuildError, match="not a Dask scheduler address"):
        build_dask(sf.root, tmp_path / "s.zarr", dataset="sceneflow", scheduler="bogus://x")
    assert not (tmp_path / "s.zarr").exists()  # nothing is created before connecting
