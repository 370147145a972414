"""The recipes in examples/ run, and the "my own Dataset" recipe gives the right tables.

Every top-level ``examples/*.py`` is run as a user would, from the repository root,
``python examples/NAME.py --steps 2`` in a subprocess (each writes the bundled
sample, builds its store in a temporary folder and trains a tiny network on CPU).
"""
from __future__ import annotations

import importlib
import math
import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import start_early

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.torch
REPO = Path(__file__).resolve().parents[1]
EXAMPLES = sorted(p.name for p in (REPO / "examples").glob("*.py"))


def test_the_families_are_there():
    assert {"psmnet_three_heads.py", "coarse_volume.py", "mixed_heads.py",
            "my_own_dataset.py", "train_minimal.py"} <= set(EXAMPLES)


def _example(tmp, params):
    env = {**os.environ, "PYTHONHASHSEED": "0"}
    return [sys.executable, f"examples/{params['name']}", "--steps", "2"], {"cwd": REPO,
                                                                          "env": env}


@pytest.mark.parametrize("name", EXAMPLES)
@start_early(_example)  # a subprocess of ~15 s each, run beside other tests (conftest.py)
def test_example_runs(name, early_process):
    rc, stdout, stderr = early_process.wait(timeout=280)
    assert rc == 0, stdout[-3000:] + stderr[-3000:]
    steps = re.findall(r"^step (\d+)/2 .*?(-?\d+\.\d+)", stdout, re.M)
    assert [s for s, _ in steps] == ["1", "2"], stdout
    assert all(math.isfinite(float(v)) and float(v) > 0 for _, v in steps), stdout
    assert "Traceback" not in stderr
    if name == "train_minimal.py":  # it also evaluates with the estimators
        assert "EPE" in stdout and ">3px" in stdout, stdout


@pytest.mark.parametrize("name", EXAMPLES)
def test_training_doc_links_every_example(name):
    doc = (REPO / "docs" / "training.md").read_text()
    assert f"(../examples/{name})" in doc, f"docs/training.md does not link {name}"


def test_readme_links_the_examples():
    assert "](examples/)" in (REPO / "README.md").read_text()


def test_my_own_dataset_tables_match_the_presented_crop(tmp_path, monkeypatch):
    """The recipe's own crop and flip (views swapped, box mirrored, flip_lr) against
    an oracle that never reads the store: window_modes of the presented full map
    (the right view's map mirrored when flipped), cropped with the same box."""
    from gtcompile import window_modes
    from gtcompile.build import build
    from gtcompile.io import read_disparity
    from gtcompile.sample import write_sample

    monkeypatch.syspath_prepend(str(REPO / "examples"))
    recipe = importlib.import_module("my_own_dataset")
    write_sample(tmp_path / "s", seed=3)
    root = str(tmp_path / "s" / "sceneflow")
    store = str(tmp_path / "s.zarr")
    build(root, store, dataset="sceneflow", views=("left", "right"), window=(1, 9), eps=3.0,
          workers=1)
    torch.manual_seed(0)
    seen, kept = set(), 0
    for flip in (0.0, 1.0, 0.5):
        ds = recipe.MySceneFlow(root, store, crop=(40, 72), flip=flip)
        assert len(ds) == 3  # the TRAIN pairs of the sample, TEST left out
        for i in range(len(ds)):
            item = ds[i]
            y0, y1, x0, x1 = item["box"].tolist()
            view = "right" if item["flipped"] else "left"
            full = read_disparity(os.path.join(root, ds.items[i][view]))
            if item["flipped"]:
                full = np.ascontiguousarray(full[:, ::-1])
            expect = window_modes(full, window=(1, 9), eps=3.0, max_disp=192.0)
            expect = expect.crop(y0, y1, x0, x1)
            got = item["table"]
            kept += got.num_kept
            np.testing.assert_array_equal(got.valid, expect.valid)
            np.testing.assert_array_equal(got.index, expect.index)
            np.testing.assert_array_equal(got.offsets, expect.offsets)
            np.testing.assert_array_equal(got.count, expect.count)
            np.testing.assert_array_equal(got.mu, expect.mu)
            np.testing.assert_array_equal(item["gt"].numpy(), full[y0:y1, x0:x1])
            seen.add(bool(item["flipped"]))
    assert seen == {False, True} and kept > 0
    batch = recipe.collate([ds[0], ds[1]])
    assert batch["modes"].shape == (2, 40, 72) and batch["left"].shape == (2, 3, 40, 72)
