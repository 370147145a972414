"""Batching mode tables for training: :func:`collate_modes` and :class:`ModeBatch`.

A :class:`ModeBatch` is the flat (CSR-like) layout of :class:`~gtcompile.ModeTable`
lifted to a batch of ``B`` same-sized crops. Pixel numbers run over the whole batch,
``n = b * H * W + y * W + x``, so the loss consumes a batch with a handful of vector
operations and no Python loop over pixels or samples.

Only *kept* pixels are stored. A valid pixel absent from the batch is uni-modal at
its own ground truth (weight 1, ``mu = gt``); which pixels are valid is decided by
the loss from the ground truth it is given (``0 < gt < D``).

Nothing in a batch depends on ``alpha``: the loss derives the mixture weights from
the counts with the rule of :attr:`ModeBatch.semantics` each time it is called.
"""
from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from gtcompile.table import SEMANTICS, ModeTable

__all__ = ["ModeBatch", "collate_modes", "mode_weights_torch"]

_FIELDS = ("index", "offsets", "mode_pixel", "mu", "count", "valid")


class ModeBatch:
    """Mode tables of a batch of ``B`` crops of size ``H x W``, as flat tensors.

    Build it with :func:`collate_modes`; the constructor only stores what it is given
    (``check=True`` validates the invariants, vectorised).

    Attributes
    ----------
    index : int64 tensor (P,)
        Batch pixel number ``b * H * W + y * W + x`` of each kept pixel, strictly
        ascending.
    offsets : int64 tensor (P+1,)
        Modes of kept pixel ``i`` are entries ``offsets[i]:offsets[i+1]``.
    mode_pixel : int64 tensor (M,)
        Kept-pixel number (``0..P-1``) of each mode entry (the inverse of ``offsets``).
    mu : float32 tensor (M,)
        Mode means in pixels of disparity; a pixel's first mode is its own ground truth.
    count : int32 tensor (M,)
        Cluster sizes (number of window disparities in each mode).
    valid : bool tensor (B, H, W)
        The tables' valid masks (the loss decides validity from ``gt``; this mask
        is kept for statistics and inspection).
    shape : (B, H, W)
    semantics : {"dbscan", "reference"}
        Weight rule of the tables (see :func:`gtcompile.table.mode_weights`).

    Notes
    -----
    :meth:`to` and :meth:`pin_memory` return new batches, so a ``ModeBatch`` can be a
    value of the dict a ``DataLoader`` ``collate_fn`` returns: the loader's
    ``pin_memory=True`` calls :meth:`pin_memory`. Batches pickle (worker queues).
    """

    __slots__ = _FIELDS + ("shape", "semantics")

    def __init__(self, index, offsets, mode_pixel, mu, count, valid, *, semantics: str,
                 check: bool = True):
        self.index = index
        self.offsets = offsets
        self.mode_pixel = mode_pixel
        self.mu = mu
        self.count = count
        self.valid = valid
        self.shape = tuple(int(s) for s in valid.shape)
        if semantics not in SEMANTICS:
            raise ValueError(f"semantics must be one of {SEMANTICS}, got {semantics!r}")
        self.semantics = semantics
        if check:
            self.check()

    # ------------------------------------------------------------------ basics
    @property
    def device(self) -> torch.device:
        return self.mu.device

    @property
    def num_kept(self) -> int:
        """Number of kept (multi-modal or otherwise non-plain) pixels P."""
        return int(self.index.shape[0])

    @property
    def num_mode_entries(self) -> int:
        """Total number of stored modes M."""
        return int(self.mu.shape[0])

    def __len__(self) -> int:
        return self.shape[0]

    def check(self) -> None:
        """Raise ``ValueError`` if the tensors break an invariant."""
        if len(self.shape) != 3:
            raise ValueError(f"valid must have shape (B, H, W), got {self.shape}")
        P, M = self.index.shape[0], self.mu.shape[0]
        B, H, W = self.shape
        if self.index.dtype != torch.int64 or self.offsets.dtype != torch.int64 \
                or self.mode_pixel.dtype != torch.int64:
            raise ValueError("index, offsets and mode_pixel must be int64 tensors")
        if self.mu.dtype != torch.float32:
            raise ValueError(f"mu must be float32, got {self.mu.dtype}")
        if self.valid.dtype != torch.bool:
            raise ValueError(f"valid must be bool, got {self.valid.dtype}")
        if tuple(self.offsets.shape) != (P + 1,):
            raise ValueError(f"offsets must have shape (P+1,) = ({P + 1},), "
                             f"got {tuple(self.offsets.shape)}")
        if tuple(self.mode_pixel.shape) != (M,) or tuple(self.count.shape) != (M,):
            raise ValueError(f"mode_pixel, mu and count must all have shape (M,) = ({M},)")
        if int(self.offsets[0]) != 0 or int(self.offsets[-1]) != M:
            raise ValueError(f"offsets must run from 0 to M={M}")
        if P:
            k = torch.diff(self.offsets)
            if bool((k < 1).any()):
                raise ValueError("every kept pixel must have at least one mode")
            if bool((torch.diff(self.index) <= 0).any()):
                raise ValueError("index must be strictly ascending")
            if int(self.index[0]) < 0 or int(self.index[-1]) >= B * H * W:
                raise ValueError(f"index out of range for shape {self.shape}")
            expect = torch.repeat_interleave(torch.arange(P, device=k.device), k)
            if not torch.equal(expect, self.mode_pixel):
                raise ValueError("mode_pixel does not match offsets")

    # ----------------------------------------------------------- transfers
    def _map(self, fn) -> "ModeBatch":
        return ModeBatch(*(fn(getattr(self, f)) for f in _FIELDS),
                         semantics=self.semantics, check=False)

    def to(self, device, non_blocking: bool = False) -> "ModeBatch":
        """All tensors on ``device`` (one call; a no-op copy-free batch if already there)."""
        return self._map(lambda t: t.to(device, non_blocking=non_blocking))

    def cpu(self) -> "ModeBatch":
        return self.to("cpu")

    def pin_memory(self, device=None) -> "ModeBatch":
        """A batch whose tensors live in page-locked memory (what ``DataLoader`` calls)."""
        if device is None:
            return self._map(lambda t: t.pin_memory())
        return self._map(lambda t: t.pin_memory(device))

    def is_pinned(self) -> bool:
        return all(getattr(self, f).is_pinned() for f in _FIELDS)

    # ------------------------------------------------------------- queries
    def num_modes(self) -> torch.Tensor:
        """``(B, H, W)`` int64: 0 where the tables are invalid, 1 uni-modal, K otherwise."""
        out = self.valid.to(torch.int64).reshape(-1).clone()
        out[self.index] = torch.diff(self.offsets)
        return out.reshape(self.shape)

    def weights(self, alpha: float = 0.8) -> torch.Tensor:
        """Mixture weight of every mode entry, float32 ``(M,)``, on the batch's device."""
        return mode_weights_torch(self.count, self.offsets, self.mode_pixel,
                                  self.semantics, alpha=alpha)

    def __repr__(self) -> str:
        B, H, W = self.shape
        return (f"ModeBatch(B={B}, {H}x{W}, kept={self.num_kept}, modes={self.num_mode_entries}, "
                f"semantics={self.semantics!r}, device={self.device})")


def collate_modes(tables: Sequence[ModeTable]) -> ModeBatch:
    """Stack the mode tables of a batch of same-sized crops into one :class:`ModeBatch`.

    Parameters
    ----------
    tables : sequence of ModeTable
        One table per sample, all of shape ``(H, W)`` and of the same semantics.

    Returns
    -------
    ModeBatch
        CPU tensors; ``shape == (len(tables), H, W)``.

    Raises
    ------
    TypeError
        If an element is not a :class:`~gtcompile.ModeTable`.
    ValueError
        If ``tables`` is empty, or shapes or semantics differ (the message names both).

    Examples
    --------
    >>> import numpy as np
    >>> from gtcompile import ModeTable, TableParams
    >>> t = ModeTable.from_pixels(np.ones((4, 6), bool), {(1, 2): ([5.0, 9.0], [6, 3])},
    ...                           TableParams())
    >>> batch = collate_modes([t, t])
    >>> batch.shape, batch.index.tolist()
    ((2, 4, 6), [8, 32])
    """
    tables = list(tables)
    if not tables:
        raise ValueError("collate_modes needs at least one table, got an empty sequence")
    for i, t in enumerate(tables):
        if not isinstance(t, ModeTable):
            raise TypeError(f"tables[{i}] must be a ModeTable, got {type(t).__name__}")
    H, W = tables[0].shape
    sem = tables[0].semantics
    for i, t in enumerate(tables[1:], start=1):
        if t.shape != (H, W):
            raise ValueError(f"tables[{i}] has shape {t.shape}, expected {(H, W)} "
                             f"like tables[0]; crops of a batch must share one size")
        if t.semantics != sem:
            raise ValueError(f"tables[{i}] has semantics {t.semantics!r}, tables[0] has "
                             f"{sem!r}; a batch needs one weight rule")
    for i, t in enumerate(tables):
        if t.num_kept and np.isnan(t.mu[t.offsets[:-1]]).any():
            raise ValueError(f"tables[{i}] has no mode-1 means (a table read from a store "
                             f"without its ground truth): read it with "
                             f"store.read(key, crop=..., disparity=gt) or use "
                             f"table.with_disparity(gt)")
    index = np.concatenate([t.index + b * H * W for b, t in enumerate(tables)])
    kps = np.concatenate([t.k for t in tables])
    offsets = np.zeros(kps.shape[0] + 1, np.int64)
    np.cumsum(kps, out=offsets[1:])
    mu = np.concatenate([t.mu for t in tables])
    count = np.concatenate([t.count for t in tables]).astype(np.int32)
    valid = np.stack([t.valid for t in tables])
    mode_pixel = np.repeat(np.arange(kps.shape[0], dtype=np.int64), kps)
    return ModeBatch(torch.from_numpy(index.astype(np.int64)), torch.from_numpy(offsets),
                     torch.from_numpy(mode_pixel), torch.from_numpy(mu.astype(np.float32)),
                     torch.from_numpy(count), torch.from_numpy(valid),
                     semantics=sem, check=False)


def mode_weights_torch(count: torch.Tensor, offsets: torch.Tensor, mode_pixel: torch.Tensor,
                       semantics: str, *, alpha: float = 0.8) -> torch.Tensor:
    """Torch twin of :func:`gtcompile.table.mode_weights` (same rule, same float32 result).

    Parameters
    ----------
    count : integer tensor (M,)
        Cluster sizes.
    offsets : int64 tensor (P+1,)
        Mode ranges of the kept pixels.
    mode_pixel : int64 tensor (M,)
        Kept-pixel number of each mode entry.
    semantics : {"dbscan", "reference"}
    alpha : float in [0, 1]
        Weight of the centre pixel.

    Returns
    -------
    float32 tensor (M,)
        Computed in float64 on ``count``'s device, then rounded, like the numpy rule.
    """
    alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha!r}")
    if semantics not in SEMANTICS:
        raise ValueError(f"semantics must be one of {SEMANTICS}, got {semantics!r}")
    c = count.to(torch.float64)
    M = c.shape[0]
    if M == 0:
        return torch.zeros(0, dtype=torch.float32, device=c.device)
    P = offsets.shape[0] - 1
    first = offsets[:-1]
    total = torch.zeros(P, dtype=torch.float64, device=c.device).index_add_(0, mode_pixel, c)
    total_m = total[mode_pixel]
    is_first = torch.zeros(M, dtype=torch.bool, device=c.device)
    is_first[first] = True
    if semantics == "dbscan":
        denom = total_m - 1.0
        single = denom <= 0
        safe = torch.where(single, torch.ones_like(denom), denom)
        w = c * (1.0 - alpha) / safe
        w = torch.where(is_first, alpha + (c - 1.0) * (1.0 - alpha) / safe, w)
        w = torch.where(is_first & single, torch.ones_like(w), w)
    else:
        denom = torch.clamp(total_m - 1.0, min=1.0)
        w = (1.0 - alpha) * c / denom
        w = torch.where(is_first, w + alpha - (1.0 - alpha) / denom, w)
        s = torch.zeros(P, dtype=torch.float64, device=c.device).index_add_(0, mode_pixel, w)
        w = w / torch.clamp(s, min=1.0)[mode_pixel]
    return w.to(torch.float32)
