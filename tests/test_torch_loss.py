"""ModeBatch / collate_modes, the dense target and the ADL loss against loop oracles."""
from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import naive_training as naive  # noqa: E402
from gtcompile import ModeTable, TableParams, window_modes  # noqa: E402
from gtcompile.table import mode_weights  # noqa: E402
from gtcompile.torch import (  # noqa: E402
    ADLLoss,
    ModeBatch,
    adl_loss,
    band_radius,
    collate_modes,
    multi_head_loss,
    smooth_l1_disparity,
    smooth_l1_soft_argmax,
    target_distribution,
    unimodal_laplacian_ce,
)
from gtcompile.torch.batch import mode_weights_torch  # noqa: E402
from gtcompile.torch.targets import valid_mask_torch  # noqa: E402

pytestmark = pytest.mark.torch
IMPLS = ("numba", "torch")


# ------------------------------------------------------------------ helpers
def random_tables(rng, gt, semantics, *, per_map=10, kmax=4, spill=3.0):
    """Hand-made tables: random kept pixels with 1..kmax modes, mode 1 at the pixel's
    gt, the others anywhere in [-spill, D + spill] (beyond the candidate range too)."""
    B, H, W = gt.shape
    D = int(np.nanmax(np.where(np.isfinite(gt), gt, 0))) + 2
    tables = []
    for bi in range(B):
        valid = np.isfinite(gt[bi]) & (gt[bi] > 0)
        pm = {}
        for _ in range(per_map):
            y, x = int(rng.integers(H)), int(rng.integers(W))
            if not valid[y, x]:
                continue
            k = int(rng.integers(1, kmax + 1))
            mus = [float(gt[bi, y, x])] + list(rng.uniform(-spill, D + spill, k - 1))
            pm[(y, x)] = (mus, list(rng.integers(1, 7, k)))
        tables.append(ModeTable.from_pixels(valid, pm, TableParams(semantics=semantics,
                                                                   max_disp=None)))
    return tables


def random_gt(rng, B, H, W, D, *, holes=True):
    gt = rng.uniform(0.2, D - 0.2, (B, H, W))
    if holes:
        gt[0, 0, 0] = 0.0          # invalid: not > 0
        gt[-1, -1, -1] = D + 0.5   # invalid: not < D
        gt[0, H // 2, W // 2] = np.nan
        gt[-1, 0, W - 1] = D - 0.1  # valid, in (D-1, D): mode beyond the last candidate
    return gt


def dense_ce(x, gt, modes, *, D, alpha, b, from_logits=True, mask=None):
    """Mean CE of the untruncated dense target (float64), the reference of the loss."""
    t = target_distribution(gt, modes, max_disp=D, alpha=alpha, b=b, mask=mask,
                            dtype=torch.float64)
    logp = torch.log_softmax(x, 1) if from_logits else torch.log(x + 1e-30)
    per = -(t * logp).sum(1)
    valid = torch.isfinite(gt) & (gt > 0) & (gt < D)
    if mask is not None:
        valid &= mask
    return per, per.sum() / valid.sum()


# ------------------------------------------------------------------ batching
def test_collate_layout_matches_tables():
    rng = np.random.default_rng(0)
    gt = random_gt(rng, 3, 5, 7, 20)
    tables = random_tables(rng, gt, "dbscan")
    mb = collate_modes(tables)
    assert mb.shape == (3, 5, 7) and len(mb) == 3 and mb.semantics == "dbscan"
    mb.check()
    assert mb.index.dtype == torch.int64 and mb.mu.dtype == torch.float32
    expect_index = np.concatenate([t.index + i * 35 for i, t in enumerate(tables)])
    assert mb.index.tolist() == expect_index.tolist()
    assert mb.mu.numpy().tolist() == np.concatenate([t.mu for t in tables]).tolist()
    assert mb.count.tolist() == np.concatenate([t.count for t in tables]).tolist()
    for i, t in enumerate(tables):
        assert np.array_equal(mb.num_modes()[i].numpy(), t.num_modes())
        assert np.array_equal(mb.valid[i].numpy(), t.valid)
    # every mode entry's pixel, via mode_pixel, is its table's pixel
    pix = mb.index[mb.mode_pixel].numpy()
    expect_pix = np.concatenate([t.index[t.mode_pixel()] + i * 35 for i, t in enumerate(tables)])
    assert pix.tolist() == expect_pix.tolist()


def test_collate_errors():
    v = np.ones((4, 6), bool)
    a = ModeTable.empty(v, TableParams())
    with pytest.raises(ValueError, match=r"tables\[1\] has shape \(4, 5\), expected \(4, 6\)"):
        collate_modes([a, ModeTable.empty(np.ones((4, 5), bool), TableParams())])
    with pytest.raises(ValueError, match="semantics 'reference'.*'dbscan'"):
        collate_modes([a, ModeTable.empty(v, TableParams(semantics="reference"))])
    with pytest.raises(ValueError, match="at least one table"):
        collate_modes([])
    with pytest.raises(TypeError, match=r"tables\[0\] must be a ModeTable"):
        collate_modes([np.zeros((4, 6))])
    # a store read without its ground truth has NaN mode-1 means: refused, not NaN loss
    t = ModeTable.from_pixels(v, {(1, 2): ([np.nan, 7.0], [3, 2])}, TableParams())
    with pytest.raises(ValueError, match=r"tables\[1\] has no mode-1 means.*disparity=gt"):
        collate_modes([a, t])
    gt = np.full((4, 6), 2.5, np.float32)
    mb = collate_modes([a, t.with_disparity(gt)])
    assert mb.mu.tolist() == [2.5, 7.0]


def test_batch_invariants_checked():
    mb = collate_modes([ModeTable.from_pixels(np.ones((2, 3), bool), {(0, 1): ([2.0, 7.0], [3, 2])},
                                              TableParams())])
    with pytest.raises(ValueError, match="mode_pixel does not match offsets"):
        ModeBatch(mb.index, mb.offsets, torch.zeros_like(mb.mode_pixel) + 5, mb.mu, mb.count,
                  mb.valid, semantics="dbscan")
    with pytest.raises(ValueError, match="semantics must be one of"):
        ModeBatch(mb.index, mb.offsets, mb.mode_pixel, mb.mu, mb.count, mb.valid,
                  semantics="mystery")


@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
def test_weights_match_numpy_rule(semantics):
    rng = np.random.default_rng(1)
    gt = random_gt(rng, 2, 6, 8, 30)
    mb = collate_modes(random_tables(rng, gt, semantics, per_map=30, kmax=5))
    for alpha in (0.0, 0.5, 0.8, 1.0):
        ref = mode_weights(mb.count.numpy(), mb.offsets.numpy(), semantics, alpha)
        np.testing.assert_allclose(mb.weights(alpha).numpy(), ref, rtol=1e-7, atol=0)
    with pytest.raises(ValueError, match="alpha must lie in"):
        mode_weights_torch(mb.count, mb.offsets, mb.mode_pixel, semantics, alpha=1.5)


def test_to_pin_memory_and_pickle(monkeypatch):
    rng = np.random.default_rng(2)
    mb = collate_modes(random_tables(rng, random_gt(rng, 2, 4, 5, 10), "dbscan"))
    same = mb.to("cpu", non_blocking=True)
    assert isinstance(same, ModeBatch) and torch.equal(same.mu, mb.mu)
    meta = mb.to("meta")
    assert meta.device.type == "meta" and meta.shape == mb.shape
    back = pickle.loads(pickle.dumps(mb))
    assert torch.equal(back.index, mb.index) and back.semantics == mb.semantics
    # the DataLoader's pinning thread recurses into dicts and calls .pin_memory()
    from torch.utils.data._utils.pin_memory import pin_memory as loader_pin

    calls = []

    def fake_pin(self, *a, **k):  # a CPU-only build cannot pin; record the call
        calls.append(tuple(self.shape))
        return self.clone()

    if not torch.cuda.is_available():
        monkeypatch.setattr(torch.Tensor, "pin_memory", fake_pin)
    out = loader_pin({"gt": torch.zeros(2, 4, 5), "modes": mb})
    assert isinstance(out["modes"], ModeBatch)
    assert torch.equal(out["modes"].offsets, mb.offsets)
    if not torch.cuda.is_available():
        assert len(calls) == 1 + 6  # gt + the six tensors of the batch
    else:
        assert out["modes"].is_pinned()


# ------------------------------------------------------------------ targets
@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
@pytest.mark.parametrize("b", [0.5, 2.0])
def test_target_matches_loop_oracle(semantics, b):
    rng = np.random.default_rng(3)
    D = 14
    gt = random_gt(rng, 2, 3, 5, D)
    tables = random_tables(rng, gt, semantics, per_map=8)
    mask = rng.random(gt.shape) > 0.2
    got = target_distribution(torch.from_numpy(gt), collate_modes(tables), max_disp=D,
                              alpha=0.7, b=b, mask=torch.from_numpy(mask))
    ref = naive.target(gt, tables, D, 0.7, b, mask=mask)
    assert got.dtype == torch.float64 and got.shape == (2, D, 3, 5)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-15)
    sums = got.sum(1).numpy()
    valid = np.isfinite(gt) & (gt > 0) & (gt < D) & mask
    assert np.all(sums[~valid] == 0)
    if semantics == "dbscan":
        np.testing.assert_allclose(sums[valid], 1.0, rtol=1e-6)  # float32 weights
    else:
        assert np.all(sums[valid] <= 1 + 1e-6)


@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
def test_torch_and_numpy_definitions_of_the_target_agree(semantics):
    # the target has one torch definition (target_distribution, the kernels' reference)
    # and one numpy definition (gtcompile.targets); they must give the same mixture
    from gtcompile.targets import target_distribution_np

    rng = np.random.default_rng(11)
    D = 12
    gt = random_gt(rng, 2, 4, 6, D)
    tables = random_tables(rng, gt, semantics, per_map=10)
    mask = rng.random(gt.shape) > 0.25
    got = target_distribution(torch.from_numpy(gt), collate_modes(tables), max_disp=D,
                              alpha=0.6, b=0.9, mask=torch.from_numpy(mask))
    ref = target_distribution_np(gt, tables, max_disp=D, alpha=0.6, b=0.9, mask=mask,
                                 dtype=np.float64)
    assert got.shape == ref.shape == (2, D, 4, 6)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-12, atol=1e-15)


def test_reference_target_can_sum_below_one():
    # reference rule, a lone count (1,): D = max(1 - 1, 1) = 1, w1 = 0.2 * 1 / 1 = 0.2,
    # then w1 += 0.8 - 0.2 / 1 -> 0.8, divided by max(0.8, 1) = 1: the target sums to 0.8
    t = ModeTable.from_pixels(np.ones((1, 2), bool), {(0, 0): ([3.0], [1])},
                              TableParams(semantics="reference"))
    gt = torch.tensor([[[3.0, 5.0]]])
    p = target_distribution(gt, collate_modes([t]), max_disp=10)
    assert p[0, :, 0, 0].sum().item() == pytest.approx(0.8, rel=1e-6)
    assert p[0, :, 0, 1].sum().item() == pytest.approx(1.0, rel=1e-6)


def test_torch_and_numpy_definitions_of_the_valid_mask_agree():
    # one torch definition (valid_mask_torch: every loss implementation takes its valid
    # pixels from it) and one numpy definition (cluster.valid_mask); both against the
    # rule written out per value: finite and 0 < gt < D, ANDed with the mask
    from gtcompile.cluster import valid_mask
    from gtcompile.torch.targets import valid_mask_torch

    D = 16
    edges = [np.nan, np.inf, -np.inf, -1.0, -0.0, 0.0, 1e-30, 0.5, 1.0, D - 1.0,
             np.nextafter(D, 0), float(D), np.nextafter(D, 2 * D), D + 0.5, 1e30]
    rng = np.random.default_rng(12)
    values = np.array(edges + list(rng.uniform(-2, D + 2, 49)))
    for dtype in (np.float32, np.float64):
        gt = values.astype(dtype).reshape(2, 4, 8)
        mask = rng.random(gt.shape) > 0.3
        for max_disp in (D, None):
            rule = np.array([bool(math.isfinite(v) and v > 0 and (max_disp is None or v < max_disp))
                             for v in gt.reshape(-1).tolist()]).reshape(gt.shape)
            np.testing.assert_array_equal(valid_mask(gt, max_disp), rule)
            got = valid_mask_torch(torch.from_numpy(gt), max_disp, None)
            assert got.dtype == torch.bool
            np.testing.assert_array_equal(got.numpy(), rule)
            np.testing.assert_array_equal(
                valid_mask_torch(torch.from_numpy(gt), max_disp, torch.from_numpy(mask)).numpy(),
                rule & mask)


def _op_per_pixel(x, gt, mb, *, b, mask, from_logits):
    """The custom op gtcompile::adl_band_ce called directly (eager), its registered
    backward reached through autograd."""
    from gtcompile.torch import _ops

    out = _ops.adl_band_ce(x, gt, mask, mb.index, mb.offsets, mb.mu, mb.count, mb.semantics,
                           0.8, b, band_radius(b), from_logits, from_logits)
    return out[0]


@pytest.mark.parametrize("from_logits", [True, False])
@pytest.mark.parametrize("impl", ["numba", "torch", "custom_op"])
def test_every_implementation_against_the_target_definition(impl, from_logits):
    # the numba forward and backward, the torch band path and the custom op, each
    # against the cross-entropy of target_distribution (the torch definition of the
    # mixture, its weights and its valid mask): per-pixel values, zeros exactly at the
    # invalid pixels, gradients; for numba also the second backward (retain_graph)
    from gtcompile.torch.loss import BAND_NATS
    from gtcompile.torch.targets import valid_mask_torch

    rng = np.random.default_rng(13)
    D, b = 40, 0.7
    gt = torch.from_numpy(random_gt(rng, 2, 5, 35, D))   # W = 35: two blocks per row
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan", per_map=30))
    mask = torch.from_numpy(rng.random((2, 5, 35)) > 0.15)
    x = 2 * torch.randn(2, D, 5, 35, dtype=torch.float64)
    if not from_logits:
        x = torch.softmax(x, 1)
    x.requires_grad_()
    ref_per, _ = dense_ce(x, gt, mb, D=D, alpha=0.8, b=b, from_logits=from_logits, mask=mask)
    (g_ref,) = torch.autograd.grad(ref_per.sum(), x)
    if impl == "custom_op":
        per = _op_per_pixel(x, gt, mb, b=b, mask=mask, from_logits=from_logits)
    else:
        per = adl_loss(x, gt, mb, b=b, mask=mask, from_logits=from_logits,
                       implementation=impl, reduction="none")
    valid = valid_mask_torch(gt, D, mask)
    assert torch.all(per[~valid] == 0) and torch.all(per[valid] > 0)
    torch.testing.assert_close(per, ref_per, rtol=1e-6, atol=1e-12)

    def assert_gradient_close(g):
        if from_logits:   # mass * softmax - q: the truncated target (< e^-30) is absolute
            torch.testing.assert_close(g, g_ref, rtol=1e-6, atol=1e-12)
        else:             # -q / p: the band leaves out q(d) < e^-30, divided by p(d)
            bound = 1e-6 * g_ref.abs() + 2 * math.exp(-BAND_NATS) / x.detach()
            assert torch.all((g - g_ref).abs() <= bound)

    (g,) = torch.autograd.grad(per.sum(), x, retain_graph=True)
    assert_gradient_close(g)
    if impl == "numba":   # the second backward runs the backward kernel on logits too
        (g2,) = torch.autograd.grad(per.sum(), x)
        assert_gradient_close(g2)


# ------------------------------------------------------------------ the loss
@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
@pytest.mark.parametrize("b", [0.5, 0.8, 2.0])
def test_loss_equals_dense_cross_entropy_random_tables(semantics, b):
    rng = np.random.default_rng(4)
    D = 160 if b == 2.0 else 64        # radius 60 < D: the band really truncates
    assert 2 * band_radius(b) + 2 < D   # the band (2R + 2 candidates) really truncates
    gt = torch.from_numpy(random_gt(rng, 2, 6, 37, D))   # W = 37 > one 32-pixel block
    tables = random_tables(rng, gt.numpy(), semantics, per_map=40)
    mb = collate_modes(tables)
    x = (3 * torch.randn(2, D, 6, 37, dtype=torch.float64)).requires_grad_()
    mask = torch.from_numpy(rng.random((2, 6, 37)) > 0.1)
    ref_per, ref = dense_ce(x, gt, mb, D=D, alpha=0.8, b=b, mask=mask)
    (g_ref,) = torch.autograd.grad(ref, x)
    for impl in IMPLS:
        loss = adl_loss(x, gt, mb, b=b, mask=mask, implementation=impl)
        assert abs(loss.item() - ref.item()) <= 1e-6 * abs(ref.item()), impl
        (g,) = torch.autograd.grad(loss, x)
        torch.testing.assert_close(g, g_ref, rtol=1e-6, atol=1e-12)
        per = adl_loss(x, gt, mb, b=b, mask=mask, implementation=impl, reduction="none")
        torch.testing.assert_close(per, ref_per, rtol=1e-6, atol=1e-12)


@pytest.mark.parametrize("semantics", ["dbscan", "reference"])
def test_loss_on_motorcycle_tables(motorcycle, semantics):
    crop = motorcycle[300:364, 420:548]
    tables = [window_modes(crop, window=(1, 9), eps=3.0, max_disp=None, semantics=semantics),
              window_modes(motorcycle[100:164, 200:328], window=(1, 9), eps=3.0,
                           max_disp=None, semantics=semantics)]
    assert sum(t.num_kept for t in tables) > 50 and max(t.kmax for t in tables) >= 2
    gt_np = np.stack([crop, motorcycle[100:164, 200:328]]).astype(np.float64)
    D = int(np.nanmax(np.where(np.isfinite(gt_np), gt_np, 0))) + 8   # D > every gt
    gt = torch.from_numpy(gt_np)
    mb = collate_modes(tables)
    torch.manual_seed(0)
    x = torch.randn(2, D, 64, 128, dtype=torch.float64, requires_grad=True)
    for b in (0.5, 0.8, 2.0):
        _, ref = dense_ce(x, gt, mb, D=D, alpha=0.8, b=b)
        for impl in IMPLS:
            loss = adl_loss(x, gt, mb, b=b, implementation=impl)
            assert abs(loss.item() - ref.item()) <= 1e-6 * ref.item(), (b, impl)
    # the multi-modal target really differs from the uni-modal one here
    assert abs(adl_loss(x, gt, mb).item() - adl_loss(x, gt, None).item()) > 1e-4


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("from_logits", [True, False])
def test_gradcheck(impl, from_logits):
    rng = np.random.default_rng(5)
    D = 9
    gt = torch.from_numpy(random_gt(rng, 2, 2, 3, D))
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan", per_map=6))
    x = torch.randn(2, D, 2, 3, dtype=torch.float64)
    if not from_logits:
        x = torch.softmax(x, 1) + 0.05
    x.requires_grad_()
    torch.autograd.gradcheck(
        lambda t: adl_loss(t, gt, mb, b=0.7, from_logits=from_logits, implementation=impl,
                           reduction="none"), (x,))


def test_function_equals_module_and_repeated_backward():
    rng = np.random.default_rng(6)
    gt = torch.from_numpy(random_gt(rng, 2, 4, 6, 24)).float()
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan"))
    x = torch.randn(2, 24, 4, 6, requires_grad=True)
    crit = ADLLoss(alpha=0.7, b=1.1, reduction="sum")
    assert "alpha=0.7" in repr(crit)
    a, m = adl_loss(x, gt, mb, alpha=0.7, b=1.1, reduction="sum"), crit(x, gt, mb)
    assert torch.equal(a, m)
    with torch.no_grad():   # no gradient wanted: the forward skips folding it
        assert torch.equal(crit(x, gt, mb), a.detach())
    (g1,) = torch.autograd.grad(a, x, retain_graph=True)
    (g2,) = torch.autograd.grad(a, x)      # the second backward rebuilds its buffer
    torch.testing.assert_close(g1, g2, rtol=1e-5, atol=1e-7)
    (g_ref,) = torch.autograd.grad(adl_loss(x, gt, mb, alpha=0.7, b=1.1, reduction="sum",
                                            implementation="torch"), x)
    torch.testing.assert_close(g1, g_ref, rtol=1e-5, atol=1e-7)


def test_single_mode_and_hand_computed_two_modes():
    D, b = 12, 0.8
    x = torch.randn(1, D, 1, 1, dtype=torch.float64).repeat(1, 1, 1, 3)  # same logits
    gt = torch.tensor([[[4.25, 4.25, 6.0]]], dtype=torch.float64)  # exact in float32
    # pixel 1: one stored mode (count 5 -> weight 1); pixel 2: counts (6, 3) -> N = 9
    t = ModeTable.from_pixels(np.ones((1, 3), bool),
                              {(0, 1): ([4.25], [5]), (0, 2): ([6.0, 1.5], [6, 3])},
                              TableParams())
    per = adl_loss(x, gt, collate_modes([t]), b=b, reduction="none")[0, 0]
    logp = [naive.log_softmax(x[0, :, 0, i].tolist()) for i in range(3)]

    def ce(mu, lp):
        return -sum(q * v for q, v in zip(naive.laplacian(mu, D, b), lp))

    assert per[0].item() == pytest.approx(ce(4.25, logp[0]), rel=1e-6)
    assert per[1].item() == pytest.approx(per[0].item(), rel=1e-12)
    w1, w2 = 0.8 + 5 * 0.2 / 8, 3 * 0.2 / 8     # the paper's rule, N = |O1| + |O2| = 9
    assert per[2].item() == pytest.approx(w1 * ce(6.0, logp[2]) + w2 * ce(1.5, logp[2]),
                                          rel=1e-6)
    # uni-modal: ADL without modes is the uni-modal Laplacian CE
    assert unimodal_laplacian_ce(x, gt, b=b).item() == pytest.approx(
        adl_loss(x, gt, None, b=b).item(), rel=0, abs=0)


@pytest.mark.parametrize("impl", IMPLS)
def test_logits_and_probabilities_agree(impl):
    rng = np.random.default_rng(7)
    gt = torch.from_numpy(random_gt(rng, 2, 3, 40, 48))
    mb = collate_modes(random_tables(rng, gt.numpy(), "reference", per_map=20))
    x = torch.randn(2, 48, 3, 40, dtype=torch.float64, requires_grad=True)
    a = adl_loss(x, gt, mb, implementation=impl)
    p = adl_loss(torch.softmax(x, 1), gt, mb, from_logits=False, implementation=impl)
    assert a.item() == pytest.approx(p.item(), rel=1e-9)
    ga, = torch.autograd.grad(a, x)
    gp, = torch.autograd.grad(p, x)
    torch.testing.assert_close(ga, gp, rtol=1e-7, atol=1e-12)
    _, ref = dense_ce(torch.softmax(x, 1), gt, mb, D=48, alpha=0.8, b=0.8, from_logits=False)
    assert p.item() == pytest.approx(ref.item(), rel=1e-6)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16, torch.float32])
@pytest.mark.parametrize("impl", IMPLS)
def test_low_precision_smoke(dtype, impl):
    rng = np.random.default_rng(8)
    gt = torch.from_numpy(random_gt(rng, 2, 4, 6, 32)).float()
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan"))
    x64 = torch.randn(2, 32, 4, 6, dtype=torch.float64)
    x = x64.to(dtype).requires_grad_()
    loss = adl_loss(x, gt, mb, implementation=impl)
    loss.backward()
    assert torch.isfinite(loss) and x.grad.dtype == dtype
    ref = adl_loss(x.detach().double(), gt.double(), mb)
    assert loss.item() == pytest.approx(ref.item(), rel=1e-5)


@pytest.mark.parametrize("dtype, Ds", [(torch.bfloat16, (257, 259, 300, 515)),
                                        (torch.float16, (2049, 2053, 4097))])
def test_low_precision_gt_is_valid_as_float64_says(dtype, Ds):
    """A bfloat16/float16 ground truth is valid where its exact value lies in (0, D):
    D is not rounded to gt's dtype (a bfloat16 256 is below D = 257), and every path
    (the numba kernels see float64, the torch path gt's own dtype) agrees."""
    for D in Ds:
        # every value of the dtype near D (and 0, a negative, inf, NaN)
        near = torch.arange(D - 12, D + 12, dtype=torch.float64).to(dtype).unique()
        extra = torch.tensor([0.0, -1.0, math.inf, math.nan, 1.0], dtype=dtype)
        g = torch.cat([near, extra])
        g64 = g.double().numpy()
        with np.errstate(invalid="ignore"):
            want = np.isfinite(g64) & (g64 > 0) & (g64 < D)  # the definition, exactly
        assert want.any() and not want.all()
        got = valid_mask_torch(g, D, None).numpy()
        assert np.array_equal(got, want), (D, g64[got != want])
        gt = g.reshape(1, 1, -1)
        x = torch.randn(1, D, 1, g.shape[0], dtype=torch.float64)
        per = {impl: adl_loss(x, gt, None, implementation=impl, reduction="none")
               for impl in IMPLS}
        ref = adl_loss(x, gt.double(), None, implementation="torch", reduction="none")
        for impl, v in per.items():
            assert np.array_equal(v.numpy().reshape(-1) > 0, want), impl
            torch.testing.assert_close(v, ref, rtol=1e-9, atol=0, msg=impl)


def test_reductions_and_mask():
    rng = np.random.default_rng(9)
    gt = torch.from_numpy(random_gt(rng, 2, 5, 6, 20))
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan"))
    x = torch.randn(2, 20, 5, 6, dtype=torch.float64)
    mask = torch.from_numpy(rng.random((2, 5, 6)) > 0.3)
    per = adl_loss(x, gt, mb, mask=mask, reduction="none")
    valid = torch.isfinite(gt) & (gt > 0) & (gt < 20) & mask
    assert per.shape == (2, 5, 6)
    assert torch.all(per[~valid] == 0) and torch.all(per[valid] > 0)
    assert adl_loss(x, gt, mb, mask=mask, reduction="sum").item() == pytest.approx(
        per.sum().item(), rel=1e-12)
    assert adl_loss(x, gt, mb, mask=mask).item() == pytest.approx(
        per.sum().item() / valid.sum().item(), rel=1e-12)
    nothing = adl_loss(x, gt, mb, mask=torch.zeros_like(mask))
    assert nothing.item() == 0.0
    # non-contiguous x
    xt = torch.randn(2, 6, 20, 5, dtype=torch.float64).permute(0, 2, 3, 1)
    assert adl_loss(xt, gt, mb).item() == pytest.approx(
        adl_loss(xt.contiguous(), gt, mb).item(), rel=1e-12)


def test_shape_and_argument_errors():
    x = torch.randn(2, 192, 64)
    gt = torch.ones(2, 4, 5)
    with pytest.raises(ValueError, match=r"expected x of shape \(B, D, H, W\), got \(2, 192, 64\)"):
        adl_loss(x, gt)
    x = torch.randn(2, 16, 4, 5)
    with pytest.raises(ValueError, match=r"expected gt of shape \(B, H, W\) = \(2, 4, 5\), "
                                         r"got \(2, 4, 6\)"):
        adl_loss(x, torch.ones(2, 4, 6))
    mb = collate_modes([ModeTable.empty(np.ones((4, 6), bool), TableParams())] * 2)
    with pytest.raises(ValueError, match=r"modes has shape \(2, 4, 6\), but x and gt have "
                                         r"\(B, H, W\) = \(2, 4, 5\)"):
        adl_loss(x, gt, mb)
    good = collate_modes([ModeTable.empty(np.ones((4, 5), bool), TableParams())] * 2)
    with pytest.raises(ValueError, match="modes is on meta but x is on cpu"):
        adl_loss(x, gt, good.to("meta"))
    with pytest.raises(TypeError, match="modes must be a ModeBatch"):
        adl_loss(x, gt, [ModeTable.empty(np.ones((4, 5), bool), TableParams())])
    with pytest.raises(ValueError, match="reduction must be one of"):
        adl_loss(x, gt, reduction="avg")
    with pytest.raises(ValueError, match="b must be a finite number > 0, got 0.0"):
        adl_loss(x, gt, b=0)
    with pytest.raises(ValueError, match="alpha must lie in"):
        adl_loss(x, gt, alpha=-0.1)
    with pytest.raises(ValueError, match=r"expected mask of shape \(B, H, W\)"):
        adl_loss(x, gt, mask=torch.ones(2, 4, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="floating-point"):
        adl_loss(x.long(), gt)
    with pytest.raises(ValueError, match="max_disp must be the number of disparity"):
        target_distribution(gt, max_disp=None)


# ------------------------------------------------------------------ heads, baselines
def test_multi_head_loss():
    rng = np.random.default_rng(10)
    gt = torch.from_numpy(random_gt(rng, 2, 3, 4, 16)).float()
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan"))
    outs = [torch.randn(2, 16, 3, 4) for _ in range(3)]
    total = multi_head_loss(outs, gt, mb, b=1.0)
    expect = sum(w * adl_loss(o, gt, mb, b=1.0) for w, o in zip((0.5, 0.7, 1.0), outs))
    assert total.item() == pytest.approx(expect.item(), rel=1e-6)
    sl1 = multi_head_loss(outs[:2], gt, None, weights=(1.0, 2.0), loss_fn=smooth_l1_soft_argmax)
    assert sl1.item() == pytest.approx(smooth_l1_soft_argmax(outs[0], gt).item()
                                       + 2 * smooth_l1_soft_argmax(outs[1], gt).item(), rel=1e-6)
    with pytest.raises(ValueError, match="got 2 outputs but 3 weights"):
        multi_head_loss(outs[:2], gt, mb)
    with pytest.raises(TypeError, match="sequence of tensors"):
        multi_head_loss(outs[0], gt, mb)


def test_smooth_l1_soft_argmax_by_hand():
    x = torch.log(torch.tensor([0.1, 0.2, 0.7, 1e-9, 1e-9], dtype=torch.float64)).view(1, 5, 1, 1)
    x = x.repeat(1, 1, 1, 3)
    gt = torch.tensor([[[1.0, 3.0, 0.0]]], dtype=torch.float64)   # last pixel invalid
    p = torch.softmax(x[0, :, 0, 0], 0)
    pred = float((p * torch.arange(5.0, dtype=torch.float64)).sum())
    e1, e2 = abs(pred - 1.0), abs(pred - 3.0)
    sl1 = [0.5 * e ** 2 if e < 1 else e - 0.5 for e in (e1, e2)]
    per = smooth_l1_soft_argmax(x, gt, reduction="none")
    assert per[0, 0].tolist() == pytest.approx(sl1 + [0.0], rel=1e-12)
    assert smooth_l1_soft_argmax(x, gt).item() == pytest.approx(sum(sl1) / 2, rel=1e-12)
    probs = smooth_l1_soft_argmax(torch.softmax(x, 1), gt, from_logits=False)
    assert probs.item() == pytest.approx(sum(sl1) / 2, rel=1e-12)
    assert math.isfinite(smooth_l1_soft_argmax(x.float(), gt.float()).item())


# ------------------------------------------- disparity heads (issues #10.10, #14)
def _volume_losses():
    return [("adl_loss", lambda x, gt, **kw: adl_loss(x, gt, **kw)),
            ("adl_loss", lambda x, gt, **kw: ADLLoss()(x, gt)),
            ("adl_loss", lambda x, gt, **kw: unimodal_laplacian_ce(x, gt)),
            ("smooth_l1_soft_argmax", lambda x, gt, **kw: smooth_l1_soft_argmax(x, gt))]


@pytest.mark.parametrize("impl", IMPLS)
def test_volume_losses_refuse_a_disparity_head(impl):
    """A (B, 1, H, W) regression output used to give ADL = 0.0 (every gt fails gt < 1)."""
    x = torch.randn(2, 1, 4, 5, requires_grad=True)
    gt = torch.full((2, 4, 5), 3.0)
    rng = np.random.default_rng(3)
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan"))
    for name, fn in _volume_losses():
        with pytest.raises(ValueError) as err:
            fn(x, gt, implementation=impl)
        msg = str(err.value)
        assert "(2, 1, 4, 5)" in msg and name in msg
        assert "cost volume" in msg and "D candidates" in msg
        assert "multi_head_loss" in msg and "smooth_l1_disparity" in msg
    with pytest.raises(ValueError, match=r"\(2, 1, 4, 5\).*cost volume"):
        adl_loss(x, gt, mb, implementation=impl)
    # a (B, H, W) map given to a volume loss says where to go too
    with pytest.raises(ValueError, match=r"got \(2, 4, 5\) \(a \(B, H, W\) disparity map"):
        adl_loss(x[:, 0], gt, implementation=impl)
    # D = 2 is a (tiny) volume: still accepted
    assert torch.isfinite(adl_loss(torch.randn(2, 2, 4, 5), torch.full((2, 4, 5), 1.5),
                                   implementation=impl))


def _smooth_l1_loop(pred, gt, beta, max_disp=None, mask=None):
    """Oracle: smooth L1 pixel by pixel in Python floats, mean over valid pixels."""
    tot, n = 0.0, 0
    P, G = pred.reshape(gt.shape).tolist(), gt.tolist()
    M = None if mask is None else mask.tolist()
    for b in range(len(G)):
        for y in range(len(G[b])):
            for x in range(len(G[b][y])):
                g = G[b][y][x]
                if not (math.isfinite(g) and g > 0) or (max_disp is not None and g >= max_disp):
                    continue
                if M is not None and not M[b][y][x]:
                    continue
                e = abs(P[b][y][x] - g)
                tot += 0.5 * e * e / beta if e < beta else e - 0.5 * beta
                n += 1
    return tot / max(n, 1), n


@pytest.mark.parametrize("beta", [1.0, 0.5])
def test_smooth_l1_disparity_against_loop(beta):
    rng = np.random.default_rng(11)
    gt = rng.uniform(0.5, 40.0, (2, 5, 7))
    gt[0, 0, 0], gt[1, 2, 3], gt[0, 4, 6], gt[1, 0, 1] = np.nan, 0.0, np.inf, 35.0
    gt = torch.from_numpy(gt)
    pred = (gt.nan_to_num(0.0, 0.0, 0.0) + torch.from_numpy(rng.normal(0, 1.5, (2, 5, 7))))
    mask = torch.from_numpy(rng.random((2, 5, 7)) > 0.2)
    for kw in ({}, {"max_disp": 32}, {"mask": mask}, {"max_disp": 32, "mask": mask}):
        expect, n = _smooth_l1_loop(pred, gt, beta, kw.get("max_disp"), kw.get("mask"))
        assert n > 0
        for p in (pred[:, None], pred):  # (B, 1, H, W) and (B, H, W) alike
            got = smooth_l1_disparity(p, gt, beta=beta, **kw)
            assert got.item() == pytest.approx(expect, rel=1e-12)
        tot = smooth_l1_disparity(pred, gt, beta=beta, reduction="sum", **kw)
        assert tot.item() == pytest.approx(expect * n, rel=1e-12)
    per = smooth_l1_disparity(pred[:, None], gt, beta=beta, reduction="none")
    assert per.shape == (2, 5, 7) and per[0, 0, 0] == 0 and per[0, 4, 6] == 0


def test_smooth_l1_disparity_gradient_and_errors():
    gt = torch.tensor([[[2.0, float("nan"), 0.0, 9.0]]])
    pred = torch.tensor([[[[2.5, 7.0, 1.0, 5.0]]]], requires_grad=True)
    loss = smooth_l1_disparity(pred, gt, torch.zeros(0))  # modes are accepted, unused
    loss.backward()
    # valid pixels 0 and 3: d/dpred of mean(0.5 e^2, |e| - 0.5) = (0.5, -1) / 2
    assert pred.grad.tolist() == [[[[0.25, 0.0, 0.0, -0.5]]]]
    with pytest.raises(ValueError, match=r"\(1, 8, 1, 4\): a cost volume with D = 8 "
                                         r"candidates needs a volume loss"):
        smooth_l1_disparity(torch.zeros(1, 8, 1, 4), gt)
    with pytest.raises(ValueError, match=r"expected pred of shape \(B, 1, H, W\) or "
                                         r"\(B, H, W\), got \(4,\)"):
        smooth_l1_disparity(torch.zeros(4), gt)
    with pytest.raises(ValueError, match=r"expected gt of shape \(B, H, W\) = \(1, 1, 3\)"):
        smooth_l1_disparity(torch.zeros(1, 1, 3), gt)
    with pytest.raises(ValueError, match="floating-point"):
        smooth_l1_disparity(torch.zeros(1, 1, 4, dtype=torch.long), gt)
    with pytest.raises(ValueError, match="max_disp must be a positive int"):
        smooth_l1_disparity(pred, gt, max_disp=0)
    with pytest.raises(ValueError, match="reduction must be one of"):
        smooth_l1_disparity(pred, gt, reduction="avg")


def test_multi_head_loss_one_loss_per_head():
    """IGEV/PCWNet: a volume head with ADL, disparity heads with smooth L1, one call;
    every head's output reaches its function unchanged (the same object)."""
    rng = np.random.default_rng(12)
    gt = torch.from_numpy(random_gt(rng, 2, 3, 4, 16)).float()
    mb = collate_modes(random_tables(rng, gt.numpy(), "dbscan"))
    vol = torch.randn(2, 16, 3, 4)
    d4 = gt.nan_to_num(0.0)[:, None] + torch.randn(2, 1, 3, 4)
    d3 = gt.nan_to_num(0.0) + torch.randn(2, 3, 4)
    seen = []

    def record(fn):
        def wrapped(out, gt_, modes_, **kw):
            seen.append((out, gt_, modes_, kw))
            return fn(out, gt_, modes_, **kw)
        return wrapped

    mask = torch.ones(2, 3, 4, dtype=torch.bool)
    fns = [record(adl_loss), record(smooth_l1_disparity), record(smooth_l1_disparity)]
    total = multi_head_loss([vol, d4, d3], gt, mb, weights=(1.0, 0.5, 0.25), loss_fn=fns,
                            mask=mask)
    assert [s[0] is o for s, o in zip(seen, (vol, d4, d3))] == [True] * 3
    assert all(s[1] is gt and s[2] is mb and s[3] == {"mask": mask} for s in seen)
    expect = (adl_loss(vol, gt, mb).item() + 0.5 * smooth_l1_disparity(d4, gt).item()
              + 0.25 * smooth_l1_disparity(d3, gt).item())
    assert total.item() == pytest.approx(expect, rel=1e-6)
    # module losses and tuples work; one function for all heads is the old behaviour
    t2 = multi_head_loss((vol, d3), gt, mb, weights=(1.0, 2.0),
                         loss_fn=(ADLLoss(b=1.0), smooth_l1_disparity))
    assert t2.item() == pytest.approx(adl_loss(vol, gt, mb, b=1.0).item()
                                      + 2 * smooth_l1_disparity(d3, gt).item(), rel=1e-6)
    t3 = multi_head_loss((vol, vol), gt, mb, weights=(1.0, 2.0),
                         loss_fn=torch.nn.ModuleList([ADLLoss(b=1.0), ADLLoss(b=2.0)]))
    assert t3.item() == pytest.approx(adl_loss(vol, gt, mb, b=1.0).item()
                                      + 2 * adl_loss(vol, gt, mb, b=2.0).item(), rel=1e-6)
    same = multi_head_loss([vol, vol], gt, mb, weights=(1.0, 1.0), loss_fn=[adl_loss] * 2)
    assert same.item() == pytest.approx(
        multi_head_loss([vol, vol], gt, mb, weights=(1.0, 1.0)).item(), rel=1e-7)


def test_multi_head_loss_per_head_errors():
    gt = torch.full((1, 2, 2), 3.0)
    vol, disp = torch.randn(1, 8, 2, 2), torch.randn(1, 1, 2, 2)
    with pytest.raises(ValueError, match="got 3 outputs but 2 loss functions; pass one loss "
                                         "function per head, or a single one for all"):
        multi_head_loss([vol, disp, disp], gt, None, loss_fn=[adl_loss, smooth_l1_disparity])
    with pytest.raises(ValueError, match="got 2 outputs but 3 loss functions"):
        multi_head_loss([vol, disp], gt, None, weights=(1, 1),
                        loss_fn=[adl_loss, smooth_l1_disparity, smooth_l1_disparity])
    with pytest.raises(TypeError, match="loss_fn\\[1\\] must be callable, got str"):
        multi_head_loss([vol, disp], gt, None, weights=(1, 1), loss_fn=[adl_loss, "l1"])
    with pytest.raises(TypeError, match="loss_fn must be a callable or a sequence of "
                                        "callables \\(one per head\\), got int"):
        multi_head_loss([vol, disp], gt, None, weights=(1, 1), loss_fn=3)
    # the default (ADL for every head) on a disparity head is the shape error, not 0.0
    with pytest.raises(ValueError, match=r"\(1, 1, 2, 2\): D = 1"):
        multi_head_loss([vol, disp], gt, None, weights=(1, 1))


def test_a_channels_last_volume_and_a_float_mask_get_errors_that_say_so():
    from gtcompile.torch import adl_loss, smooth_l1_soft_argmax

    x = torch.randn(2, 6, 8, 32)  # (B, H, W, D): channels-last logits
    gt = torch.full((2, 6, 8), 3.0)
    for fn in (adl_loss, smooth_l1_soft_argmax):
        with pytest.raises(ValueError, match=r"expected gt of shape \(B, H, W\) = \(2, 8, 32\), "
                                             r"got \(2, 6, 8\); the volume looks channels-last"
                                             r".*permute\(0, 3, 1, 2\)"):
            fn(x, gt)
    x = torch.randn(2, 32, 6, 8)
    weights = torch.full((2, 6, 8), 0.3)  # a float "mask" would have counted as True
    for fn in (adl_loss, smooth_l1_soft_argmax):
        with pytest.raises(ValueError, match=r"mask must be a bool \(or integer: != 0\) tensor, "
                                             r"got torch.float32"):
            fn(x, gt, mask=weights)
        fn(x, gt, mask=weights > 0.5)  # what was meant
        fn(x, gt, mask=(weights > 0.5).to(torch.uint8))  # integers: != 0
