"""gtcompile.build: the store a build writes must equal clustering every discovered
sample directly (the oracle below), whatever the backend, worker count or history
of reruns, touches, changes, removals and failures."""
from __future__ import annotations

import datetime
import hashlib
import importlib
import io
import os
import pickle
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import xxhash

import gtcompile
gbuild = importlib.import_module("gtcompile.build")  # the module (gtcompile.build is the function)
from gtcompile.datasets import discover, load_disparity
from gtcompile.errors import BuildError, DatasetLayoutError, StoreLockedError
from gtcompile.progress import ProgressEvent, ProgressPrinter, format_duration
from gtcompile.store import open_store
from gtcompile.table import TableParams

from stored import same_table
from fake_helpers import FakeHelper
from fake_trees import (fake_disparity, make_eth3d, make_kitti2012, make_kitti2015,
                        make_middlebury, make_sceneflow)

FORMATS = ["zarr", "hdf5"]
SUFFIX = {"zarr": ".zarr", "hdf5": ".h5"}


# ----------------------------------------------------------------------- oracle
def oracle_tables(root, dataset="sceneflow", params=TableParams(), **discover_kw):
    """Slow, obviously right: discover, load and cluster every sample one by one."""
    out = {}
    for s in discover(root, dataset, **discover_kw):
        t = gtcompile.window_modes(load_disparity(s), window=params.window, eps=params.eps,
                                   min_pts=params.min_pts, max_disp=params.max_disp,
                                   semantics=params.semantics)
        out[s.key] = t
    return out


def store_tables(path):
    s = open_store(path, mode="r")
    try:
        return {k: s[k] for k in s.keys()}
    finally:
        getattr(s, "close", lambda: None)()


def assert_store_equals(path, expected):
    got = store_tables(path)
    assert sorted(got) == sorted(expected)
    for k in expected:
        assert same_table(got[k], expected[k]), k


def provenance(path):
    s = open_store(path, mode="r")
    try:
        return dict(s.provenance_all())
    finally:
        getattr(s, "close", lambda: None)()


def failures(path):
    s = open_store(path, mode="r")
    try:
        f = s.failures()
        return dict(f) if isinstance(f, dict) else {k: m for k, m in f}
    finally:
        getattr(s, "close", lambda: None)()


@pytest.fixture
def sf(tmp_path):
    """A small SceneFlow tree: 8 left maps (FT3D TRAIN/TEST, Driving, Monkaa)."""
    return make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)


def _build(tree, store, **kw):
    kw.setdefault("workers", 1)
    kw.setdefault("dataset", tree.dataset)
    return gbuild.build(tree.root, store, **kw)


class _NoClustering:
    """Patch that fails the test if anything gets clustered or even loaded."""

    def __init__(self, monkeypatch):
        import gtcompile.cluster as cl
        import gtcompile.datasets as ds

        def boom(*a, **k):
            raise AssertionError("clustering/loading happened on an up-to-date build")

        monkeypatch.setattr(cl, "window_modes", boom)
        monkeypatch.setattr(cl, "window_modes_tallied", boom)
        monkeypatch.setattr(cl, "window_modes_rows", boom)  # what a build calls
        monkeypatch.setattr(ds, "load_disparity", boom)


# --------------------------------------------------------------- basic correctness
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("whole", [True, False], ids=["read-once", "streamed-hash"])
def test_build_equals_oracle_and_records_provenance(sf, tmp_path, fmt, whole, monkeypatch):
    if not whole:  # sources above the read-once size are hashed in a separate pass
        monkeypatch.setattr(importlib.import_module("gtcompile.pipeline.sample"), "_READ_WHOLE", 0)
    store = tmp_path / f"s{SUFFIX[fmt]}"
    summary = _build(sf, store)
    expected = oracle_tables(sf.root)
    assert summary.built == len(expected) == 8
    assert summary.format == fmt
    assert_store_equals(store, expected)

    prov = provenance(store)
    for k, t in expected.items():
        p = prov[k]
        path = sf.path(k)
        st = os.stat(path)
        assert p["source"] == k
        assert (p["size"], p["mtime_ns"]) == (st.st_size, st.st_mtime_ns)
        assert p["hash_algorithm"] == "xxh3-128" and "sha256" not in p
        assert p["hash"] == xxhash.xxh3_128_hexdigest(path.read_bytes())
        assert p["gtcompile_version"] == gtcompile.__version__
        assert p["params"] == TableParams().to_dict()
        when = datetime.datetime.fromisoformat(p["built_at"])
        assert when.utcoffset() == datetime.timedelta(0)
        assert abs((datetime.datetime.now(datetime.timezone.utc) - when).total_seconds()) < 600
        assert p["sample"]["subset"] == sf.meta[k]["subset"]

    # summary statistics against the oracle tables
    pix = sum(t.valid.size for t in expected.values())
    nm = np.concatenate([t.num_modes().ravel() for t in expected.values()])
    hist = [int((nm == 1).sum()), int((nm == 2).sum()), int((nm == 3).sum()),
            int((nm >= 4).sum())]
    assert summary.pixels == pix
    assert summary.valid_pixels == int((nm > 0).sum())
    assert summary.k_hist == hist
    assert hist[1] > 0  # the fake trees have multi-modal borders
    assert summary.multimodal_share == pytest.approx(sum(hist[1:]) / (nm > 0).sum())
    assert summary.bytes_on_disk > 0
    d = summary.to_dict()
    assert d["samples"]["built"] == 8 and d["k_hist"]["2"] == hist[1]
    assert "8 built" in summary.as_text()


def test_other_layouts_and_params(tmp_path):
    kitti = make_kitti2015(tmp_path / "k15", n=2, views=("left", "right"))
    p = TableParams(window=(3, 9), eps=2.0)
    s = gbuild.build(kitti.root, tmp_path / "k.zarr", dataset="kitti2015", window="3x9",
                     eps=2.0, views=("left", "right"), workers=1)
    assert s.built == 4
    assert_store_equals(tmp_path / "k.zarr",
                        oracle_tables(kitti.root, "kitti2015", p, views=("left", "right")))
    mb = make_middlebury(tmp_path / "mb", views=("left",))
    gbuild.build(mb.root, tmp_path / "mb.h5", dataset="middlebury", workers=1,
                 semantics="reference", max_disp=None)
    assert_store_equals(tmp_path / "mb.h5", oracle_tables(
        mb.root, "middlebury", TableParams(semantics="reference", max_disp=None)))


@pytest.mark.parametrize("maker,name", [
    (lambda r: make_sceneflow(r, n=1, with_images=False), "sceneflow"),
    (lambda r: make_kitti2015(r, n=1), "kitti2015"),
    (lambda r: make_kitti2012(r, n=1), "kitti2012"),
    (lambda r: make_middlebury(r, views=("left",)), "middlebury"),
    (lambda r: make_eth3d(r, style="split"), "eth3d"),
])
def test_detect_dataset(tmp_path, maker, name):
    tree = maker(tmp_path / "root")
    assert gbuild.detect_dataset(tree.root) == name


def test_detect_dataset_refuses_to_guess(tmp_path):
    make_eth3d(tmp_path / "flat", style="flat")  # disp0GT.pfm scenes: MiddEval3 or ETH3D?
    with pytest.raises(DatasetLayoutError, match="pass --dataset"):
        gbuild.detect_dataset(tmp_path / "flat")
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        gbuild.detect_dataset(tmp_path / "nope")


def test_store_format_from_suffix():
    assert gbuild.store_format("a.h5") == gbuild.store_format("a.HDF5") == "hdf5"
    assert gbuild.store_format("a.zarr") == gbuild.store_format("a") == "zarr"
    assert gbuild.store_format("a.h5", "zarr") == "zarr"
    with pytest.raises(ValueError, match="format"):
        gbuild.store_format("a", "npz")


def test_process_sample_is_pure_and_picklable(sf):
    s = discover(sf.root, "sceneflow")[0]
    p = TableParams()
    r = gbuild.process_sample(s, p, root=sf.root)
    r2 = pickle.loads(pickle.dumps(r))
    assert r2.ok and r2.table is not None and r2.table.disparity is None
    assert same_table(r2.table, oracle_tables(sf.root)[s.key])
    again = gbuild.process_sample(s, p, root=sf.root)
    assert same_table(again.table, r.table) and again.provenance["hash"] == r.provenance["hash"]
    # a matching content hash short-cuts to a provenance refresh
    ref = gbuild.process_sample(s, p, root=sf.root, expect_hash=("xxh3-128", r.provenance["hash"]))
    assert ref.refreshed and ref.table is None
    # so does a format 3.0 record (sha256), and the refresh records this version's hash
    sha = hashlib.sha256(open(s.path, "rb").read()).hexdigest()
    ref = gbuild.process_sample(s, p, root=sf.root, expect_hash=("sha256", sha))
    assert ref.refreshed and ref.provenance["hash"] == r.provenance["hash"]
    assert not gbuild.process_sample(s, p, root=sf.root, expect_hash=("sha256", "0" * 64)).refreshed


# ------------------------------------------------------------ reruns and changes
def test_rerun_does_no_clustering_and_imports_no_numba(sf, tmp_path, monkeypatch):
    store = tmp_path / "s.zarr"
    _build(sf, store)
    with monkeypatch.context() as m:
        _NoClustering(m)
        s = _build(sf, store)
    assert (s.built, s.rebuilt, s.refreshed, s.skipped) == (0, 0, 0, 8)
    assert "up to date" in s.as_text()
    # a fresh process checking a complete store never imports numba (or torch)
    code = textwrap.dedent(f"""
        import sys
        from gtcompile.build import build
        s = build({str(sf.root)!r}, {str(store)!r}, dataset="sceneflow")
        assert s.skipped == 8 and s.built == 0, s.to_dict()
        print(sorted(m for m in ("numba", "torch") if m in sys.modules))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_changed_touched_and_removed_sources(sf, tmp_path, monkeypatch):
    store = tmp_path / "s.zarr"
    _build(sf, store)
    keys = sf.keys(view="left")
    changed, touched, removed = keys[0], keys[1], keys[2]
    # new content (same size), new mtime
    gtcompile.io.write_pfm(sf.path(changed), fake_disparity((24, 48), seed=99))
    # same content, new mtime
    st = os.stat(sf.path(touched))
    os.utime(sf.path(touched), ns=(st.st_atime_ns, st.st_mtime_ns + 5_000_000_000))
    sf.remove(removed)

    dry = _build(sf, store, dry_run=True)
    assert dry.plan["changed"] == sorted([changed, touched])
    assert dry.plan["missing"] == [removed]
    assert len(dry.plan["up_to_date"]) == 5 and dry.plan["new"] == []

    calls = []
    real = gtcompile.cluster.window_modes_rows  # what a build calls
    monkeypatch.setattr(gtcompile.cluster, "window_modes_rows",
                        lambda d, **kw: calls.append(1) or real(d, **kw))
    warned = []
    s = _build(sf, store, warn=warned.append)
    assert (s.rebuilt, s.refreshed, s.built, s.skipped) == (1, 1, 0, 5)
    assert len(calls) == 1  # the touched file was hashed, not re-clustered
    assert s.missing == [removed] and s.pruned == []
    assert any("--prune" in w for w in warned)
    expected = oracle_tables(sf.root)
    got = store_tables(store)
    assert same_table(got[changed], expected[changed])
    assert removed in got  # kept until --prune
    prov = provenance(store)
    assert prov[touched]["mtime_ns"] == os.stat(sf.path(touched)).st_mtime_ns
    assert prov[changed]["hash"] == xxhash.xxh3_128_hexdigest(sf.path(changed).read_bytes())

    s = _build(sf, store, prune=True)
    assert s.pruned == [removed] and s.missing == [] and s.skipped == 7
    assert_store_equals(store, expected)
    s = _build(sf, store)
    assert (s.built, s.rebuilt, s.refreshed, s.skipped, s.missing) == (0, 0, 0, 7, [])


def test_new_sources_are_added(sf, tmp_path):
    store = tmp_path / "s.h5"
    _build(sf, store, split="train")
    s = _build(sf, store)  # all = train + the test samples
    assert s.built == 2 and s.skipped == 6
    assert_store_equals(store, oracle_tables(sf.root))


def test_prune_leaves_samples_outside_the_selection_alone(sf, tmp_path):
    store = tmp_path / "s.zarr"
    _build(sf, store)
    s = _build(sf, store, split="train", prune=True)
    assert (s.other, s.pruned, s.missing, s.skipped) == (2, [], [], 6)
    assert "2 other samples" in s.as_text()
    assert_store_equals(store, oracle_tables(sf.root))


def test_params_mismatch_refused_unless_overwrite(sf, tmp_path):
    store = tmp_path / "s.zarr"
    _build(sf, store)
    with pytest.raises(BuildError) as e:
        _build(sf, store, eps=2.0)
    msg = str(e.value)
    assert "eps=3" in msg and "eps=2" in msg and "--overwrite" in msg
    with pytest.raises(BuildError):
        _build(sf, store, window=(3, 9), dry_run=True)
    s = _build(sf, store, eps=2.0, overwrite=True)
    assert s.built == 8
    assert_store_equals(store, oracle_tables(sf.root, params=TableParams(eps=2.0)))


def test_same_tables_whatever_the_worker_count(sf, tmp_path):
    a, b = tmp_path / "w1.zarr", tmp_path / "w2.zarr"
    _build(sf, a, workers=1)
    s = _build(sf, b, workers=2)
    assert s.workers == 2 and s.built == 8
    ta, tb = store_tables(a), store_tables(b)
    assert sorted(ta) == sorted(tb)
    for k in ta:
        assert same_table(ta[k], tb[k]), k
    pa, pb = provenance(a), provenance(b)
    assert {k: p["hash"] for k, p in pa.items()} == {k: p["hash"] for k, p in pb.items()}


def test_dry_run_writes_nothing(sf, tmp_path):
    store = tmp_path / "s.zarr"
    s = _build(sf, store, dry_run=True)
    assert not store.exists()
    assert s.plan["new"] == sf.keys(view="left") and s.dry_run
    assert "nothing written" in s.as_text()


# ------------------------------------------------------------------ bad input
def _corrupt(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])  # truncated PFM


def test_corrupt_source_fails_with_path_and_keeps_earlier_samples(sf, tmp_path):
    store = tmp_path / "s.zarr"
    keys = sf.keys(view="left")
    bad = keys[4]
    _corrupt(sf.path(bad))
    with pytest.raises(BuildError) as e:
        _build(sf, store)
    assert str(sf.path(bad)) in str(e.value) and "--keep-going" in str(e.value)
    got = store_tables(store)
    assert sorted(got) == keys[:4]  # plan order is key order; the ones before are saved
    expected = {k: t for k, t in oracle_tables_safe(sf.root).items()}
    for k in got:
        assert same_table(got[k], expected[k])


def oracle_tables_safe(root):
    out = {}
    for s in discover(root, "sceneflow"):
        try:
            out[s.key] = gtcompile.window_modes(load_disparity(s))
        except gtcompile.DisparityReadError:
            pass
    return out


@pytest.mark.parametrize("workers", [1, 2])
def test_keep_going_records_failures(sf, tmp_path, workers):
    store = tmp_path / "s.h5"
    keys = sf.keys(view="left")
    bad = [keys[1], keys[6]]
    for k in bad:
        _corrupt(sf.path(k))
    s = _build(sf, store, keep_going=True, workers=workers)
    assert [k for k, _ in s.failed] == bad
    assert all(str(sf.path(k)) in m for (k, m) in s.failed)
    assert s.built == 6
    f = failures(store)
    assert sorted(f) == bad and all(str(sf.path(k)) in str(f[k]) for k in bad)
    assert_store_equals(store, oracle_tables_safe(sf.root))
    # fixing the files and rerunning builds exactly them
    for k in bad:
        gtcompile.io.write_pfm(sf.path(k), sf.arrays[k])
    s = _build(sf, store)
    assert s.built == 2 and s.skipped == 6
    assert_store_equals(store, oracle_tables(sf.root))


def test_empty_map_builds_empty_table_with_warning(tmp_path):
    root = tmp_path / "g"
    root.mkdir()
    gtcompile.io.write_pfm(root / "a.pfm", fake_disparity((16, 32), 1))
    gtcompile.io.write_pfm(root / "empty.pfm", np.full((16, 32), np.nan, np.float32))
    warned = []
    s = gbuild.build(root, tmp_path / "s.zarr", dataset="glob", pattern="*.pfm", workers=1,
                     warn=warned.append)
    assert s.built == 2 and s.empty == ["empty.pfm"]
    assert any("empty.pfm" in w and "no valid pixel" in w for w in warned)
    t = store_tables(tmp_path / "s.zarr")["empty.pfm"]
    assert t.shape == (16, 32) and not t.valid.any() and t.num_kept == 0


def test_sparse_and_max_disp_warnings(tmp_path):
    kitti = make_kitti2015(tmp_path / "k", n=1, views=("left",))
    warned = []
    gbuild.build(kitti.root, tmp_path / "k.zarr", dataset="kitti2015", workers=1,
                 warn=warned.append)
    assert any("3x9" in w and "sparse" in w for w in warned)
    warned.clear()
    gbuild.build(kitti.root, tmp_path / "k3.zarr", dataset="kitti2015", window=(3, 9),
                 workers=1, warn=warned.append)
    assert warned == []

    root = tmp_path / "big"
    root.mkdir()
    d = fake_disparity((20, 40), 2) + 165.0  # ~170-215 px: a good share >= 192
    share = float(((d >= 192) & np.isfinite(d)).mean())
    assert share > 0.01
    gtcompile.io.write_pfm(root / "big.pfm", d)
    s = gbuild.build(root, tmp_path / "b.zarr", dataset="glob", pattern="*.pfm", workers=1,
                     warn=warned.append)
    assert s.over_max == int((d >= 192).sum())
    msgs = [w for w in warned if "max_disp" in w]
    assert len(msgs) == 1 and f"{100 * share:.1f}%" in msgs[0]
    warned.clear()
    gbuild.build(root, tmp_path / "b2.zarr", dataset="glob", pattern="*.pfm", workers=1,
                 max_disp=None, warn=warned.append)
    assert not [w for w in warned if "max_disp" in w]


def test_missing_root_and_bad_parameters(tmp_path):
    with pytest.raises(DatasetLayoutError, match="does not exist"):
        gbuild.build(tmp_path / "nope", tmp_path / "s.zarr", dataset="sceneflow")
    with pytest.raises(BuildError, match="window"):
        gbuild.build(tmp_path, tmp_path / "s.zarr", dataset="sceneflow", window=(2, 9))
    with pytest.raises(BuildError, match="workers"):
        gbuild.build(tmp_path, tmp_path / "s.zarr", dataset="sceneflow", workers=0)
    assert not (tmp_path / "s.zarr").exists()


def test_unwritable_output(sf, tmp_path, monkeypatch):
    import errno

    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            with pytest.raises(BuildError, match="cannot write store"):
                _build(sf, ro / "s.zarr")
        finally:
            ro.chmod(0o755)
    if os.path.isdir("/sys/kernel"):  # a real file system that refuses new entries
        with pytest.raises((BuildError, gtcompile.StoreError), match="s.zarr"):
            _build(sf, "/sys/kernel/gtcompile-test/s.zarr")
    import gtcompile.store as gs

    def refuse(path, *a, **k):
        raise OSError(errno.EROFS, "Read-only file system", str(path))

    with monkeypatch.context() as m:
        m.setattr(gs, "open_store", refuse)
        with pytest.raises(BuildError, match="read-only file system"):
            _build(sf, tmp_path / "x.zarr")


def test_disk_full_keeps_committed_samples(sf, tmp_path, monkeypatch):
    import errno
    import gtcompile.store as gs

    store = tmp_path / "s.zarr"
    real_open = gs.open_store

    class Full:
        def __init__(self, w):
            self.w, self.n = w, 0

        def _count(self):
            self.n += 1
            if self.n == 4:
                raise OSError(errno.ENOSPC, "No space left on device")

        def put(self, *a):
            self._count()
            return self.w.put(*a)

        def put_encoded(self, *a):  # what the build calls: workers encode
            self._count()
            return self.w.put_encoded(*a)

        def __getattr__(self, name):
            return getattr(self.w, name)

    def opener(path, mode="r", **kw):
        w = real_open(path, mode=mode, **kw)
        return Full(w) if mode == "a" else w

    monkeypatch.setattr(gs, "open_store", opener)
    with pytest.raises(BuildError, match="no space left"):
        _build(sf, store, flush_every=1)
    monkeypatch.setattr(gs, "open_store", real_open)
    assert len(store_tables(store)) == 3
    s = _build(sf, store)
    assert s.built == 5
    assert_store_equals(store, oracle_tables(sf.root))


# ------------------------------------------------------------------- locking
_HOLD = textwrap.dedent("""
    import sys, time
    from gtcompile.store import open_store
    from gtcompile.table import TableParams
    w = open_store(sys.argv[1], mode="a", params=TableParams(), format=sys.argv[2])
    print("locked", flush=True)
    time.sleep(120)
""")


def _holder(store, fmt):
    p = subprocess.Popen([sys.executable, "-c", _HOLD, str(store), fmt],
                         stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "locked"
    return p


@pytest.mark.parametrize("fmt", FORMATS)
def test_live_lock_refused_stale_lock_ok(sf, tmp_path, fmt):
    store = tmp_path / f"s{SUFFIX[fmt]}"
    p = _holder(store, fmt)
    try:
        with pytest.raises(StoreLockedError):
            _build(sf, store)
    finally:
        p.kill()  # SIGKILL: the lock is left behind by a dead process
        p.wait()
    s = _build(sf, store)
    assert s.built == 8
    assert_store_equals(store, oracle_tables(sf.root))


def test_a_locked_store_stops_the_early_compile_helper(sf, tmp_path, monkeypatch):
    """A first run's compile helper starts before the build opens the store: where
    the store then refuses the build (locked by a live writer), the helper is
    stopped, not left compiling after the error."""
    from gtcompile import jit

    started = []

    def fake_start(code, check=True):
        started.append(FakeHelper())
        return started[-1]

    monkeypatch.setattr(jit, "start_helper", fake_start)
    monkeypatch.setattr(jit, "helper_slots", lambda: 1)
    monkeypatch.setattr(jit, "_ready", set())  # as in a fresh process
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "no-stamps"))  # a first run
    store = tmp_path / "s.zarr"
    p = _holder(store, "zarr")
    try:
        with pytest.raises(StoreLockedError):
            _build(sf, store)
    finally:
        p.kill()
        p.wait()
    assert len(started) == 1 and started[0].killed and jit._early == {}


# ------------------------------------------------------------------- progress
class _Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def test_progress_log_mode_every_interval_or_step():
    buf, clock = io.StringIO(), _Clock()
    pr = ProgressPrinter(buf, tty=False, clock=clock, log_interval=10.0, log_step=0.1)
    total = 1000
    for i in range(1, total + 1):
        clock.t = i * 0.05  # 50 s in all: 10% steps (every 5 s) come first
        pr(ProgressEvent(done=i, total=total, pixels=i * 1000, elapsed=clock.t))
    pr(ProgressEvent(done=total, total=total, pixels=total * 1000, elapsed=clock.t, final=True))
    lines = buf.getvalue().splitlines()
    assert len(lines) == 11
    assert lines[0].startswith("[build] 100/1000 maps (10.0%) 20.0 maps/s 0.0 Mpx/s ETA 45s")
    assert "done in 50s" in lines[-1]
    # slow builds: a line every log_interval seconds
    buf, clock = io.StringIO(), _Clock()
    pr = ProgressPrinter(buf, tty=False, clock=clock, log_interval=10.0, log_step=0.1)
    for i in range(1, 31):
        clock.t = i * 1.0
        pr(ProgressEvent(done=i, total=10_000, pixels=0, elapsed=clock.t))
    assert len(buf.getvalue().splitlines()) == 2  # at 11 s and 21 s


def test_progress_bar_mode_throttled_one_line():
    buf, clock = io.StringIO(), _Clock()
    pr = ProgressPrinter(buf, tty=True, clock=clock, min_interval=0.1)
    for i in range(1, 101):
        clock.t = i * 0.01  # 1 s: at most ~10 redraws
        pr(ProgressEvent(done=i, total=100, pixels=i * 518400, elapsed=clock.t))
    pr(ProgressEvent(done=100, total=100, pixels=100 * 518400, elapsed=1.0, final=True))
    out = buf.getvalue()
    assert 5 <= out.count("\r") <= 12
    assert out.endswith("\n") and out.count("\n") == 1
    last = out.rsplit("\r", 1)[1]
    assert "100/100 maps" in last and "51.8 Mpx/s" in last and "|" in last
    assert len(pr.bar_line(ProgressEvent(5, 100, 0, 1.0), width=60)) <= 59


def test_format_duration():
    assert [format_duration(s) for s in (0, 48, 408, 7500, None)] == \
        ["0s", "48s", "6m48s", "2h05m", "?"]


@pytest.mark.parametrize("suffix", [".zarr", ".h5"])
def test_prune_drops_a_failure_record_and_a_source_turned_folder(tmp_path, suffix):
    # a failure record names only its key: once its source was deleted, no build saw
    # it as missing, so --prune left it and verify --sources failed on it for good;
    # a source replaced by a folder counted as "other" (outside the selection)
    root = tmp_path / "r"
    (root / "a").mkdir(parents=True)
    for i in range(3):
        gtcompile.io.write_pfm(root / "a" / f"{i:03d}.pfm", fake_disparity((10, 20), seed=i))
    (root / "a" / "002.pfm").write_bytes(b"PF\n")  # broken: recorded as a failure
    store = tmp_path / f"s{suffix}"
    kw = dict(dataset="glob", pattern="a/*.pfm", workers=1)
    s = gtcompile.build(root, store, keep_going=True, **kw)
    assert s.failed and list(open_store(store).failures()) == ["a/002.pfm"]
    (root / "a" / "002.pfm").unlink()
    (root / "a" / "001.pfm").unlink()
    (root / "a" / "001.pfm").mkdir()
    plan = gbuild.plan_build(root, store, dataset="glob", pattern="a/*.pfm")
    assert sorted(plan.missing) == ["a/001.pfm", "a/002.pfm"] and plan.other == 0
    s = gtcompile.build(root, store, prune=True, **kw)
    assert sorted(s.pruned) == ["a/001.pfm", "a/002.pfm"]
    with open_store(store) as st:
        assert st.keys() == ["a/000.pfm"] and st.failures() == {}


def test_hdf5_consolidation_without_space_says_everything_is_committed(sf, tmp_path,
                                                                         monkeypatch):
    # an HDF5 store that fits once but not twice: every sample is in the sidecar, only
    # the copy into one .h5 fails; "free some space and rerun to resume" (0.4.0) sent
    # the user round the same failure
    import errno
    from gtcompile.errors import StoreError
    from gtcompile.store import _hdf5

    store = tmp_path / "s.h5"
    real = _hdf5.Hdf5Backend._write_main

    def full(self, manifest, dumps, copy_parts):
        if copy_parts:  # consolidating; creating the empty store still works
            raise OSError(errno.ENOSPC, "No space left on device")
        return real(self, manifest, dumps, copy_parts)

    monkeypatch.setattr(_hdf5.Hdf5Backend, "_write_main", full)
    with pytest.raises(StoreError, match=r"every sample is committed, but consolidating "
                                         r"the store into one file failed \(No space left "
                                         r"on device\).*reads correctly as it is"):
        _build(sf, store)
    assert (tmp_path / "s.h5.parts").is_dir()
    assert_store_equals(store, oracle_tables(sf.root))  # all there, from the sidecar
    monkeypatch.setattr(_hdf5.Hdf5Backend, "_write_main", real)
    s = _build(sf, store)  # with the space back: nothing to build, consolidated
    assert s.built == 0 and not (tmp_path / "s.h5.parts").exists()
    assert_store_equals(store, oracle_tables(sf.root))


def test_hdf5_file_size_limit_is_one_line_not_h5py_close_error(tmp_path):
    # a write that hits RLIMIT_FSIZE (EFBIG) used to surface as h5py's RuntimeError
    # from closing the half-written file: a 90-line traceback
    from gtcompile.synthetic import sceneflow_like

    (tmp_path / "a").mkdir()
    for i in range(30):  # ~15 KB of tables each: parts outgrow the limit
        gtcompile.io.write_pfm(tmp_path / "a" / f"{i:03d}.pfm", sceneflow_like(120, 200, seed=i))
    code = ("import resource, sys; resource.setrlimit(resource.RLIMIT_FSIZE, (150000, 150000));"
            "from gtcompile_cli.main import main; sys.argv[0] = 'gtcompile'; main()")
    r = subprocess.run([sys.executable, "-c", code, "build", str(tmp_path), "-o",
                        str(tmp_path / "s.h5"), "--dataset", "glob", "--pattern", "a/*.pfm",
                        "--workers", "1", "-q", "--commit-interval", "0"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and "RuntimeError" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("Error: cannot write store") and "File too large" in last, last
    with open_store(tmp_path / "s.h5") as st:  # what was committed before it is intact
        for k in st.keys():
            st.verify(k)


def test_lock_held_by_a_process_that_has_not_written_its_details(tmp_path):
    # two builds starting at once: the loser read the lock file before the winner
    # wrote its pid, and said "(pid ? on host ?, since ?)"
    import fcntl

    from gtcompile.store._lock import WriteLock

    path = tmp_path / ".lock"
    path.write_bytes(b"")
    fd = os.open(path, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # locked, nothing written
        with pytest.raises(StoreLockedError, match=r"\(a process that took the lock just "
                                                   r"now; lock file .*\.lock\)") as e:
            WriteLock(path, "s.zarr").acquire()
        assert "?" not in str(e.value)
    finally:
        os.close(fd)
    with WriteLock(path, "s.zarr").acquire() as lock:  # free again: taken at once
        assert lock.held


@pytest.mark.parametrize("name", ["s.zarr", "s.h5"])
def test_a_store_inside_its_root_is_never_read_as_its_own_sources(tmp_path, name):
    # with a glob matching everything, the second build used to read the store's
    # manifest as a disparity map ("unknown disparity format")
    import shutil

    (tmp_path / "a").mkdir()
    for i in range(2):
        gtcompile.io.write_pfm(tmp_path / "a" / f"{i}.pfm", fake_disparity((10, 20), seed=i))
    store = tmp_path / name
    everything = dict(dataset="glob", pattern="**/*", workers=1)
    if name == "s.h5":  # the file itself is no match yet; a sidecar left behind is
        (tmp_path / "s.h5.parts").mkdir()
        (tmp_path / "s.h5.parts" / "manifest.json").write_text("{}")
    else:
        assert gtcompile.build(tmp_path, store, **everything).built == 2  # no store yet
    with pytest.raises(DatasetLayoutError, match=rf"source\(s\) are files of the output "
                                                 rf"store .*{name}.*narrow the selection"):
        gtcompile.build(tmp_path, store, **everything)
    shutil.rmtree(tmp_path / "s.h5.parts", ignore_errors=True)
    s = gtcompile.build(tmp_path, store, dataset="glob", pattern="**/*.pfm", workers=1)
    assert s.built + s.skipped == 2


def test_the_first_broken_source_error_counts_in_words(tmp_path):
    (tmp_path / "a").mkdir()
    gtcompile.io.write_pfm(tmp_path / "a" / "0.pfm", fake_disparity((10, 20), seed=1))
    (tmp_path / "a" / "1.pfm").write_bytes(b"PF\n")  # sorted after 0.pfm: one built first
    (tmp_path / "a" / "00.pfm").write_bytes(b"PF\n")
    kw = dict(dataset="glob", workers=1)
    with pytest.raises(BuildError, match=r"\(no sample was built before it; --keep-going"):
        gtcompile.build(tmp_path, tmp_path / "s.zarr", pattern="a/00.pfm", **kw)
    with pytest.raises(BuildError, match=r"\(the 1 sample built before it is saved; "):
        gtcompile.build(tmp_path, tmp_path / "t.zarr", pattern="a/[01].pfm", **kw)
