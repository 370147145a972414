"""The ``"dbscan"`` kernel against sklearn.cluster.DBSCAN, window by window."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import gtcompile
from gtcompile.cluster import valid_mask

from naive_dbscan import oracle_pixels, oracle_table

f32 = np.float32
UP = float(np.nextafter(f32(13), f32(20)))
DOWN = float(np.nextafter(f32(13), f32(0)))
# values around gaps of exactly eps=3 and one ulp either side, ties, and holes
PALETTE = [10.0, 13.0, UP, DOWN, 16.0, 16.0, 19.5, 1.0, 4.0, 7.0, 50.0, 53.0, 191.5,
           192.0, 0.0, -2.0, float("nan"), float("inf"), float("-inf")]


# default calls run threaded even on these small maps (conftest.threads_on_small_maps)
pytestmark = pytest.mark.usefixtures("threads_on_small_maps")


def assert_matches_oracle(d, window, eps=3.0, min_pts=1, max_disp=192.0, num_threads=None):
    table = gtcompile.window_modes(d, window=window, eps=eps, min_pts=min_pts,
                                   max_disp=max_disp, num_threads=num_threads)
    expect = oracle_table(d, window, eps, min_pts, max_disp)
    np.testing.assert_array_equal(table.valid, expect.valid)
    got = {(int(i) // d.shape[1], int(i) % d.shape[1]) for i in table.index}
    want = {(int(i) // d.shape[1], int(i) % d.shape[1]) for i in expect.index}
    assert got == want, f"kept pixels differ: only kernel {sorted(got - want)[:5]}, " \
                        f"only oracle {sorted(want - got)[:5]}"
    np.testing.assert_array_equal(table.offsets, expect.offsets)
    np.testing.assert_array_equal(table.count, expect.count)
    np.testing.assert_allclose(table.mu, expect.mu, rtol=2e-7, atol=0)
    return table


@st.composite
def maps(draw, palette=True):
    m = draw(st.sampled_from([1, 3, 5]))
    n = draw(st.sampled_from([1, 3, 5, 7, 9, 11]))
    H = draw(st.integers(1, 6))
    W = draw(st.integers(1, 14))
    if palette:
        elems = st.sampled_from(PALETTE)
    else:
        elems = st.one_of(st.floats(0.25, 40, width=32), st.sampled_from(PALETTE))
    d = draw(hnp.arrays(np.float32, (H, W), elements=elems))
    return d, (m, n)


SETTINGS = settings(max_examples=60, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow])


@SETTINGS
@given(maps(), st.integers(1, 6))
def test_palette_maps_match_sklearn(case, min_pts):
    d, window = case
    assert_matches_oracle(d, window, min_pts=min_pts)


@SETTINGS
@given(maps(palette=False), st.integers(1, 4), st.sampled_from([0.5, 1.0, 3.0]))
def test_random_maps_match_sklearn(case, min_pts, eps):
    d, window = case
    assert_matches_oracle(d, window, eps=eps, min_pts=min_pts)


@st.composite
def walk_rows(draw):
    """Rows of a few 1xN-window maps as random walks: steps of exactly eps, one ulp
    over, small and large jumps, flat runs, holes (NaN, inf, 0, negative, >=
    max_disp), so the sliding slow path of 1-row windows sees long edge spans."""
    H = draw(st.integers(1, 2))
    W = draw(st.integers(1, 40))
    steps = st.sampled_from([0.0, 0.0, 0.5, -0.5, 3.0, -3.0, 2.5, 3.5, -3.5, 10.0, -10.0,
                             "up", "down", "hole", "nan", "edge"])
    holes = draw(st.booleans())  # rows without holes take the vectorised step test
    rows = []
    for _ in range(H):
        v = draw(st.sampled_from([10.0, 13.0, 40.0, 189.0]))
        row = []
        for s in draw(st.lists(steps if holes else steps.filter(lambda s: s not in (
                "hole", "nan")), min_size=W, max_size=W)):
            if s == "hole":
                row.append(draw(st.sampled_from([0.0, -2.0, float("inf"), float("-inf"),
                                                 192.0, 1e9])))
                continue
            if s == "nan":
                row.append(float("nan"))
                continue
            if s == "edge":  # just below max_disp or a tiny positive value
                row.append(draw(st.sampled_from([191.5, float(np.nextafter(f32(192), f32(0))),
                                                 1e-30, 0.25])))
                continue
            if s in ("up", "down"):  # a gap of eps plus or minus one ulp of the value
                v = float(np.nextafter(f32(v + 3.0), f32(1e9 if s == "up" else 0)))
            else:
                v = v + s
            v = min(max(v, 0.5), 191.0)
            row.append(v)
        rows.append(row)
    return np.array(rows, np.float32)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(walk_rows(), st.sampled_from([1, 3, 5, 9, 11, 15]), st.sampled_from([3.0, 0.5, 1.0]))
def test_1row_windows_slide_along_edge_spans(d, n, eps):
    t = assert_matches_oracle(d, (1, n), eps=eps)
    assert gtcompile.window_modes(d, window=(1, n), eps=eps, num_threads=1) == t


def test_eps_is_inclusive_to_the_ulp():
    # gap exactly eps: one cluster; one ulp more: two clusters
    d = np.array([[10, 10, 10, 13, 13, 13]], f32)
    t = gtcompile.window_modes(d, window=(1, 9))
    assert t.num_kept == 0
    d[0, 3:] = UP
    t = gtcompile.window_modes(d, window=(1, 9))
    assert t.num_kept == 6
    mu, cnt = t.modes(0, 0)
    np.testing.assert_array_equal(cnt, [3, 2])  # clipped window: columns 0..4
    np.testing.assert_allclose(mu, [10, UP])
    assert_matches_oracle(d, (1, 9))


def test_min_samples_known_labels():
    # 1-D toy set: 1 2 3 | 10 | 20 21; with min_pts=3 only {1,2,3} is a cluster;
    # 10 and 20/21 are noise (dropped), a noise centre forms mode 1 alone
    d = np.array([[1, 2, 3, 10, 20, 21, 20.5]], f32)
    t = gtcompile.window_modes(d, window=(1, 15), min_pts=3)
    mu, cnt = t.modes(0, 3)  # centre 10 is noise
    np.testing.assert_array_equal(cnt, [1, 3, 3])
    np.testing.assert_allclose(mu, [10, 2, 20.5])
    assert_matches_oracle(d, (1, 15), min_pts=3)
    assert_matches_oracle(d, (1, 15), min_pts=4)


def test_border_point_joins_the_cluster_with_the_earliest_core():
    # min_pts=4: cores 9 and 3; 6 is a border point of both clusters
    for d, (mu_other, first) in [
        (np.array([[9, 11, 0.5, 6, 3, 1.0, 11.5]], f32), (1.5, "right")),
        (np.array([[3, 11, 0.5, 6, 9, 1.0, 11.5]], f32), (10.5, "left")),
    ]:
        assert_matches_oracle(d, (1, 7), min_pts=4)
        mu, cnt = gtcompile.window_modes(d, window=(1, 7), min_pts=4).modes(0, 3)
        np.testing.assert_array_equal(cnt, [4, 3], err_msg=first)
        np.testing.assert_allclose(mu, [6, mu_other], rtol=1e-6)


def test_invalid_values_take_part_in_no_window():
    d = np.array([[10, np.nan, 0, -5, np.inf, 200, 40, 10]], f32)
    t = assert_matches_oracle(d, (1, 9))
    np.testing.assert_array_equal(t.num_modes()[0], [1, 0, 0, 0, 0, 0, 2, 2])
    t = assert_matches_oracle(d, (1, 9), max_disp=None)
    assert t.valid[0, 5]


def test_all_invalid_and_tiny_maps():
    for d in (np.full((3, 4), np.nan, f32), np.zeros((1, 1), f32), np.ones((1, 1), f32),
              np.zeros((0, 5), f32)):
        t = gtcompile.window_modes(d, window=(3, 9))
        assert t.num_kept == 0 and t.shape == d.shape
        assert t.num_modes().sum() == valid_mask(d).sum()


def test_serial_equals_parallel_on_motorcycle(motorcycle):
    for w in [(1, 9), (3, 9), (5, 11)]:
        a = gtcompile.window_modes(motorcycle, window=w, num_threads=1)
        b = gtcompile.window_modes(motorcycle, window=w)
        assert a == b


@pytest.mark.parametrize("window", [(1, 9), (3, 9)])
def test_motorcycle_against_sklearn(motorcycle, window):
    """Real Middlebury disparity (inf holes). sklearn on a large stratified sample
    (every kept pixel would take minutes): kept pixels, their neighbours, and random
    pixels; plus a vectorised sort-and-split oracle on EVERY pixel for min_pts=1."""
    d = motorcycle
    t = gtcompile.window_modes(d, window=window)
    H, W = d.shape
    rng = np.random.default_rng(0)
    kept = t.index[rng.choice(t.num_kept, 600, replace=False)]
    rand = rng.choice(H * W, 600, replace=False)
    sample = sorted({(int(i) // W, int(i) % W) for i in np.concatenate([kept, kept + 1, rand])
                     if i < H * W})
    want = oracle_pixels(d, window, pixels=sample)
    for y, x in sample:
        mu, cnt = t.modes(y, x)
        if (y, x) in want:
            np.testing.assert_array_equal(cnt, want[(y, x)][1], err_msg=f"pixel {(y, x)}")
            np.testing.assert_allclose(mu, want[(y, x)][0], rtol=2e-7)
        elif t.valid[y, x]:
            assert len(mu) == 1 and cnt[0] == 0, f"pixel {(y, x)} should be plain"
    # every pixel: number of modes = number of sorted runs split at gaps > eps
    m, n = window
    with np.errstate(invalid="ignore"):  # validity by its definition, not t.valid
        valid = np.isfinite(d) & (d > 0) & (d < 192.0)
    np.testing.assert_array_equal(t.valid, valid)
    pad = np.pad(np.where(valid, d, np.nan), ((m // 2,), (n // 2,)), constant_values=np.nan)
    win = np.lib.stride_tricks.sliding_window_view(pad, (m, n)).reshape(H, W, m * n)
    s = np.sort(win.astype(np.float64), axis=-1)  # NaN sort last
    gaps = np.diff(s, axis=-1) > 3.0
    k = 1 + gaps.sum(-1)
    expect = np.where(valid, np.minimum(k, 255), 0)
    np.testing.assert_array_equal(t.num_modes(), expect)


def test_all_windows_up_to_9x15(motorcycle):
    crop = motorcycle[200:230, 300:360]
    for w in [(9, 15), (7, 13)]:
        assert_matches_oracle(crop[:12, :30], w)
        gtcompile.window_modes(crop, window=w)


def test_input_validation():
    with pytest.raises(ValueError, match="odd"):
        gtcompile.window_modes(np.ones((3, 3), f32), window=(2, 9))
    with pytest.raises(ValueError, match="MxN"):
        gtcompile.window_modes(np.ones((3, 3), f32), window="1by9")
    with pytest.raises(ValueError, match="2-D"):
        gtcompile.window_modes(np.ones(3, f32))
    with pytest.raises(ValueError, match="eps"):
        gtcompile.window_modes(np.ones((3, 3), f32), eps=-1)
    with pytest.raises(ValueError, match="min_pts"):
        gtcompile.window_modes(np.ones((3, 3), f32), min_pts=0)
    with pytest.raises(ValueError, match="semantics"):
        gtcompile.window_modes(np.ones((3, 3), f32), semantics="paper")
    for dtype in (bool, np.complex64, object, "U3"):  # never cast into a number
        with pytest.raises(ValueError, match="real numbers"):
            gtcompile.window_modes(np.ones((3, 3), dtype))
    t = gtcompile.window_modes(np.ones((3, 3), np.float64) * 5, window="3x3")
    assert t.params.window == (3, 3)


@pytest.mark.parametrize("max_disp", [192.0, 10.5, None])
def test_clean_map_equals_valid_mask(max_disp):
    from gtcompile.cluster._dbscan import clean_map

    rng = np.random.default_rng(4)
    d = rng.uniform(-5, 20, (37, 53)).astype(f32)
    d[rng.random(d.shape) < 0.1] = np.nan
    d[rng.random(d.shape) < 0.05] = np.inf
    d[rng.random(d.shape) < 0.05] = -np.inf
    d[rng.random(d.shape) < 0.05] = 0
    for threads in (1, 3):
        clean, valid = clean_map(d, np.inf if max_disp is None else max_disp, threads)
        expect = valid_mask(d, max_disp)
        np.testing.assert_array_equal(valid, expect)
        np.testing.assert_array_equal(clean[expect], d[expect])
        assert np.isnan(clean[~expect]).all()


def test_row_slot_overflow_retry_gives_the_same_table(motorcycle, monkeypatch):
    from gtcompile.cluster import _dbscan

    want = {w: gtcompile.window_modes(motorcycle, window=w) for w in [(1, 9), (3, 9)]}
    monkeypatch.setattr(_dbscan, "_ROW_MODES", 0)  # every row overflows its first try
    for w, t in want.items():
        assert gtcompile.window_modes(motorcycle, window=w) == t
        assert gtcompile.window_modes(motorcycle, window=w, num_threads=1) == t
    for chunk in (1, 3):  # threads take chunks of rows; an overflow stops them all
        monkeypatch.setattr(_dbscan, "_CHUNK_ROWS", chunk)
        for w, t in want.items():
            assert gtcompile.window_modes(motorcycle, window=w) == t


def test_blocks_of_rows_give_the_same_table(motorcycle, monkeypatch):
    from gtcompile.cluster import _dbscan

    crop = motorcycle[100:160]
    cases = [((1, 9), 1), ((3, 9), 1), ((1, 9), 3), ((3, 5), 2)]
    want = {c: gtcompile.window_modes(crop, window=c[0], min_pts=c[1]) for c in cases}
    W = crop.shape[1]
    for rows, chunk in ((1, 8), (7, 2), (7, 8)):  # rows per block of the first try
        monkeypatch.setattr(_dbscan, "_BLOCK_SLOTS", rows * (4 * W + 9))
        monkeypatch.setattr(_dbscan, "_CHUNK_ROWS", chunk)  # rows a thread takes at once
        for (window, min_pts), t in want.items():
            for num_threads in (None, 1):
                got = gtcompile.window_modes(crop, window=window, min_pts=min_pts,
                                             num_threads=num_threads)
                assert got == t, (window, min_pts, rows, num_threads)
