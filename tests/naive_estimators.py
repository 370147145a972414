"""Plain-Python oracles of the disparity estimators, one pixel at a time.

Written from the definitions, not from ``gtcompile/torch/estimators.py`` (it imports
nothing from gtcompile and shares none of its helpers):

* ``soft_argmax``: ``sum_d d p(d)`` (GCNet).
* ``sme``: the single-modal estimator of SMNet / PDSNet as the ADL authors' code
  computes it (``single_modal_estimator``): walk out from the first argmax while
  the values do not increase (docs/training.md).
* ``dme``: the paper's dominant-modal estimator: every peak's mode is its SME walk,
  a minimum that two walks share goes to the higher peak (docs/training.md), with
  the tie rule there.
* ``dme_reference``: the authors' dominant-modal estimator
  (``dominant_modal_estimator`` in ADL's ``disparity_estimator.py``) as issue #11
  and docs/algorithm.md describe it in words: the blur is the *mean* of 5
  neighbours with zero padding, mode 1 is found on the blur, ``y = p`` inside mode
  1, ``z = p - y`` restricted to mode 2 (found the same way on the blur with mode
  1's bins zeroed), ``y`` if ``sum(y) >= sum(z)`` else ``z``, renormalised.

Every input value is turned into an exact ``Fraction`` and all arithmetic
(blur, comparisons, masses, the expectation) is exact; the result is the exactly
rounded float of the exact answer. So "first index on ties" and ">=" are the
mathematical ties of the inputs, and the tests choose inputs on which the float
implementation's sums are exact as well (values on a common binary grid), so
its ties are the same ties.

An all-zero mode (zero mass) gives 0, the convention of gtcompile (the authors'
code divides 0 by 0 there).
"""
from __future__ import annotations

from fractions import Fraction


def _exact(p) -> list:
    out = [Fraction(float(v)) for v in p]
    if any(v < 0 for v in out):
        raise ValueError("probabilities must be non-negative")
    return out


def _mean_over(p: list, members) -> float:
    """Exact expectation of d under p renormalised over the index set ``members``."""
    mass = Fraction(0)
    moment = Fraction(0)
    for d in members:
        mass += p[d]
        moment += d * p[d]
    if mass == 0:
        return 0.0
    return float(moment / mass)


def _first_max(v: list) -> int:
    """Index of the maximum; the lowest such index when several are equal."""
    best_value = max(v)
    for d in range(len(v)):
        if v[d] == best_value:
            return d
    raise AssertionError("unreachable")


# --------------------------------------------------------------------- GCNet
def soft_argmax(p) -> float:
    q = _exact(p)
    return float(sum(d * q[d] for d in range(len(q))))


# --------------------------------------------------------------------- SME
def sme_interval(p, strict: bool = False) -> tuple[int, int]:
    q = _exact(p)
    D = len(q)
    a = _first_max(q)
    lo = a
    while lo - 1 >= 0:
        if q[lo - 1] < q[lo] or (not strict and q[lo - 1] == q[lo]):
            lo -= 1
        else:
            break
    hi = a
    while hi + 1 <= D - 1:
        if q[hi + 1] < q[hi] or (not strict and q[hi + 1] == q[hi]):
            hi += 1
        else:
            break
    return lo, hi


def sme(p, strict: bool = False) -> float:
    lo, hi = sme_interval(p, strict)
    return _mean_over(_exact(p), range(lo, hi + 1))


# ------------------------------------------------------------ DME, the paper
def paper_modes(p) -> list[tuple[int, int]]:
    """The modes ``[(lo, hi), ...]`` left to right. A peak is a run of equal values
    higher than the runs beside it (one at an end of ``p`` needs only its one
    neighbour lower; a ``p`` of one run is one peak). Each peak's mode is the SME
    walk from its first index (:func:`sme_interval`'s non-strict walk); two
    neighbouring walks meet on the minimum between them. The peaks take their walks
    in the order the authors' code finds modes, highest first (lowest index on equal
    heights), each keeping the bins that no earlier one took."""
    q = _exact(p)
    runs = []                                   # [start, end, value]
    for d, v in enumerate(q):
        if runs and runs[-1][2] == v:
            runs[-1][1] = d
        else:
            runs.append([d, d, v])
    peaks = []
    for i, (start, _end, v) in enumerate(runs):
        left_lower = i == 0 or runs[i - 1][2] < v
        right_lower = i == len(runs) - 1 or runs[i + 1][2] < v
        if left_lower and right_lower:
            peaks.append((start, v))
    owner = [None] * len(q)
    for start, _v in sorted(peaks, key=lambda pk: (-pk[1], pk[0])):
        lo = start
        while lo - 1 >= 0 and q[lo - 1] <= q[lo]:
            lo -= 1
        hi = start
        while hi + 1 < len(q) and q[hi + 1] <= q[hi]:
            hi += 1
        for d in range(lo, hi + 1):
            if owner[d] is None:
                owner[d] = start
    assert None not in owner, "every bin lies on a peak's walk"
    modes = []
    for d, who in enumerate(owner):
        if modes and modes[-1][2] == who:
            modes[-1][1] = d
        else:
            assert all(m[2] != who for m in modes), "a mode is one interval"
            modes.append([d, d, who])
    return [(lo, hi) for lo, hi, _who in modes]


def dme(p) -> float:
    q = _exact(p)
    modes = paper_modes(p)
    masses = [sum(q[lo:hi + 1], Fraction(0)) for lo, hi in modes]
    best = max(masses)
    tied = [m for m, mass in zip(modes, masses) if mass == best]
    a = _first_max(q)
    holding_argmax = [m for m in tied if m[0] <= a <= m[1]]
    lo, hi = holding_argmax[0] if holding_argmax else tied[0]
    return _mean_over(q, range(lo, hi + 1))


# ------------------------------------------------- DME, the authors' code
def blur_mean5(q: list) -> list:
    """Mean of the 5 values ``q[d-2..d+2]``, values outside ``0..D-1`` read as 0."""
    D = len(q)
    out = []
    for d in range(D):
        total = Fraction(0)
        for e in (d - 2, d - 1, d, d + 1, d + 2):
            if 0 <= e < D:
                total += q[e]
        out.append(total / 5)
    return out


def authors_mode(v: list) -> tuple[int, int]:
    """``[l, r]`` of the mode of ``v`` around its first argmax (docs/algorithm.md)."""
    D = len(v)
    peak = _first_max(v)
    r = peak
    while r + 1 < D and v[r + 1] <= v[r]:       # stop before the first strict rise
        r += 1
    l = peak
    while l - 1 >= 0 and v[l - 1] <= v[l]:      # stop where v(l) < v(l - 1)
        l -= 1
    if abs(2 * peak - l - r) >= 3:
        half = min(r - peak, peak - l)
        return peak - half, peak + half
    return l, r


def dme_reference_parts(p):
    """``(mode1, mode2, keep_mode1)`` with the modes as ``(l, r)``."""
    q = _exact(p)
    blur = blur_mean5(q)
    l1, r1 = authors_mode(blur)
    blur2 = [Fraction(0) if l1 <= d <= r1 else blur[d] for d in range(len(q))]
    l2, r2 = authors_mode(blur2)
    y = [q[d] if l1 <= d <= r1 else Fraction(0) for d in range(len(q))]
    z = [(q[d] - y[d]) if l2 <= d <= r2 else Fraction(0) for d in range(len(q))]
    return (l1, r1), (l2, r2), sum(y) >= sum(z)


def dme_reference(p) -> float:
    q = _exact(p)
    (l1, r1), (l2, r2), keep1 = dme_reference_parts(p)
    if keep1:
        members = [d for d in range(len(q)) if l1 <= d <= r1]
    else:
        members = [d for d in range(len(q)) if l2 <= d <= r2 and not l1 <= d <= r1]
    return _mean_over(q, members)
