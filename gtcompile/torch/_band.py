"""The torch implementation of the ADL loss's band cross-entropy (any device, and
``torch.compile``), differentiated by autograd."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from gtcompile.torch._common import PROB_EPS


def _per_pixel_torch(x, gt, valid, modes, weight, b, radius, from_logits):
    """Same numbers as the numba kernel with plain torch ops (autograd backward).

    Eager: one entry per valid non-kept pixel (its own ground truth, found with
    ``nonzero``) plus one per stored mode (weight 0 where its pixel is invalid).
    While compiling every shape must follow the inputs' shapes (``nonzero`` is a
    graph break), so every pixel gets an entry, of weight 0 unless it is valid and
    not kept: the same sums, with band work for invalid pixels too (about 2x slower
    than compacting on a KITTI-like map with 30% valid pixels, the same when dense).
    """
    B, D, H, W = x.shape
    dev, ct = x.device, x.dtype
    N = B * H * W
    vflat = valid.reshape(-1)
    zero = torch.zeros((), dtype=ct, device=dev)
    plain = vflat
    if modes is not None:
        kept = torch.zeros(N, dtype=torch.bool, device=dev).index_fill(0, modes.index, True)
        plain = vflat & ~kept
    if torch.compiler.is_compiling():
        pix = torch.arange(N, device=dev)
        mu = torch.where(plain, gt.reshape(-1).to(ct), zero)
        wt = plain.to(ct)
    else:
        pix = torch.nonzero(plain).squeeze(1)
        mu = gt.reshape(-1)[pix].to(ct)
        wt = torch.ones_like(mu)
    if modes is not None:
        mpix = modes.index[modes.mode_pixel]
        keep = vflat[mpix]
        pix = torch.cat([pix, mpix])
        mu = torch.cat([mu, torch.where(keep, modes.mu.to(ct), zero)])
        wt = torch.cat([wt, torch.where(keep, weight.to(ct), zero)])
    mu = mu.clamp(0.0, D - 1.0)
    k = torch.floor(mu).clamp(max=D - 1)
    f = mu - k
    el, er = torch.exp(-f / b), torch.exp(-(1.0 - f) / b)
    one_m_r = -math.expm1(-1.0 / b)
    z = (el * -torch.expm1(-(k + 1.0) / b) + er * -torch.expm1(-(D - 1.0 - k) / b)) / one_m_r
    j = torch.arange(-radius, radius + 2, device=dev, dtype=ct)
    d = k[:, None] + j[None, :]  # (E, 2R+2)
    use = (d >= 0) & (d <= D - 1) & (wt > 0)[:, None]
    q = wt[:, None] * torch.exp(-(d - mu[:, None]).abs() / b) / z[:, None]
    dc = d.clamp(0, D - 1).to(torch.int64)
    bidx, hw = pix // (H * W), pix % (H * W)
    flat = (bidx * (D * H * W) + hw)[:, None] + dc * (H * W)
    if from_logits:
        vals = F.log_softmax(x, dim=1).reshape(-1)[flat]
    else:
        vals = torch.log(x.reshape(-1)[flat] + PROB_EPS)
    per = -torch.where(use, q * vals, zero).sum(1)
    out = torch.zeros(N, dtype=ct, device=dev).index_add(0, pix, per)
    return out.reshape(B, H, W)
