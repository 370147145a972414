r"""Disparity estimators: from probabilities (B, D, H, W) to disparities (B, H, W).

All are vectorised over pixels (segment ids by cumulative sums and cumulative
max/min over D; no Python loop over pixels) and take *probabilities* (apply a
softmax over D to logits first). Candidates are ``d = 0..D-1`` pixels of disparity.

``soft_argmax``  full-band expectation :math:`\sum_d d\,p(d)` (GCNet).
``sme``          expectation over the mode around the argmax (SMNet / PDSNet).
``dme``          expectation over the mode with the largest total probability (ADL),
                 ``variant="paper"`` (the paper's definition) or ``"reference"`` (the
                 authors' code).

A mode whose probabilities sum to zero (an all-zero distribution) gives 0.
float16/bfloat16 inputs are computed in float32; the result has ``p``'s dtype.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

__all__ = ["soft_argmax", "sme", "dme"]


def _check_p(p, who: str = "p") -> torch.Tensor:
    if not isinstance(p, torch.Tensor):
        raise TypeError(f"{who} must be a torch.Tensor, got {type(p).__name__}")
    if p.ndim != 4:
        raise ValueError(f"expected {who} of shape (B, D, H, W), got {tuple(p.shape)}")
    if not p.dtype.is_floating_point:
        raise ValueError(f"{who} must be a floating-point tensor, got {p.dtype}")
    if p.shape[1] < 1:
        raise ValueError(f"expected {who} of shape (B, D, H, W) with D >= 1, "
                         f"got {tuple(p.shape)}")
    return p if p.dtype in (torch.float32, torch.float64) else p.float()


def _disp(p: torch.Tensor) -> torch.Tensor:
    return torch.arange(p.shape[1], device=p.device, dtype=p.dtype).view(1, -1, 1, 1)


def _index(p: torch.Tensor) -> torch.Tensor:
    return torch.arange(p.shape[1], device=p.device).view(1, -1, 1, 1).expand_as(p)


def _masked_expectation(p: torch.Tensor, inside: torch.Tensor) -> torch.Tensor:
    """Expectation of d under p renormalised over ``inside``; 0 where the mass is 0."""
    q = torch.where(inside, p, torch.zeros((), dtype=p.dtype, device=p.device))
    den = q.sum(1)
    num = (q * _disp(p)).sum(1)
    return torch.where(den > 0, num / torch.where(den > 0, den, torch.ones_like(den)),
                       torch.zeros_like(den))


def _last_at_or_before(cond: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Largest ``j <= pos`` with ``cond[j]`` (cond[0] must hold), per pixel. (B,1,H,W)"""
    j = torch.where(cond, _index(cond), torch.zeros_like(_index(cond)))
    return torch.cummax(j, dim=1).values.gather(1, pos)


def _first_at_or_after(cond: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
    """Smallest ``j >= pos`` with ``cond[j]`` (cond[D-1] must hold), per pixel. (B,1,H,W)"""
    D = cond.shape[1]
    j = torch.where(cond, _index(cond), torch.full_like(_index(cond), D - 1))
    rev = torch.cummin(j.flip(1), dim=1).values.flip(1)
    return rev.gather(1, pos)


def soft_argmax(p: torch.Tensor) -> torch.Tensor:
    r"""Full-band expectation :math:`\hat d = \sum_{d=0}^{D-1} d \, p(d)`.

    Parameters
    ----------
    p : tensor (B, D, H, W)
        Probabilities over D (not renormalised).

    Returns
    -------
    tensor (B, H, W)
        Disparity in pixels; differentiable.

    Examples
    --------
    >>> p = torch.zeros(1, 4, 1, 1); p[0, 1] = 0.5; p[0, 3] = 0.5
    >>> soft_argmax(p).item()
    2.0
    """
    dtype = p.dtype if isinstance(p, torch.Tensor) else None
    q = _check_p(p)
    return (q * _disp(q)).sum(1).to(dtype)


def sme(p: torch.Tensor, *, strict: bool = False) -> torch.Tensor:
    r"""Single-modal estimator: expectation over the mode around the argmax.

    From ``a = argmax_d p(d)`` (the first index on ties) the mode grows left and
    right while the probability does not increase going outward: ``d-1`` joins while
    ``p(d-1) <= p(d)``, ``d+1`` while ``p(d+1) <= p(d)`` (``strict=True``: ``<``, so
    a plateau stops the walk). The probabilities in ``[l, r]`` are renormalised and
    their expectation returned.

    Parameters
    ----------
    p : tensor (B, D, H, W)
        Probabilities.
    strict : bool
        Whether equal neighbours end the mode (default: they join it).

    Returns
    -------
    tensor (B, H, W)
        Disparity in pixels.

    Examples
    --------
    >>> p = torch.tensor([0.1, 0.3, 0.2, 0.05, 0.35]).view(1, 5, 1, 1)
    >>> round(sme(p).item(), 4)  # the argmax d=4 and its left slope down to d=3
    3.875
    """
    dtype = p.dtype if isinstance(p, torch.Tensor) else None
    q = _check_p(p)
    D = q.shape[1]
    a = q.argmax(1, keepdim=True)
    pad_hi = torch.full_like(q[:, :1], float("inf"))
    left_nb = torch.cat([pad_hi, q[:, :-1]], 1)   # p(d-1); "inf" at d = 0 stops the walk
    right_nb = torch.cat([q[:, 1:], pad_hi], 1)   # p(d+1); "inf" at d = D-1
    if strict:
        stop_l, stop_r = left_nb >= q, right_nb >= q
    else:
        stop_l, stop_r = left_nb > q, right_nb > q
    stop_l[:, 0] = True
    stop_r[:, D - 1] = True
    lo = _last_at_or_before(stop_l, a)
    hi = _first_at_or_after(stop_r, a)
    d = _index(q)
    return _masked_expectation(q, (d >= lo) & (d <= hi)).to(dtype)


def _paper_segments(q: torch.Tensor) -> torch.Tensor:
    """Mode id of every candidate. The modes are cut at each local-minimum plateau
    (reached by a strict descent, left by a strict ascent), and the plateau goes to
    the neighbouring mode with the higher peak (the left one when the peaks are
    equal): where both modes' SME walks reach it, the mode found first keeps it.
    Computed along the last axis of a ``(B, H, W, D)`` copy, where torch's cumulative
    min/max run ~3x faster than along ``D`` of ``(B, D, H, W)``
    (and faster again on int32)."""
    B, D, H, W = q.shape
    if D == 1:
        return torch.zeros_like(q, dtype=torch.int64)
    v = q.permute(0, 2, 3, 1).contiguous()                     # (B, H, W, D)
    sgn = torch.sign(v[..., 1:] - v[..., :-1]).to(torch.int8)  # sgn[..., d-1] = sign(p(d) - p(d-1))
    sgn = torch.cat([torch.zeros_like(sgn[..., :1]), sgn], -1)  # index d
    # indices in int32 (cummin/cummax run ~3x faster than in int64), int64 to gather
    idx = torch.arange(D, device=q.device, dtype=torch.int32).expand_as(sgn)
    end = torch.full_like(sgn[..., :1], D, dtype=torch.int64)
    big = torch.full((), D, dtype=torch.int32, device=q.device)
    zero = torch.zeros((), dtype=torch.int32, device=q.device)

    def first_at_or_after(mask):   # first e >= d with mask[e], D if none
        e = torch.where(mask, idx, big).flip(-1)
        return torch.cummin(e, dim=-1).values.flip(-1).long()

    def last_at_or_before(mask):   # last e <= d with mask[e], 0 if none
        return torch.cummax(torch.where(mask, idx, zero), dim=-1).values.long()

    nxt = torch.cat([first_at_or_after(sgn != 0)[..., 1:], end], -1)   # first e > d with a slope
    nxt_sign = torch.cat([sgn, torch.zeros_like(sgn[..., :1])], -1).gather(-1, nxt)
    start = (sgn == -1) & (nxt_sign == 1)   # the first index of a minimum plateau
    # the left mode's peak: where its last ascent before the plateau lands (p(0) if none)
    left_peak = v.gather(-1, last_at_or_before(sgn == 1))
    # the right mode's peak: the last index before its first descent (p(D-1) if none)
    down = torch.cat([first_at_or_after(sgn == -1), end], -1).gather(-1, nxt)
    right_peak = v.gather(-1, down - 1)
    keep_left = start & (left_peak >= right_peak)
    # the ascent that ends a plateau the left mode keeps starts the next mode instead
    last = last_at_or_before(sgn != 0)
    last = torch.cat([torch.zeros_like(last[..., :1]), last[..., :-1]], -1)   # last e < d
    cut = (start & ~keep_left) | ((sgn == 1) & keep_left.gather(-1, last))
    return torch.cumsum(cut.to(torch.int64), dim=-1).permute(0, 3, 1, 2).contiguous()


def _box5(q: torch.Tensor) -> torch.Tensor:
    """Sum of ``p(d-2..d+2)`` with zero padding, added left to right."""
    D = q.shape[1]
    pp = F.pad(q, (0, 0, 0, 0, 2, 2))
    return (((pp[:, 0:D] + pp[:, 1:D + 1]) + pp[:, 2:D + 2]) + pp[:, 3:D + 3]) + pp[:, 4:D + 4]


def _reference_mode(bl: torch.Tensor):
    """``(lo, hi)`` (B,1,H,W) of the mode the authors' code finds on blurred ``bl``."""
    D = bl.shape[1]
    peak = bl.argmax(1, keepdim=True)
    inf = torch.full_like(bl[:, :1], float("inf"))
    left_nb = torch.cat([inf, bl[:, :-1]], 1)
    right_nb = torch.cat([bl[:, 1:], -inf], 1)
    c_l = bl < left_nb
    c_l[:, 0] = True
    c_r = right_nb > bl
    c_r[:, D - 1] = True
    lo = _last_at_or_before(c_l, peak)
    hi = _first_at_or_after(c_r, peak)
    asym = (2 * peak - lo - hi).abs() >= 3
    half = torch.minimum(hi - peak, peak - lo)
    return torch.where(asym, peak - half, lo), torch.where(asym, peak + half, hi)


def dme(p: torch.Tensor, *, variant: str = "paper") -> torch.Tensor:
    r"""Dominant-modal estimator: expectation over the mode with the most probability.

    ``variant="paper"`` (the paper's definition): the distribution is split into all
    its modes at its local minima. A minimum is a plateau entered by a strict
    descent and left by a strict ascent. The SME walks of the two modes around it
    (downhill from each peak, over equal values) both reach the plateau; it goes to
    the mode with the higher peak, the left one when the peaks are equal (as the
    authors' code gives shared bins to the mode it finds first). So the estimate of
    a mirrored ``p`` is mirrored too, unless peaks tie. Leading and trailing flat runs
    never split. The mode with the largest total probability is
    kept; on an exact tie the mode containing the global argmax (first index) wins if
    it is among the tied ones, else the tied mode of lowest ``d``. Its probabilities
    are renormalised and their expectation returned.

    ``variant="reference"`` (the authors' dominant-modal estimator, ADL's
    ``disparity_estimator.py``): modes are found on a copy of ``p`` blurred along D,
    ``bl(d) = p(d-2) + ... + p(d+2)`` with zero padding. (The authors divide by 5; the
    scale changes no comparison in exact arithmetic, and a sum of values on a common
    binary grid is exact, so on such inputs every tie below is a true tie.) A mode of
    a blurred vector ``v`` is found as follows:

    * ``peak`` = argmax of ``v``, the **first** index on ties (as ``torch.argmax``);
    * ``r`` = the last index before the first strict increase right of the peak
      (``D - 1`` if none): ``d + 1`` joins while ``v(d+1) <= v(d)``;
    * ``l`` = the last index at or left of the peak whose value is strictly below its
      left neighbour (``0`` if none): ``d - 1`` joins while ``v(d-1) <= v(d)``;
    * if ``|2 peak - l - r| >= 3`` the mode is ``[peak - q, peak + q]`` with
      ``q = min(r - peak, peak - l)``, else ``[l, r]``.

    Mode 1 is the mode of ``bl``; ``y = p`` inside mode 1, 0 elsewhere. Mode 2 is the
    mode of ``bl`` with mode 1's bins set to 0; its interval may reach over those
    zeroed bins, and ``z = p - y`` (``p`` outside mode 1) restricted to mode 2, so no
    bin counts in both. ``y`` is kept if ``sum(y) >= sum(z)`` (ties: mode 1), else
    ``z``; it is renormalised and its expectation returned. (The authors pad the
    differences with ones, which equals the ``0`` / ``D - 1`` defaults above whenever
    the blurred means are below 1, i.e. for any ``p`` summing to less than 5.)

    Parameters
    ----------
    p : tensor (B, D, H, W)
        Probabilities.
    variant : {"paper", "reference"}

    Returns
    -------
    tensor (B, H, W)
        Disparity in pixels.

    Examples
    --------
    >>> p = torch.tensor([0.0, 0.3, 0.0, 0.0, 0.2, 0.25, 0.25]).view(1, 7, 1, 1)
    >>> round(dme(p).item(), 4)  # the mode d=2..6 (0.7) beats the sharper peak at d=1 (0.3)
    5.0714
    """
    if variant not in ("paper", "reference"):
        raise ValueError(f"variant must be 'paper' or 'reference', got {variant!r}")
    dtype = p.dtype if isinstance(p, torch.Tensor) else None
    q = _check_p(p)
    d = _index(q)
    if variant == "paper":
        seg = _paper_segments(q)
        mass = torch.zeros_like(q).scatter_add_(1, seg, q)
        top = mass.amax(1, keepdim=True)
        is_max = mass == top
        seg_a = seg.gather(1, q.argmax(1, keepdim=True))
        first_max = is_max.to(torch.uint8).argmax(1, keepdim=True)
        chosen = torch.where(is_max.gather(1, seg_a), seg_a, first_max)
        return _masked_expectation(q, seg == chosen).to(dtype)
    bl = _box5(q)
    lo1, hi1 = _reference_mode(bl)
    in1 = (d >= lo1) & (d <= hi1)
    lo2, hi2 = _reference_mode(torch.where(in1, torch.zeros_like(bl), bl))
    # mode 2's interval may reach back over mode 1's zeroed bins; the authors' z is
    # p - y (p outside mode 1) restricted to it, so those bins never count twice
    in2 = (d >= lo2) & (d <= hi2) & ~in1
    zero = torch.zeros((), dtype=q.dtype, device=q.device)
    m1 = torch.where(in1, q, zero).sum(1, keepdim=True)
    m2 = torch.where(in2, q, zero).sum(1, keepdim=True)
    inside = torch.where(m1 >= m2, in1, in2)
    return _masked_expectation(q, inside).to(dtype)
