"""The table tally (``gtcompile.table.TableTally``): what the clustering kernel counts
while it writes a table (``window_modes_tallied``), and what ``tally_table`` counts
from the arrays, against plain-Python counts over the sklearn oracle's tables; and
the encoder fed the kernel's tally writes the same bytes as without it."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

import gtcompile
from gtcompile.cluster import window_modes_tallied
from gtcompile.store._codec import encode_table
from gtcompile.table import tally_table

from naive_dbscan import oracle_table

# default calls run threaded even on these small maps (conftest.threads_on_small_maps)
pytestmark = pytest.mark.usefixtures("threads_on_small_maps")


def naive_tally(index, offsets, count, shape):
    """(row_ptr, k_max, k_ge, count_max) by loops, from the definition: kept pixels
    before each row, most modes of a kept pixel, kept pixels with >= 2/3/4 modes,
    largest cluster size (0 where there is none)."""
    H, W = shape
    flat = [int(i) for i in index]
    row_ptr = [sum(1 for i in flat if i < y * W) for y in range(H + 1)]
    ks = [int(offsets[i + 1]) - int(offsets[i]) for i in range(len(flat))]
    k_ge = tuple(sum(1 for k in ks if k >= j) for j in (2, 3, 4))
    return row_ptr, max(ks, default=0), k_ge, max((int(c) for c in count), default=0)


def assert_tally(tally, index, offsets, count, shape):
    row_ptr, k_max, k_ge, count_max = naive_tally(index, offsets, count, shape)
    assert tally.row_ptr.dtype == np.int64
    assert tally.row_ptr.tolist() == row_ptr
    assert (tally.k_max, tally.k_ge, tally.count_max) == (k_max, k_ge, count_max)


@st.composite
def maps(draw):
    window = (draw(st.sampled_from([1, 3, 5])), draw(st.sampled_from([1, 3, 9])))
    H, W = draw(st.integers(0, 7)), draw(st.integers(1, 16))
    elems = st.one_of(st.floats(0.25, 40, width=32),
                      st.sampled_from([10.0, 13.0, 16.0, 0.0, float("nan"), float("inf")]))
    return draw(hnp.arrays(np.float32, (H, W), elements=elems)), window


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps(), st.integers(1, 4), st.sampled_from([1.0, 3.0]))
def test_the_kernels_tally_counts_the_oracles_table(case, min_pts, eps):
    d, window = case
    table, tally = window_modes_tallied(d, window=window, eps=eps, min_pts=min_pts)
    want = oracle_table(d, window, eps, min_pts)
    np.testing.assert_array_equal(table.offsets, want.offsets)  # the table it counted
    assert_tally(tally, want.index, want.offsets, want.count, d.shape)
    assert_tally(tally_table(table), want.index, want.offsets, want.count, d.shape)


@pytest.mark.parametrize("window,min_pts", [((1, 9), 1), ((3, 9), 1), ((3, 5), 2), ((1, 9), 3)])
def test_the_kernels_tally_over_blocks_and_retries_on_motorcycle(motorcycle, window, min_pts):
    from gtcompile.cluster import _dbscan

    crop = motorcycle[100:180]
    W = crop.shape[1]
    cases = [{}, {"_BLOCK_SLOTS": 7 * (4 * W + 9)}, {"_ROW_MODES": 0},
             {"_BLOCK_SLOTS": 3 * (4 * W + 9), "_ROW_MODES": 0}]
    seen = set()
    for patch in cases:  # one block; blocks of 7 rows; every row redone; both
        with pytest.MonkeyPatch.context() as mp:
            for name, value in patch.items():
                mp.setattr(_dbscan, name, value)
            for threads in (1, None):
                table, tally = window_modes_tallied(crop, window=window, min_pts=min_pts,
                                                    num_threads=threads)
                assert_tally(tally, table.index, table.offsets, table.count, crop.shape)
                seen.add((tally.k_max, tally.k_ge))
    assert len(seen) == 1  # the same counts whichever way the rows were split
    assert tally.k_ge[0] > 0  # a real map: multi-modal pixels were counted


def test_the_reference_semantics_gets_the_arrays_tally(motorcycle):
    table, tally = window_modes_tallied(motorcycle, window=(3, 9), semantics="reference")
    assert_tally(tally, table.index, table.offsets, table.count, motorcycle.shape)
    assert tally.k_ge[0] > 0


def test_the_encoder_writes_the_same_bytes_with_the_kernels_tally(motorcycle):
    rng = np.random.default_rng(5)
    noisy = rng.uniform(0, 40, (40, 70)).astype(np.float32)  # many modes per pixel
    for d, window in ((motorcycle, (1, 9)), (motorcycle, (3, 9)), (noisy, (3, 9)),
                      (np.full((4, 6), np.nan, np.float32), (1, 9))):
        table, tally = window_modes_tallied(d, window=window)
        seg, meta = encode_table(table, tally=tally)
        want_seg, want_meta = encode_table(table)
        np.testing.assert_array_equal(seg, want_seg)
        assert meta[:9] == want_meta[:9]
        np.testing.assert_array_equal(meta.band_off, want_meta.band_off)
        np.testing.assert_array_equal(meta.band_rest, want_meta.band_rest)


def test_the_encoder_refuses_another_tables_tally(motorcycle):
    a, ta = window_modes_tallied(motorcycle[:40], window=(1, 9))
    b, tb = window_modes_tallied(motorcycle[:48], window=(1, 9))
    c, tc = window_modes_tallied(motorcycle[40:80], window=(1, 9))
    assert a.num_kept != c.num_kept
    for table, wrong in ((a, tb), (a, tc), (c, ta)):
        with pytest.raises(ValueError, match="tally given is not this table's"):
            encode_table(table, tally=wrong)
    flat = ta._replace(row_ptr=np.full_like(ta.row_ptr, a.num_kept))  # rows out of order
    flat.row_ptr[0] = 0
    flat.row_ptr[1] = a.num_kept + 1
    with pytest.raises(ValueError, match="tally given is not this table's"):
        encode_table(a, tally=flat)


def test_window_modes_is_the_tallied_table(motorcycle):
    t, _ = window_modes_tallied(motorcycle, window=(3, 9), min_pts=2)
    assert gtcompile.window_modes(motorcycle, window=(3, 9), min_pts=2) == t
