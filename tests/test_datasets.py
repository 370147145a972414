"""Dataset layouts: discovery against what the fake trees wrote and against a naive
pathlib oracle, pairing by name, every error path, and load_disparity conventions."""
import os
import re
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from gtcompile import io as gio
from gtcompile.datasets import LAYOUTS, DatasetOptionError, Sample, discover, load_disparity
from gtcompile.datasets.glob import _glob_match
from gtcompile.datasets.tree import LOCAL
from gtcompile.errors import DatasetLayoutError, DisparityReadError, GtcompileError

from fake_trees import (make_eth3d, make_kitti2012, make_kitti2015, make_middlebury,
                        make_sceneflow, write_list)

FIELDS = ("view", "split", "subset", "other_view_key", "left_image", "right_image")


def assert_matches_tree(samples, tree, keys=None, dataset=None, sparse=False):
    """Every sample is exactly what the tree wrote, keys sorted, nothing missing."""
    keys = tree.keys() if keys is None else keys
    got = [s.key for s in samples]
    assert got == sorted(got), "samples must be sorted by key"
    assert got == keys
    for s in samples:
        m = tree.meta[s.key]
        assert s.path == tree.root / s.key and s.path.is_absolute()
        assert s.dataset == (dataset or tree.dataset)
        assert s.sparse is sparse
        assert s.root == tree.root
        for f in FIELDS:
            assert getattr(s, f) == m[f], (s.key, f, getattr(s, f), m[f])


def E(text):
    return re.escape(str(text))


# ------------------------------------------------------------------------ sceneflow


@pytest.fixture(scope="module")
def sceneflow(tmp_path_factory):
    return make_sceneflow(tmp_path_factory.mktemp("sf") / "SceneFlow", negative_right=True)


def test_sceneflow_both_views_match_tree(sceneflow):
    samples = discover(sceneflow.root, "sceneflow", views=("left", "right"))
    assert_matches_tree(samples, sceneflow)
    assert {s.subset for s in samples} == {"FlyingThings3D", "Driving", "Monkaa"}
    assert discover(sceneflow.root, "sceneflow", views=("right", "left")) == samples


def test_sceneflow_default_is_left_view_all_splits(sceneflow):
    samples = discover(sceneflow.root)
    assert_matches_tree(samples, sceneflow, keys=sceneflow.keys(view="left"))
    # the right view's key is reported even though only the left view was asked for
    assert all(s.other_view_key == s.key.replace("/left/", "/right/") for s in samples)
    right = discover(sceneflow.root, views="right")
    assert_matches_tree(right, sceneflow, keys=sceneflow.keys(view="right"))


def test_flyingthings_train_and_test_never_mix(sceneflow):
    train = discover(sceneflow.root, split="train", views=("left", "right"))
    test = discover(sceneflow.root, split="test", views=("left", "right"))
    assert_matches_tree(train, sceneflow, keys=sceneflow.keys(split="train"))
    assert_matches_tree(test, sceneflow, keys=sceneflow.keys(split="test"))
    assert all("/TEST/" in s.key and s.subset == "FlyingThings3D" for s in test)
    assert not any("/TEST/" in s.key for s in train)
    # same frame names in TRAIN and TEST: the keys keep them apart
    names = lambda ss, sub: {s.key.rsplit("/", 1)[1] for s in ss if s.subset == sub}
    assert names(train, "FlyingThings3D") == names(test, "FlyingThings3D")
    assert {s.subset for s in train} == {"FlyingThings3D", "Driving", "Monkaa"}


def test_flyingthings_split_folder_case_insensitive(tmp_path):
    tree = make_sceneflow(tmp_path, n=2, parts=("FlyingThings3D",), views=("left",),
                          with_images=False)
    disp = tmp_path / "FlyingThings3D" / "disparity"
    (disp / "TRAIN").rename(disp / "train")
    (disp / "TEST").rename(disp / "Test")
    train = discover(tmp_path, split="train")
    test = discover(tmp_path, split="test")
    assert [s.key for s in train] == [k.replace("/TRAIN/", "/train/")
                                      for k in tree.keys(split="train")]
    assert [s.key for s in test] == [k.replace("/TEST/", "/Test/")
                                     for k in tree.keys(split="test")]
    assert {s.split for s in train} == {"train"} and {s.split for s in test} == {"test"}


def test_sceneflow_pairs_by_name_not_position(tmp_path):
    """Holes in the right view and in the images: sorted-position pairing would pair
    left frame 0006 with right frame 0007; name pairing must not."""
    tree = make_sceneflow(tmp_path, n=4, parts=("FlyingThings3D",), ft3d_splits=("TRAIN",))
    base = "FlyingThings3D/disparity/TRAIN/A/0000"
    img = tmp_path / "FlyingThings3D/frames_cleanpass/TRAIN/A/0000"
    tree.remove(f"{base}/right/0006.pfm")
    tree.remove(f"{base}/left/0009.pfm")
    tree.remove(img / "right/0007.png")
    tree.remove(img / "left/0008.png")
    samples = discover(tmp_path, views=("left", "right"))
    assert_matches_tree(samples, tree)
    by = {s.key: s for s in samples}
    assert by[f"{base}/left/0006.pfm"].other_view_key is None
    assert by[f"{base}/left/0007.pfm"].other_view_key == f"{base}/right/0007.pfm"
    assert by[f"{base}/right/0009.pfm"].other_view_key is None
    assert by[f"{base}/left/0007.pfm"].left_image is None
    assert by[f"{base}/left/0006.pfm"].left_image == img / "left/0006.png"
    assert by[f"{base}/left/0006.pfm"].right_image == img / "right/0006.png"
    assert by[f"{base}/right/0009.pfm"].right_image == img / "right/0009.png"


def test_sceneflow_single_part_root(tmp_path):
    root = tmp_path / "FlyingThings3D"
    tree = make_sceneflow(root, n=2, parts=("FlyingThings3D",), single_part=True)
    samples = discover(root, views=("left", "right"))
    assert_matches_tree(samples, tree)
    assert all(s.key.startswith("disparity/") for s in samples)
    assert discover(root, split="test")[0].key.startswith("disparity/TEST/")
    s = samples[0]
    assert s.image_paths() == (s.left_image, s.right_image)
    rel = s.key[len("disparity/"):-len(".pfm")].rsplit("/", 2)[0]
    assert s.left_image == root / "frames_cleanpass" / rel / "left" / (s.path.stem + ".png")


def test_sceneflow_single_part_root_needs_its_name(tmp_path):
    root = tmp_path / "mydata"
    make_sceneflow(root, n=1, parts=("Driving",), single_part=True, with_images=False)
    with pytest.raises(DatasetLayoutError, match=E("'mydata' is none of FlyingThings3D, "
                                                   "Driving, Monkaa")):
        discover(root)
    # a symlink named after the part is enough
    link = tmp_path / "Driving"
    link.symlink_to(root)
    assert [s.subset for s in discover(link)] == ["Driving"]


def test_sceneflow_images_passes(tmp_path):
    make_sceneflow(tmp_path, n=1, parts=("Monkaa",), passes=("final",))
    s = discover(tmp_path)[0]
    assert "frames_finalpass" in str(s.left_image)
    assert s.image_paths("final") == (s.left_image, s.right_image)
    with pytest.raises(FileNotFoundError, match="frames_cleanpass.*0048.png.*does not exist"):
        s.image_paths("clean")
    with pytest.raises(DatasetOptionError, match=E("pass_ must be one of ('clean', 'final'), "
                                                   "got 'dirty'")):
        s.image_paths("dirty")
    both = tmp_path / "both"
    make_sceneflow(both, n=1, parts=("Monkaa",), passes=("clean", "final"))
    s = discover(both)[0]
    assert "frames_cleanpass" in str(s.left_image)
    lf, rf = s.image_paths("final")
    assert "frames_finalpass" in str(lf) and lf.name == "0048.png" and rf.parent.name == "right"


def test_sceneflow_images_absent_are_none(tmp_path):
    make_sceneflow(tmp_path, n=2, with_images=False)
    samples = discover(tmp_path, views=("left", "right"))
    assert samples and all(s.left_image is None and s.right_image is None for s in samples)
    with pytest.raises(FileNotFoundError, match="frames_cleanpass"):
        samples[0].image_paths()


def test_hidden_files_ignored_and_symlinks_followed(tmp_path):
    tree = make_sceneflow(tmp_path / "data", n=2, parts=("Monkaa",), views=("left",),
                          with_images=False)
    leaf = tmp_path / "data/Monkaa/disparity/a_rain_of_stones_x2/left"
    (leaf / ".0001.pfm").write_bytes(b"junk")
    (leaf.parent.parent / ".trash" / "left").mkdir(parents=True)
    (leaf.parent.parent / ".trash" / "left" / "0001.pfm").write_bytes(b"junk")
    (leaf / "._0048.pfm").write_bytes(b"junk")
    # a scene that lives elsewhere, linked in; and a loop back to an ancestor
    other = tmp_path / "elsewhere" / "flower_storm_x2" / "left"
    other.mkdir(parents=True)
    gio.write_pfm(other / "0100.pfm", np.ones((4, 5), np.float32))
    (tmp_path / "data/Monkaa/disparity/flower_storm_x2").symlink_to(other.parent)
    (leaf / "loop").symlink_to(leaf.parent.parent)
    keys = [s.key for s in discover(tmp_path / "data")]
    assert keys == sorted(tree.keys() + ["Monkaa/disparity/flower_storm_x2/left/0100.pfm"])


def test_sceneflow_layout_errors(tmp_path):
    with pytest.raises(DatasetLayoutError, match=E(f"dataset root {tmp_path / 'nope'} does "
                                                   f"not exist")):
        discover(tmp_path / "nope")
    (tmp_path / "f.txt").write_text("x")
    with pytest.raises(DatasetLayoutError, match="is not a directory"):
        discover(tmp_path / "f.txt")
    bad = tmp_path / "bad"
    (bad / "a").mkdir(parents=True)
    (bad / "c").mkdir()
    (bad / "b.txt").write_text("x")
    (bad / ".hidden").write_text("x")
    with pytest.raises(DatasetLayoutError, match=E(
            f"expected FlyingThings3D/, Driving/ or Monkaa/ with disparity/**/left/*.pfm "
            f"under {bad}; found: a/, b.txt, c/ (3 entries)")):
        discover(bad)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetLayoutError, match=E("found: nothing (empty folder)")):
        discover(empty, views=("left", "right"))
    assert issubclass(DatasetLayoutError, GtcompileError)


def test_sceneflow_nothing_for_split_or_view(tmp_path):
    make_sceneflow(tmp_path, n=1, parts=("Driving", "Monkaa"), views=("left",),
                   with_images=False)
    with pytest.raises(DatasetLayoutError, match=E(
            "FlyingThings3D/disparity/TEST/**/left/*.pfm matched nothing") + ".*no test split"):
        discover(tmp_path, split="test")
    with pytest.raises(DatasetLayoutError, match=E("Driving/disparity/**/right/*.pfm matched "
                                                   "nothing")):
        discover(tmp_path, views=("left", "right"))
    ft = tmp_path / "ft"
    make_sceneflow(ft, n=1, parts=("FlyingThings3D",), ft3d_splits=("TEST",),
                   with_images=False)
    with pytest.raises(DatasetLayoutError, match=E("FlyingThings3D/disparity/TRAIN/**/left/"
                                                   "*.pfm matched nothing")):
        discover(ft, split="train")
    assert {s.split for s in discover(ft)} == {"test"}


def test_sceneflow_part_without_disparity_or_outside_train_test(tmp_path):
    make_sceneflow(tmp_path, n=1, parts=("Driving",), with_images=False)
    (tmp_path / "Monkaa" / "frames_cleanpass").mkdir(parents=True)
    with pytest.raises(DatasetLayoutError, match=E("expected Monkaa/disparity/ (SceneFlow "
                                                   "ground truth)") + ".*frames_cleanpass/"):
        discover(tmp_path)
    shutil.rmtree(tmp_path / "Monkaa")
    stray = tmp_path / "FlyingThings3D/disparity/VAL/A/0000/left"
    stray.mkdir(parents=True)
    gio.write_pfm(stray / "0006.pfm", np.ones((2, 2), np.float32))
    with pytest.raises(DatasetLayoutError, match="TRAIN/ or .*TEST/, found 'VAL'"):
        discover(tmp_path)
    (tmp_path / "flyingthings3d").mkdir()
    if not (tmp_path / "FLYINGTHINGS3D").exists():  # case-sensitive file system
        with pytest.raises(DatasetLayoutError, match="holds both"):
            discover(tmp_path)


def naive_sceneflow(root, split, views):
    """Slow, obvious oracle: rglob every part's disparity folder, pair by string."""
    root = Path(root)
    out = {}
    for part in ("FlyingThings3D", "Driving", "Monkaa"):
        for p in sorted((root / part / "disparity").rglob("*.pfm")):
            rel = p.relative_to(root).as_posix()
            parts = rel.split("/")
            view = parts[-2]
            sp = ("test" if parts[2] == "TEST" else "train") if part == "FlyingThings3D" \
                else "train"
            if view not in views or split not in ("all", sp):
                continue
            other = rel.replace(f"/{view}/", "/right/" if view == "left" else "/left/")
            imgs = [root / rel.replace("/disparity/", "/frames_cleanpass/").replace(
                f"/{view}/", f"/{v}/")[:-4] for v in ("left", "right")]
            imgs = [Path(str(i) + ".png") for i in imgs]
            ok = all(i.exists() for i in imgs)
            out[rel] = (view, sp, part, other if (root / other).exists() else None,
                        imgs[0] if ok else None, imgs[1] if ok else None)
    return out


@settings(max_examples=25, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
@given(keep=st.lists(st.booleans(), min_size=48, max_size=48),
       split=st.sampled_from(["all", "train"]),
       views=st.sampled_from([("left",), ("right",), ("left", "right")]))
def test_sceneflow_random_holes_match_naive_oracle(tmp_path_factory, keep, split, views):
    base = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    tree = make_sceneflow(base, n=2, size=(3, 4), parts=("FlyingThings3D", "Driving"))
    files = sorted(p for p in tree.paths if p.suffix in (".pfm", ".png"))
    for p, k in zip(files, keep * 2):
        if not k:
            p.unlink()
    want = naive_sceneflow(base, split, views)
    try:
        got = discover(base, split=split, views=views)
    except DatasetLayoutError as err:
        # only when a part has nothing for a view, and the error names such a glob
        empty = [(part, v) for part in ("FlyingThings3D", "Driving") for v in views
                 if not any(k.startswith(part + "/") and w[0] == v for k, w in want.items())]
        assert empty, f"discover failed on a tree where every part has files: {err}"
        assert any(re.search(f"{part}/disparity/.*/{v}/\\*\\.pfm matched nothing", str(err))
                   for part, v in empty), str(err)
        return
    assert [s.key for s in got] == sorted(want)
    for s in got:
        assert (s.view, s.split, s.subset, s.other_view_key, s.left_image,
                s.right_image) == want[s.key]


# ---------------------------------------------------------------------------- KITTI


def test_kitti2015_occ_noc_views_and_frame11_ignored(tmp_path):
    tree = make_kitti2015(tmp_path, decoy_frame11=True)
    occ = [k for k in tree.keys() if "occ" in k]
    samples = discover(tmp_path, "kitti2015", views=("left", "right"))
    assert_matches_tree(samples, tree, keys=occ, sparse=True)
    assert not any("_11" in s.key for s in samples)
    assert {s.split for s in samples} == {"train"} and {s.subset for s in samples} == {"training"}
    noc = discover(tmp_path, "kitti2015", kitti_gt="noc")
    assert_matches_tree(noc, tree, keys=tree.keys(view="left")[:3], sparse=True)
    assert all("disp_noc_0" in s.key and "disp_noc_1" in s.other_view_key for s in noc)
    assert all(s.left_image.name.endswith("_10.png") for s in samples)
    assert LAYOUTS["kitti2015"].sparse and LAYOUTS["kitti2012"].sparse


def test_kitti2015_pairs_by_name_with_gaps(tmp_path):
    tree = make_kitti2015(tmp_path, frames=(0, 3, 7, 12), with_noc=False)
    tree.remove("training/disp_occ_1/000003_10.png")
    tree.remove("training/image_3/000007_10.png")
    samples = discover(tmp_path, "kitti2015", views=("left", "right"))
    assert_matches_tree(samples, tree, sparse=True)
    by = {s.key: s for s in samples}
    assert by["training/disp_occ_0/000003_10.png"].other_view_key is None
    assert by["training/disp_occ_0/000012_10.png"].other_view_key == \
        "training/disp_occ_1/000012_10.png"
    assert by["training/disp_occ_0/000007_10.png"].left_image is None
    s12 = by["training/disp_occ_1/000012_10.png"]
    assert s12.image_paths() == (tmp_path / "training/image_2/000012_10.png",
                                 tmp_path / "training/image_3/000012_10.png")
    with pytest.raises(FileNotFoundError, match="no left/right images known"):
        by["training/disp_occ_0/000007_10.png"].image_paths()
    with pytest.raises(DatasetOptionError, match="applies to sceneflow only"):
        s12.image_paths("final")


def test_kitti2012(tmp_path):
    tree = make_kitti2012(tmp_path, decoy_frame11=True)
    samples = discover(tmp_path, "kitti2012")
    assert_matches_tree(samples, tree, keys=[k for k in tree.keys() if "disp_occ/" in k],
                        sparse=True)
    assert samples[0].left_image.parent.name == "colored_0"
    noc = discover(tmp_path, "kitti2012", kitti_gt="noc")
    assert [s.key for s in noc] == [k for k in tree.keys() if "disp_noc/" in k]
    with pytest.raises(DatasetOptionError, match=E("kitti2012 has no right-view ground truth "
                                                   "(available: left)")):
        discover(tmp_path, "kitti2012", views=("left", "right"))


def test_kitti_layout_errors(tmp_path):
    k12 = tmp_path / "k12"
    make_kitti2012(k12, with_images=False)
    with pytest.raises(DatasetLayoutError, match=E("expected training/disp_occ_0/*_10.png") +
                       ".*" + E("this looks like KITTI 2012: use dataset='kitti2012'")):
        discover(k12, "kitti2015")
    with pytest.raises(DatasetLayoutError, match=E("ROOT looks like the training/ folder "
                                                   "itself: pass its parent")):
        discover(k12 / "training", "kitti2012")
    k15 = tmp_path / "k15"
    make_kitti2015(k15, views=("left",), with_images=False, with_noc=False)
    with pytest.raises(DatasetLayoutError, match=E("expected training/disp_occ_1/*_10.png")):
        discover(k15, "kitti2015", views=("left", "right"))
    with pytest.raises(DatasetLayoutError, match=E("expected training/disp_noc_0/*_10.png")):
        discover(k15, "kitti2015", kitti_gt="noc")
    for f in (k15 / "training/disp_occ_0").iterdir():
        f.rename(f.with_name(f.name.replace("_10", "_11")))
    with pytest.raises(DatasetLayoutError, match=E("training/disp_occ_0/*_10.png matched "
                                                   "nothing")):
        discover(k15, "kitti2015")
    with pytest.raises(DatasetOptionError, match=E("split='test' cannot be used with "
                                                   "dataset='kitti2015'")):
        discover(k15, "kitti2015", split="test")
    with pytest.raises(DatasetLayoutError, match=E("expected training/disp_occ_0/*_10.png "
                                                   "under") + ".*found: nothing"):
        (tmp_path / "e").mkdir()
        discover(tmp_path / "e", "kitti2015")


# ---------------------------------------------------------------- Middlebury, ETH3D


@pytest.mark.parametrize("style", ["2014", "eval3"])
def test_middlebury(tmp_path, style):
    scenes = ("Adirondack-perfect", "Motorcycle-imperfect") if style == "2014" \
        else ("Adirondack", "Jadeplant", "Motorcycle")
    tree = make_middlebury(tmp_path, scenes=scenes, style=style)
    samples = discover(tmp_path, "middlebury", views=("left", "right"))
    assert_matches_tree(samples, tree)
    assert {s.subset for s in samples} == set(scenes)
    left = discover(tmp_path, "middlebury")
    assert [s.key for s in left] == tree.keys(view="left")


def test_middlebury_right_view_where_present(tmp_path):
    make_middlebury(tmp_path, scenes=("A", "B"), style="eval3")
    (tmp_path / "B" / "disp1GT.pfm").unlink()
    samples = discover(tmp_path, "middlebury", views=("left", "right"))
    assert [s.key for s in samples] == ["A/disp0GT.pfm", "A/disp1GT.pfm", "B/disp0GT.pfm"]
    assert samples[2].other_view_key is None
    (tmp_path / "A" / "disp1GT.pfm").unlink()
    with pytest.raises(DatasetLayoutError, match=E("*/disp1.pfm or */disp1GT.pfm matched "
                                                   "nothing")):
        discover(tmp_path, "middlebury", views=("right",))


def test_middlebury_errors(tmp_path):
    make_middlebury(tmp_path / "m", scenes=("A", "B"), style="eval3")
    shutil.copy(tmp_path / "m/A/disp0GT.pfm", tmp_path / "m/A/disp0.pfm")
    with pytest.raises(DatasetLayoutError, match="holds both disp0.pfm and disp0GT.pfm"):
        discover(tmp_path / "m", "middlebury")
    (tmp_path / "m/A/disp0.pfm").unlink()
    (tmp_path / "m/B/disp0GT.pfm").unlink()
    (tmp_path / "m/B/disp1GT.pfm").unlink()
    with pytest.raises(DatasetLayoutError, match=E("have im0.png but no disp0.pfm or "
                                                   "disp0GT.pfm ground truth: B/")):
        discover(tmp_path / "m", "middlebury")
    ev = tmp_path / "MiddEval3"
    make_middlebury(ev / "trainingH", scenes=("A",), style="eval3")
    make_middlebury(ev / "trainingQ", scenes=("A",), style="eval3")
    with pytest.raises(DatasetLayoutError, match=E("ROOT looks like MiddEval3/ itself") +
                       ".*trainingH or .*trainingQ"):
        discover(ev, "middlebury")
    assert [s.key for s in discover(ev / "trainingQ", "middlebury")] == ["A/disp0GT.pfm"]


@pytest.mark.parametrize("style", ["flat", "split"])
def test_eth3d(tmp_path, style):
    tree = make_eth3d(tmp_path, style=style)
    samples = discover(tmp_path, "eth3d")
    assert_matches_tree(samples, tree)
    assert all(s.image_paths()[0].name == "im0.png" for s in samples)
    if style == "split":  # ROOT = two_view_training_gt beside two_view_training
        gt = discover(tmp_path / "two_view_training_gt", "eth3d")
        assert [s.key for s in gt] == [k.split("/", 1)[1] for k in tree.keys()]
        assert [s.left_image for s in gt] == [s.left_image for s in samples]
        with pytest.raises(DatasetLayoutError, match="ships separately as "
                                                     "two_view_training_gt"):
            discover(tmp_path / "two_view_training", "eth3d")
    with pytest.raises(DatasetOptionError, match=E("eth3d has no right-view ground truth")):
        discover(tmp_path, "eth3d", views=("left", "right"))


# ------------------------------------------------------------------------ list, glob


def test_list_layout(tmp_path, sceneflow):
    keys = sceneflow.keys()[::-1]  # the list's order does not matter
    lf = write_list(sceneflow, tmp_path / "train.txt", keys=keys)
    with open(lf, "a") as f:
        f.write("\n   \n# trailing comment\n")
    samples = discover(sceneflow.root, "list", list_file=lf, column=2, image_columns=(0, 1))
    assert [s.key for s in samples] == sorted(keys)
    for s in samples:
        m = sceneflow.meta[s.key]
        assert (s.left_image, s.right_image) == (m["left_image"], m["right_image"])
        assert s.view == "left" and s.split is None and s.other_view_key is None
        assert s.subset == s.key.split("/")[0] and s.dataset == "list" and not s.sparse
    last = discover(sceneflow.root, "list", list_file=lf, column=-1, sparse=True)
    assert [s.key for s in last] == sorted(keys) and all(s.sparse for s in last)
    assert all(s.left_image is None for s in last)


def test_list_layout_errors(tmp_path, sceneflow):
    root = sceneflow.root
    k = sceneflow.keys()
    lf = tmp_path / "l.txt"
    lf.write_text(f"# header\n{k[0]}\n\n{k[1]}\n{k[1][:-4]}_missing.pfm\n")
    with pytest.raises(DatasetLayoutError, match=E(f"{lf}:5: listed disparity file "
                                                   f"{root / k[1][:-4]}_missing.pfm does "
                                                   f"not exist")):
        discover(root, "list", list_file=lf)
    lf.write_text(f"{k[0]}\n{k[1]}\n./{k[0]}\n")
    with pytest.raises(DatasetLayoutError, match=E(f"{lf}:3: duplicate disparity key {k[0]} "
                                                   f"(first listed on line 1)")):
        discover(root, "list", list_file=lf)
    lf.write_text(f"a b {k[0]}\nc {k[1]}\n")
    with pytest.raises(DatasetLayoutError, match=E(f"{lf}:2: line has 2 column(s), column 2")):
        discover(root, "list", list_file=lf, column=2)
    lf.write_text(f"../{k[0]}\n")
    with pytest.raises(DatasetLayoutError, match=E(f"{lf}:1: path '../{k[0]}' is not inside")):
        discover(root, "list", list_file=lf)
    lf.write_text(f"{root / k[0]}\n")  # absolute paths under ROOT are fine
    assert [s.key for s in discover(root, "list", list_file=lf)] == [k[0]]
    # the images a list names are held to the disparity's rules: under ROOT, and there
    m = sceneflow.meta[k[0]]
    li, ri = (Path(m[f"{s}_image"]).relative_to(root).as_posix() for s in ("left", "right"))
    outside = tmp_path / "elsewhere.png"
    outside.write_bytes(Path(m["left_image"]).read_bytes())
    for line, want in [
            (f"../elsewhere.png {ri} {k[0]}", f"{lf}:1: left image path '../elsewhere.png' "
                                               f"is not inside the dataset root {root}"),
            (f"{li} {outside} {k[0]}", f"{lf}:1: right image path '{outside}' is not "
                                        f"inside the dataset root {root}"),
            (f"{li} {li[:-4]}_gone.png {k[0]}", f"{lf}:1: listed right image "
                                                 f"{root / li[:-4]}_gone.png does not exist")]:
        lf.write_text(line + "\n")
        with pytest.raises(DatasetLayoutError, match=E(want)):
            discover(root, "list", list_file=lf, column=2, image_columns=(0, 1))
    lf.write_text(f"{root / li} ./{ri} {k[0]}\n- - {k[1]}\n")  # absolute, normalised; none
    got = discover(root, "list", list_file=lf, column=2, image_columns=(0, 1))
    assert (got[0].left_image, got[0].right_image) == (m["left_image"], m["right_image"])
    assert (got[1].left_image, got[1].right_image) == (None, None)
    lf.write_text(f"{li} - {k[0]}\n")
    with pytest.raises(DatasetLayoutError, match=E(f"{lf}:1: one image column is '-' (no "
                                                   f"image) and the other is not")):
        discover(root, "list", list_file=lf, column=2, image_columns=(0, 1))
    lf.write_text("# only a comment\n\n")
    with pytest.raises(DatasetLayoutError, match="lists no files"):
        discover(root, "list", list_file=lf)
    with pytest.raises(DatasetLayoutError, match=E(f"list file {tmp_path / 'x.txt'} does not "
                                                   f"exist")):
        discover(root, "list", list_file=tmp_path / "x.txt")
    with pytest.raises(DatasetOptionError, match="list_file is required"):
        discover(root, "list")
    with pytest.raises(DatasetOptionError, match="column must be an integer"):
        discover(root, "list", list_file=lf, column="2")


def test_glob_layout(sceneflow):
    pat = "*/disparity/**/right/*.pfm"
    samples = discover(sceneflow.root, "glob", pattern=pat)
    assert [s.key for s in samples] == sceneflow.keys(view="right")
    assert all(s.subset == s.key.split("/")[0] and s.view == "left" and s.split is None
               for s in samples)
    assert [s.key for s in discover(sceneflow.root, "glob", pattern="Monkaa/**/left/0048.pfm")
            ] == ["Monkaa/disparity/a_rain_of_stones_x2/left/0048.pfm"]
    monkaa = [k for k in sceneflow.keys() if k.startswith("Monkaa/")]
    imgs = sorted(p.relative_to(sceneflow.root).as_posix() for p in sceneflow.images
                  if p.relative_to(sceneflow.root).parts[0] == "Monkaa")
    assert [s.key for s in discover(sceneflow.root, "glob", pattern="Monkaa/**")] == \
        sorted(monkaa + imgs)
    with pytest.raises(DatasetLayoutError, match=E(f"pattern '**/*.flo' matched no files "
                                                   f"under {sceneflow.root}")):
        discover(sceneflow.root, "glob", pattern="**/*.flo")
    with pytest.raises(DatasetOptionError, match="pattern must be relative to ROOT"):
        discover(sceneflow.root, "glob", pattern="/etc/*.pfm")
    with pytest.raises(DatasetOptionError, match="no '..'"):
        discover(sceneflow.root, "glob", pattern="../*/*.pfm")
    with pytest.raises(DatasetOptionError, match="pattern is required"):
        discover(sceneflow.root, "glob")
    with pytest.raises(DatasetOptionError, match=E("split='train' cannot be used with "
                                                   "dataset='glob'")):
        discover(sceneflow.root, "glob", pattern="**/*.pfm", split="train")


@pytest.mark.parametrize("pattern", [
    "**/*.pfm", "*/disparity/**/left/*.pfm", "FlyingThings3D/disparity/TRAIN/A/0000/left/000[67].pfm",
    "**/left/*.p?m", "*/frames_cleanpass/**/0048.png", "Driving/**/*", "*", "**/fast/**/*.pfm",
    "Monkaa/disparity/a_rain_of_stones_x2/left/0049.pfm", "nothing/**/*.pfm",
])
def test_glob_matches_pathlib(sceneflow, pattern):
    want = sorted(p.relative_to(sceneflow.root).as_posix()
                  for p in sceneflow.root.glob(pattern) if p.is_file())
    got = ["/".join(parts) for parts in _glob_match(LOCAL, str(sceneflow.root), pattern)]
    assert got == want


def test_glob_follows_symlinks_skips_hidden_and_dirs(tmp_path):
    (tmp_path / "real" / "x").mkdir(parents=True)
    (tmp_path / "root" / ".hid").mkdir(parents=True)
    (tmp_path / "real" / "x" / "a.pfm").write_bytes(b"")
    (tmp_path / "root" / ".hid" / "b.pfm").write_bytes(b"")
    (tmp_path / "root" / ".c.pfm").write_bytes(b"")
    (tmp_path / "root" / "d.pfm").mkdir()  # a directory is not a match
    (tmp_path / "root" / "link").symlink_to(tmp_path / "real")
    (tmp_path / "real" / "x" / "up").symlink_to(tmp_path / "real")  # a loop
    keys = [s.key for s in discover(tmp_path / "root", "glob", pattern="**/*.pfm")]
    assert keys == ["link/x/a.pfm"]
    assert [s.key for s in discover(tmp_path / "root", "glob", pattern=".hid/*.pfm")] == \
        [".hid/b.pfm"]


def _break(path: Path, how: str) -> None:
    """Replace the file ``path`` by a broken link, a FIFO or a link to itself."""
    path.unlink()
    if how == "dangling":
        path.symlink_to(path.parent / "gone" / "x.pfm")
    elif how == "fifo":
        os.mkfifo(path)
    else:
        path.symlink_to(path.name)  # a loop: stat fails with ELOOP


@pytest.mark.parametrize("how", ["dangling", "fifo", "loop"])
def test_a_source_that_cannot_be_read_is_discovered_not_skipped(tmp_path, how):
    """A broken link, a FIFO or a link loop where a disparity file belongs is a sample
    like any other (reading it then says what is wrong), in every way a layout lists
    a tree: the SceneFlow walk, glob's walk (``**``) and listing (``*``), the other
    view's and the images' listings, and isfile."""
    tree = make_sceneflow(tmp_path / "sf", n=3, size=(8, 16), with_images=True)
    want = [s.key for s in discover(tree.root, "sceneflow", views=("left", "right"))]
    left = sorted(Path(tree.root).glob("FlyingThings3D/disparity/TRAIN/A/0000/left/*.pfm"))
    bad = left[1]
    _break(bad, how)
    # the right view of another frame, and that frame's left image
    _break(Path(str(left[2]).replace("/left/", "/right/")), how)
    img = Path(str(left[2]).replace("/disparity/", "/frames_cleanpass/")).with_suffix(".png")
    _break(img, how)
    got = discover(tree.root, "sceneflow", views=("left", "right"))
    assert [s.key for s in got] == want
    third = next(s for s in got if s.path == left[2])
    assert third.other_view_key is not None and third.left_image == img
    with pytest.raises(FileNotFoundError) as e:  # the pair's check says what is wrong
        third.image_paths()
    assert f"image {img} of {third.key} " + {
        "dangling": f"is a symbolic link to '{img.parent / 'gone' / 'x.pfm'}', which does not "
                    f"exist", "fifo": "is a FIFO, not a regular file",
        "loop": "cannot open: Too many levels of symbolic links"}[how] in str(e.value)
    assert [s.key for s in discover(tree.root, "glob", pattern="**/*.pfm")] == \
        sorted(str(p.relative_to(tree.root)) for p in Path(tree.root).rglob("*.pfm"))
    rel = bad.parent.relative_to(tree.root)
    keys = [s.key for s in discover(tree.root, "glob", pattern=f"{rel}/*.pfm")]
    assert f"{rel}/{bad.name}" in keys and len(keys) == 3
    assert LOCAL.isfile(str(bad))
    with pytest.raises(DisparityReadError) as e:
        load_disparity(next(s for s in got if s.path == bad))
    assert str(bad) in str(e.value)
    assert {"dangling": "is a symbolic link to", "fifo": "is a FIFO",
            "loop": "symbolic links"}[how] in str(e.value)
    if how == "dangling":
        assert str(bad.parent / "gone" / "x.pfm") in str(e.value)  # the target, named


@pytest.mark.parametrize("dataset, pattern", [
    ("glob", "*/*.pfm"), ("glob", "b/*.pfm"), ("glob", "**/*.pfm"), ("glob", "b/**"),
    ("glob", "*/[01].pfm")])
def test_a_folder_that_cannot_be_listed_is_an_error_not_an_empty_folder(
        tmp_path, monkeypatch, dataset, pattern):
    """Permissions (or a failing disk) that stop a folder being listed fail the
    discovery with a one-line error naming the folder, in every way a pattern lists a
    tree, instead of its files silently missing from the build. (The suite may run as
    root, whom chmod does not stop: the listing is made to fail instead.)"""
    for d in "ab":
        (tmp_path / d).mkdir()
        for i in range(2):
            (tmp_path / d / f"{i}.pfm").write_bytes(b"")
    assert len(discover(tmp_path, dataset, pattern=pattern)) in (2, 4)
    real = os.scandir
    denied = str(tmp_path / "b")

    def scandir(path="."):
        if os.fspath(path).rstrip("/") == denied:
            raise PermissionError(13, "Permission denied", denied)
        return real(path)
    monkeypatch.setattr(os, "scandir", scandir)
    with pytest.raises(DatasetLayoutError, match=f"cannot list {re.escape(denied)}: "
                                                 f"Permission denied"):
        discover(tmp_path, dataset, pattern=pattern)


# ------------------------------------------------------------------------- options


@pytest.mark.parametrize("kw, msg", [
    ({"dataset": "kitti"}, "dataset must be one of sceneflow, kitti2015, kitti2012, "
                           "middlebury, eth3d, list, glob; got 'kitti'"),
    ({"split": "val"}, "split must be one of ('train', 'test', 'all'), got 'val'"),
    ({"views": ()}, "views must be a non-empty selection"),
    ({"views": ("left", "left")}, "without repeats"),
    ({"views": ("centre",)}, "got ('centre',)"),
    ({"views": 3}, "views must be"),
    ({"kitti_gt": "all"}, "kitti_gt must be one of ('occ', 'noc'), got 'all'"),
    ({"kitti_gt": "noc"}, "kitti_gt applies to dataset kitti2015 / kitti2012 only, not "
                          "'sceneflow'"),
    ({"pattern": "**/*.pfm"}, "pattern applies to dataset glob only"),
    ({"list_file": "l.txt"}, "list_file applies to dataset list only"),
    ({"column": 2}, "column applies to dataset list only"),
    ({"sparse": True}, "sparse applies to dataset list / glob only"),
    ({"dataset": "list", "list_file": "x", "image_columns": (1,)},
     "image_columns must be two integers"),
    ({"dataset": "glob", "pattern": "*", "sparse": "yes"}, "sparse must be True, False"),
])
def test_bad_options(tmp_path, kw, msg):
    kw = dict(kw)
    dataset = kw.pop("dataset", "sceneflow")
    with pytest.raises(DatasetOptionError, match=E(msg)) as info:
        discover(tmp_path, dataset, **kw)
    assert isinstance(info.value, ValueError) and isinstance(info.value, GtcompileError)


def test_layouts_document_themselves():
    assert set(LAYOUTS) == {"sceneflow", "kitti2015", "kitti2012", "middlebury", "eth3d",
                            "list", "glob"}
    for name, lay in LAYOUTS.items():
        assert lay.name == name and lay.summary
        assert "Honours" in lay.__doc__
        assert set(lay.views) <= {"left", "right"}
    assert "disparity/" in LAYOUTS["sceneflow"].__doc__ and "TRAIN/" in LAYOUTS["sceneflow"].__doc__
    assert "disp_occ_0/" in LAYOUTS["kitti2015"].__doc__
    assert LAYOUTS["sceneflow"].views == ("left", "right") and LAYOUTS["kitti2012"].views == ("left",)


# ------------------------------------------------------------------ load_disparity


def test_load_disparity_sceneflow_abs(sceneflow):
    samples = discover(sceneflow.root, views=("left", "right"))
    right = [s for s in samples if s.view == "right"]
    raw = gio.read_disparity(right[0].path)
    assert np.nanmax(raw) < 0, "the fake right view is stored negative"
    for s in samples:
        d = load_disparity(s)
        assert d.dtype == np.float32 and d.shape == (40, 64) and d.flags.c_contiguous
        np.testing.assert_array_equal(d, sceneflow.arrays[s.key])
        assert np.all(d > 0)


def test_load_disparity_applies_abs_to_any_reader_output(monkeypatch, sceneflow):
    """The convention is the layout's, not the reader's: a fake reader's values come
    back absolute for SceneFlow and untouched for the other layouts."""
    import gtcompile.io

    fake = np.array([[-2.5, 3.0], [np.nan, -0.5]], np.float32)
    monkeypatch.setattr(gtcompile.io, "read_disparity", lambda p: fake.copy())
    s = discover(sceneflow.root)[0]
    np.testing.assert_array_equal(load_disparity(s), np.abs(fake))
    other = Sample(key="x.pfm", path=Path("/x.pfm"), dataset="glob", view="left", subset=".",
                   split=None)
    np.testing.assert_array_equal(load_disparity(other), fake)


def test_load_disparity_kitti_middlebury_eth3d(tmp_path):
    trees = [make_kitti2015(tmp_path / "k15", with_images=False),
             make_kitti2012(tmp_path / "k12", with_images=False),
             make_middlebury(tmp_path / "mb", with_images=False),
             make_eth3d(tmp_path / "eth", with_images=False)]
    for tree in trees:
        views = ("left", "right") if "right" in LAYOUTS[tree.dataset].views else ("left",)
        for s in discover(tree.root, tree.dataset, views=views):
            d = load_disparity(s)
            assert d.dtype == np.float32
            np.testing.assert_array_equal(d, tree.arrays[s.key])
            assert np.isnan(d).any() and np.nanmin(d) > 0


def test_load_disparity_broken_file(tmp_path):
    tree = make_eth3d(tmp_path, scenes=("s",), with_images=False)
    s = discover(tmp_path, "eth3d")[0]
    s.path.write_bytes(b"Pf\n4 4\n-1\n" + b"\0" * 7)
    with pytest.raises(DisparityReadError, match=E(str(s.path))):
        load_disparity(s)
    with pytest.raises(TypeError, match="expects a Sample"):
        load_disparity(str(tree.path(s.key)))


def test_samples_are_frozen_hashable_and_picklable(sceneflow):
    """DataLoader workers receive samples by pickling."""
    import dataclasses
    import pickle

    samples = discover(sceneflow.root, views=("left", "right"))
    assert pickle.loads(pickle.dumps(samples)) == samples
    assert len(set(samples)) == len(samples)
    with pytest.raises(dataclasses.FrozenInstanceError):
        samples[0].key = "x"


# ------------------------------------------------------------------------- detection
# Each row: the entries of a ROOT (a trailing "/" is a folder, else an empty file), the
# name of ROOT's folder, and the layout detect_dataset must name, or None when it must
# refuse. Written from the rules its docstring states, not from the layouts' code.
DETECT_CASES = [
    (["FlyingThings3D/"], "root", "sceneflow"),
    (["flyingthings3d/", "Driving/"], "root", "sceneflow"),  # any case, several parts
    (["disparity/"], "Monkaa", "sceneflow"),  # ROOT is one part
    (["disparity/"], "driving", "sceneflow"),
    (["frames_cleanpass/"], "Monkaa", None),  # a part without disparity/
    (["Driving"], "root", None),  # a file named like a part
    ([".FlyingThings3D/"], "root", None),  # hidden
    (["training/disp_occ_0/"], "root", "kitti2015"),
    (["training/disp_noc_0/"], "root", "kitti2015"),
    (["training/disp_occ/"], "root", "kitti2012"),
    (["training/disp_noc/"], "root", "kitti2012"),
    (["training/image_2/"], "root", None),
    (["training/disp_occ_0"], "root", None),  # a file, not a folder
    ([], "trainingH", "middlebury"),
    ([], "trainingQ", "middlebury"),
    ([], "trainingX", None),
    (["Adirondack/disp0.pfm"], "root", "middlebury"),
    (["Adirondack/disp0.pfm/"], "root", None),  # a folder named disp0.pfm
    (["Adirondack/disp0GT.pfm"], "root", None),  # MiddEval3 or ETH3D: not guessed
    (["two_view_training_gt/"], "root", "eth3d"),
    ([], "two_view_training_gt", "eth3d"),
    (["two_view_training_gt"], "root", None),  # a file
]


@pytest.mark.parametrize("entries,base,want", DETECT_CASES)
def test_detect_dataset_rules(tmp_path, entries, base, want):
    from gtcompile.datasets import detect_dataset

    root = tmp_path / base
    root.mkdir()
    for e in entries:
        p = root / e.rstrip("/")
        p.parent.mkdir(parents=True, exist_ok=True)
        if e.endswith("/"):
            p.mkdir()
        else:
            p.write_bytes(b"")
    if want is not None:
        assert detect_dataset(root) == want
        assert detect_dataset(str(root) + "/") == want
    else:
        with pytest.raises(DatasetLayoutError, match=r"looks like none of them\); pass "
                                                     r"--dataset \(dataset= in Python\), "
                                                     r"one of sceneflow, "
                                                     r"kitti2015, kitti2012, middlebury, "
                                                     r"eth3d, list, glob$"):
            detect_dataset(root)


def test_detect_dataset_names_every_layout_it_matches(tmp_path):
    from gtcompile.datasets import detect_dataset

    (tmp_path / "FlyingThings3D").mkdir()
    (tmp_path / "training" / "disp_occ").mkdir(parents=True)
    (tmp_path / "two_view_training_gt").mkdir()
    with pytest.raises(DatasetLayoutError, match=r"it looks like sceneflow and kitti2012 "
                                                 r"and eth3d\)"):
        detect_dataset(tmp_path)


def test_detect_dataset_documents_every_detected_layout():
    from gtcompile.datasets import detect_dataset

    doc = detect_dataset.__doc__
    rows = [line.split()[0] for line in doc.splitlines()
            if line.startswith("    ") and line[4:5].isalpha() and line[16:18] == "  "]
    assert rows == ["sceneflow", "kitti2015", "kitti2012", "middlebury", "eth3d"]
    assert [n for n, lay in LAYOUTS.items() if lay.detected_by] == rows
    assert "``FlyingThings3D/``, ``Driving/`` or ``Monkaa/`` (any case), or ROOT" in doc


def test_the_0_4_names_stay_importable():
    # the package split kept every public name of datasets.py, and a Sample pickled
    # by 0.4 names gtcompile.datasets.Sample
    import pickle

    import gtcompile.datasets as ds
    from gtcompile.build import detect_dataset

    for name in ("discover", "load_disparity", "Sample", "Layout", "LAYOUTS",
                 "DatasetOptionError", "DatasetLayoutError", "GtcompileError", "SPLITS",
                 "VIEWS", "KITTI_GT", "PASSES", "SceneFlowLayout", "Kitti2015Layout",
                 "Kitti2012Layout", "MiddleburyLayout", "Eth3dLayout", "ListLayout",
                 "GlobLayout"):
        assert hasattr(ds, name), name
    assert [type(lay).__name__ for lay in ds.LAYOUTS.values()] == [
        "SceneFlowLayout", "Kitti2015Layout", "Kitti2012Layout", "MiddleburyLayout",
        "Eth3dLayout", "ListLayout", "GlobLayout"]
    assert detect_dataset is ds.detect_dataset
    s = Sample("a.pfm", "/r/a.pfm", "glob", "left", ".", None)
    now = pickle.dumps(s, protocol=0)  # text opcodes: the class is named as "module\nname"
    assert b"gtcompile.datasets.layout\nSample\n" in now
    old = now.replace(b"gtcompile.datasets.layout\n", b"gtcompile.datasets\n")
    assert pickle.loads(old) == s
