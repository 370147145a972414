"""Tests written to kill the mutants that survived the rest of the suite
(``make mutation``, docs/testing.md section 3): each pins a behaviour that no other
test checked. Grouped by the module they kill mutants in."""
from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import naive_estimators as naive  # noqa: E402
from gtcompile.torch import dme, sme, soft_argmax  # noqa: E402

pytestmark = pytest.mark.torch


# ------------------------------------------------- gtcompile.torch.estimators
ESTIMATORS = {
    "soft_argmax": (soft_argmax, naive.soft_argmax),
    "sme": (sme, naive.sme),
    "sme_strict": (lambda p: sme(p, strict=True), lambda v: naive.sme(v, strict=True)),
    "dme": (dme, naive.dme),
    "dme_reference": (lambda p: dme(p, variant="reference"), naive.dme_reference),
}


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
