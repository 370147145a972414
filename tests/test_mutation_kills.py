"""Tests written to kill the mutants that survived the rest of the suite
(``make mutation``, docs/testing.md section 3): each pins a behaviour that no other
test checked. Grouped by the module they kill mutants in."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

pytestmark = pytest.mark.torch


# ------------------------------------------------- gtcompile.torch.estimators
from test_estimators import ESTIMATORS  # noqa: E402  (each estimator beside its oracle)


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimators_on_short_bands(name):
    # D = 1..4: fewer candidates than the blur's width, no room for a split (the
    # paper DME's D == 1 early return was never run)
    fast, slow = ESTIMATORS[name]
    rng = np.random.default_rng(2)
    for D in (1, 2, 3, 4):
        levels = rng.integers(0, 4, (1, D, 1, 16)).astype(np.float64)
        levels[0, :, 0, 0] = 0
        for dtype in (torch.float64, torch.float32):
            p = torch.from_numpy(levels / 64.0).to(dtype)
            got = fast(p)
            assert got.shape == (1, 1, 16) and got.dtype == dtype
            want = [slow(p[0, :, 0, i].tolist()) for i in range(16)]
            np.testing.assert_allclose(got[0, 0].double().numpy(), want, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimators_low_precision_and_non_tensors(name):
    fast, _ = ESTIMATORS[name]
    # float16 in, float16 out, computed in float32 (the values are exact in float16)
    rows = np.array([[0, 10, 0, 0, 3, 3, 3, 3, 3, 3, 3, 3, 0, 0],
                     [30, 8, 1, 0, 0, 0, 0, 0, 2, 9, 25, 0, 0, 0]], float).T / 64
    p = torch.from_numpy(rows).view(1, 14, 1, 2).half()
    out = fast(p)
    assert out.dtype == torch.float16 and torch.equal(out, fast(p.float()).half())
    # D = 256 values on a grid that float16 and bfloat16 hold exactly: computing in
    # the low precision itself would round the products d * p(d) and the sums
    rng = np.random.default_rng(3)
    grid = rng.integers(0, 8, (1, 256, 1, 8)) / 2048.0
    for low in (torch.float16, torch.bfloat16):
        p = torch.from_numpy(grid).to(low)
        assert torch.equal(p.double(), torch.from_numpy(grid))
        out = fast(p)
        assert out.dtype == low and torch.equal(out, fast(p.float()).to(low)), low
    # something without a .dtype must meet the TypeError, not an AttributeError
    with pytest.raises(TypeError, match="p must be a torch.Tensor, got list"):
        fast([[[[0.5]]]])


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimators_reject_integers_and_empty_bands(name):
    fast, _ = ESTIMATORS[name]
    with pytest.raises(ValueError, match="p must be a floating-point tensor, got torch.int64"):
        fast(torch.zeros(1, 4, 1, 1, dtype=torch.int64))
    with pytest.raises(ValueError, match=r"with D >= 1, got \(1, 0, 2, 2\)"):
        fast(torch.zeros(1, 0, 2, 2))
    assert fast(torch.zeros(1, 3, 0, 2)).shape == (1, 0, 2)    # no pixels is fine


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimators_gradient_is_finite_at_an_all_zero_pixel(name):
    # the expectation divides by the mode's mass; where that is 0 the result is 0
    # and the gradient must stay finite (no 0/0 inside the unselected branch)
    fast, _ = ESTIMATORS[name]
    p = torch.zeros(1, 6, 1, 2, dtype=torch.float64)
    p[0, :, 0, 1] = torch.tensor([0.1, 0.4, 0.2, 0.0, 0.2, 0.1], dtype=torch.float64)
    p.requires_grad_(True)
    fast(p).sum().backward()
    assert torch.isfinite(p.grad).all(), p.grad


# ---------------------------------------------------------- gtcompile.targets
def _table_with_modes(H=3, W=4, semantics="dbscan"):
    from gtcompile import ModeTable, TableParams

    pix = {(1, 2): ([5.0, 9.5], [6, 3]), (2, 0): ([2.0, 7.0], [4, 4])}
    pix = {k: v for k, v in pix.items() if k[0] < H and k[1] < W}
    return ModeTable.from_pixels(np.ones((H, W), bool), pix, TableParams(semantics=semantics))


def test_laplacian_np_defaults_and_far_centres():
    from gtcompile.targets import laplacian_np

    np.testing.assert_array_equal(laplacian_np([2.5], 6), laplacian_np([2.5], 6, b=0.8))
    # max_disp = 1 is one candidate: probability 1
    np.testing.assert_array_equal(laplacian_np([0.3, 7.0], 1), [[1.0], [1.0]])
    with pytest.raises(ValueError, match=r"b must be a finite number > 0, got 0\.0"):
        laplacian_np([1.0], 4, b=0.0)
    # centres thousands of pixels outside [0, D-1]: the Laplacian of the nearest end,
    # per centre (no underflow to 0/0 from shifting by the wrong maximum)
    mu = np.array([[0.0, -5000.0, 3.0], [9000.0, 1.0, -2.0]])
    got = laplacian_np(mu, 5)
    assert got.shape == (2, 3, 5)
    for i in range(2):
        for j in range(3):
            c = min(max(mu[i, j], 0.0), 4.0)
            np.testing.assert_allclose(got[i, j], laplacian_np([c], 5)[0], rtol=1e-12)


def test_target_np_argument_paths():
    from gtcompile.targets import target_distribution_np

    D = 12
    rng = np.random.default_rng(4)
    gt = rng.uniform(0.5, D - 0.5, (2, 3, 4))
    t = _table_with_modes()
    # a 3-D gt without tables: every map uni-modal, like the 2-D calls
    both = target_distribution_np(gt, None, max_disp=D)
    for i in range(2):
        one = target_distribution_np(gt[i], None, max_disp=D)
        assert one.dtype == np.float32 and one.shape == (D, 3, 4)
        np.testing.assert_array_equal(both[i], one)
    assert target_distribution_np(gt[0], t, max_disp=D).dtype == np.float32
    # a 0/1 uint8 mask is a mask
    mask = (rng.random(gt.shape) > 0.3)
    np.testing.assert_array_equal(target_distribution_np(gt, [t, t], max_disp=D, mask=mask.astype(np.uint8)),
                                  target_distribution_np(gt, [t, t], max_disp=D, mask=mask))
    # max_disp = 1 is allowed (no pixel of gt in (0, 1) here: all zero)
    assert not target_distribution_np(gt, None, max_disp=1).any()
    with pytest.raises(TypeError, match=r"^a 2-D gt takes one ModeTable \(or None\), got list$"):
        target_distribution_np(gt[0], [t], max_disp=D)
    with pytest.raises(TypeError, match=r"^a 3-D gt \(B, H, W\) takes a sequence of B ModeTables, got one table$"):
        target_distribution_np(gt, t, max_disp=D)
    with pytest.raises(TypeError, match=r"^tables\[1\] must be a ModeTable or None, got object$"):
        target_distribution_np(gt, [t, object()], max_disp=D)
    with pytest.raises(ValueError, match=r"^tables\[0\] has shape \(2, 2\), but gt has shape \(3, 4\)$"):
        target_distribution_np(gt, [_table_with_modes(2, 2), t], max_disp=D)


def test_target_np_fills_mode1_of_a_stored_table_from_gt():
    # a table read from a store has NaN mode-1 means; the target takes them from gt
    from gtcompile import ModeTable
    from gtcompile.targets import target_distribution_np

    gt = np.full((3, 4), 3.0)
    gt[1, 2], gt[2, 0] = 5.0, 2.0
    t = _table_with_modes()
    mu = t.mu.copy()
    mu[t.offsets[:-1]] = np.nan
    stored = ModeTable(t.valid, t.index, t.offsets, mu, t.count, t.params)
    got = target_distribution_np(gt, stored, max_disp=12)
    assert np.isfinite(got).all()
    np.testing.assert_array_equal(got, target_distribution_np(gt, t, max_disp=12))


# ------------------------------------------------------ gtcompile.torch.batch
def _batch():
    from gtcompile.torch.batch import collate_modes

    t = _table_with_modes()                       # 3x4, kept pixels 6 and 8
    return collate_modes([t, t])                  # index 6, 8, 18, 20; M = 8


def _corrupt(**fields):
    from gtcompile.torch.batch import ModeBatch

    b = _batch()
    f = {k: getattr(b, k) for k in ("index", "offsets", "mode_pixel", "mu", "count", "valid")}
    f.update(fields)
    return ModeBatch(**f, semantics="dbscan", check=True)


def test_mode_batch_check_messages():
    b = _batch()
    i64 = torch.int64
    cases = [
        (dict(valid=b.valid[0]), r"valid must have shape \(B, H, W\), got \(3, 4\)"),
        (dict(index=b.index.int()), "index, offsets and mode_pixel must be int64 tensors"),
        (dict(offsets=b.offsets.int()), "index, offsets and mode_pixel must be int64 tensors"),
        (dict(mode_pixel=b.mode_pixel.int()), "index, offsets and mode_pixel must be int64 tensors"),
        (dict(mu=b.mu.double()), "mu must be float32, got torch.float64"),
        (dict(valid=b.valid.to(torch.uint8)), "valid must be bool, got torch.uint8"),
        (dict(offsets=b.offsets[:-1]), r"offsets must have shape \(P\+1,\) = \(5,\), got \(4,\)"),
        (dict(mode_pixel=b.mode_pixel[:-1]), r"mode_pixel, mu and count must all have shape \(M,\) = \(8,\)"),
        (dict(count=b.count[:-1]), r"mode_pixel, mu and count must all have shape \(M,\) = \(8,\)"),
        (dict(offsets=torch.tensor([1, 2, 4, 6, 8], dtype=i64)), "offsets must run from 0 to M=8"),
        (dict(offsets=torch.tensor([0, 2, 4, 6, 7], dtype=i64)), "offsets must run from 0 to M=8"),
        (dict(offsets=torch.tensor([0, 2, 2, 6, 8], dtype=i64)), "every kept pixel must have at least one mode"),
        (dict(index=torch.tensor([6, 8, 8, 20], dtype=i64)), "index must be strictly ascending"),
        (dict(index=torch.tensor([-1, 8, 18, 20], dtype=i64)), r"index out of range for shape \(2, 3, 4\)"),
        (dict(index=torch.tensor([6, 8, 18, 24], dtype=i64)), r"index out of range for shape \(2, 3, 4\)"),
        (dict(mode_pixel=torch.tensor([0, 0, 1, 1, 2, 3, 3, 3], dtype=i64)), "mode_pixel does not match offsets"),
    ]
    for fields, msg in cases:
        with pytest.raises(ValueError, match=f"^{msg}$"):
            _corrupt(**fields)
    # the edges of the valid range pass: pixel 0 and the last pixel of the batch
    _corrupt(index=torch.tensor([0, 8, 18, 23], dtype=i64))


def test_mode_batch_transfers_repr_and_defaults():
    b = _batch()
    c = b.cpu()
    assert c.device.type == "cpu" and torch.equal(c.index, b.index) and c.shape == b.shape
    assert b.is_pinned() in (True, False) and (b.is_pinned() is False or torch.cuda.is_available())
    assert repr(b) == "ModeBatch(B=2, 3x4, kept=4, modes=8, semantics='dbscan', device=cpu)"
    assert torch.equal(b.weights(), b.weights(0.8))
    assert b.count.dtype == torch.int32 and b.mode_pixel.dtype == torch.int64
    for args in ((), ("cuda",)):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", DeprecationWarning)  # the device argument
                pinned = b.pin_memory(*args)
        except RuntimeError:      # no accelerator to pin for: torch's own refusal
            continue
        assert pinned.is_pinned() and torch.equal(pinned.mu, b.mu)


def test_collate_modes_messages():
    from gtcompile import ModeTable
    from gtcompile.torch.batch import collate_modes

    with pytest.raises(ValueError, match="^collate_modes needs at least one table, got an empty sequence$"):
        collate_modes([])
    with pytest.raises(TypeError, match=r"^tables\[1\] must be a ModeTable, got int$"):
        collate_modes([_table_with_modes(), 3])
    t = _table_with_modes()
    mu = t.mu.copy()
    mu[t.offsets[1]] = np.nan                      # the second kept pixel only
    half_read = ModeTable(t.valid, t.index, t.offsets, mu, t.count, t.params)
    with pytest.raises(ValueError, match=r"^tables\[1\] has no mode-1 means"):
        collate_modes([t, half_read])


def test_mode_weights_torch_empty_and_messages():
    from gtcompile.torch.batch import mode_weights_torch

    z = torch.zeros(0, dtype=torch.int32)
    w = mode_weights_torch(z, torch.zeros(1, dtype=torch.int64), torch.zeros(0, dtype=torch.int64),
                           "dbscan")
    assert w.shape == (0,) and w.dtype == torch.float32
    b = _batch()
    np.testing.assert_array_equal(
        mode_weights_torch(b.count, b.offsets, b.mode_pixel, "reference").numpy(),
        mode_weights_torch(b.count, b.offsets, b.mode_pixel, "reference", alpha=0.8).numpy())
    with pytest.raises(ValueError, match=r"^semantics must be one of \('dbscan', 'reference'\), got 'paper'$"):
        mode_weights_torch(b.count, b.offsets, b.mode_pixel, "paper")


# ------------------------------------------------------------ gtcompile.table
def test_mode_weights_default_empty_and_message():
    from gtcompile.table import mode_weights

    count = np.array([6, 3, 4, 4], np.uint16)
    offsets = np.array([0, 2, 4], np.int64)
    for sem in ("dbscan", "reference"):
        np.testing.assert_array_equal(mode_weights(count, offsets, sem),
                                      mode_weights(count, offsets, sem, alpha=0.8))
        w = mode_weights(np.zeros(0, np.uint16), np.zeros(1, np.int64), sem)
        assert w.shape == (0,) and w.dtype == np.float32
    with pytest.raises(ValueError, match=r"^semantics must be one of \('dbscan', 'reference'\), got 'paper'$"):
        mode_weights(count, offsets, "paper")
    # the documented edge case of the dbscan rule, N = 1 gives w_1 = 1 (and N = 0 the
    # equation's 1), next to ordinary pixels; alpha may be 0 or 1 (the closed interval)
    from naive_weights import weights as loop_weights
    count = np.array([1, 3, 2, 0, 5], np.uint16)
    offsets = np.array([0, 1, 3, 4, 5], np.int64)
    for sem in ("dbscan", "reference"):
        for alpha in (0.0, 0.35, 1.0):
            w = mode_weights(count, offsets, sem, alpha)
            want = [v for a, b in zip(offsets[:-1], offsets[1:])
                    for v in loop_weights(count[a:b].tolist(), sem, alpha)]
            assert w.dtype == np.float32
            np.testing.assert_allclose(w, want, rtol=1e-6, atol=1e-7)
    assert mode_weights(count, offsets, "dbscan")[[0, 3]].tolist() == [1.0, 1.0]


# ---------------------------------------------- gtcompile.table (ModeTable API)
# Each expected value below is built from the layout of gtcompile/table.py's module
# docstring with plain Python loops (naive_table.expected_table, naive_weights), not
# with ModeTable's own methods.
def _pixels():
    # inserted out of order; (0, 5) and (1, 0) are neighbours in y*W+x order only
    return {(2, 3): ([7.25, 1.0, 30.5], [5, 2, 1]), (0, 5): ([4.0, 12.0], [3, 3]),
            (1, 0): ([9.5, 2.5], [1, 7]), (0, 0): ([0.5, 60.0, 8.0, 3.0], [2, 1, 1, 4])}


def _table(semantics="dbscan", disparity=None):
    from gtcompile import ModeTable, TableParams

    valid = np.ones((3, 6), bool)
    valid[1, 4] = valid[2, 5] = False
    return ModeTable.from_pixels(valid, _pixels(), TableParams(semantics=semantics),
                                 disparity=disparity)


def _disparity():
    return (np.arange(18, dtype=np.float64).reshape(3, 6) * 1.5 + 0.25)


def _assert_table_is(t, expected, disparity=None):
    for f in ("valid", "index", "offsets", "mu", "count"):
        got, want = getattr(t, f), getattr(expected, f)
        assert got.dtype == want.dtype and got.shape == want.shape, f
        np.testing.assert_array_equal(got, want, err_msg=f)
    if disparity is None:
        assert t.disparity is None
    else:
        assert t.disparity.dtype == np.float32
        np.testing.assert_array_equal(t.disparity, np.asarray(disparity, np.float32))


def test_table_from_pixels_layout_and_properties():
    from naive_table import expected_table
    from gtcompile import ModeTable, TableParams

    t = _table(disparity=_disparity())
    _assert_table_is(t, expected_table(t.valid, _pixels()), _disparity())
    assert t.shape == (3, 6) and t.num_kept == 4 and t.num_mode_entries == 11
    assert t.k.tolist() == [4, 2, 2, 3] and t.k.dtype == np.int64 and t.kmax == 4
    assert t.semantics == "dbscan" and _table("reference").semantics == "reference"
    # scalars, 2-D lists and the "no pixel" case
    s = ModeTable.from_pixels([[1, 1], [0, 1]], {(1, 1): (3.0, 4), (0, 1): ([[1.0, 2.0]], [[1, 1]])},
                              TableParams())
    _assert_table_is(s, expected_table(np.array([[1, 1], [0, 1]], bool),
                                       {(0, 1): ([1.0, 2.0], [1, 1]), (1, 1): ([3.0], [4])}))
    e = ModeTable.from_pixels(np.ones((2, 3), bool), {}, TableParams())
    _assert_table_is(e, expected_table(np.ones((2, 3), bool), {}))
    assert e.kmax == 1 and e.k.shape == (0,)
    with pytest.raises(ValueError, match="every kept pixel must be a valid pixel"):
        ModeTable.from_pixels(np.eye(2, dtype=bool), {(0, 1): ([1.0], [1])}, TableParams())


def test_table_empty_and_constructor_conversions():
    from naive_table import expected_table
    from gtcompile import ModeTable, TableParams

    p = TableParams(window=(3, 5), eps=2.0)
    e = ModeTable.empty([[1, 0, 1]], p)
    _assert_table_is(e, expected_table(np.array([[1, 0, 1]], bool), {}))
    assert e.params == p and e.kmax == 1
    # any array-like of the right values is converted to the documented dtypes,
    # C-contiguous; params may come as the dict of TableParams.to_dict
    t = _table()
    src = np.zeros((3, 12), np.int8)
    src[:, ::2] = t.valid
    u = ModeTable(src[:, ::2], t.index.astype(np.int32), t.offsets.astype(np.int16),
                  t.mu.astype(np.float64), t.count.astype(np.int64), p.to_dict(),
                  disparity=_disparity())
    for f in ("valid", "index", "offsets", "mu", "count"):
        a = getattr(u, f)
        assert a.dtype == getattr(t, f).dtype and a.flags.c_contiguous, f
        np.testing.assert_array_equal(a, getattr(t, f))
    assert u.params == p and u.disparity.dtype == np.float32
    # check=False takes broken arrays as they are (the kernel's fast path) ...
    broken = ModeTable(t.valid, t.index[::-1], t.offsets, t.mu, t.count, t.params, check=False)
    assert broken.index[0] == t.index[-1]
    # ... and check() finds the break later
    with pytest.raises(ValueError, match="^index must be strictly ascending$"):
        broken.check()


def test_table_check_messages():
    from gtcompile import ModeTable

    t = _table()
    v, i, o, m, c, p = t.valid, t.index, t.offsets, t.mu, t.count, t.params

    def mk(**kw):
        f = dict(valid=v, index=i, offsets=o, mu=m, count=c)
        f.update(kw)
        return ModeTable(f["valid"], f["index"], f["offsets"], f["mu"], f["count"], p,
                         kw.get("disparity"))

    cases = [
        (dict(valid=v.reshape(-1)), r"valid must be 2-D \(H, W\), got shape \(18,\)"),
        (dict(valid=v[None]), r"valid must be 2-D \(H, W\), got shape \(1, 3, 6\)"),
        (dict(offsets=o[:-1]), r"offsets must have shape \(P\+1,\) = \(5,\), got \(4,\)"),
        (dict(index=i[:, None]), r"offsets must have shape \(P\+1,\) = \(5,\), got \(5,\)"),
        (dict(count=c[:-1]), r"mu and count must be 1-D of equal length, got \(11,\) and \(10,\)"),
        (dict(mu=m[:, None], count=c[:, None]),
         r"mu and count must be 1-D of equal length, got \(11, 1\) and \(11, 1\)"),
        (dict(offsets=o + 1), r"offsets must run from 0 to M=11, got 1\.\.12"),
        (dict(offsets=np.r_[o[:-1], 10]), r"offsets must run from 0 to M=11, got 0\.\.10"),
        (dict(offsets=np.array([0, 4, 4, 8, 11])), "every kept pixel must have at least one mode"),
        (dict(index=np.array([0, 5, 5, 15])), "index must be strictly ascending"),
        (dict(index=np.array([-1, 5, 6, 15])), r"index out of range for shape \(3, 6\)"),
        (dict(index=np.array([0, 5, 6, 18])), r"index out of range for shape \(3, 6\)"),
        (dict(index=np.array([0, 5, 6, 17])), "every kept pixel must be a valid pixel"),
        (dict(index=np.array([0, 5, 10, 15])), "every kept pixel must be a valid pixel"),
        (dict(disparity=np.zeros((6, 3))), r"disparity must have shape \(3, 6\), got \(6, 3\)"),
    ]
    for kw, msg in cases:
        with pytest.raises(ValueError, match=f"^{msg}$"):
            mk(**kw)
    # the edges of the valid range pass: the first and the last pixel of the map
    mk(index=np.array([0, 5, 6, 17]), valid=np.ones((3, 6), bool)).check()
    # a P = 0 table with M = 0 is fine; with a stray mode it is not
    ModeTable(v, [], [0], [], [], p)
    with pytest.raises(ValueError, match=r"^offsets must run from 0 to M=1, got 0\.\.0$"):
        ModeTable(v, [], [0], [1.0], [1], p)


def test_table_num_modes_modes_mode_pixel_and_rank():
    from gtcompile import ModeTable, TableParams

    t = _table(disparity=_disparity())
    pix = _pixels()
    H, W = t.shape
    want = np.zeros((H, W), np.uint8)
    for y in range(H):
        for x in range(W):
            if t.valid[y, x]:
                want[y, x] = len(pix[(y, x)][0]) if (y, x) in pix else 1
    nm = t.num_modes()
    assert nm.dtype == np.uint8
    np.testing.assert_array_equal(nm, want)
    for y in range(H):
        for x in range(W):
            mu, cnt = t.modes(y, x)
            assert mu.dtype == np.float32 and cnt.dtype == np.uint16
            if not t.valid[y, x]:
                assert mu.shape == cnt.shape == (0,)
            elif (y, x) in pix:
                np.testing.assert_array_equal(mu, np.float32(pix[(y, x)][0]))
                np.testing.assert_array_equal(cnt, pix[(y, x)][1])
            else:
                assert mu.tolist() == [np.float32(_disparity()[y, x])] and cnt.tolist() == [0]
    mu, cnt = t.modes(0, 0)
    mu[:] = -1
    cnt[:] = 99
    assert t.modes(0, 0)[0][0] == 0.5 and t.modes(0, 0)[1][0] == 2   # copies
    for y, x in ((-1, 0), (0, -1), (H, 0), (0, W)):
        with pytest.raises(IndexError, match=rf"^pixel \({y}, {x}\) outside table of shape \(3, 6\)$"):
            t.modes(y, x)
    # plain pixels after the last kept one, and without a disparity: NaN
    bare = _table()
    assert np.isnan(bare.modes(2, 4)[0]).all() and bare.modes(2, 4)[1].tolist() == [0]
    assert bare.modes(2, 4)[0].dtype == np.float32 and bare.modes(2, 4)[1].dtype == np.uint16
    # weights: the documented default alpha = 0.8, the table's own semantics
    from naive_weights import weights as loop_weights
    for sem in ("dbscan", "reference"):
        ts = _table(sem)
        want = [w for key in sorted(pix, key=lambda yx: yx[0] * W + yx[1])
                for w in loop_weights(pix[key][1], sem, 0.8)]
        assert ts.weights().dtype == np.float32
        np.testing.assert_allclose(ts.weights(), want, rtol=1e-6)
        np.testing.assert_array_equal(ts.weights(), ts.weights(0.8))
    # K clipped at 255 in num_modes only
    big = ModeTable.from_pixels(np.ones((1, 2), bool), {(0, 1): (np.arange(300.0), np.ones(300))},
                                TableParams())
    assert big.num_modes().tolist() == [[1, 255]] and big.kmax == 300
    # mode_pixel / mode_rank against a loop over the CSR offsets
    mp, mr = [], []
    for i, k in enumerate(len(pix[key][0]) for key in sorted(pix, key=lambda yx: yx[0] * W + yx[1])):
        mp += [i] * k
        mr += list(range(k))
    assert t.mode_pixel().tolist() == mp and t.mode_rank().tolist() == mr
    assert t.mode_pixel().dtype == t.mode_rank().dtype == np.int64


def _crop_oracle(valid, pixels, disp, y0, y1, x0, x1):
    from naive_table import expected_table

    H, W = valid.shape
    y0, y1, x0, x1 = max(0, y0), min(H, y1), max(0, x0), min(W, x1)
    sub = {(y - y0, x - x0): v for (y, x), v in pixels.items() if y0 <= y < y1 and x0 <= x < x1}
    return (expected_table(valid[y0:y1, x0:x1], sub),
            None if disp is None else disp[y0:y1, x0:x1])


def test_table_crop_against_a_loop():
    t = _table(disparity=_disparity())
    for box in [(0, 3, 0, 6), (1, 3, 0, 4), (0, 1, 1, 6), (-5, 2, 3, 60), (2, 2, 0, 6),
                (0, 3, 6, 6), (1, 2, 0, 1), (0, 3, 5, 6), (np.int64(0), np.int32(2), 0, 6)]:
        c = t.crop(*box)
        want, wd = _crop_oracle(t.valid, _pixels(), _disparity(), *(int(b) for b in box))
        _assert_table_is(c, want, wd)
        assert c.params == t.params
        c.check()
    assert _table().crop(0, 2, 0, 2).disparity is None
    with pytest.raises(ValueError, match=r"^crop must be integers, got \(0, 2\.5, 0, 3\)$"):
        t.crop(0, 2.5, 0, 3)
    with pytest.raises(ValueError, match=r"^crop must be integers, got \(0, 2, None, 3\)$"):
        t.crop(0, 2, None, 3)
    with pytest.raises(ValueError, match=r"^empty or inverted crop \(2, 1, 0, 6\)$"):
        t.crop(2, 1, 0, 6)
    with pytest.raises(ValueError, match=r"^empty or inverted crop \(0, 3, 4, 3\)$"):
        t.crop(0, 3, 4, 3)


def test_table_flip_lr_against_a_loop():
    from naive_table import expected_table
    from gtcompile import ModeTable, TableParams

    t = _table("reference", disparity=_disparity())
    H, W = t.shape
    f = t.flip_lr()
    want = expected_table(t.valid[:, ::-1], {(y, W - 1 - x): v for (y, x), v in _pixels().items()})
    _assert_table_is(f, want, _disparity()[:, ::-1])
    assert f.params == t.params and f.valid.flags.c_contiguous
    f.check()
    assert _table().flip_lr().disparity is None
    z = ModeTable.empty(np.ones((3, 0), bool), TableParams()).flip_lr()
    assert z.shape == (3, 0) and z.num_kept == 0


@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
def test_table_to_dense_against_a_loop(semantics):
    from naive_weights import weights as loop_weights

    t = _table(semantics, disparity=_disparity())
    pix = _pixels()
    H, W = t.shape
    for alpha, kmax in ((0.8, None), (0.6, 6)):
        K = kmax or 4
        d = t.to_dense(alpha, kmax) if kmax else t.to_dense()
        assert sorted(d) == ["count", "mu", "num_modes", "weight"]
        assert d["mu"].dtype == np.float32 and d["weight"].dtype == np.float32
        assert d["count"].dtype == np.uint16 and d["num_modes"].dtype == np.uint8
        for key in ("mu", "count", "weight"):
            assert d[key].shape == (H, W, K), key
        np.testing.assert_array_equal(d["num_modes"], t.num_modes())
        for y in range(H):
            for x in range(W):
                mu, cnt, wt = d["mu"][y, x], d["count"][y, x], d["weight"][y, x]
                if not t.valid[y, x]:
                    n, emu, ecnt, ewt = 0, [], [], []
                elif (y, x) in pix:
                    emu, ecnt = pix[(y, x)]
                    n, ewt = len(emu), loop_weights(ecnt, semantics, alpha)
                else:
                    n, emu, ecnt, ewt = 1, [_disparity()[y, x]], [0], [1.0]
                np.testing.assert_array_equal(mu[:n], np.float32(emu))
                assert np.isnan(mu[n:]).all()
                np.testing.assert_array_equal(cnt, list(ecnt) + [0] * (K - n))
                np.testing.assert_allclose(wt, list(ewt) + [0.0] * (K - n), rtol=1e-6, atol=1e-7)
    # without a disparity plain pixels get NaN, weight 1
    bare = _table(semantics).to_dense()
    assert np.isnan(bare["mu"][0, 1, 0]) and bare["weight"][0, 1, 0] == 1.0
    with pytest.raises(ValueError, match=r"^kmax=3 is smaller than the table's largest K=4$"):
        t.to_dense(kmax=3)
    # the default alpha is 0.8
    np.testing.assert_array_equal(t.to_dense()["weight"], t.to_dense(0.8)["weight"])
    # K = 1: kept pixels whose one mode is not at the pixel's gt (a reference table)
    from gtcompile import ModeTable, TableParams
    one = ModeTable.from_pixels(np.ones((2, 2), bool), {(0, 1): ([3.5], [2]), (1, 0): ([8.0], [1])},
                                TableParams(semantics=semantics), disparity=np.full((2, 2), 4.0))
    d1 = one.to_dense(0.7)
    assert d1["mu"].shape == (2, 2, 1)
    assert d1["mu"][..., 0].tolist() == [[4.0, 3.5], [8.0, 4.0]]
    assert d1["count"][..., 0].tolist() == [[0, 2], [1, 0]]
    np.testing.assert_allclose(d1["weight"][..., 0], [[1.0, loop_weights([2], semantics, 0.7)[0]],
                                                      [loop_weights([1], semantics, 0.7)[0], 1.0]],
                               rtol=1e-6)


def test_table_with_disparity_contract():
    from gtcompile import ModeTable

    t = _table()
    mu = t.mu.copy()
    mu[[0, 6]] = np.nan                  # pixels (0, 0) and (1, 0): stored without gt
    stored = ModeTable(t.valid, t.index, t.offsets, mu, t.count, t.params)
    d = _disparity()
    got = stored.with_disparity(d)
    want = t.mu.copy()
    want[0], want[6] = np.float32(d[0, 0]), np.float32(d[1, 0])
    np.testing.assert_array_equal(got.mu, want)
    assert got.disparity.dtype == np.float32 and got.params == t.params
    np.testing.assert_array_equal(got.index, t.index)
    np.testing.assert_array_equal(got.count, t.count)
    np.testing.assert_array_equal(got.valid, t.valid)
    assert np.isnan(stored.mu[[0, 6]]).all()      # the original is untouched
    # None drops the disparity and leaves the means as they are
    none = got.with_disparity(None)
    assert none.disparity is None
    np.testing.assert_array_equal(none.mu, got.mu)
    with pytest.raises(ValueError, match=r"^disparity must have shape \(3, 6\), got \(6, 3\)$"):
        stored.with_disparity(d.T)


def test_table_from_pixels_rejects_a_pixel_outside_the_map_and_counts_out_of_range():
    # (0, W + 1) once became the flat index of (1, 1), another pixel, silently; and a
    # count of 70000 given as a numpy array wrapped around to 4464
    from gtcompile import ModeTable, TableParams

    valid, p = np.ones((2, 6), bool), TableParams()
    for yx in [(0, 7), (0, 6), (2, 0), (-1, 0), (0, -1)]:
        with pytest.raises(ValueError, match=r"outside the 2x6 map"):
            ModeTable.from_pixels(valid, {yx: ([1.0, 5.0], [1, 1])}, p)
    for bad in [np.array([70000, 1]), [1, -1], np.array([1.5, 1.0])]:
        with pytest.raises(ValueError, match=r"counts must be integers"):
            ModeTable.from_pixels(valid, {(1, 5): ([1.0, 5.0], bad)}, p)
    t = ModeTable.from_pixels(valid, {(1, 5): ([1.0, 5.0], np.array([65535, 2]))}, p)
    assert t.count.tolist() == [65535, 2] and t.index.tolist() == [11]


def test_table_with_disparity_rejects_a_wrong_shape_without_kept_pixels():
    from gtcompile import ModeTable, TableParams

    e = ModeTable.empty(np.ones((3, 6), bool), TableParams())
    with pytest.raises(ValueError, match="disparity must have shape"):
        e.with_disparity(np.zeros((2, 2), np.float32))


def test_table_equality_and_repr():
    from gtcompile import ModeTable, TableParams

    t = _table()

    def with_(**kw):
        f = {k: getattr(t, k) for k in ("valid", "index", "offsets", "mu", "count", "params")}
        f.update(kw)
        return ModeTable(f["valid"], f["index"], f["offsets"], f["mu"], f["count"], f["params"])

    assert t == with_() and not (t != with_())
    assert (t == 3) is False and t != "table" and t.__eq__(3) is NotImplemented
    assert t != with_(params=TableParams(eps=2.0))
    assert t != with_(count=t.count + 1)
    assert t != with_(mu=np.where(np.arange(11) == 3, np.float32(12.5), t.mu))
    v = t.valid.copy()
    v[2, 5] = True
    assert t != with_(valid=v)
    # same flat arrays, other shape: (6, 3) holds the same kept indices
    assert t != ModeTable(np.ones((6, 3), bool), t.index, t.offsets, t.mu, t.count, t.params)
    moved = with_(index=np.array([0, 5, 6, 14]))
    assert t != moved
    assert t != with_(offsets=np.array([0, 3, 6, 8, 11]))
    # means compare bitwise: NaN equals NaN, -0.0 is not 0.0
    nan = with_(mu=np.where(np.arange(11) == 0, np.float32("nan"), t.mu))
    assert nan == with_(mu=nan.mu.copy())
    zero = with_(mu=np.where(np.arange(11) == 0, np.float32(0.0), t.mu))
    assert zero != with_(mu=np.where(np.arange(11) == 0, np.float32(-0.0), t.mu))
    with pytest.raises(TypeError):
        hash(t)
    assert repr(t) == ("ModeTable(3x6, valid=16, kept=4 (25.0%), kmax=4, window=1x9, eps=3, "
                       "semantics='dbscan')")
    r = ModeTable.empty(np.zeros((2, 5), bool), TableParams(window=(3, 7), eps=2.5,
                                                            semantics="reference"))
    assert repr(r) == ("ModeTable(2x5, valid=0, kept=0 (0.0%), kmax=1, window=3x7, eps=2.5, "
                       "semantics='reference')")


def test_concat_ranges_against_a_loop():
    from gtcompile.table import concat_ranges

    rng = np.random.default_rng(5)
    for _ in range(30):
        n = int(rng.integers(0, 6))
        s = rng.integers(-3, 20, n)
        e = s + rng.integers(-3, 5, n)
        want = [v for a, b in zip(s, e) for v in range(a, b)]
        got = concat_ranges(s.astype(np.int32), e.tolist())
        assert got.dtype == np.int64 and got.tolist() == want
    assert concat_ranges([3, 7], [3, 2]).tolist() == [] and concat_ranges([3], [3]).dtype == np.int64
    # any integer dtype, unsigned 64-bit too (which numpy does not mix with int64)
    for dt in (np.uint64, np.uint32, np.int16):
        got = concat_ranges(np.array([0, 5, 9], dt), np.array([2, 5, 12], dt))
        assert got.dtype == np.int64 and got.tolist() == [0, 1, 9, 10, 11], dt
        assert concat_ranges(np.array([4], dt), [6]).tolist() == [4, 5]
        assert concat_ranges([4], np.array([6], dt)).tolist() == [4, 5]


# ------------------------------------------- gtcompile.torch.loss (the torch path)
# The oracle is naive_training (loops over pixels, modes and candidates, from the
# paper's eq. 5/6 and docs/training.md); the gradient of -sum_d t(d) log p(d) is
# written from calculus: logits p * sum(t) - t, probabilities -t / (x + 1e-30).
def _loss_case(D=9, semantics="dbscan", seed=0):
    """gt (2, 3, 4) float64 with every kind of invalid pixel, tables whose kept pixels
    include one whose gt is invalid, one masked out, modes beyond [0, D-1] and at its
    ends, and the ModeBatch."""
    from gtcompile import ModeTable, TableParams
    from gtcompile.torch import collate_modes

    rng = np.random.default_rng(seed)
    gt = rng.uniform(0.3, D - 0.3, (2, 3, 4))
    gt[0, 0, 0], gt[0, 0, 1], gt[0, 0, 2], gt[1, 2, 3] = 0.0, float(D), np.nan, np.inf
    gt[1, 0, 0] = D - 0.05                     # valid, beyond the last candidate
    gt[1, 1, 1] = 1e-3                         # valid, just above 0
    p = TableParams(semantics=semantics, max_disp=None)
    t0 = ModeTable.from_pixels(np.ones((3, 4), bool), {
        (0, 2): ([3.0, 5.5], [2, 2]),                  # gt NaN here: the pixel is invalid
        (1, 1): ([gt[0, 1, 1], -4.0, D + 3.0], [4, 1, 2]),
        (2, 3): ([gt[0, 2, 3], 0.0, D - 1.0], [1, 3, 3]),
        (2, 0): ([gt[0, 2, 0], 2.5], [3, 5])}, p)      # masked out below
    t1 = ModeTable.from_pixels(np.ones((3, 4), bool), {
        (1, 0): ([gt[1, 1, 0], 0.4], [1, 1]),
        (0, 0): ([gt[1, 0, 0], 1.0, 4.2, 7.7], [2, 1, 1, 1])}, p)
    mask = np.ones((2, 3, 4), bool)
    mask[0, 2, 0] = mask[1, 2, 2] = False
    return gt, [t0, t1], collate_modes([t0, t1]), mask


def _oracle_per_pixel(x, gt, tables, D, alpha, b, mask, from_logits):
    import naive_training as naive

    t = naive.target(gt, tables, D, alpha, b, mask)
    xn = x.detach().double().numpy()
    if from_logits:
        logp = np.zeros_like(xn)
        for bi in range(xn.shape[0]):
            for y in range(xn.shape[2]):
                for xx in range(xn.shape[3]):
                    logp[bi, :, y, xx] = naive.log_softmax(list(xn[bi, :, y, xx]))
    else:
        logp = np.log(xn + 1e-30)
    return t, naive.cross_entropy(t, logp)


def _valid_loop(gt, D, mask):
    import math as m

    return np.array([[[m.isfinite(g) and 0 < g < D and bool(k) for g, k in zip(r, kr)]
                      for r, kr in zip(b, kb)] for b, kb in zip(gt, mask)])


@pytest.mark.parametrize("semantics,D,b,alpha", [("dbscan", 9, 0.8, 0.8), ("reference", 9, 1.7, 0.6),
                                                 ("dbscan", 3, 2.5, 0.7), ("reference", 2, 0.3, 0.9)])
@pytest.mark.parametrize("from_logits", [True, False])
def test_adl_torch_path_against_loop_oracle(semantics, D, b, alpha, from_logits):
    from gtcompile.torch import adl_loss

    gt, tables, mb, mask = _loss_case(D, semantics)
    rng = np.random.default_rng(1)
    raw = rng.normal(size=(2, D, 3, 4)) * 2
    if not from_logits:
        raw = np.exp(raw) / np.exp(raw).sum(1, keepdims=True)
    valid = _valid_loop(gt, D, mask)
    g = torch.from_numpy(gt)
    mt = torch.from_numpy(mask)
    for dtype, rtol in ((torch.float64, 1e-10), (torch.float32, 2e-5)):
        x = torch.tensor(raw, dtype=dtype, requires_grad=True)
        t, want = _oracle_per_pixel(x, gt, tables, D, alpha, b, mask, from_logits)
        kw = dict(alpha=alpha, b=b, mask=mt, from_logits=from_logits, implementation="torch")
        per = adl_loss(x, g, mb, reduction="none", **kw)
        assert per.dtype == dtype and per.shape == (2, 3, 4)
        np.testing.assert_allclose(per.detach().double().numpy(), want, rtol=rtol, atol=1e-12)
        assert (per.detach().numpy()[~valid] == 0).all()
        total = adl_loss(x, g, mb, reduction="sum", **kw)
        mean = adl_loss(x, g, mb, **kw)
        assert total.dtype == mean.dtype == dtype
        np.testing.assert_allclose(total.item(), want.sum(), rtol=rtol)
        np.testing.assert_allclose(mean.item(), want.sum() / valid.sum(), rtol=rtol)
        # gradient of the mean, from calculus
        mean.backward()
        xn = x.detach().double().numpy()
        if from_logits:
            sm = np.exp(xn - xn.max(1, keepdims=True))
            sm /= sm.sum(1, keepdims=True)
            grad = sm * t.sum(1, keepdims=True) - t
        else:
            grad = -t / (xn + 1e-30)
        np.testing.assert_allclose(x.grad.double().numpy(), grad / valid.sum(), rtol=max(rtol, 1e-9),
                                   atol=1e-6 if dtype == torch.float32 else 1e-12)


def test_adl_torch_path_defaults_dtypes_and_dispatch():
    from gtcompile.torch import adl_loss, band_radius

    gt, tables, mb, mask = _loss_case()
    g = torch.from_numpy(gt)
    x = torch.randn(2, 9, 3, 4, dtype=torch.float64)
    # the defaults: alpha = b = 0.8, logits, mean
    _, want = _oracle_per_pixel(x, gt, tables, 9, 0.8, 0.8, np.ones_like(mask), True)
    valid = _valid_loop(gt, 9, np.ones_like(mask))
    for impl in ("torch", "auto", "numba"):
        got = adl_loss(x, g, mb, implementation=impl)
        np.testing.assert_allclose(got.item(), want.sum() / valid.sum(), rtol=1e-10)
    # no modes: every valid pixel uni-modal
    _, uni = _oracle_per_pixel(x, gt, None, 9, 0.8, 0.8, np.ones_like(mask), True)
    np.testing.assert_allclose(adl_loss(x, g, None, implementation="torch", reduction="none").numpy(),
                               uni, rtol=1e-10, atol=1e-12)
    # a mask of 0/1 integers is a mask; nothing valid gives 0 (not NaN)
    m8 = torch.from_numpy(mask.astype(np.uint8))
    np.testing.assert_array_equal(adl_loss(x, g, mb, mask=m8, implementation="torch").numpy(),
                                  adl_loss(x, g, mb, mask=torch.from_numpy(mask), implementation="torch").numpy())
    none = adl_loss(x, g, mb, mask=torch.zeros(2, 3, 4, dtype=torch.bool), implementation="torch")
    assert none.item() == 0.0 and none.dtype == torch.float64
    # float16 / bfloat16 are computed in float32; the gradient keeps x's dtype
    for low in (torch.float16, torch.bfloat16):
        xl = x.to(low).requires_grad_(True)
        out = adl_loss(xl, g, mb, implementation="torch")
        assert out.dtype == torch.float32
        np.testing.assert_allclose(out.item(), adl_loss(xl.detach().float(), g, mb,
                                                        implementation="torch").item(), rtol=1e-6)
        out.backward()
        assert xl.grad.dtype == low
    # a float32 gt with a float64 volume, an integer gt
    assert adl_loss(x, g.float(), mb, implementation="torch").dtype == torch.float64
    np.testing.assert_allclose(
        adl_loss(x, torch.full((2, 3, 4), 4), None, implementation="torch").item(),
        adl_loss(x, torch.full((2, 3, 4), 4.0, dtype=torch.float64), None, implementation="torch").item(),
        rtol=1e-12)
    assert [band_radius(v) for v in (0.8, 1.0, 0.01, 2)] == [24, 30, 1, 60]
    with pytest.raises(ValueError, match=r"^implementation must be 'auto', 'numba' or 'torch', got 'cuda'$"):
        adl_loss(x, g, mb, implementation="cuda")
    with pytest.raises(ValueError, match=r"^implementation='numba' needs CPU tensors, x is on meta$"):
        adl_loss(x.to("meta"), g, None, implementation="numba")


def test_loss_argument_messages():
    from gtcompile.torch import adl_loss, smooth_l1_soft_argmax, target_distribution

    gt, _, mb, _ = _loss_case()
    g = torch.from_numpy(gt)
    x = torch.randn(2, 9, 3, 4, dtype=torch.float64)
    cases = [
        (TypeError, lambda: adl_loss([1.0], g), "^x must be a torch.Tensor, got list$"),
        (TypeError, lambda: adl_loss(x, gt), "^gt must be a torch.Tensor, got ndarray$"),
        (ValueError, lambda: adl_loss(x, g[0]), r"^expected gt of shape \(B, H, W\) = \(2, 3, 4\), got \(3, 4\)$"),
        (ValueError, lambda: adl_loss(x[None], g), r"^expected x of shape \(B, D, H, W\), got \(1, 2, 9, 3, 4\)$"),
        (ValueError, lambda: adl_loss(x[:, 0], g),
         r"^expected x of shape \(B, D, H, W\), got \(2, 3, 4\) \(a \(B, H, W\) disparity map needs a "
         r"disparity loss such as smooth_l1_disparity; multi_head_loss takes one loss per head\)$"),
        (ValueError, lambda: adl_loss(x[:, :0], g), r"^expected x of shape \(B, D, H, W\) with D >= 1, got \(2, 0, 3, 4\)$"),
        (ValueError, lambda: adl_loss(x.int(), g), "^x must be a floating-point tensor, got torch.int32$"),
        (ValueError, lambda: adl_loss(x[:, :1], g), r"^x has shape \(2, 1, 3, 4\): D = 1 disparity candidate\. adl_loss expects"),
        (ValueError, lambda: smooth_l1_soft_argmax(x[:, :1], g),
         r"^x has shape \(2, 1, 3, 4\): D = 1 disparity candidate\. smooth_l1_soft_argmax expects"),
        (TypeError, lambda: adl_loss(x, g, "modes"),
         "^modes must be a ModeBatch \\(see collate_modes\\) or None, got str$"),
        (ValueError, lambda: adl_loss(x, g, mb.to("meta")),
         r"^modes is on meta but x is on cpu; call modes\.to\(x\.device\)$"),
        (TypeError, lambda: adl_loss(x, g, mask=np.ones((2, 3, 4), bool)),
         "^mask must be a bool torch.Tensor or None, got ndarray$"),
        (ValueError, lambda: adl_loss(x, g, mask=torch.ones(2, 4, 3, dtype=torch.bool)),
         r"^expected mask of shape \(B, H, W\) = \(2, 3, 4\), got \(2, 4, 3\)$"),
        (ValueError, lambda: adl_loss(x, g, reduction="avg"),
         r"^reduction must be one of \('none', 'mean', 'sum'\), got 'avg'$"),
        (ValueError, lambda: adl_loss(x, g, alpha=1.5), r"^alpha must lie in \[0, 1\], got 1\.5$"),
        (ValueError, lambda: smooth_l1_soft_argmax(x, g, reduction="all"),
         r"^reduction must be one of \('none', 'mean', 'sum'\), got 'all'$"),
        (ValueError, lambda: smooth_l1_soft_argmax(x, g[:, :2]),
         r"^expected gt of shape \(B, H, W\) = \(2, 3, 4\), got \(2, 2, 4\)$"),
        (ValueError, lambda: target_distribution(gt, max_disp=9), "^expected gt of shape \\(B, H, W\\), got ndarray$"),
        (ValueError, lambda: target_distribution(g[0], max_disp=9), r"^expected gt of shape \(B, H, W\), got \(3, 4\)$"),
        (ValueError, lambda: target_distribution(g, max_disp=9, b=-1), r"^b must be a finite number > 0, got -1\.0$"),
        (TypeError, lambda: target_distribution(g, [1], max_disp=9), "^modes must be a ModeBatch"),
    ]
    for b in (0, -0.5, float("inf"), float("nan")):
        cases.append((ValueError, lambda b=b: adl_loss(x, g, b=b), rf"^b must be a finite number > 0, got {float(b)!r}$"))
    for exc, call, msg in cases:
        with pytest.raises(exc, match=msg):
            call()
    # the edges of the accepted ranges
    for a in (0.0, 1.0):
        assert torch.isfinite(adl_loss(x, g, mb, alpha=a, implementation="torch"))
    assert torch.isfinite(adl_loss(x[:, :2], g, None, implementation="torch"))


@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
def test_target_distribution_against_loop_oracle(semantics):
    import naive_training as naive
    from gtcompile.torch import collate_modes, target_distribution

    gt, tables, mb, mask = _loss_case(9, semantics)
    g = torch.from_numpy(gt)
    for alpha, b, m in ((0.8, 0.8, None), (0.55, 1.9, mask)):
        kw = {} if (alpha, b) == (0.8, 0.8) else dict(alpha=alpha, b=b)
        got = target_distribution(g, mb, max_disp=9, mask=None if m is None else torch.from_numpy(m), **kw)
        want = naive.target(gt, tables, 9, alpha, b, m)
        assert got.shape == (2, 9, 3, 4) and got.dtype == torch.float64 and got.is_contiguous()
        np.testing.assert_allclose(got.numpy(), want, rtol=1e-12, atol=1e-15)
    # modes=None and a batch without kept pixels are the uni-modal target
    from gtcompile import ModeTable, TableParams
    empty = collate_modes([ModeTable.empty(np.ones((3, 4), bool), TableParams(semantics=semantics))] * 2)
    uni = naive.target(gt, None, 9, 0.8, 0.8)
    for modes in (None, empty):
        np.testing.assert_allclose(target_distribution(g, modes, max_disp=9).numpy(), uni, rtol=1e-12, atol=1e-15)
    # the result's dtype: gt's when floating, else float32, or the one asked for
    assert target_distribution(g.float(), mb, max_disp=9).dtype == torch.float32
    ig = torch.full((2, 3, 4), 3, dtype=torch.int64)
    ti = target_distribution(ig, None, max_disp=9)
    assert ti.dtype == torch.float32
    np.testing.assert_allclose(ti.numpy(), naive.target(np.full((2, 3, 4), 3.0), None, 9, 0.8, 0.8), rtol=1e-6)
    assert target_distribution(g, mb, max_disp=9, dtype=torch.float16).dtype == torch.float16
    # computed in float64 whatever gt's dtype: a float32 gt gives the float64 result rounded once
    g32 = g.float()
    np.testing.assert_array_equal(target_distribution(g32, mb, max_disp=9).numpy(),
                                  target_distribution(g32.double(), mb, max_disp=9).float().numpy())


def test_adl_module_and_uni_modal_baseline():
    from gtcompile.torch import ADLLoss, adl_loss, unimodal_laplacian_ce

    gt, tables, mb, mask = _loss_case()
    g, mt = torch.from_numpy(gt), torch.from_numpy(mask)
    x = torch.randn(2, 9, 3, 4, dtype=torch.float64)
    p = torch.softmax(x, 1)
    crit = ADLLoss()
    assert (crit.alpha, crit.b, crit.from_logits, crit.reduction) == (0.8, 0.8, True, "mean")
    assert crit.extra_repr() == "alpha=0.8, b=0.8, from_logits=True, reduction='mean'"
    assert torch.equal(crit(x, g, mb), adl_loss(x, g, mb))
    c2 = ADLLoss(alpha=0.6, b=1.5, from_logits=False, reduction="none")
    assert repr(c2) == "ADLLoss(alpha=0.6, b=1.5, from_logits=False, reduction='none')"
    _, want = _oracle_per_pixel(p, gt, tables, 9, 0.6, 1.5, mask, False)
    np.testing.assert_allclose(c2(p, g, mb, mask=mt).numpy(), want, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(c2(p, g, mb).numpy(),
                               _oracle_per_pixel(p, gt, tables, 9, 0.6, 1.5, np.ones_like(mask), False)[1],
                               rtol=1e-10, atol=1e-12)
    # UM: ADL without modes, whatever the arguments
    valid = _valid_loop(gt, 9, np.ones_like(mask))
    _, uni = _oracle_per_pixel(x, gt, None, 9, 0.8, 0.8, np.ones_like(mask), True)
    np.testing.assert_allclose(unimodal_laplacian_ce(x, g).item(), uni.sum() / valid.sum(), rtol=1e-10)
    _, uni2 = _oracle_per_pixel(p, gt, None, 9, 0.8, 1.3, mask, False)
    np.testing.assert_allclose(
        unimodal_laplacian_ce(p, g, b=1.3, mask=mt, from_logits=False, reduction="none").numpy(),
        uni2, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(unimodal_laplacian_ce(x, g, reduction="sum").item(), uni.sum(), rtol=1e-10)


def _sl1(e, beta):
    e = abs(e)
    return 0.5 * e * e / beta if e < beta else e - 0.5 * beta


def test_smooth_l1_soft_argmax_against_a_loop():
    from gtcompile.torch import smooth_l1_soft_argmax

    gt, _, _, mask = _loss_case()
    g, mt = torch.from_numpy(gt), torch.from_numpy(mask)
    rng = np.random.default_rng(7)
    x = torch.tensor(rng.normal(size=(2, 9, 3, 4)) * 3, requires_grad=True)
    for from_logits in (True, False):
        xin = x if from_logits else torch.softmax(x, 1)
        xn = xin.detach().numpy()
        for beta, m in ((1.0, None), (0.3, mask), (4.0, None)):
            valid = _valid_loop(gt, 9, np.ones_like(mask) if m is None else m)
            want = np.zeros((2, 3, 4))
            for bi, y, xx in np.argwhere(valid):
                v = xn[bi, :, y, xx]
                pr = np.exp(v - v.max()) / np.exp(v - v.max()).sum() if from_logits else v
                want[bi, y, xx] = _sl1(sum(d * pr[d] for d in range(9)) - gt[bi, y, xx], beta)
            kw = dict(from_logits=from_logits, mask=None if m is None else mt)
            if beta != 1.0:
                kw["beta"] = beta
            per = smooth_l1_soft_argmax(xin, g, reduction="none", **kw)
            np.testing.assert_allclose(per.detach().numpy(), want, rtol=1e-10, atol=1e-14)
            np.testing.assert_allclose(smooth_l1_soft_argmax(xin, g, reduction="sum", **kw).item(),
                                       want.sum(), rtol=1e-10)
            np.testing.assert_allclose(smooth_l1_soft_argmax(xin, g, **kw).item(),
                                       want.sum() / valid.sum(), rtol=1e-10)
    # invalid pixels (NaN, inf, 0, D) put nothing into the gradient, and no NaN
    x.grad = None
    smooth_l1_soft_argmax(x, g).backward()
    assert torch.isfinite(x.grad).all()
    bad = ~torch.from_numpy(_valid_loop(gt, 9, np.ones_like(mask)))
    assert (x.grad.permute(0, 2, 3, 1)[bad] == 0).all()
    assert smooth_l1_soft_argmax(x, g, mask=torch.zeros_like(mt)).item() == 0.0


def test_multi_head_loss_contract():
    from gtcompile.torch import adl_loss, multi_head_loss, smooth_l1_disparity

    gt, _, mb, mask = _loss_case()
    g, mt = torch.from_numpy(gt), torch.from_numpy(mask)
    rng = np.random.default_rng(8)
    outs = [torch.tensor(rng.normal(size=(2, 9, 3, 4))) for _ in range(3)]
    want = sum(w * adl_loss(o, g, mb, b=1.2, mask=mt).item() for w, o in zip((0.5, 0.7, 1.0), outs))
    np.testing.assert_allclose(multi_head_loss(outs, g, mb, b=1.2, mask=mt).item(), want, rtol=1e-12)
    np.testing.assert_allclose(multi_head_loss(tuple(outs[:1]), g, mb, weights=[2.0]).item(),
                               2.0 * adl_loss(outs[0], g, mb).item(), rtol=1e-12)
    calls = []

    def no_modes(out, gt_, **kw):             # a baseline without a modes parameter
        calls.append(kw)
        return out.sum() * 0 + 1.0

    assert multi_head_loss(outs[:2], g, None, weights=(3.0, 4.0), loss_fn=no_modes, k=1).item() == 7.0
    assert calls == [{"k": 1}, {"k": 1}]
    # one function per head (a list, or an nn.ModuleList of loss modules)
    from gtcompile.torch import ADLLoss
    disp = torch.tensor(rng.uniform(0, 9, (2, 1, 3, 4)))
    mixed = multi_head_loss([outs[0], disp], g, mb, weights=(1.0, 0.5),
                            loss_fn=[adl_loss, smooth_l1_disparity], mask=mt)
    np.testing.assert_allclose(mixed.item(), adl_loss(outs[0], g, mb, mask=mt).item()
                               + 0.5 * smooth_l1_disparity(disp, g, mask=mt).item(), rtol=1e-12)
    ml = torch.nn.ModuleList([ADLLoss(b=2.0), ADLLoss(alpha=0.5)])
    np.testing.assert_allclose(multi_head_loss(outs[:2], g, mb, weights=(1.0, 1.0), loss_fn=ml).item(),
                               adl_loss(outs[0], g, mb, b=2.0).item()
                               + adl_loss(outs[1], g, mb, alpha=0.5).item(), rtol=1e-12)
    cases = [
        (TypeError, dict(outputs=outs[0]), "^outputs must be a sequence of tensors \\(one per head\\), "
                                            "got one tensor; wrap it in a list$"),
        (ValueError, dict(outputs=[], weights=()), "^outputs is empty$"),
        (ValueError, dict(outputs=outs, weights=(1.0,)), "^got 3 outputs but 1 weights$"),
        (TypeError, dict(outputs=outs[:1], weights=(1.0,), loss_fn=3),
         "^loss_fn must be a callable or a sequence of callables \\(one per head\\), got int$"),
        (ValueError, dict(outputs=outs[:2], weights=(1.0, 1.0), loss_fn=[adl_loss]),
         "^got 2 outputs but 1 loss functions; pass one loss function per head, or a single one for all$"),
        (TypeError, dict(outputs=outs[:2], weights=(1.0, 1.0), loss_fn=[adl_loss, "adl"]),
         r"^loss_fn\[1\] must be callable, got str$"),
    ]
    for exc, kw, msg in cases:
        with pytest.raises(exc, match=msg):
            multi_head_loss(kw.pop("outputs"), g, mb, **kw)


def test_smooth_l1_losses_keep_the_prediction_dtype_and_edges():
    from gtcompile.torch import smooth_l1_disparity, smooth_l1_soft_argmax

    gt, _, _, _ = _loss_case()
    g = torch.from_numpy(gt)                           # float64 ground truth
    rng = np.random.default_rng(11)
    x = torch.tensor(rng.normal(size=(2, 9, 3, 4)), dtype=torch.float32)
    pred = torch.tensor(rng.uniform(0, 9, (2, 3, 4)), dtype=torch.float32)
    # a float32 network's loss stays float32 next to a float64 gt (and equals the loss
    # against the gt rounded to float32)
    for fn, inp in ((smooth_l1_soft_argmax, x), (smooth_l1_disparity, pred)):
        per = fn(inp, g, reduction="none")
        assert per.dtype == torch.float32, fn
        torch.testing.assert_close(per, fn(inp, g.float(), reduction="none"), rtol=0, atol=0)
        assert fn(inp, g).dtype == torch.float32
    # max_disp = 1 is a valid bound: only gt in (0, 1) is valid
    gt1 = torch.tensor([[[0.5, 1.0, 3.0]]], dtype=torch.float64)
    p1 = torch.tensor([[[0.25, 1.0, 1.0]]], dtype=torch.float64)
    per = smooth_l1_disparity(p1, gt1, max_disp=1, reduction="none")
    assert per.tolist() == [[[_sl1(0.25 - 0.5, 1.0), 0.0, 0.0]]]
    for bad in (0, 1.0, 2.5, -3):
        with pytest.raises(ValueError, match=rf"^max_disp must be a positive int or None, got {bad!r}$"):
            smooth_l1_disparity(p1, gt1, max_disp=bad)
    with pytest.raises(TypeError, match="^pred must be a torch.Tensor, got list$"):
        smooth_l1_disparity([[0.5]], gt1)


def test_adl_torch_path_edges_of_the_band_and_of_the_input():
    import naive_training as naive
    from gtcompile import ModeTable, TableParams
    from gtcompile.torch import adl_loss, collate_modes

    D, b = 40, 0.3
    gt = np.array([[[5.0, 20.0, np.nan]]])
    g = torch.from_numpy(gt)
    t = ModeTable.from_pixels(np.ones((1, 3), bool), {
        (0, 1): ([20.0, -5000.0, D + 5000.0], [3, 2, 2]),   # centres far outside [0, D-1]
        (0, 2): ([7.0, 30.0], [2, 2])}, TableParams(max_disp=None))   # gt NaN: invalid
    mb = collate_modes([t])
    # the documented "Laplacian of the nearest end" for the far centres
    near = ModeTable.from_pixels(np.ones((1, 3), bool), {
        (0, 1): ([20.0, 0.0, D - 1.0], [3, 2, 2]), (0, 2): ([7.0, 30.0], [2, 2])},
        TableParams(max_disp=None))
    # logits: 0, except -1e4 from 7 candidates right of each centre and -inf at the
    # invalid pixel: the band must reach every weight above exp(-30) of its mode, and
    # an invalid pixel must add nothing whatever x holds there
    x = np.zeros((1, D, 1, 3))
    x[0, 12:, 0, 0] = -1e4
    x[0, 27:, 0, 1] = -1e4
    x[0, :3, 0, 1] = -1e4
    x[0, 5:9, 0, 2] = -np.inf
    logp = np.zeros_like(x)
    for i in range(3):
        col = x[0, :, 0, i]
        logp[0, :, 0, i] = naive.log_softmax(list(np.where(np.isinf(col), -1e300, col)))
    want = naive.cross_entropy(naive.target(gt, [near], D, 0.8, b), logp)
    for dtype in (torch.float64, torch.float32):
        xt = torch.tensor(x, dtype=dtype)
        per = adl_loss(xt, g, mb, b=b, implementation="torch", reduction="none")
        assert torch.isfinite(per).all(), per
        assert per[0, 0, 2] == 0
        if dtype == torch.float64:
            np.testing.assert_allclose(per.numpy(), want, rtol=1e-10)
    # probabilities with exact zeros: log(p + 1e-30), as in the authors' code
    p = np.full((1, D, 1, 3), 1.0 / (D - 4))
    p[0, 18:22, 0, 1] = 0.0
    p[0, 3:7, 0, 0] = 0.0
    want = naive.cross_entropy(naive.target(gt, [near], D, 0.8, b), np.log(p + 1e-30))
    for dtype in (torch.float64, torch.float32):
        per = adl_loss(torch.tensor(p, dtype=dtype), g, mb, b=b, from_logits=False,
                       implementation="torch", reduction="none")
        np.testing.assert_allclose(per.double().numpy(), want, rtol=1e-10 if dtype == torch.float64 else 2e-5)


def test_loss_masks_reductions_and_dispatch_contract():
    from gtcompile.torch import (adl_loss, smooth_l1_disparity, smooth_l1_soft_argmax,
                                 target_distribution)

    gt, _, mb, mask = _loss_case()
    g = torch.from_numpy(gt)
    rng = np.random.default_rng(12)
    x = torch.tensor(rng.normal(size=(2, 9, 3, 4)))
    pred = torch.tensor(rng.uniform(0, 9, (2, 1, 3, 4)))
    volume = dict(adl=lambda **kw: adl_loss(x, g, mb, implementation="torch", **kw),
                  sl1=lambda **kw: smooth_l1_soft_argmax(x, g, **kw),
                  disp=lambda **kw: smooth_l1_disparity(pred, g, **kw))
    one = torch.zeros(2, 3, 4, dtype=torch.bool)
    one[1, 1, 2] = True                               # a single valid pixel
    for name, fn in volume.items():
        # "mean" over one valid pixel is that pixel's loss
        per = fn(mask=one, reduction="none")
        assert fn(mask=one).item() == per.sum().item() == per[1, 1, 2].item() != 0, name
        # an integer mask means mask != 0 (torch's bool conversion)
        m = torch.from_numpy(mask)
        torch.testing.assert_close(fn(mask=m.to(torch.uint8) * 2), fn(mask=m), rtol=0, atol=0)
        # every loss checks its mask, whichever path it takes
        with pytest.raises(ValueError, match=r"^expected mask of shape \(B, H, W\) = \(2, 3, 4\), got \(1, 3, 4\)$"):
            fn(mask=m[:1])
        with pytest.raises(TypeError, match="^mask must be a bool torch.Tensor or None, got ndarray$"):
            fn(mask=mask)
    with pytest.raises(ValueError, match=r"^expected mask of shape \(B, H, W\) = \(2, 3, 4\), got \(1, 3, 4\)$"):
        target_distribution(g, mb, max_disp=9, mask=torch.from_numpy(mask[:1]))
    # implementation="auto" on CPU is the numba kernel (docstring), to the bit
    for dtype in (torch.float32, torch.float64):
        xd = x.to(dtype)
        for kw in ({}, dict(reduction="none"), dict(from_logits=False)):
            xin = torch.softmax(xd, 1) if kw.get("from_logits") is False else xd
            assert torch.equal(adl_loss(xin, g, mb, **kw), adl_loss(xin, g, mb, implementation="numba", **kw))


def test_adl_torch_path_under_torch_compile():
    # while compiling, the torch path gives every pixel an entry (no nonzero); the same
    # numbers as the loop oracle. backend="eager": dynamo traces, nothing is code-generated
    from gtcompile.torch import adl_loss

    gt, tables, mb, mask = _loss_case()
    g, mt = torch.from_numpy(gt), torch.from_numpy(mask)
    x = torch.tensor(np.random.default_rng(13).normal(size=(2, 9, 3, 4)))
    torch._dynamo.reset()
    step = torch.compile(lambda x, g, m, mask: adl_loss(x, g, m, mask=mask, b=1.1, implementation="torch",
                                                        reduction="none"),
                         backend="eager", fullgraph=True)
    _, want = _oracle_per_pixel(x, gt, tables, 9, 0.8, 1.1, mask, True)
    np.testing.assert_allclose(step(x, g, mb, mt).numpy(), want, rtol=1e-10, atol=1e-12)
    # a float32 volume with a float64 gt: computed, and returned, in float32
    per = step(x.float(), g, mb, mt)
    assert per.dtype == torch.float32
    np.testing.assert_allclose(per.numpy(), want, rtol=2e-5, atol=1e-6)
