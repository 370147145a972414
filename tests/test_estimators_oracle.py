"""``sme`` and ``dme(variant="reference")`` against the plain-Python oracles of
naive_estimators (exact arithmetic, written from the authors' algorithm in words).

Tie rule (documented in ``dme``'s docstring and docs/algorithm.md): the argmax is the
first index among equal maxima, a walk continues over equal values, and mode 1 wins
an equal mass. Ties are exact by design, never left to rounding: every input here is
on a binary grid (integers / 64, or multiples of 2**-24 resp. 2**-50 summing to at
most 1), so each blur value, each mass and each comparison is computed exactly by
the float32 / float64 implementation as well as by the oracle, whatever the draw.

Tolerances: float64 to 1e-9 px (the issue asks 1e-6). float32 carries ~7 digits,
so 1e-6 px cannot be represented at d ~ 200; there the result must agree to a
relative 1e-6 (about 8 float32 ulps; measured worst 2.5e-7), and the choice of the
mode is checked bit-exactly by the float64 runs on the same grid values.
"""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

torch = pytest.importorskip("torch")

import naive_estimators as oracle  # noqa: E402
from gtcompile.torch import dme, sme  # noqa: E402

pytestmark = pytest.mark.torch


def _ref_dme(p):
    return dme(p, variant="reference")


FAST = {
    "dme_reference": (_ref_dme, oracle.dme_reference),
    "sme": (sme, oracle.sme),
    "sme_strict": (lambda p: sme(p, strict=True), lambda v: oracle.sme(v, strict=True)),
}


def _tensor(columns, dtype):
    """(D, N) array of grid values -> (1, D, 1, N) tensor of ``dtype`` (exactly)."""
    a = np.asarray(columns, dtype=np.float64)
    t = torch.from_numpy(a).to(dtype)
    assert torch.equal(t.double(), torch.from_numpy(a)), "inputs must be exact in dtype"
    return t.reshape(1, a.shape[0], 1, a.shape[1])


def _check(name, p):
    fast, slow = FAST[name]
    got = fast(p)
    assert got.shape == (1, 1, p.shape[3]) and got.dtype == p.dtype
    got = got.double().reshape(-1).tolist()
    for i in range(p.shape[3]):
        ref = slow(p[0, :, 0, i].tolist())     # plain Python floats in, float out
        if p.dtype == torch.float64:
            assert abs(got[i] - ref) <= 1e-9, (name, i, got[i], ref)
        else:
            assert abs(got[i] - ref) <= 1e-6 * max(1.0, abs(ref)), (name, i, got[i], ref)


def _on_grid(P, bits):
    """Columns of probabilities floored onto multiples of 2**-bits (sum <= 1)."""
    P = np.asarray(P, dtype=np.float64)
    P = P / P.sum(0, keepdims=True)
    return np.floor(P * 2.0 ** bits) / 2.0 ** bits


# ------------------------------------------------------------- hand-made cases
# integers / 64; comments give the oracle's modes of the blur (l, r) and the winner
HAND = [
    # mode 2's interval reaches back over mode 1's bins (both sides):
    [0, 0, 9, 12, 9, 0, 0, 0, 4, 6, 7, 6, 4, 0, 0],
    [4, 6, 7, 6, 4, 0, 0, 0, 0, 9, 12, 9, 0, 0, 0],
    [0, 0, 0, 0, 0, 20, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0],
    [1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 1, 20, 0, 0, 0, 0, 0],
    [0, 10, 0, 0, 3, 3, 3, 3, 3, 3, 3, 3, 0, 0],
    # peaks at d = 0 and d = D - 1
    [30, 8, 1, 0, 0, 0, 0, 0, 2, 9, 25],
    [25, 9, 2, 0, 0, 0, 0, 0, 1, 8, 30],
    [16, 0, 0, 0, 16],                       # D = 5, equal masses: mode 1 (first peak)
    [0, 0, 0, 0, 16],
    [16, 0, 0, 0, 0],
    # plateaus and exact ties
    [4, 4, 4, 4, 4, 4, 4, 4, 4, 4],
    [0, 8, 8, 0, 0, 0, 0, 8, 8, 0],          # tie of masses: mode 1 wins
    [0, 8, 8, 0, 0, 0, 0, 8, 9, 0],          # one unit heavier right: its blur wins
    [0, 9, 8, 0, 0, 0, 0, 8, 9, 0],
    [5, 5, 5, 0, 0, 0, 0, 0, 0, 5, 5, 5],
    [0, 5, 5, 2, 2, 2, 5, 5, 0, 0],
    [9, 1, 1, 1, 9, 1, 1, 1, 1, 9],
    [0, 0, 0, 0, 0, 0, 0, 0, 0, 0],          # all zero: 0
    [0, 0, 0, 1, 0, 0, 0],
    # near-ties: masses and blur maxima one unit apart
    [0, 10, 10, 10, 0, 0, 0, 0, 0, 10, 10, 11, 0],
    [0, 10, 10, 11, 0, 0, 0, 0, 0, 10, 10, 10, 0],
    [0, 7, 7, 7, 7, 0, 0, 0, 0, 0, 2, 13, 13, 0],
    [6, 6, 6, 6, 6, 0, 0, 0, 0, 0, 0, 10, 10, 10, 1],
]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
@pytest.mark.parametrize("name", list(FAST))
def test_hand_made(name, dtype):
    for row in HAND:
        _check(name, _tensor(np.asarray(row, float)[:, None] / 64.0, dtype))


def test_hand_made_cases_exercise_the_overlap():
    """The hand-made list really holds the cases the issue names."""
    overlap = mode2_wins = 0
    for row in HAND:
        (l1, r1), (l2, r2), keep1 = oracle.dme_reference_parts([v / 64 for v in row])
        overlap += l2 <= r1 and l1 <= r2 and sum(row) > 0
        mode2_wins += not keep1
    assert overlap >= 5 and mode2_wins >= 3


def test_known_values():
    def run(row):
        return _ref_dme(_tensor(np.asarray(row, float)[:, None] / 64, torch.float64)).item()

    # [0, 10, 0, 0, 3 x 8, 0, 0]: blur sums 10, 10, 13, 16, 12, 15, 18, ... Mode 1 is
    # [0, 4] (peak d=2 by the asymmetry rule), 13/64. Mode 2, on the blur with d=0..4
    # zeroed, walks left over the zeros to [0, 13]; outside mode 1 it holds the
    # plateau d=5..11 (21/64 > 13/64): z wins, mean 8. Counting mode 2 over its whole
    # interval (34/64, the misreading of issue #11) would give 190/34 instead.
    assert run(HAND[4]) == 8.0
    # [30, 8, 1, 0 ..., 2, 9, 25]: mode 1 collapses to [0, 0] (asymmetry rule with
    # peak d=0), 30/64; mode 2 is [0, 2] but holds only 9/64 outside mode 1: y, 0.
    # (The misreading: 39/64 > 30/64, answer 10/39.)
    assert run(HAND[5]) == 0.0
    # [0, 8, 8, 0, 0, 0, 0, 8, 8, 0]: the blur's first maximum is d=0 (16 at d=0..3),
    # r=5, so mode 1 is [0, 0] and holds nothing; mode 2 [0, 2] holds 16/64: 1.5
    assert run(HAND[11]) == 1.5
    # equal masses at both ends of D = 5: blur 16, 16, 16, 16, 16 -> mode 1 = [0, 4]
    assert run([16, 0, 0, 0, 16]) == 2.0
    for row in (HAND[4], HAND[5]):
        (l1, r1), (l2, r2), _ = oracle.dme_reference_parts([v / 64 for v in row])
        assert l2 <= r1 and l1 <= r2      # the two intervals overlap


# ------------------------------------------------------- random mixtures
def _mixtures(rng, D, n):
    """Columns of 1-4 Laplacian peaks (centres anywhere in [-2, D + 1], so peaks
    at and beyond both ends), flat plateaus and uniform noise."""
    d = np.arange(D)
    out = np.zeros((D, n))
    for i in range(n):
        v = np.zeros(D)
        for _ in range(rng.integers(1, 5)):
            c = rng.uniform(-2, D + 1)
            v += rng.uniform(0.1, 1.0) * np.exp(-np.abs(d - c) / rng.uniform(0.4, max(1.0, D / 8)))
        if rng.random() < 0.3:                      # a plateau
            a = rng.integers(0, D)
            v[a:a + rng.integers(1, 8)] = v.max() * rng.uniform(0.2, 1.0)
        v += rng.uniform(0, 0.05) * rng.random(D) * v.max()
        out[:, i] = v
    return out


CASES = [(5, 60), (6, 60), (7, 60), (9, 60), (16, 60), (48, 150), (192, 40), (256, 30)]


@pytest.mark.parametrize("dtype,bits", [(torch.float64, 50), (torch.float32, 24)])
@pytest.mark.parametrize("D,n", CASES)
@pytest.mark.parametrize("name", list(FAST))
def test_random_mixtures(name, D, n, dtype, bits):
    rng = np.random.default_rng([D, bits])
    _check(name, _tensor(_on_grid(_mixtures(rng, D, n), bits), dtype))


def test_random_mixtures_exercise_the_overlap():
    """The random mixtures are not all easy: mode 2 wins on some, and the
    double-counting reading of issue #11 picks another mode on many."""
    misread = mode2 = total = 0
    for D, n in CASES[:6]:
        rng = np.random.default_rng([D, 50])
        P = _on_grid(_mixtures(rng, D, n), 50)
        for i in range(n):
            col = P[:, i].tolist()
            (l1, r1), (l2, r2), keep1 = oracle.dme_reference_parts(col)
            double = sum(col[l2:r2 + 1]) > sum(col[l1:r1 + 1])
            misread += double != (not keep1)
            mode2 += not keep1
            total += 1
    assert misread >= total // 10 and mode2 >= 10, (misread, mode2, total)


# ---------------------------------------------------------------- hypothesis
@st.composite
def _levels(draw):
    """Small integer levels / 64: plateaus, exact ties and end peaks are common."""
    D = draw(st.integers(5, 40))
    top = draw(st.sampled_from([1, 2, 4, 9, 64]))
    v = draw(st.lists(st.integers(0, top), min_size=D, max_size=D))
    if draw(st.booleans()):
        v[draw(st.sampled_from([0, D - 1]))] = top + draw(st.integers(0, 3))
    return [x / 64.0 for x in v]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(_levels(), min_size=1, max_size=4), st.sampled_from(["f64", "f32"]))
def test_property_levels(cols, dt):
    dtype = torch.float64 if dt == "f64" else torch.float32
    for col in cols:
        for name in FAST:
            _check(name, _tensor(np.asarray(col)[:, None], dtype))


@st.composite
def _grid_mixture(draw):
    """A Laplacian mixture with drawn integer centres / scales on the 2**-24 grid."""
    D = draw(st.integers(5, 256))
    k = draw(st.integers(1, 4))
    d = np.arange(D)
    v = np.zeros(D)
    for _ in range(k):
        c = draw(st.integers(-2, D + 1))
        b = draw(st.sampled_from([0.5, 1.0, 2.0, 4.0, 16.0]))
        w = draw(st.integers(1, 8))
        v += w * np.exp(-np.abs(d - c) / b)
    return _on_grid(v[:, None], 24)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_grid_mixture(), st.sampled_from(["f64", "f32"]))
def test_property_mixtures(col, dt):
    dtype = torch.float64 if dt == "f64" else torch.float32
    for name in FAST:
        _check(name, _tensor(col, dtype))
