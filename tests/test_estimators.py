"""Disparity estimators against the plain-Python oracles in naive_estimators
(more cases for sme and the authors' DME: test_estimators_oracle.py)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

import naive_estimators as naive  # noqa: E402
from gtcompile.torch import dme, sme, soft_argmax  # noqa: E402

pytestmark = pytest.mark.torch

ESTIMATORS = {
    "soft_argmax": (soft_argmax, naive.soft_argmax),
    "sme": (sme, naive.sme),
    "sme_strict": (lambda p: sme(p, strict=True), lambda v: naive.sme(v, strict=True)),
    "dme": (dme, naive.dme),
    "dme_reference": (lambda p: dme(p, variant="reference"), naive.dme_reference),
}

# hand-made distributions (in 1/64 steps, so every sum is exact and ties are real ties)
HAND = [
    [0, 4, 10, 4, 0, 0, 8, 30, 8, 0],        # two peaks, the larger one wins either way
    [0, 30, 0, 0, 8, 10, 10, 10, 8, 0],      # sharp high peak vs broad heavier mode
    [20, 10, 5, 0, 0, 0, 5, 10, 14, 0],      # peak at d = 0 (heavier) and near the end
    [0, 0, 1, 3, 0, 0, 0, 5, 10, 20],        # peak at d = D-1
    [4, 4, 4, 4, 4, 4, 4, 4, 4, 4],          # flat
    [0, 8, 8, 0, 0, 0, 0, 8, 8, 0],          # exact tie of two plateau modes
    [0, 6, 10, 0, 3, 3, 3, 0, 10, 6],        # tie of masses, argmax in the first
    [6, 10, 0, 0, 10, 6, 0, 0, 1, 15],       # three modes, masses 16, 16, 16
    [0, 5, 5, 2, 2, 2, 5, 5, 0, 0],          # plateau minimum inside one hump
    [1, 0, 0, 2, 0, 0, 0, 3, 0, 1],          # spikes with zero plateaus between
    [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],          # all zero: every estimator gives 0
    [9, 1, 1, 1, 9, 1, 1, 1, 1, 9],          # plateaus between equal peaks
]


def _vol(rows, dtype=torch.float64):
    """(len(rows),) distributions of length D -> (1, D, 1, N) tensor."""
    a = np.asarray(rows, dtype=np.float64).T / 64.0
    return torch.from_numpy(a).to(dtype).view(1, a.shape[0], 1, a.shape[1])


def _check(name, p):
    fast, slow = ESTIMATORS[name]
    got = fast(p)
    B, D, H, W = p.shape
    assert got.shape == (B, H, W) and got.dtype == p.dtype
    pn = p.numpy()
    ref = np.array([[[slow(list(pn[b, :, y, x])) for x in range(W)] for y in range(H)]
                    for b in range(B)])
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6, atol=1e-6, err_msg=name)


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_hand_made(name):
    _check(name, _vol(HAND))


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_random_quantised(name):
    # small integer levels: many plateaus, ties and peaks at both ends
    rng = np.random.default_rng(0)
    levels = rng.integers(0, 5, (2, 12, 3, 40)).astype(np.float64)
    levels[:, :, 0, ::7] = 0
    p = torch.from_numpy(levels / 64.0)
    _check(name, p)
    _check(name, p.to(torch.float32))


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_random_multipeak_softmax(name):
    rng = np.random.default_rng(1)
    D = 48
    d = np.arange(D)[None, :, None, None]
    c = rng.uniform(0, D - 1, (3, 1, 4, 6, 1)).squeeze(-1)
    logits = np.zeros((3, D, 4, 6))
    for k in range(3):
        logits = np.logaddexp(logits, -np.abs(d - c[k][:, None]) / rng.uniform(0.5, 3.0)
                              + rng.normal(0, 1.0))
    logits += rng.normal(0, 0.3, logits.shape)
    p = torch.softmax(torch.from_numpy(logits), dim=1)
    _check(name, p)


def test_known_values():
    p = _vol([HAND[1]])
    # SME: argmax d=1, mode [0, 3] (0, 30, 0, 0 -> walks over the zero plateau)
    assert sme(p).item() == pytest.approx(1.0)
    assert sme(p, strict=True).item() == pytest.approx(1.0)
    # DME: modes [0, 3] (30: the zeros go to the higher peak) and [4, 9] (46): the
    # broad one wins
    assert dme(p).item() == pytest.approx((4 * 8 + 5 * 10 + 6 * 10 + 7 * 10 + 8 * 8) / 46)
    tie = _vol([HAND[5]])     # [0,8,8,0 | 0,0,0,8,8,0]: tie, argmax (d=1) in the first
    assert dme(tie).item() == pytest.approx(1.5)
    three = _vol([HAND[7]])   # masses 16, 16, 16; argmax d=9 lies in the third mode
    assert dme(three).item() == pytest.approx((8 * 1 + 9 * 15) / 16)
    zero = _vol([HAND[10]])
    assert [f(zero).item() for f in (soft_argmax, sme, dme)] == [0.0, 0.0, 0.0]


def test_dme_gives_a_shared_minimum_to_the_higher_peak():
    # both modes' SME walks reach the valley d=2; it goes to the higher peak (d=1), so
    # the modes are [0, 2] (0.61) and [3, 4] (0.39). Up to 0.4.0 the valley went to
    # the right mode: [0, 1] (0.41) lost to [2, 4] (0.59), and the mirror image of this
    # p gave the other mode (2.7705 there, 2.8983 here).
    p = torch.tensor([0.06, 0.35, 0.20, 0.25, 0.14], dtype=torch.float64).view(1, 5, 1, 1)
    want = (0.35 * 1 + 0.20 * 2) / 0.61
    assert dme(p).item() == pytest.approx(want)
    assert dme(p.flip(1)).item() == pytest.approx(4 - want)
    assert sme(p).item() == pytest.approx(want)  # SME's walk from the argmax agrees


@settings(max_examples=200, deadline=None)
@given(order=st.permutations(list(range(12))), zeros=st.integers(0, 11),
       dt=st.sampled_from([torch.float64, torch.float32]))
def test_dme_of_a_mirrored_distribution_is_mirrored(order, zeros, dt):
    # distinct powers of two (and zeros): no two peaks are equal and no two sets of
    # bins have the same mass, so no tie rule decides, and every sum is exact
    v = [0.0 if k < zeros else 2.0 ** (k - 12) for k in order]
    p = torch.tensor(v, dtype=dt).view(1, 12, 1, 1)
    assert dme(p.flip(1)).item() == pytest.approx(11 - dme(p).item(), abs=1e-6)


def test_low_precision_and_errors():
    p = _vol(HAND, torch.float16)
    for f in (soft_argmax, sme, dme):
        out = f(p)
        assert out.dtype == torch.float16 and out.shape == (1, 1, len(HAND))
    with pytest.raises(ValueError, match=r"expected p of shape \(B, D, H, W\), got \(2, 192, 64\)"):
        dme(torch.zeros(2, 192, 64))
    with pytest.raises(ValueError, match="variant must be 'paper' or 'reference'"):
        dme(torch.zeros(1, 4, 1, 1), variant="authors")
    with pytest.raises(TypeError, match="must be a torch.Tensor"):
        sme(np.zeros((1, 4, 1, 1)))
