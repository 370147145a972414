"""The per-sample statistics of process_sample (pixels, valid, over_max, hist) against
their definitions, computed here straight from the disparity map and the table's
mode counts: valid = finite, > 0 and < max_disp; over_max = finite values >= max_disp;
hist = valid pixels with K = 1, 2, 3, >= 4 modes (a plain pixel has K = 1)."""
from __future__ import annotations

import numpy as np
import pytest

import gtcompile
from gtcompile.datasets import discover
from gtcompile.pipeline import process_sample
from gtcompile.store import chunk_codec
from gtcompile.table import TableParams

from fake_trees import fake_disparity


def _definitions(d: np.ndarray, params: TableParams):
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(d)
        md = np.inf if params.max_disp is None else params.max_disp
        valid = finite & (d > 0) & (d < md)
        over = finite & (d >= md) if params.max_disp is not None else np.zeros_like(finite)
    table = gtcompile.window_modes(d, window=params.window, eps=params.eps,
                                   min_pts=params.min_pts, max_disp=params.max_disp,
                                   semantics=params.semantics, num_threads=1)
    k = np.zeros(d.size, np.int64)  # modes per pixel, by the table's definition
    k[valid.reshape(-1)] = 1
    k[table.index] = table.offsets[1:] - table.offsets[:-1]
    hist = (int((k == 1).sum()), int((k == 2).sum()), int((k == 3).sum()),
            int((k >= 4).sum()))
    return int(valid.sum()), int(over.sum()), hist


def _map(kind: str, seed: int) -> np.ndarray:
    d = fake_disparity((48, 72), seed)
    rng = np.random.default_rng(seed)
    if kind == "all valid":
        return d
    if kind == "large":  # a share of the values at or above max_disp, some exactly there
        d = d + 170.0
        d[0, :5] = 192.0
    pick = rng.random(d.shape)
    d[pick < 0.03] = np.nan
    d[(pick >= 0.03) & (pick < 0.05)] = np.inf
    d[(pick >= 0.05) & (pick < 0.06)] = -np.inf
    d[(pick >= 0.06) & (pick < 0.08)] = -3.0
    d[(pick >= 0.08) & (pick < 0.09)] = 0.0
    d[(pick >= 0.09) & (pick < 0.11)] = 250.0  # finite, over any max_disp used here
    return d


@pytest.mark.parametrize("kind", ["all valid", "holes", "large"])
@pytest.mark.parametrize("params", [TableParams(), TableParams(max_disp=None),
                                    TableParams(window=(3, 9)),
                                    TableParams(semantics="reference")],
                         ids=["default", "no-max-disp", "3x9", "reference"])
@pytest.mark.parametrize("encode", [False, True], ids=["table", "encoded"])
def test_statistics_match_their_definitions(tmp_path, kind, params, encode):
    d = _map(kind, seed=len(kind))
    # PFM keeps every float32 bit pattern; the inf holes are read back as NaN
    gtcompile.io.write_pfm(tmp_path / "m.pfm", d)
    read = gtcompile.io.read_disparity(tmp_path / "m.pfm")
    (sample,) = discover(tmp_path, "glob", pattern="*.pfm")
    res = process_sample(sample, params, root=tmp_path, num_threads=1,
                         codec=chunk_codec("zarr") if encode else None)
    assert res.ok, res.error
    valid, over, hist = _definitions(read, params)
    assert (res.pixels, res.valid, res.over_max, res.hist) == (read.size, valid, over, hist)
    if kind == "all valid":
        assert valid == read.size and over == 0
    else:
        assert valid < read.size
        if kind == "holes":
            assert sum(hist[1:]) > 0  # the block's borders are multi-modal
        if kind == "large" and params.max_disp is not None:
            assert over > 0


@pytest.mark.parametrize("workers, n_maps, threads", [(1, 3, 1), (2, 3, 1), (2, 1, 2),
                                                      (4, 2, 2), (3, 2, 1)])
def test_local_build_threads_per_map(tmp_path, monkeypatch, workers, n_maps, threads):
    # each worker clusters on one core; only samples fewer than the workers get the
    # cores left over, so a build never runs more kernel threads than --workers
    import gtcompile.pipeline.local as local

    seen = []
    real = local.process_sample

    def spy(*a, **kw):
        seen.append(kw["num_threads"])
        return real(*a, **kw)

    monkeypatch.setattr(local, "process_sample", spy)
    root = tmp_path / "maps"
    root.mkdir()
    for i in range(n_maps):
        gtcompile.io.write_pfm(root / f"m{i}.pfm", fake_disparity((24, 32), i))
    s = gtcompile.build(root, tmp_path / "s.zarr", dataset="glob", pattern="*.pfm",
                        workers=workers)
    assert s.built == n_maps
    assert seen == [threads] * n_maps
