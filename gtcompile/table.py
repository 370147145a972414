"""The in-memory mode table: the unit that the kernel produces, the store keeps and
the loss consumes.

A :class:`ModeTable` describes, for one disparity map of shape ``(H, W)``, the
multi-modal ground-truth target of every valid pixel. It is *sparse*: a pixel whose
target is exactly the uni-modal Laplacian at its own ground truth ("plain" pixel)
costs no mode storage; every other valid pixel ("kept" pixel) keeps its modes
(mean ``mu`` and cluster size ``count``), mode 1 first.

Flat (CSR-like) representation, consumed without Python loops over pixels:

``index``   int64 ``(P,)``   flat pixel index ``y * W + x`` of each kept pixel, strictly
                              ascending (row-major), every one a valid pixel.
``offsets`` int64 ``(P+1,)`` modes of kept pixel ``i`` are ``offsets[i]:offsets[i+1]``;
                              ``offsets[0] == 0`` and each pixel has >= 1 mode.
``mu``      float32 ``(M,)`` mode means in pixels of disparity; the first mode of a
                              pixel is the centre's own disparity.
``count``   uint16 ``(M,)``  cluster sizes (how many window disparities the mode holds).
``valid``   bool ``(H, W)``  which pixels have valid ground truth.

Weights are not stored: :meth:`ModeTable.weights` derives them from the counts for
any ``alpha`` chosen later, with the rule of the table's ``semantics``.
"""
from __future__ import annotations

import operator
from typing import Any, Mapping, NamedTuple

from gtcompile.lazy import on_first_use
from gtcompile.params import SEMANTICS, TableParams  # noqa: F401  (re-exported)

np = on_first_use("numpy", globals(), "np")

__all__ = ["ModeTable", "TableParams", "TableTally", "RowModes", "tally_table", "FORMAT_VERSION",
           "SEMANTICS", "concat_ranges", "as_disparity"]

#: Version of the table layout (and of the on-disk format that stores it).
FORMAT_VERSION = "4.0"


class TableTally(NamedTuple):
    """What encoding a table (``gtcompile.store``) and a build's statistics need to know
    about it beyond its arrays: made while the table is written, by the clustering
    kernel (:func:`gtcompile.cluster.window_modes_tallied`), or afterwards from the
    arrays by :func:`tally_table`.

    ``row_ptr``: int64 ``(H + 1,)``, kept pixels before each row (``index`` positions);
    ``k_max``: most modes of any kept pixel (0: none kept); ``k_ge``: how many kept
    pixels have >= 2, >= 3 and >= 4 modes; ``count_max``: largest cluster size (0: no
    modes).
    """

    row_ptr: Any
    k_max: int
    k_ge: tuple
    count_max: int


class RowModes(NamedTuple):
    """A map's modes as the clustering's row pass left them, before they are compacted
    into a :class:`ModeTable` (what a build encodes for a store, skipping the copy;
    ``gtcompile.store.encode_sample`` takes either). The same modes as the table
    :func:`gtcompile.cluster.window_modes` returns for the map, held per row:

    ``valid`` bool ``(H, W)``; row ``y``'s kept pixels are the ``tally.row_ptr[y+1] -
    tally.row_ptr[y]`` entries of ``pix_x`` (int32 column) and ``pix_k`` (int32 modes
    per pixel) from ``row_pb[y]``, in ascending column order, and their modes (mode 1
    first, pixel after pixel) the ``mode_ptr[y+1] - mode_ptr[y]`` entries of ``mu``
    (float32) and ``count`` (uint16) from ``row_mb[y]``. ``mode_ptr`` int64 ``(H + 1,)``:
    mode entries before each row. The buffers may hold other data between rows, and
    are views of the clustering thread's scratch: valid until that thread clusters
    again.
    """

    valid: Any
    pix_x: Any
    pix_k: Any
    mu: Any
    count: Any
    row_pb: Any
    row_mb: Any
    mode_ptr: Any
    tally: TableTally
    params: TableParams

    @property
    def shape(self) -> tuple:
        return tuple(self.valid.shape)


def tally_table(table: "ModeTable") -> TableTally:
    """The :class:`TableTally` of ``table``, from its arrays (a few numpy passes). On
    the way it checks what an encoder reads unchecked: ``ValueError`` unless the index
    is strictly ascending within the image, there is one count per mean, and the
    offsets run from 0 to the number of modes in steps >= 1."""
    H, W = table.shape
    P, M = table.num_kept, table.num_mode_entries
    index, offsets = table.index, table.offsets
    if P and (index[0] < 0 or index[-1] >= H * W or not (index[1:] > index[:-1]).all()):
        raise ValueError("table index is not ascending within the image (not a valid table)")
    if table.count.shape != (M,):
        raise ValueError(f"table has {M} means but {table.count.shape[0]} counts "
                         f"(not a valid table)")
    k = table.k  # modes per kept pixel
    if offsets.shape != (P + 1,) or offsets[0] != 0 or offsets[-1] != M or (
            P and int(k.min()) < 1):
        raise ValueError("table offsets do not run from 0 to the number of modes in steps "
                         ">= 1 (not a valid table)")
    row_ptr = np.searchsorted(index, np.arange(H + 1, dtype=np.int64) * W)
    # three compares: np.bincount on top of np.minimum costs ~3x as much
    k_ge = tuple(int(np.count_nonzero(k >= j)) for j in (2, 3, 4))
    return TableTally(row_ptr, int(k.max()) if P else 0, k_ge,
                      int(table.count.max()) if M else 0)


def as_disparity(disparity) -> np.ndarray:
    """``disparity`` as a 2-D array of real numbers (integer or float dtype), else
    ``ValueError``: a bool, complex, object or string array is never cast into one
    (a complex map would silently lose its imaginary part)."""
    d = np.asarray(disparity)
    if d.ndim != 2:
        raise ValueError(f"disparity must be 2-D (H, W), got shape {d.shape}")
    if not (np.issubdtype(d.dtype, np.integer) or np.issubdtype(d.dtype, np.floating)):
        raise ValueError(f"disparity must be real numbers (an integer or float dtype), got "
                         f"dtype {d.dtype}")
    return d


def concat_ranges(starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Concatenate ``arange(s, e)`` for each pair, vectorised (int64)."""
    starts = np.asarray(starts, dtype=np.int64)
    ends = np.asarray(ends, dtype=np.int64)
    lengths = ends - starts
    keep = lengths > 0
    starts, lengths = starts[keep], lengths[keep]
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    # position within output minus position within its range gives the run start
    run_first = np.cumsum(lengths) - lengths
    out = np.arange(total, dtype=np.int64)
    out += np.repeat(starts - run_first, lengths)
    return out


class ModeTable:
    """Sparse table of window modes for one disparity map (see module docstring).

    Parameters
    ----------
    valid : bool array (H, W)
    index, offsets, mu, count : flat arrays (see module docstring)
    params : TableParams
    disparity : float32 array (H, W), optional
        The ground truth the table was built from. Only used to report the single
        mode of plain pixels in :meth:`modes` and :meth:`to_dense`; never stored.
    check : bool
        Validate the invariants (cheap, vectorised). Readers of untrusted data keep
        it on; the kernel, which produces valid tables by construction, turns it off.
    """

    __slots__ = ("valid", "index", "offsets", "mu", "count", "params", "disparity")

    def __init__(self, valid, index, offsets, mu, count, params: TableParams,
                 disparity=None, *, check: bool = True):
        self.valid = np.ascontiguousarray(valid, dtype=bool)
        self.index = np.ascontiguousarray(index, dtype=np.int64)
        self.offsets = np.ascontiguousarray(offsets, dtype=np.int64)
        self.mu = np.ascontiguousarray(mu, dtype=np.float32)
        self.count = np.ascontiguousarray(count, dtype=np.uint16)
        if not isinstance(params, TableParams):
            params = TableParams.from_dict(params)
        self.params = params
        self.disparity = (None if disparity is None
                          else as_disparity(disparity).astype(np.float32, copy=False))
        if check:
            self.check()

    # ------------------------------------------------------------------ basics
    @property
    def shape(self) -> tuple[int, int]:
        return self.valid.shape  # type: ignore[return-value]

    @property
    def num_kept(self) -> int:
        """Number of kept (non-plain) pixels P."""
        return int(self.index.shape[0])

    @property
    def num_mode_entries(self) -> int:
        """Total number of stored modes M."""
        return int(self.mu.shape[0])

    @property
    def k(self) -> np.ndarray:
        """Number of modes of each kept pixel, int64 ``(P,)``."""
        return np.diff(self.offsets)

    @property
    def kmax(self) -> int:
        """Largest number of modes of any pixel (1 if no pixel is kept)."""
        return int(self.k.max()) if self.num_kept else 1

    @property
    def semantics(self) -> str:
        return self.params.semantics

    def check(self) -> None:
        """Raise ``ValueError`` if the flat arrays break an invariant."""
        if self.valid.ndim != 2:
            raise ValueError(f"valid must be 2-D (H, W), got shape {self.valid.shape}")
        H, W = self.valid.shape
        P = self.index.shape[0]
        if self.index.ndim != 1 or self.offsets.shape != (P + 1,):
            raise ValueError(
                f"offsets must have shape (P+1,) = ({P + 1},), got {self.offsets.shape}")
        if self.mu.ndim != 1 or self.mu.shape != self.count.shape:
            raise ValueError(f"mu and count must be 1-D of equal length, got "
                             f"{self.mu.shape} and {self.count.shape}")
        if self.offsets[0] != 0 or self.offsets[-1] != self.mu.shape[0]:
            raise ValueError(f"offsets must run from 0 to M={self.mu.shape[0]}, got "
                             f"{self.offsets[0]}..{self.offsets[-1]}")
        if P:
            if np.any(np.diff(self.offsets) < 1):
                raise ValueError("every kept pixel must have at least one mode")
            if np.any(np.diff(self.index) <= 0):
                raise ValueError("index must be strictly ascending")
            if self.index[0] < 0 or self.index[-1] >= H * W:
                raise ValueError(f"index out of range for shape {(H, W)}")
            if not self.valid.reshape(-1)[self.index].all():
                raise ValueError("every kept pixel must be a valid pixel")
        if self.disparity is not None and self.disparity.shape != (H, W):
            raise ValueError(f"disparity must have shape {(H, W)}, got {self.disparity.shape}")

    # --------------------------------------------------------------- queries
    def num_modes(self) -> np.ndarray:
        """``(H, W)`` uint8: 0 invalid, 1 uni-modal, K otherwise (clipped at 255)."""
        out = self.valid.astype(np.uint8)
        flat = out.reshape(-1)
        flat[self.index] = np.minimum(self.k, 255).astype(np.uint8)
        return out

    def modes(self, y: int, x: int) -> tuple[np.ndarray, np.ndarray]:
        """Modes of pixel ``(y, x)``: ``(mu float32 (K,), count uint16 (K,))``, mode 1 first.

        A plain pixel gives one mode at its own disparity (NaN when the table carries
        no disparity) with count 0 (= not kept); an invalid pixel gives empty arrays.
        """
        H, W = self.shape
        if not (0 <= y < H and 0 <= x < W):
            raise IndexError(f"pixel ({y}, {x}) outside table of shape {(H, W)}")
        if not self.valid[y, x]:
            return np.zeros(0, np.float32), np.zeros(0, np.uint16)
        flat = y * W + x
        i = int(np.searchsorted(self.index, flat))
        if i < self.num_kept and self.index[i] == flat:
            a, b = self.offsets[i], self.offsets[i + 1]
            return self.mu[a:b].copy(), self.count[a:b].copy()
        d = np.nan if self.disparity is None else self.disparity[y, x]
        return np.array([d], np.float32), np.zeros(1, np.uint16)

    def mode_pixel(self) -> np.ndarray:
        """Kept-pixel number (0..P-1) of every mode entry, int64 ``(M,)``."""
        return np.repeat(np.arange(self.num_kept, dtype=np.int64), self.k)

    def mode_rank(self) -> np.ndarray:
        """Rank of every mode entry within its pixel (0 = mode 1), int64 ``(M,)``."""
        M = self.num_mode_entries
        return np.arange(M, dtype=np.int64) - np.repeat(self.offsets[:-1], self.k)

    def weights(self, alpha: float = 0.8) -> np.ndarray:
        """Mixture weight of every mode entry, float32 ``(M,)``, for this ``alpha``.

        ``dbscan``: ``N = sum_k c_k``; ``w_1 = a + (c_1 - 1)(1 - a)/(N - 1)``,
        ``w_k = c_k (1 - a)/(N - 1)``; ``N = 1`` gives ``w_1 = 1``.

        ``reference``: ``M = sum_k c_k``, ``D = max(M - 1, 1)``; ``w_k = (1 - a) c_k / D``,
        then ``w_1 += a - (1 - a)/D``, then all divided by ``max(sum_k w_k, 1)``.
        """
        return mode_weights(self.count, self.offsets, self.params.semantics, alpha)

    # ------------------------------------------------------------- transforms
    def crop(self, y0: int, y1: int, x0: int, x1: int) -> "ModeTable":
        """The table of the sub-image ``[y0:y1, x0:x1]`` (half-open, clipped to the image).

        Exact for tables built on the full image: the modes of a pixel depend on its
        full-image window, which the crop keeps.
        """
        H, W = self.shape
        try:  # integers only: a crop of 0.5 is a mistake, not a row
            y0, y1, x0, x1 = (operator.index(v) for v in (y0, y1, x0, x1))
        except TypeError:
            raise ValueError(f"crop must be integers, got ({y0!r}, {y1!r}, {x0!r}, "
                             f"{x1!r})") from None
        y0, y1 = max(0, y0), min(H, y1)
        x0, x1 = max(0, x0), min(W, x1)
        if y1 < y0 or x1 < x0:
            raise ValueError(f"empty or inverted crop ({y0}, {y1}, {x0}, {x1})")
        rows = np.arange(y0, y1, dtype=np.int64)
        lo = np.searchsorted(self.index, rows * W + x0)
        hi = np.searchsorted(self.index, rows * W + x1)
        sel = concat_ranges(lo, hi)
        idx = self.index[sel]
        ny, nx = idx // W - y0, idx % W - x0
        starts, ends = self.offsets[sel], self.offsets[sel + 1]
        msel = concat_ranges(starts, ends)
        offsets = np.zeros(sel.shape[0] + 1, np.int64)
        np.cumsum(ends - starts, out=offsets[1:])
        disp = None if self.disparity is None else self.disparity[y0:y1, x0:x1]
        return ModeTable(self.valid[y0:y1, x0:x1], ny * (x1 - x0) + nx, offsets,
                         self.mu[msel], self.count[msel], self.params, disp, check=False)

    def flip_lr(self) -> "ModeTable":
        """The table mirrored left-right (column ``x`` becomes ``W - 1 - x``).

        For ``min_pts = 1`` the clusters of a window do not depend on the order of
        its values, so this equals the table of the mirrored disparity map exactly
        in the ``dbscan`` semantics (the reflect padding of ``reference`` is
        symmetric too, up to float32 rounding of its member means). Used for the
        horizontal flip augmentation, which takes the *other* view's table.
        """
        H, W = self.shape
        y, x = np.divmod(self.index, W) if W else (self.index, self.index)
        new = y * W + (W - 1 - x)
        # rows stay in place; within a row the order reverses: sort back ascending
        order = np.argsort(new, kind="stable")
        starts, ends = self.offsets[:-1][order], self.offsets[1:][order]
        msel = concat_ranges(starts, ends)
        offsets = np.zeros(self.num_kept + 1, np.int64)
        np.cumsum(ends - starts, out=offsets[1:])
        disp = None if self.disparity is None else self.disparity[:, ::-1]
        return ModeTable(self.valid[:, ::-1], new[order], offsets, self.mu[msel],
                         self.count[msel], self.params, disp, check=False)

    def to_dense(self, alpha: float = 0.8, kmax: int | None = None) -> dict[str, np.ndarray]:
        """Padded dense export for users without torch.

        Returns ``mu`` float32 ``(H, W, K)`` (NaN padding), ``count`` uint16 ``(H, W, K)``
        (0 padding), ``weight`` float32 ``(H, W, K)`` (0 padding) and ``num_modes``
        uint8 ``(H, W)``. Plain pixels get ``mu[..., 0]`` = their disparity (NaN if the
        table carries none), count 0 and weight 1. ``K = kmax or self.kmax``; a
        smaller ``kmax`` than needed raises ``ValueError``.
        """
        H, W = self.shape
        K = self.kmax if kmax is None else int(kmax)
        if K < self.kmax:
            raise ValueError(f"kmax={K} is smaller than the table's largest K={self.kmax}")
        mu = np.full((H * W, K), np.nan, np.float32)
        count = np.zeros((H * W, K), np.uint16)
        weight = np.zeros((H * W, K), np.float32)
        vflat = self.valid.reshape(-1)
        if self.disparity is not None:
            mu[vflat, 0] = self.disparity.reshape(-1)[vflat]
        weight[vflat, 0] = 1.0
        weight[self.index, 0] = 0.0
        pix = self.index[self.mode_pixel()]
        rank = self.mode_rank()
        mu[pix, rank] = self.mu
        count[pix, rank] = self.count
        weight[pix, rank] = self.weights(alpha)
        return {
            "mu": mu.reshape(H, W, K),
            "count": count.reshape(H, W, K),
            "weight": weight.reshape(H, W, K),
            "num_modes": self.num_modes(),
        }

    def with_disparity(self, disparity) -> "ModeTable":
        """A copy that carries ``disparity`` (for :meth:`modes` / :meth:`to_dense`).

        Mode-1 means that are NaN -- a table read from a store without its ground
        truth, since the store does not repeat it -- are set to ``disparity`` there.
        """
        mu = self.mu
        d = None
        if disparity is not None:
            d = as_disparity(disparity).astype(np.float32, copy=False)
            if d.shape != self.shape:
                raise ValueError(f"disparity must have shape {self.shape}, got {d.shape}")
        if d is not None and self.num_kept:
            first = self.offsets[:-1]
            missing = np.isnan(mu[first])
            if missing.any():
                mu = mu.copy()
                mu[first[missing]] = d.reshape(-1)[self.index[missing]]
        return ModeTable(self.valid, self.index, self.offsets, mu, self.count,
                         self.params, d, check=False)  # d: checked and cast once

    # -------------------------------------------------------------- builders
    @classmethod
    def empty(cls, valid, params: TableParams) -> "ModeTable":
        """A table with no kept pixel (every valid pixel plain)."""
        return cls(valid, np.zeros(0, np.int64), np.zeros(1, np.int64),
                   np.zeros(0, np.float32), np.zeros(0, np.uint16), params)

    @classmethod
    def from_pixels(cls, valid, pixel_modes: Mapping[tuple[int, int], tuple[Any, Any]],
                    params: TableParams, disparity=None) -> "ModeTable":
        """Build from ``{(y, x): (mu_list, count_list)}`` for the kept pixels (slow;
        for oracles, tests and hand-made tables)."""
        valid = np.asarray(valid, dtype=bool)
        if valid.ndim != 2:
            raise ValueError(f"valid must be 2-D, got shape {valid.shape}")
        H, W = valid.shape
        for (y, x), (_, c) in pixel_modes.items():
            if not (0 <= y < H and 0 <= x < W):
                raise ValueError(f"pixel ({y}, {x}) lies outside the {H}x{W} map")
            c = np.asarray(c).reshape(-1)
            if c.size and (c.dtype.kind not in "iuf" or not np.all(np.isfinite(c))
                           or np.any(c != np.round(c)) or c.min() < 0 or c.max() > 0xFFFF):
                raise ValueError(f"pixel ({y}, {x}): counts must be integers in "
                                 f"[0, 65535], got {c[:8].tolist()}")
        items = sorted(pixel_modes.items(), key=lambda kv: kv[0][0] * W + kv[0][1])
        index = [y * W + x for (y, x), _ in items]
        mus = [np.asarray(m, np.float32).reshape(-1) for _, (m, _) in items]
        cnts = [np.asarray(c).reshape(-1).astype(np.uint16) for _, (_, c) in items]
        offsets = np.zeros(len(items) + 1, np.int64)
        offsets[1:] = np.cumsum([len(m) for m in mus]) if items else []
        mu = np.concatenate(mus) if items else np.zeros(0, np.float32)
        count = np.concatenate(cnts) if items else np.zeros(0, np.uint16)
        return cls(valid, np.asarray(index, np.int64), offsets, mu, count, params, disparity)

    # -------------------------------------------------------------- equality
    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ModeTable):
            return NotImplemented
        return (self.params == other.params
                and self.valid.shape == other.valid.shape
                and np.array_equal(self.valid, other.valid)
                and np.array_equal(self.index, other.index)
                and np.array_equal(self.offsets, other.offsets)
                and np.array_equal(self.mu.view(np.uint32), other.mu.view(np.uint32))
                and np.array_equal(self.count, other.count))

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        H, W = self.shape
        nv = int(self.valid.sum())
        share = self.num_kept / nv if nv else 0.0
        return (f"ModeTable({H}x{W}, valid={nv}, kept={self.num_kept} ({share:.1%}), "
                f"kmax={self.kmax}, window={self.params.window[0]}x{self.params.window[1]}, "
                f"eps={self.params.eps:g}, semantics={self.params.semantics!r})")


def mode_weights(count: np.ndarray, offsets: np.ndarray, semantics: str,
                 alpha: float = 0.8) -> np.ndarray:
    """Per-mode weights from flat counts/offsets (see :meth:`ModeTable.weights`)."""
    alpha = float(alpha)
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must lie in [0, 1], got {alpha!r}")
    c = np.asarray(count, dtype=np.float64)
    offsets = np.asarray(offsets, dtype=np.int64)
    k = np.diff(offsets)
    P = k.shape[0]
    if c.shape[0] == 0:
        return np.zeros(0, np.float32)
    first = offsets[:-1][k > 0]
    total = np.add.reduceat(c, offsets[:-1][k > 0]) if P else np.zeros(0)
    total_m = np.repeat(total, k[k > 0])
    if semantics == "dbscan":
        denom = total_m - 1.0
        single = denom <= 0
        with np.errstate(divide="ignore", invalid="ignore"):
            w = c * (1.0 - alpha) / np.where(single, 1.0, denom)
        w[first] = alpha + (c[first] - 1.0) * (1.0 - alpha) / np.where(
            single[first], 1.0, denom[first])
        w[first[single[first]]] = 1.0
    elif semantics == "reference":
        denom = np.maximum(total_m - 1.0, 1.0)
        w = (1.0 - alpha) * c / denom
        w[first] += alpha - (1.0 - alpha) / denom[first]
        s = np.add.reduceat(w, first)
        w /= np.repeat(np.maximum(s, 1.0), k[k > 0])
    else:
        raise ValueError(f"semantics must be one of {SEMANTICS}, got {semantics!r}")
    return w.astype(np.float32)
