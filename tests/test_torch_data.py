"""StereoModesDataset / collate_stereo against independent oracles.

Oracles: the fake trees' own arrays (what each ground-truth file holds), images read
back with Pillow, ``window_modes`` of the whole (mirrored, resized) map cropped (the
kernel itself is checked against sklearn in test_dbscan.py), and a loop version of
the nearest-neighbour disparity resize. Loaders run with 2 workers under fork and
spawn over tiny trees (4 pairs of 48x96) to keep the file under a minute.
"""
from __future__ import annotations

import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import gtcompile  # noqa: E402
from gtcompile import TableParams, window_modes  # noqa: E402
from gtcompile.build import build  # noqa: E402
from gtcompile.errors import DatasetOptionError, StoreError  # noqa: E402
from gtcompile.torch.batch import ModeBatch, collate_modes  # noqa: E402
from gtcompile.torch.data import (StereoModesDataset, collate_stereo, read_image,  # noqa: E402
                                  resize_disparity)

from fake_trees import (make_eth3d, make_kitti2015, make_middlebury,  # noqa: E402
                        make_sceneflow, write_list)

pytestmark = pytest.mark.torch

SIZE = (48, 96)
CROP = (24, 40)


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def sf(tmp_path_factory):
    """4 SceneFlow pairs (both views) and a store of each backend (both views)."""
    base = tmp_path_factory.mktemp("sf")
    tree = make_sceneflow(base / "sf", n=4, size=SIZE, parts=("FlyingThings3D",),
                          ft3d_splits=("TRAIN",), seed=3)
    stores = {}
    for fmt, name in (("zarr", "s.zarr"), ("hdf5", "s.h5")):
        build(tree.root, base / name, dataset="sceneflow", views=("left", "right"),
                        workers=1)
        stores[fmt] = str(base / name)
    build(tree.root, base / "left.zarr", dataset="sceneflow", views=("left",),
                    workers=1)
    stores["left-only"] = str(base / "left.zarr")
    return tree, stores


def _presented_gt(tree, key, flipped):
    d = tree.arrays[key]
    return d[:, ::-1] if flipped else d


def _expected_table(tree, key, flipped, crop, params=TableParams()):
    y0, y1, x0, x1 = crop
    p = params
    return window_modes(_presented_gt(tree, key, flipped), window=p.window, eps=p.eps,
                        min_pts=p.min_pts, max_disp=p.max_disp,
                        semantics=p.semantics).crop(y0, y1, x0, x1)


def _pil(path):
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _check_item(tree, left, right, gt, valid, key, flipped, crop, *, dtype="float32"):
    """Images, ground truth and mask of one item against the files."""
    y0, y1, x0, x1 = (int(v) for v in crop)
    m = tree.meta[key]
    L, R = _pil(m["left_image"]), _pil(m["right_image"])
    assert m["view"] == ("right" if flipped else "left")
    if flipped:  # a right-view ground truth is presented mirrored, views swapped
        L, R = R[:, ::-1], L[:, ::-1]
    scale = 255.0 if dtype == "float32" else 1.0
    for got, want in ((left, L), (right, R)):
        want = torch.from_numpy(np.ascontiguousarray(want[y0:y1, x0:x1].transpose(2, 0, 1)))
        np.testing.assert_array_equal((got * scale).round().to(torch.uint8).numpy(),
                                      want.numpy())
    d = _presented_gt(tree, key, flipped)[y0:y1, x0:x1]
    ok = np.isfinite(d) & (d > 0) & (d < 192)
    np.testing.assert_array_equal(valid.numpy(), ok)
    np.testing.assert_array_equal(gt.numpy(), np.where(ok, d, 0).astype(np.float32))


def _same_batch(got: ModeBatch, want: ModeBatch):
    assert got.shape == want.shape and got.semantics == want.semantics
    for f in ("index", "offsets", "mode_pixel", "mu", "count", "valid"):
        assert torch.equal(getattr(got, f), getattr(want, f)), f


# --------------------------------------------------------------------------- loaders


def _collate_probe(items):
    """collate_stereo, plus whether numba's thread pool runs in this (worker) process."""
    from numba.np.ufunc import parallel

    out = collate_stereo(items)
    out["numba_pool"] = bool(parallel._is_initialized)
    return out


@pytest.mark.parametrize("context,backends", [
    ("fork", ("zarr",)), ("fork", ("hdf5",)),
    # one spawn start-up (slow) serves both backends and the on-the-fly path
    ("spawn", ("zarr", "hdf5", None)),
], ids=["fork-zarr", "fork-hdf5", "spawn-all"])
def test_loader_workers_match_recomputed_tables(sf, context, backends):
    tree, stores = sf
    parts = [StereoModesDataset(tree.root, None if b is None else stores[b], "sceneflow",
                                crop=CROP, hflip=0.5, seed=11) for b in backends]
    ds = torch.utils.data.ConcatDataset(parts)
    loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2,
                                         multiprocessing_context=context,
                                         collate_fn=_collate_probe)
    seen, flips = [], set()
    for batch in loader:
        B = batch["left"].shape[0]
        assert batch["left"].shape == (B, 3, *CROP) and batch["left"].dtype == torch.float32
        assert batch["right"].shape == (B, 3, *CROP)
        assert batch["gt"].shape == (B, *CROP) and batch["gt"].dtype == torch.float32
        assert batch["valid"].shape == (B, *CROP) and batch["valid"].dtype == torch.bool
        assert isinstance(batch["modes"], ModeBatch) and batch["modes"].shape == (B, *CROP)
        want = []
        for b in range(B):
            key, flipped, crop = batch["key"][b], bool(batch["flipped"][b]), batch["crop"][b]
            _check_item(tree, batch["left"][b], batch["right"][b], batch["gt"][b],
                        batch["valid"][b], key, flipped, crop)
            want.append(_expected_table(tree, key, flipped, crop.tolist()))
            seen.append(key)
            flips.add(flipped)
        _same_batch(batch["modes"], collate_modes(want))
        if context == "spawn":  # a fresh worker: only the serial kernels ran in it
            assert not batch["numba_pool"]
    assert len(seen) == len(ds) == 4 * len(backends)
    assert flips == {False, True}  # seed 11 flips some items and not others


def test_pin_memory_loader_and_structure(sf, monkeypatch):
    tree, stores = sf
    ds = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # "no accelerator is found" on CPU-only torch
        loader = torch.utils.data.DataLoader(ds, batch_size=2, num_workers=2,
                                             collate_fn=collate_stereo, pin_memory=True)
        batches = list(loader)
    assert len(batches) == 2 and isinstance(batches[0]["modes"], ModeBatch)
    # without an accelerator nothing is pinned, so check what torch's pinning does to the
    # batch structure with a stand-in for Tensor.pin_memory that marks its outputs
    from torch.utils.data._utils.pin_memory import pin_memory

    pinned = []

    def fake_pin(self, *args, **kwargs):
        out = self.clone()
        pinned.append(out)
        return out

    monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    batch = collate_stereo([ds[0], ds[1]])
    out = pin_memory(batch)
    assert type(out) is dict and set(out) == set(batch)
    assert isinstance(out["modes"], ModeBatch) and out["key"] == batch["key"]
    ids = {id(t) for t in pinned}
    tensors = [out[k] for k in ("left", "right", "gt", "valid", "crop", "flipped", "scale")]
    tensors += [getattr(out["modes"], f) for f in
                ("index", "offsets", "mode_pixel", "mu", "count", "valid")]
    assert all(id(t) in ids for t in tensors)
    _same_batch(out["modes"], batch["modes"])


# --------------------------------------------------------------------------- flips


def test_hflip_uses_other_view_table(sf):
    tree, stores = sf
    ds = StereoModesDataset(tree.root, stores["hdf5"], "sceneflow", crop=CROP, hflip=1.0,
                            seed=5)
    for i, s in enumerate(ds.samples):
        item = ds[i]
        assert item["flipped"] and item["key"] == s.other_view_key
        assert tree.meta[item["key"]]["view"] == "right"
        crop = item["crop"].tolist()
        _check_item(tree, item["left"], item["right"], item["gt"], item["valid"],
                    item["key"], True, crop)
        # the other view's stored table mirrored == the table of the mirrored map
        assert item["modes"] == _expected_table(tree, item["key"], True, crop)


def test_right_view_samples_are_presented_mirrored(sf):
    tree, stores = sf
    ds = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", views=("left", "right"),
                            crop=CROP, seed=2)
    assert len(ds) == 8
    for i in range(len(ds)):
        item = ds[i]
        flipped = tree.meta[item["key"]]["view"] == "right"
        assert item["key"] == ds.samples[i].key and item["flipped"] == flipped
        crop = item["crop"].tolist()
        _check_item(tree, item["left"], item["right"], item["gt"], item["valid"],
                    item["key"], flipped, crop)
        assert item["modes"] == _expected_table(tree, item["key"], flipped, crop)


def test_hflip_refused_without_right_views(tmp_path, sf):
    left_only = make_sceneflow(tmp_path / "sf", n=2, size=SIZE, views=("left",),
                               parts=("FlyingThings3D",), ft3d_splits=("TRAIN",))
    with pytest.raises(DatasetOptionError, match=r"hflip=0.5 needs the other view.*2 of 2"):
        StereoModesDataset(left_only.root, None, "sceneflow", crop=CROP, hflip=0.5)
    StereoModesDataset(left_only.root, None, "sceneflow", crop=CROP)  # no flip: fine
    # right views on disk but not in the store
    tree, stores = sf
    with pytest.raises(KeyError, match=r"right/0006\.pfm.*left\.zarr.*hflip"):
        StereoModesDataset(tree.root, stores["left-only"], "sceneflow", crop=CROP, hflip=0.1)
    StereoModesDataset(tree.root, stores["left-only"], "sceneflow", crop=CROP)
    # KITTI 2015's disp_occ_1 is the second frame, not the right view
    kitti = make_kitti2015(tmp_path / "kitti", n=2, size=SIZE)
    with pytest.raises(DatasetOptionError, match="second frame"):
        StereoModesDataset(kitti.root, None, "kitti2015", crop=CROP, hflip=0.5)


# --------------------------------------------------------------------------- store checks


def test_missing_key_names_key_and_store(tmp_path, sf):
    tree, stores = sf
    extra = make_sceneflow(tmp_path / "sf", n=5, size=SIZE, parts=("FlyingThings3D",),
                           ft3d_splits=("TRAIN",), seed=3)
    with pytest.raises(KeyError, match=r"left/0010\.pfm.*s\.zarr.*1 of 5"):
        StereoModesDataset(extra.root, stores["zarr"], "sceneflow", crop=CROP)


def test_store_params_are_checked(sf):
    tree, stores = sf
    path = stores["zarr"]
    StereoModesDataset(tree.root, path, "sceneflow", params=TableParams(), window="1x9", eps=3)
    with pytest.raises(StoreError, match="window 1x9.*you asked for window 3x9"):
        StereoModesDataset(tree.root, path, "sceneflow", params=TableParams(window=(3, 9)))
    with pytest.raises(StoreError, match="window 1x9, you asked for 3x9"):
        StereoModesDataset(tree.root, path, "sceneflow", window=(3, 9))
    with pytest.raises(StoreError, match="eps 3, you asked for 2"):
        StereoModesDataset(tree.root, path, "sceneflow", eps=2.0)


def test_stale_store_is_detected(tmp_path):
    tree = make_sceneflow(tmp_path / "sf", n=1, size=SIZE, parts=("FlyingThings3D",),
                          ft3d_splits=("TRAIN",))
    build(tree.root, tmp_path / "s.zarr", dataset="sceneflow", workers=1)
    key = tree.keys("left")[0]
    d = tree.arrays[key].copy()
    d[:, :] = np.nan  # the file changes after the build
    gtcompile.io.write_pfm(tree.path(key), d)
    ds = StereoModesDataset(tree.root, tmp_path / "s.zarr", "sceneflow", crop=CROP)
    with pytest.raises(StoreError, match="content hash differs.*rebuild"):
        ds[0]


def test_a_store_of_another_tree_with_the_same_keys_is_detected(tmp_path):
    # dense SceneFlow maps: every pixel valid in both trees, so the valid masks agree
    # and only the content hash tells the tables of one tree from the other's maps
    kw = dict(n=2, size=SIZE, parts=("FlyingThings3D",), ft3d_splits=("TRAIN",))
    built = make_sceneflow(tmp_path / "a", seed=1, **kw)
    other = make_sceneflow(tmp_path / "b", seed=2, **kw)
    assert built.keys("left") == other.keys("left")
    for key in other.keys("left"):
        assert np.isfinite(other.arrays[key]).all() and np.isfinite(built.arrays[key]).all()
    build(built.root, tmp_path / "s.zarr", dataset="sceneflow", workers=1)
    assert len(StereoModesDataset(built.root, tmp_path / "s.zarr", "sceneflow", crop=CROP)[0]
               ["modes"].index) >= 0  # its own tree reads
    ds = StereoModesDataset(other.root, tmp_path / "s.zarr", "sceneflow", crop=CROP)
    with pytest.raises(StoreError, match=f"the table of {ds.samples[0].key!r} was not built "
                                         f"from .*content hash differs.*another dataset root"):
        ds[0]


def test_lazy_store_and_pickling(sf):
    tree, stores = sf
    from gtcompile.store import open_store

    with open_store(stores["hdf5"]) as st:  # a Store object is accepted: only its path is kept
        ds = StereoModesDataset(tree.root, st, "sceneflow", crop=CROP, seed=1)
    assert ds._store is None  # construction checks the store and closes it
    fresh = pickle.loads(pickle.dumps(ds))
    first = ds[0]
    assert ds._store is not None and ds._store_pid == os.getpid()
    handle = ds._store
    used = pickle.loads(pickle.dumps(ds))  # after use: the open handle is not pickled
    assert used._store is None and fresh._store is None
    for other in (fresh, used):
        assert other[0]["modes"] == first["modes"]
    ds._store_pid = -1  # as in a forked child: the next item reopens the store
    assert ds[0]["modes"] == first["modes"] and ds._store is not handle
    ds.close()
    assert ds._store is None and ds[1]["modes"].shape == CROP


# --------------------------------------------------------------------------- on the fly


def test_on_the_fly_equals_cached(sf):
    tree, stores = sf
    kw = dict(crop=CROP, hflip=0.5, seed=7, views=("left", "right"))
    cached = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", **kw)
    fly = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", on_the_fly=True, **kw)
    nostore = StereoModesDataset(tree.root, None, "sceneflow", **kw)
    assert fly.params == nostore.params == cached.params
    for i in range(len(cached)):
        a, b, c = cached[i], fly[i], nostore[i]
        for other in (b, c):
            assert other["key"] == a["key"] and other["flipped"] == a["flipped"]
            assert torch.equal(other["crop"], a["crop"]) and torch.equal(other["gt"], a["gt"])
            assert torch.equal(other["left"], a["left"]) and torch.equal(other["valid"], a["valid"])
            assert other["modes"] == a["modes"]


@pytest.mark.parametrize("params", [
    TableParams(window=(3, 9), eps=3.0),
    TableParams(window=(5, 3), eps=1.5, min_pts=2),
    TableParams(window=(3, 9), eps=3.0, semantics="reference"),
], ids=["3x9", "5x3-minpts2", "reference"])
def test_on_the_fly_halo_equals_full_map(tmp_path, params):
    tree = make_middlebury(tmp_path / "mb", size=SIZE, views=("left",))
    ds = StereoModesDataset(tree.root, None, "middlebury", crop=(13, 30), params=params,
                            seed=4)
    for epoch in range(4):  # crops at different places, borders included
        ds.set_epoch(epoch)
        for i in range(len(ds)):
            item = ds[i]
            want = _expected_table(tree, item["key"], False, item["crop"].tolist(), params)
            assert item["modes"] == want
    full = StereoModesDataset(tree.root, None, "middlebury", crop=None, params=params)
    item = full[0]
    assert item["modes"] == _expected_table(tree, item["key"], False, (0, SIZE[0], 0, SIZE[1]),
                                            params)


def _resize_loop(d, shape):
    H, W = d.shape
    Hn, Wn = shape
    out = np.empty(shape, np.float32)
    for y in range(Hn):
        for x in range(Wn):
            sy = min(int(np.floor((y + 0.5) * H / Hn)), H - 1)
            sx = min(int(np.floor((x + 0.5) * W / Wn)), W - 1)
            out[y, x] = d[sy, sx] * np.float32(Wn / W)
    return out


@pytest.mark.parametrize("shape", [(48, 96), (72, 144), (30, 50), (7, 13)])
def test_resize_disparity_matches_loop(shape):
    rng = np.random.default_rng(shape[0])
    d = rng.uniform(1, 60, size=SIZE).astype(np.float32)
    d[rng.random(SIZE) < 0.1] = np.nan
    np.testing.assert_array_equal(resize_disparity(d, shape), _resize_loop(d, shape))


def test_scale_on_the_fly(sf):
    tree, stores = sf
    with pytest.raises(DatasetOptionError, match="scale changes the disparities"):
        StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, scale=1.5)
    ds = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, scale=(1.2, 1.6),
                            on_the_fly=True, hflip=0.5, seed=9)
    from PIL import Image

    for i in range(len(ds)):
        item = ds[i]
        f, key, flipped = item["scale"], item["key"], item["flipped"]
        assert 1.2 <= f <= 1.6 + 1e-6
        H, W = round(SIZE[0] * f), round(SIZE[1] * f)
        assert abs(f - W / SIZE[1]) < 1e-12
        full = resize_disparity(_presented_gt(tree, key, flipped), (H, W))
        y0, y1, x0, x1 = item["crop"].tolist()
        assert 0 <= y0 and y1 <= H and 0 <= x0 and x1 <= W
        np.testing.assert_array_equal(item["gt"].numpy(), full[y0:y1, x0:x1])
        assert item["modes"] == window_modes(full).crop(y0, y1, x0, x1)
        img = _pil(tree.meta[key]["right_image" if not flipped else "left_image"])
        img = img[:, ::-1] if flipped else img
        img = np.asarray(Image.fromarray(np.ascontiguousarray(img)).resize((W, H),
                                                                          Image.BILINEAR))
        right = (item["right"] * 255).round().to(torch.uint8).numpy().transpose(1, 2, 0)
        np.testing.assert_array_equal(right, img[y0:y1, x0:x1])


# --------------------------------------------------------------------------- layouts, options


def test_layouts_read_images_and_gt(tmp_path):
    mb = make_middlebury(tmp_path / "mb", size=SIZE)
    eth = make_eth3d(tmp_path / "eth", size=SIZE, style="split")
    kitti = make_kitti2015(tmp_path / "kitti", n=2, size=SIZE, views=("left",))
    listed = write_list(mb, tmp_path / "list.txt", keys=mb.keys("left"))
    cases = [(mb, "middlebury", {"hflip": 1.0}), (eth, "eth3d", {}),
             (kitti, "kitti2015", {}),
             (mb, "list", {"list_file": listed, "column": 2, "image_columns": (0, 1)})]
    for tree, name, kw in cases:
        ds = StereoModesDataset(tree.root, None, name, crop=CROP, seed=3, **kw)
        want = [k for k in tree.keys("left") if tree.meta[k].get("kind", "occ") == "occ"]
        assert [s.key for s in ds.samples] == want, name
        for i in range(len(ds)):
            item = ds[i]
            crop = item["crop"].tolist()
            _check_item(tree, item["left"], item["right"], item["gt"], item["valid"],
                        item["key"], item["flipped"], crop)
            params = ds.params
            assert params.window == ((3, 9) if name == "kitti2015" else (1, 9)), name
            assert item["modes"] == _expected_table(tree, item["key"], item["flipped"], crop,
                                                    params)


def test_sceneflow_final_pass_and_uint8(tmp_path):
    tree = make_sceneflow(tmp_path / "sf", n=1, size=SIZE, parts=("Driving",),
                          passes=("clean", "final"))
    key = tree.keys("left")[0]
    final = Path(str(tree.meta[key]["left_image"]).replace("frames_cleanpass",
                                                          "frames_finalpass"))
    from PIL import Image

    other = np.random.default_rng(1).integers(0, 256, size=(*SIZE, 3), dtype=np.uint8)
    Image.fromarray(other).save(final)  # the fake tree writes equal images for both passes
    ds = StereoModesDataset(tree.root, None, "sceneflow", crop=CROP, pass_="final",
                            image_dtype="uint8", with_modes=False, seed=0)
    item = ds[0]
    assert "modes" not in item and item["left"].dtype == torch.uint8
    y0, y1, x0, x1 = item["crop"].tolist()
    np.testing.assert_array_equal(item["left"].numpy(), other[y0:y1, x0:x1].transpose(2, 0, 1))
    clean = StereoModesDataset(tree.root, None, "sceneflow", crop=CROP, seed=0)[0]
    want = _pil(tree.meta[key]["left_image"])[y0:y1, x0:x1].transpose(2, 0, 1)
    np.testing.assert_array_equal((clean["left"] * 255).round().to(torch.uint8).numpy(), want)


def test_seeds_epochs_and_torch_rng(sf):
    tree, stores = sf
    a = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, hflip=0.5, seed=1)
    b = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, hflip=0.5, seed=1)
    boxes = [a[i]["crop"].tolist() for i in range(4)]
    assert boxes == [b[i]["crop"].tolist() for i in range(4)]
    a.set_epoch(1)
    assert boxes != [a[i]["crop"].tolist() for i in range(4)]
    c = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, hflip=0.5)
    torch.manual_seed(0)
    first = [c[i]["crop"].tolist() for i in range(4)]
    torch.manual_seed(0)
    assert first == [c[i]["crop"].tolist() for i in range(4)]


def test_option_errors(sf):
    tree, stores = sf
    root = tree.root
    for kw, msg in [({"crop": (0, 10)}, "crop must be positive"),
                    ({"crop": "big"}, "crop must be"),
                    ({"hflip": 1.5}, "hflip must be a probability"),
                    ({"scale": (2.0, 1.0)}, "scale must be finite"),
                    ({"image_dtype": "float16"}, "image_dtype must be one of"),
                    ({"seed": 1.5}, "seed must be an int"),
                    ({"image_transform": 3}, "image_transform must be callable"),
                    ({"window": "1x8"}, "window sizes must be odd"),
                    ({"params": TableParams(), "window": (3, 9)}, "window=3x9 contradicts"),
                    ({"params": TableParams(), "eps": 2.0}, "eps=2.0 contradicts")]:
        with pytest.raises(DatasetOptionError, match=msg):
            StereoModesDataset(root, None, "sceneflow", **kw)
    ds = StereoModesDataset(root, None, "sceneflow", crop=(SIZE[0] + 1, 8))
    with pytest.raises(ValueError, match=r"crop 49x8 does not fit the image of size 48x96"):
        ds[0]
    with pytest.raises(IndexError):
        ds[len(ds)]


#: The keyword options of StereoModesDataset in 0.3.0/0.4.0 (after root, store, dataset).
KEYWORDS_03 = {"split", "views", "pass_", "crop", "hflip", "scale", "seed", "on_the_fly",
               "params", "window", "eps", "with_modes", "image_dtype", "image_transform",
               "kitti_gt", "list_file", "column", "image_columns"}


def test_option_groups_hold_every_keyword_once():
    import dataclasses
    import inspect

    from gtcompile.torch.data import AugmentOptions, OutputOptions, ReadOptions, TableOptions

    names = [f.name for cls in (ReadOptions, AugmentOptions, TableOptions, OutputOptions)
             for f in dataclasses.fields(cls)]
    assert sorted(names) == sorted(KEYWORDS_03)   # each in exactly one group
    # the groups' defaults are the 0.3 signature's defaults
    want = {"split": "all", "views": ("left",), "pass_": "clean", "crop": (288, 576),
            "hflip": 0.0, "scale": None, "seed": None, "on_the_fly": False, "params": None,
            "window": None, "eps": None, "with_modes": True, "image_dtype": "float32",
            "image_transform": None, "kitti_gt": "occ", "list_file": None, "column": 0,
            "image_columns": None}
    got = {f.name: f.default for cls in (ReadOptions, AugmentOptions, TableOptions,
                                         OutputOptions) for f in dataclasses.fields(cls)}
    assert got == want
    sig = inspect.signature(StereoModesDataset.__init__)
    assert len(sig.parameters) <= 9   # self, root, store, dataset, four groups, **options


def test_option_groups_equal_keywords(sf):
    from gtcompile.torch.data import AugmentOptions, OutputOptions, ReadOptions, TableOptions

    tree, stores = sf
    kw = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", split="all",
                            views=("left", "right"), crop=CROP, hflip=0.5, seed=4,
                            eps=3.0, image_dtype="uint8")
    grouped = StereoModesDataset(tree.root, stores["zarr"], "sceneflow",
                                 read=ReadOptions(views=("left", "right")),
                                 augment=AugmentOptions(crop=CROP, hflip=0.5, seed=4),
                                 tables=TableOptions(eps=3.0),
                                 output=OutputOptions(image_dtype="uint8"))
    mixed = StereoModesDataset(tree.root, stores["zarr"], "sceneflow",
                               augment=AugmentOptions(crop=CROP, hflip=0.5, seed=4),
                               views=("left", "right"), eps=3.0, image_dtype="uint8")
    for ds in (grouped, mixed):
        assert [s.key for s in ds.samples] == [s.key for s in kw.samples]
        assert (ds.crop, ds.hflip, ds.seed, ds.image_dtype, ds.params) == \
            (kw.crop, kw.hflip, kw.seed, kw.image_dtype, kw.params)
        for i in range(len(kw)):
            a, b = ds[i], kw[i]
            assert a["key"] == b["key"] and a["crop"].tolist() == b["crop"].tolist()
            assert torch.equal(a["left"], b["left"]) and a["modes"] == b["modes"]
    # the checks of the options are the same whichever way they come
    with pytest.raises(DatasetOptionError, match="hflip must be a probability"):
        StereoModesDataset(tree.root, None, "sceneflow", augment=AugmentOptions(hflip=2.0))


def test_option_group_errors(sf):
    from gtcompile.torch.data import AugmentOptions, ReadOptions

    tree, _ = sf
    with pytest.raises(TypeError, match=r"^StereoModesDataset.__init__\(\) got an unexpected "
                                        r"keyword argument 'hflips'$"):
        StereoModesDataset(tree.root, None, "sceneflow", hflips=0.5)
    with pytest.raises(TypeError, match=r"got hflip= and augment=; give hflip in one of them"):
        StereoModesDataset(tree.root, None, "sceneflow", augment=AugmentOptions(), hflip=0.5)
    with pytest.raises(TypeError, match=r"^augment must be AugmentOptions or None, "
                                        r"got ReadOptions$"):
        StereoModesDataset(tree.root, None, "sceneflow", augment=ReadOptions())
    with pytest.raises(TypeError):   # the options after dataset stay keyword-only
        StereoModesDataset(tree.root, None, "sceneflow", "all")


def test_image_transform_and_collate_errors(sf):
    tree, stores = sf

    ds = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, seed=0,
                            image_transform=_invert)
    plain = StereoModesDataset(tree.root, stores["zarr"], "sceneflow", crop=CROP, seed=0)
    a, b = ds[0], plain[0]
    assert torch.allclose(a["left"], 1 - b["left"]) and a["modes"] == b["modes"]
    with pytest.raises(ValueError, match="at least one item"):
        collate_stereo([])
    full = StereoModesDataset(tree.root, None, "sceneflow", crop=None)
    with pytest.raises(ValueError, match=r"share one size.*pass crop"):
        collate_stereo([b, full[0]])
    bare = StereoModesDataset(tree.root, None, "sceneflow", crop=CROP, with_modes=False)[0]
    with pytest.raises(ValueError, match="some items carry tables"):
        collate_stereo([b, bare])
    assert "modes" not in collate_stereo([bare, bare])


def _invert(left, right):
    return 1 - left, 1 - right


def test_read_image_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.png does not exist"):
        read_image(tmp_path / "nope.png")
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(OSError, match="bad.png cannot be read"):
        read_image(tmp_path / "bad.png")


def _png_declaring(path, h, w, colour_type=2):
    """A PNG whose header declares ``h x w`` pixels (8-bit RGB) over a few bytes of
    image data: what a header check refuses before anything is decoded."""
    import struct
    import zlib

    def chunk(ctype, data):
        return (struct.pack(">I", len(data)) + ctype + data
                + struct.pack(">I", zlib.crc32(ctype + data)))
    ihdr = struct.pack(">IIBBBBB", w, h, 8, colour_type, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
                     + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b""))
    return path


def test_read_image_refuses_before_decoding(tmp_path):
    """A dataset tree is untrusted input: a FIFO where an image belongs is refused
    (a DataLoader worker would block on it for good), and an image's size is checked
    from its header, against the pixel cap and the ground truth's shape, before
    Pillow decodes (allocates) anything."""
    import threading

    from gtcompile.io import MAX_PIXELS

    fifo = tmp_path / "fifo.png"
    os.mkfifo(fifo)
    got = []

    def read():
        try:
            read_image(fifo)
        except OSError as e:
            got.append(str(e))
    t = threading.Thread(target=read, daemon=True)
    t.start()
    t.join(30)
    assert not t.is_alive(), "read_image blocked on a FIFO"
    assert got and got[0].startswith(f"image {fifo} cannot be read: is a FIFO")

    side = int(MAX_PIXELS ** 0.5) + 1  # just over the cap, under Pillow's bomb limits
    with pytest.raises(OSError, match=f"declares {side}x{side} pixels, more than the "
                                      f"{MAX_PIXELS}"):
        read_image(_png_declaring(tmp_path / "big.png", side, side))
    with pytest.raises(OSError, match="huge.png cannot be read: .*decompression bomb"):
        read_image(_png_declaring(tmp_path / "huge.png", 30000, 30000))  # Pillow's own
    with pytest.raises(ValueError, match="image .*wide.png is 500x600 pixels, expected 24x48"):
        read_image(_png_declaring(tmp_path / "wide.png", 500, 600), (24, 48))
    img = np.arange(24 * 48 * 3, dtype=np.uint8).reshape(24, 48, 3)
    from PIL import Image
    Image.fromarray(img).save(tmp_path / "ok.png")
    assert np.array_equal(read_image(tmp_path / "ok.png", (24, 48)), img)


def test_dataset_refuses_an_image_of_the_wrong_size_before_decoding_it(tmp_path):
    tree = make_sceneflow(tmp_path / "sf", n=1, size=(24, 48))
    ds = StereoModesDataset(tree.root, None, "sceneflow")
    key = ds.samples[0].key
    _png_declaring(Path(tree.meta[key]["right_image"]), 2400, 4800)
    with pytest.raises(ValueError, match=f"{key}: ground truth is 24x48 but image "
                                         f".* is 2400x4800 pixels, expected 24x48"):
        ds[0]


def test_a_store_rebuilt_with_other_params_after_the_dataset_was_made_is_refused(tmp_path):
    # the parameters are checked when the dataset is made; a worker opens the store
    # later, so a rebuild with --overwrite in between must not feed it 1x5 tables
    tree = make_sceneflow(tmp_path / "sf", n=1, size=SIZE, parts=("FlyingThings3D",),
                          ft3d_splits=("TRAIN",))
    store = tmp_path / "s.zarr"
    build(tree.root, store, dataset="sceneflow", workers=1)
    ds = StereoModesDataset(tree.root, store, "sceneflow", crop=CROP, window=(1, 9))
    build(tree.root, store, dataset="sceneflow", workers=1, window=(1, 5), overwrite=True)
    with pytest.raises(StoreError, match=r"now holds tables built with window 1x5.*made for "
                                         r"window 1x9.*rebuilt since"):
        ds[0]


def test_the_dataset_layout_is_detected_as_the_cli_does(tmp_path):
    # the default was "sceneflow": a KITTI root failed with "expected FlyingThings3D/..."
    from fake_trees import make_kitti2015
    from gtcompile.errors import DatasetLayoutError

    k = make_kitti2015(tmp_path / "k", n=2, views=("left",))
    ds = StereoModesDataset(k.root, None)
    assert ds.dataset == "kitti2015" and len(ds) == 2
    sf = make_sceneflow(tmp_path / "sf", n=1, size=SIZE, parts=("FlyingThings3D",),
                        ft3d_splits=("TRAIN",))
    assert StereoModesDataset(sf.root, None).dataset == "sceneflow"
    with pytest.raises(DatasetLayoutError, match=r"cannot tell the dataset layout .*pass "
                                                 r"--dataset \(dataset= in Python\)"):
        StereoModesDataset(tmp_path, None)
