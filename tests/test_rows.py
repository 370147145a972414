"""A build encodes the clustering's row buffers where they are
(``window_modes_rows`` -> ``RowModes`` -> ``encode_rows``), without compacting them
into a table. Checked against independent oracles: the rows hold, row by row, the
modes of the sklearn oracle's table (``naive_dbscan``) and its tally counted by
loops; their segment is, byte for byte, the numpy oracle of docs/format.md §5
(``naive_segment``) of the table ``window_modes`` returns for the same map, on random,
adversarial and real (Motorcycle) maps, over one thread or several, and when rows
are redone with room for every mode. Maps the row pass cannot hold in one block,
and the reference semantics, have no rows: a build encodes their tables, the same
bytes."""
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from hypothesis.extra import numpy as hnp

from gtcompile.cluster import window_modes, window_modes_rows
from gtcompile.store import chunk_codec, encode_sample
from gtcompile.store._codec import encode_rows, encode_table
from gtcompile.table import RowModes, TableParams

from naive_dbscan import oracle_table
from naive_segment import oracle_segment

# default calls run threaded even on these small maps (conftest.threads_on_small_maps)
pytestmark = pytest.mark.usefixtures("threads_on_small_maps")


def rows_as_lists(rows: RowModes):
    """{(y, x): (mu list, count list)} read from the buffers by the RowModes contract,
    with plain loops."""
    H, W = rows.shape
    out = {}
    rp, mp = rows.tally.row_ptr, rows.mode_ptr
    for y in range(H):
        q = int(rows.row_mb[y])
        for i in range(int(rp[y + 1] - rp[y])):
            x = int(rows.pix_x[int(rows.row_pb[y]) + i])
            k = int(rows.pix_k[int(rows.row_pb[y]) + i])
            out[(y, x)] = ([float(v) for v in rows.mu[q:q + k]],
                           [int(c) for c in rows.count[q:q + k]])
            q += k
        assert q - int(rows.row_mb[y]) == int(mp[y + 1] - mp[y])
    return out


def check_rows(d, window, eps, min_pts, want=None, **kw):
    """The rows of ``d`` against the oracle's table ``want`` (computed when not given)."""
    rows = window_modes_rows(d, window=window, eps=eps, min_pts=min_pts, **kw)
    assert isinstance(rows, RowModes)
    if want is None:
        want = oracle_table(d, window, eps, min_pts)
    np.testing.assert_array_equal(rows.valid, want.valid)
    got = rows_as_lists(rows)
    H, W = d.shape
    assert sorted(y * W + x for y, x in got) == want.index.tolist()
    for i, flat in enumerate(want.index.tolist()):
        mus, cnts = got[divmod(flat, W)]
        a, b = want.offsets[i], want.offsets[i + 1]
        assert cnts == want.count[a:b].tolist()
        np.testing.assert_allclose(mus, want.mu[a:b], rtol=2e-7)
    # the tally, by loops over the oracle's table
    ks = np.diff(want.offsets).tolist()
    row_ptr = [int(np.count_nonzero(want.index < y * W)) for y in range(H + 1)]
    t = rows.tally
    assert t.row_ptr.tolist() == row_ptr
    assert rows.mode_ptr.tolist() == [int(want.offsets[p]) for p in row_ptr]
    assert (t.k_max, t.k_ge, t.count_max) == (
        max(ks, default=0), tuple(sum(k >= j for k in ks) for j in (2, 3, 4)),
        max(want.count.tolist(), default=0))
    # the segment: the format's numpy oracle of window_modes' table for this map
    seg, meta = encode_rows(rows)
    table = window_modes(d, window=window, eps=eps, min_pts=min_pts, **kw)
    oseg, widths, band_off, band_rest = oracle_segment(table)
    assert np.array_equal(seg, oseg)
    assert (meta.cs, meta.ks, meta.ns) == widths
    assert meta.band_off.tolist() == band_off and meta.band_rest.tolist() == band_rest
    assert (meta.H, meta.W, meta.P, meta.M) == (H, W, table.num_kept, table.num_mode_entries)
    return rows


@st.composite
def maps(draw):
    window = (draw(st.sampled_from([1, 3, 5])), draw(st.sampled_from([1, 3, 9])))
    H, W = draw(st.integers(1, 20)), draw(st.integers(1, 24))
    elems = st.one_of(st.floats(0.25, 40, width=32),
                      st.sampled_from([10.0, 13.0, 16.0, 0.0, -1.0, float("nan"),
                                       float("inf"), 191.5, 192.0]))
    return draw(hnp.arrays(np.float32, (H, W), elements=elems)), window


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(maps(), st.integers(1, 4), st.sampled_from([1.0, 3.0]))
def test_rows_hold_the_oracles_modes_and_encode_to_its_segment(case, min_pts, eps):
    d, window = case
    check_rows(d, window, eps, min_pts)


@pytest.mark.parametrize("window,min_pts", [((1, 9), 1), ((3, 9), 1), ((3, 5), 2)])
def test_rows_of_the_motorcycle(motorcycle, window, min_pts):
    crop = motorcycle[150:180, 350:650]  # real depth edges and inf holes
    want = oracle_table(crop, window, 3.0, min_pts)
    for threads in (1, None):
        rows = check_rows(crop, window, 3.0, min_pts, want, num_threads=threads)
    assert rows.tally.k_ge[0] > 0  # multi-modal pixels were there to encode


def test_wide_counts_and_many_modes_take_wider_fields(motorcycle):
    """3x9 windows with eps 1: up to 27 values per window, so counts and modes per
    pixel above 15 need byte-wide fields, not nibbles."""
    rng = np.random.default_rng(3)
    d = rng.choice(np.float32([10, 10, 10, 20, 30, 40]), size=(12, 40)).astype(np.float32)
    d[:, ::2] = 10.0  # large clusters: counts above 15
    rows = check_rows(d, (3, 9), 1.0, 1)
    assert rows.tally.count_max > 15
    # every value of a window its own cluster: 27 distinct values 2 apart
    noisy = (1 + 2 * (np.arange(12 * 40).reshape(12, 40) % 90)).astype(np.float32)
    rows = check_rows(noisy, (3, 9), 1.0, 1)
    assert rows.tally.k_max > 15
    check_rows(motorcycle[200:220, 100:300], (3, 9), 0.5, 1)


def test_rows_redone_with_room_for_every_mode_are_the_same(motorcycle):
    from gtcompile.cluster import _dbscan

    crop = motorcycle[100:140, 200:600]
    want = encode_rows(window_modes_rows(crop))[0].copy()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_dbscan, "_ROW_MODES", 0)  # every row overflows its first room
        for threads in (1, None):
            assert np.array_equal(encode_rows(window_modes_rows(crop, num_threads=threads))[0],
                                  want)


def test_no_rows_where_the_row_pass_needs_blocks_or_the_semantics_has_none(motorcycle):
    from gtcompile.cluster import _dbscan

    crop = motorcycle[100:160, 200:600]
    W = crop.shape[1]
    assert window_modes_rows(crop, semantics="reference") is None
    assert window_modes_rows(crop[:0]) is None  # no rows at all
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_dbscan, "_BLOCK_SLOTS", 20 * (4 * W + 9))  # blocks of 20 rows
        assert window_modes_rows(crop) is None
        assert window_modes_rows(crop[:20]) is not None  # one block still fits
        # a block that shrinks when its rows are redone with room for every mode
        mp.setattr(_dbscan, "_ROW_MODES", 0)
        mp.setattr(_dbscan, "_BLOCK_SLOTS", 20 * (W * 9 + 9) + 1)
        assert window_modes_rows(crop[:20]) is not None
        mp.setattr(_dbscan, "_BLOCK_SLOTS", 19 * (W * 9 + 9))
        assert window_modes_rows(crop[:19]) is not None
        assert window_modes_rows(crop[:20]) is None


@pytest.mark.parametrize("semantics,patch", [("dbscan", {}), ("dbscan", {"_BLOCK_SLOTS": 5000}),
                                             ("reference", {})])
def test_a_build_sample_is_the_same_from_rows_or_a_table(tmp_path, motorcycle, semantics,
                                                         patch):
    """``process_sample`` for a store: the same chunks, metadata, checksum and
    statistics whether its map went through rows (the default) or a table (rows
    refused: blocks, the reference semantics)."""
    import gtcompile.cluster as cluster
    from gtcompile.cluster import _dbscan
    from gtcompile.datasets import discover
    from gtcompile.io import write_pfm
    from gtcompile.pipeline.sample import process_sample

    write_pfm(tmp_path / "m.pfm", motorcycle[:120, :500])
    (sample,) = discover(tmp_path, "glob", pattern="*.pfm")
    params = TableParams(semantics=semantics)
    codec = chunk_codec("zarr")
    with pytest.MonkeyPatch.context() as mp:
        for name, value in patch.items():
            mp.setattr(_dbscan, name, value)
        a = process_sample(sample, params, root=tmp_path, num_threads=1, codec=codec)
        mp.setattr(cluster, "window_modes_rows", lambda *args, **kw: None)
        b = process_sample(sample, params, root=tmp_path, num_threads=1, codec=codec)
    assert a.ok and b.ok
    assert a.encoded.chunks == b.encoded.chunks and a.encoded.checksum == b.encoded.checksum
    assert a.encoded.meta.P == b.encoded.meta.P and a.encoded.meta.M == b.encoded.meta.M
    assert (a.valid, a.hist, a.over_max, a.pixels) == (b.valid, b.hist, b.over_max, b.pixels)
    assert a.hist[1] > 0


def test_encode_sample_takes_rows_and_checks_their_params(motorcycle):
    crop = motorcycle[100:140, 200:600]
    rows = window_modes_rows(crop)
    table = window_modes(crop)
    prov = {"key": "k", "source": "k.pfm"}
    a = encode_sample("k", rows, prov, TableParams())
    b = encode_sample("k", table, prov, TableParams())
    assert np.array_equal(a.segment, b.segment) and a.checksum == b.checksum
    with pytest.raises(ValueError, match="built with"):
        encode_sample("k", rows, prov, TableParams(eps=2.0))
    n = rows.pix_x.shape[0]
    for bad in (rows._replace(row_pb=rows.row_pb[:-1]),          # a row short
                rows._replace(row_pb=rows.row_pb + n),           # past the buffer
                rows._replace(row_mb=rows.row_mb - rows.row_mb.max() - 1),
                rows._replace(mode_ptr=rows.mode_ptr[::-1].copy()),
                rows._replace(pix_x=rows.pix_x[:1])):
        with pytest.raises(ValueError, match="pointers"):
            encode_rows(bad)
    # a row's modes per pixel that do not add up: the kernel stops before it writes
    # past the segment (its first pixel taking all of the row's modes but one, which
    # would run the modes 2.. past their field)
    y = int(np.argmax(np.diff(rows.tally.row_ptr)))  # the row with the most pixels
    first = int(rows.row_pb[y])
    row_modes = int(rows.mode_ptr[y + 1] - rows.mode_ptr[y])
    for v in (0, int(rows.pix_k[first]) + 1, row_modes - 1, row_modes, 10 ** 6):
        k = rows.pix_k.copy()
        k[first] = v
        with pytest.raises(ValueError, match="add up"):
            encode_rows(rows._replace(pix_k=k))
    assert np.array_equal(encode_table(table)[0], a.segment)


_BOUNDS_SCRIPT = """
import numpy as np
from gtcompile.cluster import window_modes_rows
from gtcompile.store._codec import encode_rows
from gtcompile.synthetic import sceneflow_like

rows = window_modes_rows(sceneflow_like(48, 160, seed=2), num_threads=1)
rng = np.random.default_rng(0)
refused = 0
for trial in range(300):
    k = rows.pix_k.copy()
    for _ in range(int(rng.integers(1, 4))):
        y = int(rng.integers(rows.shape[0]))
        n = int(rows.tally.row_ptr[y + 1] - rows.tally.row_ptr[y])
        if n:
            k[int(rows.row_pb[y]) + int(rng.integers(n))] = int(rng.integers(0, 40))
    try:
        encode_rows(rows._replace(pix_k=k))
    except ValueError:
        refused += 1
# the map's last row with pixels, its first pixel taking all of the row's modes but
# one: unchecked, its modes 2.. would run past the end of the segment
n = np.diff(rows.tally.row_ptr)
y = int(np.nonzero(n)[0][-1])
assert n[y] >= 3
k = rows.pix_k.copy()
k[int(rows.row_pb[y])] = int(rows.mode_ptr[y + 1] - rows.mode_ptr[y]) - 1
try:
    encode_rows(rows._replace(pix_k=k))
except ValueError:
    refused += 1
print("refused", refused)
"""


def test_the_row_encoder_stays_in_bounds_on_rows_that_do_not_add_up(tmp_path):
    """Rows whose modes per pixel were changed at random, encoded by kernels compiled
    *with* bounds checks (a fresh cache, NUMBA_BOUNDSCHECK=1): an index past any
    buffer raises IndexError there, where the production build would write stray
    memory; each is encoded or refused with a ValueError."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path / "nb"))
    out = subprocess.run([sys.executable, "-c", _BOUNDS_SCRIPT], capture_output=True,
                         text=True, env=env, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    assert int(out.stdout.split()[-1]) > 200  # most changes do not add up
