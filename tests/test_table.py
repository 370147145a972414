"""ModeTable: weights against loop versions of the equations, crops, exports, checks."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import gtcompile
from gtcompile.table import ModeTable, TableParams, concat_ranges

from naive_dbscan import paper_weights, reference_weights


def random_table(rng, H=7, W=11, semantics="dbscan", kmax=4, share=0.4):
    valid = rng.random((H, W)) > 0.2
    pix = {}
    for y in range(H):
        for x in range(W):
            if valid[y, x] and rng.random() < share:
                K = int(rng.integers(1 if semantics == "reference" else 2, kmax + 1))
                mu = rng.uniform(1, 100, K).astype(np.float32)
                cnt = rng.integers(0 if semantics == "reference" else 1, 9, K)
                pix[(y, x)] = (mu, cnt)
    return ModeTable.from_pixels(valid, pix, TableParams(semantics=semantics))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**32 - 1), st.sampled_from(["dbscan", "reference"]),
       st.floats(0.5, 1.0))
def test_weights_match_loop_equations(seed, semantics, alpha):
    t = random_table(np.random.default_rng(seed), semantics=semantics)
    w = t.weights(alpha)
    loop = paper_weights if semantics == "dbscan" else reference_weights
    for i in range(t.num_kept):
        a, b = t.offsets[i], t.offsets[i + 1]
        np.testing.assert_allclose(w[a:b], loop(t.count[a:b].tolist(), alpha), rtol=1e-6,
                                   atol=1e-7)


def test_weights_known_values():
    p = TableParams()
    t = ModeTable.from_pixels(np.ones((1, 3), bool), {(0, 1): ([5, 20], [6, 3])}, p)
    # N = 9: w1 = .8 + 5 * .2 / 8, w2 = 3 * .2 / 8; they sum to one
    np.testing.assert_allclose(t.weights(0.8), [0.925, 0.075], rtol=1e-6)
    r = ModeTable.from_pixels(np.ones((1, 3), bool), {(0, 1): ([5], [1])},
                              TableParams(semantics="reference"))
    np.testing.assert_allclose(r.weights(0.8), [0.8])  # isolated pixel keeps w1 = alpha
    with pytest.raises(ValueError, match="alpha"):
        t.weights(1.5)


def test_num_modes_modes_and_dense(motorcycle):
    t = gtcompile.window_modes(motorcycle, window=(1, 9))
    nm = t.num_modes()
    assert nm.dtype == np.uint8 and nm.shape == motorcycle.shape
    assert ((nm > 0) == t.valid).all() and (nm[t.valid] >= 1).all()
    assert (nm >= 2).sum() == t.num_kept
    y, x = divmod(int(t.index[5]), motorcycle.shape[1])
    mu, cnt = t.modes(y, x)
    assert mu[0] == motorcycle[y, x] and len(mu) == nm[y, x] and cnt.sum() <= 9
    plain = np.argwhere(t.valid & (nm == 1))[0]
    mu, cnt = t.modes(*plain)
    assert mu.tolist() == [motorcycle[tuple(plain)]] and cnt.tolist() == [0]
    hole = np.argwhere(~t.valid)[0]
    assert t.modes(*hole)[0].size == 0
    dense = t.to_dense()
    K = t.kmax
    assert dense["mu"].shape == motorcycle.shape + (K,)
    np.testing.assert_allclose(dense["weight"].sum(-1)[t.valid], 1.0, rtol=1e-5)
    assert (dense["weight"][~t.valid] == 0).all()
    np.testing.assert_array_equal(dense["mu"][y, x, :nm[y, x]], t.modes(y, x)[0])
    stored = gtcompile.ModeTable(t.valid, t.index, t.offsets, t.mu, t.count, t.params)
    assert np.isnan(stored.modes(*plain)[0][0])  # no disparity attached
    with pytest.raises(ValueError, match="kmax"):
        t.to_dense(kmax=1)


def test_crop_equals_full_table(motorcycle):
    t = gtcompile.window_modes(motorcycle, window=(3, 9))
    rng = np.random.default_rng(1)
    H, W = motorcycle.shape
    for _ in range(20):
        y0, x0 = rng.integers(0, H), rng.integers(0, W)
        y1, x1 = rng.integers(y0, H + 1), rng.integers(x0, W + 1)
        c = t.crop(y0, y1, x0, x1)
        c.check()
        assert c.shape == (y1 - y0, x1 - x0)
        np.testing.assert_array_equal(c.num_modes(), t.num_modes()[y0:y1, x0:x1])
        for yy, xx in np.argwhere(c.num_modes() >= 2)[:20]:
            for a, b in zip(c.modes(yy, xx), t.modes(yy + y0, xx + x0)):
                np.testing.assert_array_equal(a, b)
    assert t.crop(0, H, 0, W) == t
    with pytest.raises(ValueError):
        t.crop(5, 2, 0, 3)


def test_equality_and_check():
    rng = np.random.default_rng(3)
    t = random_table(rng)
    u = ModeTable(t.valid, t.index, t.offsets, t.mu.copy(), t.count, t.params)
    assert t == u
    u.mu[0] += 1
    assert t != u
    assert t != ModeTable(t.valid, t.index, t.offsets, t.mu, t.count,
                          TableParams(window=(3, 9)))
    with pytest.raises(ValueError, match="ascending"):
        ModeTable(t.valid, t.index[::-1], t.offsets, t.mu, t.count, t.params)
    with pytest.raises(ValueError, match="offsets"):
        ModeTable(t.valid, t.index, t.offsets[:-1], t.mu, t.count, t.params)
    bad_valid = t.valid.copy()
    bad_valid.reshape(-1)[t.index[0]] = False
    with pytest.raises(ValueError, match="valid"):
        ModeTable(bad_valid, t.index, t.offsets, t.mu, t.count, t.params)
    assert "ModeTable(7x11" in repr(t)


def test_params_validation_and_json():
    p = TableParams(window=(3, 9), eps=2, max_disp=None, semantics="reference")
    assert TableParams.from_dict(p.to_dict()) == p
    for kw, msg in [({"window": (2, 9)}, "odd"), ({"eps": float("nan")}, "eps"),
                    ({"min_pts": 0}, "min_pts"), ({"max_disp": 0}, "max_disp"),
                    ({"semantics": "x"}, "semantics"),
                    # cluster sizes are uint16: a window of more pixels could overflow one
                    ({"window": (257, 257)}, "at most 65535 pixels in all"),
                    ({"window": (99999, 99999)}, "at most 65535 pixels in all")]:
        with pytest.raises(ValueError, match=msg):
            TableParams(**kw)
    assert TableParams(window=(1, 65535)).window == (1, 65535)  # the largest allowed
    with pytest.raises(ValueError, match="at most 65535 pixels in all, got 3x65535"):
        gtcompile.params.parse_window("3x65535")


def test_concat_ranges():
    np.testing.assert_array_equal(concat_ranges([0, 5, 9], [2, 5, 12]), [0, 1, 9, 10, 11])
    assert concat_ranges([], []).size == 0


@pytest.mark.parametrize("window", [(1, 9), (3, 9)])
def test_flip_lr_equals_table_of_flipped_map(motorcycle, window):
    t = gtcompile.window_modes(motorcycle, window=window)
    f = gtcompile.window_modes(motorcycle[:, ::-1], window=window)
    flipped = t.flip_lr()
    flipped.check()
    np.testing.assert_array_equal(flipped.index, f.index)
    np.testing.assert_array_equal(flipped.count, f.count)
    np.testing.assert_allclose(flipped.mu, f.mu, rtol=2e-7)
    assert flipped.flip_lr() == t


def test_with_disparity_fills_only_missing_mode1_means():
    v = np.ones((3, 4), bool)
    t = ModeTable.from_pixels(v, {(0, 1): ([np.nan, 9.0], [4, 2]), (2, 3): ([5.0, 1.0], [1, 1])},
                              TableParams())
    d = np.arange(12, dtype=np.float32).reshape(3, 4) + 0.5
    got = t.with_disparity(d)
    assert got.mu.tolist() == [1.5, 9.0, 5.0, 1.0]  # NaN filled from d; 5.0 left alone
    assert np.isnan(t.mu[0]) and got.disparity is not None  # the original is untouched
    assert got.modes(0, 1)[0].tolist() == [1.5, 9.0] and got.modes(1, 1)[0].tolist() == [5.5]
    with pytest.raises(ValueError, match="disparity must have shape"):
        t.with_disparity(d[:2])
    for bad in (d.astype(np.complex64), d > 1):  # never cast into a ground truth
        with pytest.raises(ValueError, match="real numbers"):
            t.with_disparity(bad)
        with pytest.raises(ValueError, match="real numbers"):
            ModeTable(t.valid, t.index, t.offsets, t.mu, t.count, t.params, bad)
