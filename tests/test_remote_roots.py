"""Dataset roots at fsspec URLs: fake trees copied into ``memory://`` (an in-process
object-store stand-in: no symlinks, no rename) must discover, read, build, rebuild,
prune and verify exactly like the same tree on local disk (the oracle: the local
code, itself tested in test_datasets.py / test_build.py). ``file://`` URLs are local
paths; a Dask cluster of worker processes builds from one, and an in-process cluster
(whose workers share this process's ``memory://``) builds from a memory:// root,
each worker opening the URLs itself."""
from __future__ import annotations

import json
import uuid
from pathlib import Path

import numpy as np
import pytest

fsspec = pytest.importorskip("fsspec")

import gtcompile  # noqa: E402
from gtcompile import io as gio  # noqa: E402
from gtcompile.sources import remote_stamp, same_stamp  # noqa: E402
from gtcompile.build import build, detect_dataset  # noqa: E402
from gtcompile.datasets import discover, load_disparity  # noqa: E402
from gtcompile.errors import BuildError, DatasetLayoutError, DisparityReadError  # noqa: E402
from gtcompile.store import open_store  # noqa: E402

from fake_trees import (fake_disparity, make_eth3d, make_kitti2012, make_kitti2015,  # noqa: E402
                        make_middlebury, make_sceneflow, write_list)

pytestmark = pytest.mark.timeout(120)


# ----------------------------------------------------------------------- helpers
def _upload(fs, local: Path, name: str | None = None) -> str:
    """Copy every file under ``local`` to a fresh memory:// prefix; return its URL."""
    url = f"memory://gtc-roots-{uuid.uuid4().hex[:10]}/{name or local.name}"
    base = "/" + url.split("://", 1)[1]
    n = 0
    for p in sorted(local.rglob("*")):
        if p.is_file():
            fs.pipe(f"{base}/{p.relative_to(local).as_posix()}", p.read_bytes())
            n += 1
    assert n, local
    return url


def _native(url: str) -> str:
    return "/" + url.split("://", 1)[1]


def _rel(p, root) -> str | None:
    if p is None:
        return None
    return Path(p).relative_to(root).as_posix() if not isinstance(p, str) else p


def _fields(store, key):
    """What a table holds, mode-1 means left out (they are the pixel's own ground
    truth, which a store need not keep)."""
    t = store[key]
    first = np.zeros(len(t.mu), bool)
    first[np.asarray(t.offsets)[:-1]] = True
    return (np.asarray(store.num_modes(key)), np.asarray(t.valid), np.asarray(t.index),
            np.asarray(t.offsets), np.asarray(t.count),
            np.asarray(t.mu)[~first].view(np.uint32), t.params)


def _assert_same_store(a, b) -> None:
    with open_store(a) as x, open_store(b) as y:
        assert x.keys() == y.keys() and len(x.keys()) > 0
        for k in x.keys():
            fx, fy = _fields(x, k), _fields(y, k)
            for u, v in zip(fx[:-1], fy[:-1]):
                assert np.array_equal(u, v), k
            assert fx[-1] == fy[-1]


def _trees(tmp):
    """(tree, discover options) of every layout."""
    return [
        (make_sceneflow(tmp / "sf", n=2, size=(16, 32)), dict(views=("left", "right"))),
        (make_sceneflow(tmp / "FlyingThings3D", n=1, size=(16, 32), parts=("FlyingThings3D",),
                        single_part=True, passes=("final",)), dict(split="test")),
        (make_kitti2015(tmp / "k15", n=2, decoy_frame11=True), dict(views=("left", "right"))),
        (make_kitti2015(tmp / "k15n", n=2), dict(kitti_gt="noc")),
        (make_kitti2012(tmp / "k12", n=2), {}),
        (make_middlebury(tmp / "mb"), dict(views=("left", "right"))),
        (make_middlebury(tmp / "trainingH", scenes=("Adirondack",), style="eval3"), {}),
        (make_eth3d(tmp / "eth", style="split"), {}),
        (make_eth3d(tmp / "eth_flat"), {}),
    ]


# --------------------------------------------------------------------- discovery
def test_every_layout_discovers_the_same_samples_over_memory(mem, tmp_path):
    for tree, kw in _trees(tmp_path):
        url = _upload(mem, tree.root)
        local = discover(tree.root, tree.dataset, **kw)
        remote = discover(url, tree.dataset, **kw)
        assert [s.key for s in remote] == [s.key for s in local] == sorted(
            s.key for s in local) and local, tree.dataset
        for a, b in zip(local, remote):
            assert b.path == f"{url}/{a.key}" and b.root == url
            for f in ("dataset", "view", "subset", "split", "other_view_key", "sparse"):
                assert getattr(a, f) == getattr(b, f), (a.key, f)
            for f in ("left_image", "right_image"):
                la, lb = getattr(a, f), getattr(b, f)
                assert (lb is None) == (la is None), (a.key, f)
                if la is not None:
                    assert lb == f"{url}/{_rel(la, tree.root)}"
            assert np.array_equal(load_disparity(b), load_disparity(a), equal_nan=True)
            assert np.array_equal(load_disparity(b), tree.arrays[a.key], equal_nan=True)
        if tree.dataset != "eth3d" and tree.root.name != "trainingH":
            assert detect_dataset(url) == detect_dataset(tree.root) == tree.dataset
        # images at URLs: image_paths checks they exist on the remote file system
        s = remote[0]
        if s.left_image is not None or tree.dataset == "sceneflow":
            pass_ = "final" if tree.root.name == "FlyingThings3D" else "clean"
            left, right = s.image_paths(pass_)
            assert left.startswith(url + "/") and mem.exists(_native(left))
            la, ra = local[0].image_paths(pass_)
            assert _rel(la, tree.root) == left[len(url) + 1:]


@pytest.mark.parametrize("pattern", ["**/*.pfm", "*/disparity/**/left/*.p?m", "**",
                                     "Driving/**/*", "*", "*/*", "nothing/**/*.pfm",
                                     "Monkaa/disparity/a_rain_of_stones_x2/left/0049.pfm"])
def test_glob_matches_the_local_glob(mem, tmp_path, pattern):
    tree = make_sceneflow(tmp_path / "sf", n=2, size=(8, 16))
    (tree.root / ".cache").mkdir()
    (tree.root / ".cache" / "x.pfm").write_bytes(b"hidden")
    url = _upload(mem, tree.root)

    def keys(root):
        try:
            return [s.key for s in discover(root, "glob", pattern=pattern)]
        except DatasetLayoutError as e:
            return str(e).replace(str(root), "ROOT")

    assert keys(url) == keys(tree.root)


def test_list_layout_with_a_list_file_local_or_at_a_url(mem, tmp_path):
    tree = make_kitti2015(tmp_path / "k15", n=3)
    url = _upload(mem, tree.root)
    lst = write_list(tree, tmp_path / "train.txt", keys=tree.keys(view="left")[::-1])
    lst_url = f"{url}/lists/train.txt"
    mem.pipe(_native(lst_url), lst.read_bytes())
    want = discover(tree.root, "list", list_file=lst, column=-1, image_columns=(0, 1))
    for lf in (lst, str(lst), lst_url, lst.as_uri()):
        got = discover(url, "list", list_file=lf, column=-1, image_columns=(0, 1))
        assert [s.key for s in got] == [s.key for s in want]
        assert [s.left_image for s in got] == [
            f"{url}/{_rel(s.left_image, tree.root)}" for s in want]
    # full URLs under ROOT are keys too; a URL outside ROOT is refused with the line
    mem.pipe(_native(f"{url}/abs.txt"), f"{url}/{tree.keys()[0]}\n".encode())
    assert [s.key for s in discover(url, "list", list_file=f"{url}/abs.txt")] == [tree.keys()[0]]
    mem.pipe(_native(f"{url}/out.txt"), b"memory://elsewhere/a.png\n")
    with pytest.raises(DatasetLayoutError, match=r"out.txt:1: path .* is not inside"):
        discover(url, "list", list_file=f"{url}/out.txt")
    # and so is an image URL outside ROOT, or one that does not exist
    first = lst.read_text().split("\n")[1].split()  # after the comment line
    for i, bad, why in [(0, "memory://elsewhere/a.png", "left image path .* is not inside"),
                        (1, f"{url}/{tree.keys()[0]}.gone.png",
                         "listed right image .* does not exist")]:
        fields = list(first)
        fields[i] = bad
        mem.pipe(_native(f"{url}/img.txt"), " ".join(fields).encode() + b"\n")
        with pytest.raises(DatasetLayoutError, match=f"img.txt:1: {why}"):
            discover(url, "list", list_file=f"{url}/img.txt", column=-1, image_columns=(0, 1))
    with pytest.raises(DatasetLayoutError, match=r"list file memory://.*/nope.txt does not "
                                                 r"exist"):
        discover(url, "list", list_file=f"{url}/nope.txt")
    # a listed file that is missing: the same message as for the local tree
    mem.pipe(_native(f"{url}/gone.txt"), b"training/disp_occ_0/000099_10.png\n")
    with pytest.raises(DatasetLayoutError, match=r"gone.txt:1: listed disparity file "
                                                 r"memory://.*/000099_10.png does not exist"):
        discover(url, "list", list_file=f"{url}/gone.txt")


def test_mismatched_trees_give_the_local_errors(mem, tmp_path):
    sf = make_sceneflow(tmp_path / "sf", n=1, size=(8, 16), with_images=False)
    mb = make_middlebury(tmp_path / "mb", size=(8, 16))
    k15 = make_kitti2015(tmp_path / "k15", n=1, size=(8, 16))
    for tree, other in ((sf, "kitti2015"), (mb, "sceneflow"), (k15, "kitti2012"),
                        (mb, "eth3d"), (sf, "middlebury")):
        url = _upload(mem, tree.root)
        msgs = []
        for root in (tree.root, url):
            with pytest.raises(DatasetLayoutError) as e:
                discover(root, other)
            msgs.append(str(e.value).replace(str(root), "ROOT"))
        assert msgs[0] == msgs[1], msgs
    with pytest.raises(DatasetLayoutError, match=r"dataset root memory://gtc-roots-none/x "
                                                 r"does not exist"):
        discover("memory://gtc-roots-none/x", "sceneflow")
    url = _upload(mem, sf.root)
    with pytest.raises(DatasetLayoutError, match="is not a directory"):
        discover(f"{url}/{sf.keys()[0]}", "sceneflow")


def test_protocol_not_installed_names_the_extra(tmp_path):
    for url, extra in (("s3://bucket/SceneFlow", "s3"), ("gs://bucket/SceneFlow", "gcs")):
        try:
            fsspec.core.url_to_fs(url)
        except ImportError:
            pass
        else:
            continue  # installed here: nothing to check
        for call in (lambda: discover(url, "sceneflow"),
                     lambda: build(url, tmp_path / "s.zarr", dataset="sceneflow")):
            with pytest.raises(DatasetLayoutError,
                               match=rf"{url}: the file system for .* is not installed.*"
                                     rf"pip install 'gtcompile\[{extra}\]'"):
                call()
        with pytest.raises(DisparityReadError, match=rf"gtcompile\[{extra}\]"):
            gio.read_disparity(url + "/a.pfm")
    with pytest.raises(DatasetLayoutError, match="not a URL fsspec understands"):
        discover("nosuchproto://x/y", "sceneflow")


# ------------------------------------------------------------------------ reading
def test_read_disparity_from_urls(mem, tmp_path):
    d = fake_disparity((12, 20), 3)
    url = f"memory://gtc-roots-{uuid.uuid4().hex[:8]}"
    for name, writer in (("a.pfm", gio.write_pfm), ("b.png", gio.write_png16),
                         ("c.npy", gio.write_disparity), ("d.bin", gio.write_pfm)):
        local = tmp_path / (name if name != "d.bin" else "d.pfm")
        writer(local, d)
        mem.pipe(_native(f"{url}/{name}"), local.read_bytes())
        got = gio.read_disparity(f"{url}/{name}")
        assert got.dtype == np.float32
        assert np.array_equal(got, gio.read_disparity(local), equal_nan=True)
        assert np.array_equal(got, gio.decode_disparity(local.read_bytes(), name=str(local)),
                              equal_nan=True)
    assert np.array_equal(gio.read_disparity((tmp_path / "a.pfm").as_uri()),
                          gio.read_disparity(tmp_path / "a.pfm"), equal_nan=True)
    # broken objects: the message names the URL and what is wrong
    good = (tmp_path / "a.pfm").read_bytes()
    cases = {
        "missing.pfm": (None, "no such file"),
        "trunc.pfm": (good[:len(good) // 2], "truncated PFM data"),
        # a hostile header: 100000 x 100000 floats claimed by a 40-byte object
        "huge.pfm": (b"Pf\n100000 100000\n-1.0\n" + b"\0" * 16, "truncated PFM data"),
        "bad.png": (b"\x89PNG\r\n\x1a\nxxxx", "truncated PNG"),
        "pickle.npy": (_npy_header({"descr": "|O", "fortran_order": False,
                                    "shape": (2, 2)}) + b"\0" * 32, "object array"),
    }
    for name, (data, why) in cases.items():
        if data is not None:
            mem.pipe(_native(f"{url}/{name}"), data)
        with pytest.raises(DisparityReadError) as e:
            gio.read_disparity(f"{url}/{name}")
        assert str(e.value).startswith(f"{url}/{name}: ") and why in str(e.value), str(e.value)
    mem.pipe(_native(f"{url}/dir/x"), b"1")
    with pytest.raises(DisparityReadError, match="dir: "):
        gio.read_disparity(f"{url}/dir")


def _npy_header(d: dict) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, d)
    return buf.getvalue()


def test_remote_stamps():
    import datetime

    t = datetime.datetime(2024, 5, 1, 12, 0, 0, 123456, tzinfo=datetime.timezone.utc)
    ns = int(t.timestamp() * 1e6) * 1000
    assert remote_stamp({"size": 3, "created": t.timestamp()}) == {
        "size": 3, "mtime_ns": ns, "etag": None}
    assert remote_stamp({"size": 3, "created": t})["mtime_ns"] == ns  # same either way
    s3 = remote_stamp({"size": 5, "LastModified": t, "ETag": '"abc"'})
    assert s3 == {"size": 5, "mtime_ns": ns, "etag": '"abc"'}
    gcs = remote_stamp({"size": 5, "updated": "2024-05-01T12:00:00.123456Z",
                        "generation": 17})
    assert gcs == {"size": 5, "mtime_ns": ns, "etag": "17"}
    assert remote_stamp({"size": 1}) == {"size": 1, "mtime_ns": None, "etag": None}
    assert same_stamp({"size": 5, "mtime_ns": ns, "etag": '"abc"'}, s3)
    assert not same_stamp({"size": 5, "mtime_ns": ns, "etag": '"old"'}, s3)
    assert not same_stamp({"size": 6, "mtime_ns": ns, "etag": '"abc"'}, s3)
    # nothing to compare but the size: never taken as up to date (the hash decides)
    assert not same_stamp({"size": 1, "mtime_ns": None}, remote_stamp({"size": 1}))


# ------------------------------------------------------------------------ builds
@pytest.mark.parametrize("suffix", [".zarr", ".h5"])
def test_build_from_a_url_equals_the_local_build(mem, tmp_path, suffix):
    tree = make_kitti2015(tmp_path / "k15", n=3, size=(16, 40))
    url = _upload(mem, tree.root)
    local, remote = tmp_path / f"local{suffix}", tmp_path / f"remote{suffix}"
    dry_l = build(tree.root, local, dry_run=True, window=(3, 9))
    dry_r = build(url, remote, dry_run=True, window=(3, 9))
    assert dry_r.plan == dry_l.plan and len(dry_r.plan["new"]) == 3
    assert not remote.exists()
    a = build(tree.root, local, workers=2, window=(3, 9))
    b = build(url, remote, workers=2, window=(3, 9))
    assert (a.built, b.built, b.dataset) == (3, 3, "kitti2015") and b.failed == []
    _assert_same_store(remote, local)
    with open_store(remote) as r, open_store(local) as ref:
        for k in r.keys():
            p, q = r.provenance(k), ref.provenance(k)
            assert p["root"] == url and p["source"] == q["source"] == k
            assert p["hash"] == q["hash"] and p["size"] == q["size"]
            assert isinstance(p["mtime_ns"], int)
    again = build(url, remote, workers=2, window=(3, 9))  # idempotent: nothing to do
    assert (again.built, again.rebuilt, again.refreshed, again.skipped) == (0, 0, 0, 3)


def test_changed_touched_corrupt_and_pruned_remote_sources(mem, tmp_path, monkeypatch):
    tree = make_sceneflow(tmp_path / "sf", n=2, size=(16, 32), with_images=False)
    url = _upload(mem, tree.root)
    store = tmp_path / "s.zarr"
    assert build(url, store, workers=2).built == 8
    keys = tree.keys(view="left")
    changed, touched, broken, gone = keys[1], keys[3], keys[5], keys[6]
    mem.pipe(_native(f"{url}/{changed}"), _pfm_bytes(tmp_path, tree.arrays[changed] + 9))
    mem.pipe(_native(f"{url}/{touched}"), mem.cat_file(_native(f"{url}/{touched}")))
    clustered = []
    import gtcompile.cluster as gc

    real = gc.window_modes_rows  # what a build calls
    monkeypatch.setattr(gc, "window_modes_rows", lambda d, **kw: clustered.append(d.shape)
                        or real(d, **kw))
    plan = build(url, store, dry_run=True).plan
    assert plan["changed"] == sorted([changed, touched]) and plan["new"] == []
    s = build(url, store, workers=2)
    assert (s.rebuilt, s.refreshed, s.skipped, s.built) == (1, 1, 6, 0)
    assert len(clustered) == 1  # the touched one is hashed, not re-clustered
    with open_store(store) as r:
        t = r[changed]
        assert np.array_equal(np.asarray(r.num_modes(changed)),
                              np.asarray(gtcompile.window_modes(tree.arrays[changed] + 9)
                                         .num_modes()))
        assert t.shape == tree.arrays[changed].shape
    # a corrupt object stops the build naming its URL; --keep-going builds the rest
    mem.pipe(_native(f"{url}/{broken}"), b"Pf\n32 16\n-1.0\n" + b"\0" * 10)
    mem.pipe(_native(f"{url}/{changed}"), _pfm_bytes(tmp_path, tree.arrays[changed]))
    with pytest.raises(BuildError, match=rf"{url}/{broken}: truncated PFM data"):
        build(url, store, workers=1)
    s = build(url, store, workers=2, keep_going=True)
    assert [k for k, _ in s.failed] == [broken] and url in s.failed[0][1]
    with open_store(store) as r:
        assert broken in str(r.failures())
    # a source gone from the bucket is missing; --prune deletes its table
    mem.rm(_native(f"{url}/{gone}"))
    s = build(url, store, workers=1, keep_going=True)
    assert s.missing == [gone]
    s = build(url, store, workers=1, keep_going=True, prune=True)
    assert s.pruned == [gone]
    with open_store(store) as r:
        assert gone not in r.keys()


def _pfm_bytes(tmp_path, d) -> bytes:
    p = tmp_path / f"w{uuid.uuid4().hex[:6]}.pfm"
    gio.write_pfm(p, d)
    return p.read_bytes()


def test_file_url_root_is_the_local_root(tmp_path):
    tree = make_middlebury(tmp_path / "mb", size=(16, 32), views=("left",))
    a = build(tree.root, tmp_path / "a.zarr", workers=1)
    b = build(tree.root.as_uri(), tmp_path / "a.zarr", workers=1)  # the same sources
    assert a.built == 2 and (b.built, b.skipped) == (0, 2)
    s = discover(tree.root.as_uri(), "middlebury")
    assert isinstance(s[0].path, Path) and s[0].root == tree.root


def test_missing_remote_root(mem, tmp_path):
    with pytest.raises(DatasetLayoutError, match="memory://gtc-roots-void/sf' does not exist"):
        build("memory://gtc-roots-void/sf", tmp_path / "s.zarr", dataset="sceneflow")
    with pytest.raises(DatasetLayoutError, match="memory://gtc-roots-void/sf'? does not exist"):
        build("memory://gtc-roots-void/sf", tmp_path / "s.zarr")


def test_cli_build_from_a_url(mem, tmp_path):
    from click.testing import CliRunner

    from gtcompile_cli.main import main

    tree = make_eth3d(tmp_path / "eth", size=(16, 32))
    url = _upload(mem, tree.root)
    lst = write_list(tree, tmp_path / "l.txt", with_images=False)
    mem.pipe(_native(f"{url}/l.txt"), lst.read_bytes())
    r = CliRunner().invoke(main, ["build", url, "--dataset", "list", "--list", f"{url}/l.txt",
                                  "-o", str(tmp_path / "s.h5"), "--workers", "1", "--json"])
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["samples"]["built"] == 2
    r = CliRunner().invoke(main, ["build", url + "/nothing", "--dataset", "eth3d",
                                  "-o", str(tmp_path / "t.zarr")])
    assert r.exit_code == 1 and "does not exist" in r.output


# -------------------------------------------------------------------------- dask
@pytest.mark.timeout(180)
def test_dask_builds_from_url_roots(mem, tmp_path):
    """Worker processes read a file:// root; in-process workers a memory:// one (they
    share this process's memory file system): both equal the local build."""
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    from gtcompile.distributed import build_dask

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), with_images=False)
    local = tmp_path / "local.zarr"
    build(tree.root, local, workers=1)
    url = _upload(mem, tree.root)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None, silence_logs=40) as cluster:
        s = build_dask(url, tmp_path / "m.zarr", scheduler=cluster.scheduler_address,
                       batch_size=3)
        assert s.built == 8 and s.executor == "dask"
        _assert_same_store(tmp_path / "m.zarr", local)
        again = build(url, tmp_path / "m.zarr", executor="dask",
                      scheduler=cluster.scheduler_address)
        assert again.built == 0 and again.skipped == 8
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=40) as cluster:
        s = build_dask(tree.root.as_uri(), tmp_path / "f.h5",
                       scheduler=cluster.scheduler_address, batch_size=4)
        assert s.built == 8 and s.workers == 2
    _assert_same_store(tmp_path / "f.h5", local)


# ------------------------------------------------------------------------ verify
def test_verify_sources_at_a_url(mem, tmp_path):
    from click.testing import CliRunner

    from gtcompile.report import verify_store
    from gtcompile_cli.main import main

    tree = make_sceneflow(tmp_path / "sf", n=1, size=(16, 32), with_images=False)
    url = _upload(mem, tree.root)
    store = tmp_path / "s.zarr"
    build(url, store, workers=1)
    rep = verify_store(store, sources=url, recluster=2)
    assert rep.ok, rep.problems
    assert rep.sources_checked == 4 and rep.sources_touched == 0 and len(rep.reclustered) == 2
    r = CliRunner().invoke(main, ["verify", str(store), "--sources", url])
    assert r.exit_code == 0, r.output
    keys = tree.keys(view="left")
    touched, changed, gone = keys[0], keys[1], keys[2]
    mem.pipe(_native(f"{url}/{touched}"), mem.cat_file(_native(f"{url}/{touched}")))
    mem.pipe(_native(f"{url}/{changed}"), _pfm_bytes(tmp_path, tree.arrays[changed] * 2))
    mem.rm(_native(f"{url}/{gone}"))
    rep = verify_store(store, sources=url, recluster=0)
    assert rep.sources_touched == 1
    assert sorted(rep.problems) == sorted([
        f"{changed}: source {url}/{changed} changed since the build (content hash "
        f"differs; rebuild)",
        f"{gone}: source {url}/{gone} is missing"])
    r = CliRunner().invoke(main, ["verify", str(store), "--sources", url, "--recluster", "0"])
    assert r.exit_code == 1 and "2 problem(s)" in r.output and f"{url}/{gone}" in r.output
    # a source the store lacks is reported
    mem.pipe(_native(f"{url}/{gone}"), b"")
    mem.pipe(_native(f"{url}/Monkaa/disparity/a_rain_of_stones_x2/left/0099.pfm"),
             _pfm_bytes(tmp_path, tree.arrays[keys[0]]))
    rep = verify_store(store, sources=url, recluster=0)
    assert any("1 source(s) under" in p and "0099.pfm" in p for p in rep.problems)


def test_training_dataset_over_a_url_root_reads_what_a_local_root_does(mem, tmp_path):
    # discovery and the ground truth went through fsspec, but the images did not:
    # every item of a URL root failed with "image memory://... does not exist"
    torch = pytest.importorskip("torch")
    from gtcompile.torch import StereoModesDataset

    tree = make_sceneflow(tmp_path / "sf", n=2, size=(24, 48), parts=("FlyingThings3D",),
                          ft3d_splits=("TRAIN",))
    url = _upload(mem, tree.root)
    store = tmp_path / "s.zarr"
    build(url, store, dataset="sceneflow", views=("left", "right"), workers=1)
    kw = dict(crop=(16, 32), hflip=0.5, seed=3)
    remote = StereoModesDataset(url, store, **kw)  # the layout detected over fsspec too
    local = StereoModesDataset(tree.root, store, "sceneflow", **kw)
    assert remote.dataset == "sceneflow" and len(remote) == len(local) == 2
    for i in range(len(local)):
        a, b = remote[i], local[i]
        assert a["key"] == b["key"] and a["flipped"] == b["flipped"]
        for name in ("left", "right", "gt", "valid"):
            assert torch.equal(a[name], b[name]), name
        assert np.array_equal(a["modes"].index, b["modes"].index)
        assert np.array_equal(a["modes"].mu.view(np.uint32), b["modes"].mu.view(np.uint32))
    left_image = Path(local._images[0][0]).relative_to(tree.root).as_posix()
    mem.rm(_native(f"{url}/{left_image}"))  # both images of an item are read, flipped or not
    with pytest.raises(FileNotFoundError, match=r"image memory://.* does not exist"):
        remote[0]
