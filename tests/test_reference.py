"""The ``"reference"`` semantics: numba kernel (through ``window_modes``) == loop oracle.

Hand-made cases also pin the expected modes by hand, so a mistake shared by the
kernel and the oracle still fails.
"""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import gtcompile
from gtcompile.cluster._reference import reference_modes, reflect_index
from naive_reference import reference_table

NAN, INF = np.nan, np.inf


# default calls run threaded even on these small maps (conftest.threads_on_small_maps)
pytestmark = pytest.mark.usefixtures("threads_on_small_maps")


def run(d, *, serial=False, **kw):
    kw.setdefault("window", (1, 9))
    return gtcompile.window_modes(np.asarray(d, np.float32), semantics="reference",
                                  num_threads=1 if serial else None, **kw)


def assert_same(got, want):
    """Kept pixels, offsets and counts exactly; means to float32 rounding."""
    assert got.shape == want.shape
    np.testing.assert_array_equal(got.valid, want.valid)
    np.testing.assert_array_equal(got.index, want.index)
    np.testing.assert_array_equal(got.offsets, want.offsets)
    np.testing.assert_array_equal(got.count, want.count)
    np.testing.assert_allclose(got.mu, want.mu, rtol=2e-7, atol=0)


def check(d, **kw):
    """Kernel (serial and parallel) == oracle; returns the kernel's table."""
    kw.setdefault("window", (1, 9))
    want = reference_table(np.asarray(d, np.float32), **kw)
    got = run(d, **kw)
    got.check()  # the table invariants (the wrapper builds it with check=False)
    assert_same(got, want)
    assert run(d, serial=True, **kw) == got  # bit-identical, params included
    return got


def modes_of(table):
    """``{(y, x): (mu list, count list)}`` of the kept pixels of a table."""
    H, W = table.shape
    out = {}
    for i, flat in enumerate(table.index):
        a, b = table.offsets[i], table.offsets[i + 1]
        out[divmod(int(flat), W)] = (table.mu[a:b].tolist(), table.count[a:b].tolist())
    return out


# ----------------------------------------------------------------- borders
def test_reflect_index_matches_numpy_pad():
    for length in range(1, 9):
        for pad in range(0, 20):
            a = np.arange(length)
            np.testing.assert_array_equal(a[reflect_index(length, pad)],
                                          np.pad(a, pad, mode="reflect"))


def test_left_and_right_border_reflect_without_repeating_the_edge():
    # column 0 of a 1x9 window reads columns 4,3,2,1,0,1,2,3,4
    row = np.array([[10] + [30] * 10 + [12]], np.float32)
    got = modes_of(check(row))
    want = {(0, 0): ([10.0, 30.0], [1, 8]), (0, 11): ([12.0, 30.0], [1, 8])}
    want.update({(0, x): ([30.0, 10.0], [8, 1]) for x in range(1, 5)})
    want.update({(0, x): ([30.0, 12.0], [8, 1]) for x in range(7, 11)})
    assert got == want


def test_reflected_duplicates_count_twice():
    # column 1 is read twice by the windows of columns 0 and 1 (and W-2 at the right)
    row = np.array([[30, 10] + [30] * 9 + [10, 30]], np.float32)
    got = modes_of(check(row))
    assert got[(0, 0)] == ([30.0, 10.0], [7, 2])
    assert got[(0, 1)] == ([10.0, 30.0], [2, 7])
    assert got[(0, 12)] == ([30.0, 10.0], [7, 2])
    assert got[(0, 11)] == ([10.0, 30.0], [2, 7])
    assert (0, 6) not in got


def test_vertical_reflect():
    col = np.array([[30], [10], [30], [30]], np.float32)
    got = modes_of(check(col, window=(3, 1)))
    # row 0 reads rows 1, 0, 1; row 3 reads rows 2, 3, 2
    assert got == {(0, 0): ([30.0, 10.0], [1, 2]),
                   (1, 0): ([10.0, 30.0], [1, 2]),
                   (2, 0): ([30.0, 10.0], [2, 1])}


@pytest.mark.parametrize("shape,window", [((1, 1), (3, 9)), ((1, 2), (1, 9)),
                                          ((2, 3), (5, 11)), ((1, 5), (3, 11))])
def test_map_smaller_than_the_window_reflects_repeatedly(shape, window):
    d = (np.arange(np.prod(shape), dtype=np.float32).reshape(shape) * 4 + 5)
    check(d, window=window, eps=3.0)


# -------------------------------------------------------------- strict eps
def test_gap_of_exactly_eps_splits():
    got = modes_of(check(np.array([[10, 13, 16]], np.float32), window=(1, 3)))
    # column 0 reads 13, 10, 13; column 2 reads 13, 16, 13
    assert got[(0, 0)] == ([10.0, 13.0], [1, 2])
    assert got[(0, 1)] == ([13.0, 10.0, 16.0], [1, 1, 1])
    assert got[(0, 2)] == ([16.0, 13.0], [1, 2])
    # a hair more than the gap joins everything: every pixel is plain
    assert check(np.array([[10, 13, 16]], np.float32), window=(1, 3), eps=3.5).num_kept == 0


def test_chains_grow_through_gaps_below_eps():
    row = np.array([[1, 3, 5, 7, 9, 11, 13, 15, 17]], np.float32)
    assert check(row, eps=2.5).num_kept == 0  # one chain
    got = modes_of(check(row, eps=2.0))  # every gap is exactly eps: all singletons
    assert got[(0, 4)] == ([9.0, 1.0, 3.0, 5.0, 7.0, 11.0, 13.0, 15.0, 17.0], [1] * 9)


def test_comparisons_are_float32():
    # 100 + float32(3.000002) rounds to 103.0 in float32, so 103 does not join 100,
    # although 103 - 100 < 3.000002 in float64
    got = modes_of(check(np.array([[100, 103, 100]], np.float32), window=(1, 3),
                         eps=3.000002))
    assert got[(0, 1)] == ([103.0, 100.0], [1, 2])


# ---------------------------------------------------------------- max_disp
def test_values_at_or_above_max_disp_minus_one_never_join():
    # max_disp 20: 19 is valid but >= 19 = max_disp - 1
    got = modes_of(check(np.array([[18, 19, 18]], np.float32), window=(1, 3),
                         max_disp=20))
    # centre 18 (reads 19, 18, 19): only itself; the two 19s get no mode at all
    assert got[(0, 0)] == ([18.0], [1])
    assert got[(0, 2)] == ([18.0], [1])
    # centre 19 cannot join its own cluster, which still holds both 18s: w_1 = 1,
    # so the pixel is plain
    assert (0, 1) not in got


def test_centre_at_or_above_max_disp_minus_one():
    d = np.array([[19.5, NAN, 17, 19.25, 0]], np.float32)
    t = check(d, window=(1, 3), max_disp=20)
    got = modes_of(t)
    # alone and unable to join its own cluster: count 0, w_1 = 2a - 1
    assert got[(0, 0)] == ([19.5], [0])
    # cannot join, but 17 joins mode 1 (seeded at 19.25: 16.25 < 17 < 19)
    assert got[(0, 3)] == ([19.25], [1])
    assert got[(0, 2)] == ([17.0], [1])
    w = dict(zip(t.index.tolist(), np.split(t.weights(0.8), t.offsets[1:-1])))
    np.testing.assert_allclose(w[0], [0.6], rtol=1e-6)
    np.testing.assert_allclose(w[3], [0.8], rtol=1e-6)


def test_seed_at_or_above_max_disp_minus_one_mid_window():
    row = np.array([[5, 5, 5, 5, 5, 19.5, 17, 15, 10]], np.float32)
    t = check(row, max_disp=20)
    # the 19.5 seed captures the chain 17, 15 below it and then every later seed
    # is 19.5 again: 10 gets no mode
    assert modes_of(t)[(0, 4)] == ([5.0, 16.0], [5, 2])
    i = int(np.searchsorted(t.index, 4))
    np.testing.assert_allclose(t.weights(0.8)[t.offsets[i]:t.offsets[i + 1]],
                               [0.8 + 0.2 * 4 / 6, 0.2 * 2 / 6], rtol=1e-6)
    # without the bound the same window has three clusters: 5s, 10 and 15..19.5
    free = modes_of(check(row, max_disp=None))
    assert free[(0, 4)][1] == [5, 1, 3]
    np.testing.assert_allclose(free[(0, 4)][0], [5.0, 10.0, (15 + 17 + 19.5) / 3],
                               rtol=1e-7)


# --------------------------------------------------- isolated, invalid, min_pts
def test_isolated_pixel_is_kept_with_count_one():
    d = np.array([[NAN, INF, 0], [-1, 7, NAN], [0, 300, INF]], np.float32)
    t = check(d, window=(3, 3))
    assert modes_of(t) == {(1, 1): ([7.0], [1])}
    np.testing.assert_allclose(t.weights(0.8), [0.8], rtol=1e-6)


def test_empty_map():
    t = run(np.zeros((0, 5), np.float32), window=(3, 3))
    assert t.shape == (0, 5) and t.num_kept == 0 and t.offsets.tolist() == [0]


def test_all_invalid_map_gives_an_empty_table():
    d = np.array([[NAN, 0, -3, INF], [200, NAN, 0, 0]], np.float32)
    t = check(d, window=(3, 3))
    assert t.num_kept == 0 and t.offsets.tolist() == [0] and t.mu.size == 0
    assert not t.valid.any()


@pytest.mark.parametrize("min_pts,want", [
    (1, ([10.0, 20.0, 30.0, 40.0], [3, 3, 2, 1])),
    (2, ([10.0, 20.0, 30.0], [3, 3, 2])),
    (3, ([10.0, 20.0], [3, 3])),
    (4, ([10.0], [0])),
])
def test_min_pts_zeroes_small_clusters(min_pts, want):
    row = np.array([[20, 30, 10, 10, 10, 20, 20, 30, 40]], np.float32)
    assert modes_of(check(row, min_pts=min_pts))[(0, 4)] == want


def test_min_pts_can_make_a_dense_pixel_kept():
    # one cluster of 9: plain for min_pts <= 9, count 0 (w_1 = 2a - 1) above
    row = np.full((1, 9), 12.0, np.float32)
    assert check(row, min_pts=9).num_kept == 0
    assert modes_of(check(row, min_pts=10))[(0, 4)] == ([12.0], [0])


# ------------------------------------------------------------- random maps
_INVALID = [0.0, NAN, INF, -1.0]
_VALID = [1e-7, 0.5, 1.0, 2.0, 2.5, 3.0, 4.0, 5.0, 5.5, 7.0, 8.0, 10.0, 11.0, 12.5, 13.0,
          14.0, 16.0, 18.0, 19.0]


@st.composite
def maps(draw):
    """Small maps whose values come from a small set (equal values and gaps of
    exactly eps are common), with holes, max_disp small enough to matter."""
    H = draw(st.integers(1, 6))
    W = draw(st.integers(1, 14))
    max_disp = draw(st.one_of(st.none(), st.integers(10, 20).map(float)))
    valid = list(_VALID)
    if max_disp is not None:  # values right at the max_disp - 1 and max_disp edges
        valid += [max_disp - 1.5, max_disp - 1.0, max_disp - 0.5, max_disp]
    value = st.one_of(st.sampled_from(valid), st.sampled_from(valid),
                      st.sampled_from(valid), st.sampled_from(_INVALID))
    vals = draw(st.lists(value, min_size=H * W, max_size=H * W))
    d = np.array(vals, np.float32).reshape(H, W)
    window = (draw(st.sampled_from([1, 3, 5])), draw(st.sampled_from([1, 3, 5, 7, 9, 11])))
    eps = draw(st.sampled_from([0.0, 0.5, 1.0, 2.0, 2.0, 3.0, 3.0, 3.5]))
    min_pts = draw(st.sampled_from([1, 1, 2, 3, 4]))
    return d, dict(window=window, eps=eps, min_pts=min_pts, max_disp=max_disp)


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps())
def test_random_maps_match_the_oracle(case):
    d, kw = case
    check(d, **kw)


# --------------------------------------------------------------- real data
@pytest.fixture(scope="module")
def motorcycle_crop(motorcycle):
    # a 60x120 crop with many depth edges (K up to 7 for 3x9) and 8% inf holes
    return np.ascontiguousarray(motorcycle[220:280, 460:580])


@pytest.mark.parametrize("window,max_disp", [((1, 9), 192.0), ((3, 9), 192.0),
                                             ((1, 9), 40.0)])
def test_motorcycle_crop_matches_the_oracle(motorcycle_crop, window, max_disp):
    t = check(motorcycle_crop, window=window, max_disp=max_disp)
    assert t.num_kept > 500 and t.kmax >= 4  # the crop exercises multi-modal windows


def test_motorcycle_serial_equals_parallel(motorcycle):
    for window in [(1, 9), (3, 9)]:
        par = run(motorcycle, window=window)
        assert run(motorcycle, window=window, serial=True) == par
        assert par.num_kept > 0


@pytest.mark.parametrize("row,kw", [
    ([5, 5, 6, 5, 5, 19.5, 17, 15, 10], dict(max_disp=20)),
    ([20, 30, 10, 10, 10, 20, 20, 30, 40], dict(min_pts=2)),
    ([20, 30, 10, 10, 10, 20, 20, 30, 40], dict(min_pts=4)),
    ([1, 4, 7, 7.5, 8, 30, 31, NAN, 9], dict()),
])
def test_table_weights_equal_the_oracles_exact_weights(row, kw):
    from naive_reference import reference_pixel

    row = np.array([row], np.float32)
    win = np.nan_to_num(row[0], nan=0.0)  # the oracle takes invalid values as 0
    clusters, w = reference_pixel(win, win[4], eps=3.0,
                                  min_pts=kw.get("min_pts", 1),
                                  max_disp=kw.get("max_disp", 192.0))
    rest = sorted((float(mu), float(wk)) for (mu, _, _), wk in zip(clusters[1:], w[1:]) if wk)
    want = [float(w[0])] + [wk for _, wk in rest]
    t = run(row, **kw)
    i = int(np.searchsorted(t.index, 4))
    assert i < t.num_kept and t.index[i] == 4
    np.testing.assert_allclose(t.weights(0.8)[t.offsets[i]:t.offsets[i + 1]], want,
                               rtol=1e-6)


# ------------------------------------------------------------------ errors
def test_window_too_large_for_uint16_counts():
    with pytest.raises(ValueError, match=r"m \* n must be <= 65535"):
        reference_modes(np.ones((1, 1), np.float32), np.ones((1, 1), bool), 1, 65537,
                        3.0, 1, np.inf, 1)


def test_bad_arguments_name_the_parameter():
    z = np.ones((2, 2), np.float32)
    with pytest.raises(ValueError, match="valid must have"):
        reference_modes(z, np.ones((3, 2), bool), 1, 3, 3.0, 1, 192.0, 1)
    with pytest.raises(ValueError, match="max_disp"):
        reference_modes(z, z > 0, 1, 3, 3.0, 1, 0.0, 1)


def test_serial_kernel_never_starts_the_thread_pool():
    code = ("import numpy as np, gtcompile\n"
            "from numba.np.ufunc import parallel\n"
            "d = np.arange(60, dtype=np.float32).reshape(6, 10) % 7 + 1\n"
            "gtcompile.window_modes(d, semantics='reference', num_threads=1)\n"
            "print(parallel._is_initialized)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_result_does_not_depend_on_the_row_block_size(motorcycle_crop, monkeypatch):
    from gtcompile.cluster import _reference

    want = reference_table(motorcycle_crop, window=(3, 9))
    monkeypatch.setattr(_reference, "_BLOCK_SLOTS", 7 * 120 * 27)  # blocks of 7 rows
    assert_same(run(motorcycle_crop, window=(3, 9)), want)
    monkeypatch.setattr(_reference, "_BLOCK_SLOTS", 1)  # one row per block
    assert_same(run(motorcycle_crop, window=(3, 9), serial=True), want)
