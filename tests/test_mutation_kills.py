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
