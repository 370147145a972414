"""Training-side data loading: stereo pairs, ground truth and the mode tables of the
same random crop, for a ``torch.utils.data.DataLoader``.

:class:`StereoModesDataset` finds the samples of a dataset with
:func:`gtcompile.datasets.discover` (every layout that has images: SceneFlow clean or
final pass, KITTI 2012/2015, Middlebury, ETH3D, list files with image columns),
reads the RGB images with Pillow and the ground truth with
:func:`gtcompile.datasets.load_disparity`, draws a random crop (and optionally a
horizontal flip and, on the fly only, a scale) and returns the crop's
:class:`~gtcompile.ModeTable`:

* **cached**: read from a mode store with ``store.read(key, crop=...)`` (only the
  crop's rows are read), exact because the tables were built on the full images;
* **on the fly** (``on_the_fly=True`` or no store): computed in the worker with the
  serial numba kernel (``window_modes(..., num_threads=1)``), on the crop plus a halo
  of half a window, which equals the table of the full map cropped.

:func:`collate_stereo` stacks a batch and turns its tables into one
:class:`~gtcompile.torch.ModeBatch`. See ``docs/dataloading.md`` for when cached
tables stay valid under augmentation.

Typical use::

    from torch.utils.data import DataLoader
    from gtcompile.torch.data import StereoModesDataset, collate_stereo

    ds = StereoModesDataset("/data/SceneFlow", "sceneflow_1x9.zarr", "sceneflow",
                            split="train", crop=(288, 576), hflip=0.5)
    loader = DataLoader(ds, batch_size=8, shuffle=True, num_workers=8,
                        collate_fn=collate_stereo, pin_memory=True)
    for batch in loader:
        modes = batch["modes"].to(device)       # ModeBatch (B, 288, 576)
        loss = adl_loss(model(batch["left"], batch["right"]), batch["gt"].to(device), modes)
"""
from __future__ import annotations

import dataclasses
import io
import math
import operator
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np
import torch

from gtcompile.cluster import valid_mask
from gtcompile.errors import DatasetOptionError, StoreError
from gtcompile.locations import is_url
from gtcompile.params import params_text, parse_window
from gtcompile.table import ModeTable, TableParams

__all__ = ["StereoModesDataset", "collate_stereo", "read_image", "resize_disparity",
           "IMAGE_DTYPES", "ReadOptions", "AugmentOptions", "TableOptions", "OutputOptions"]

#: Values of ``image_dtype``.
IMAGE_DTYPES = ("float32", "uint8")
#: Default clustering parameters when no store gives them (``window`` per density).
_DENSE_WINDOW = (1, 9)
_SPARSE_WINDOW = (3, 9)


# --------------------------------------------------------------------------- helpers


def read_image(path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image file as RGB.

    Only a regular file is opened (judged after following links; a FIFO or a device
    in a dataset tree would block or never end), and its size is checked from the
    header before anything is decoded: against gtcompile's pixel cap
    (:data:`gtcompile.io.MAX_PIXELS`, the disparity readers' own) and, if given,
    ``shape``. A small file that declares a huge image is refused, not decoded.

    Parameters
    ----------
    path : str or os.PathLike
    shape : (H, W), optional
        The size the image must have (its ground truth's).

    Returns
    -------
    numpy.ndarray, uint8, shape (H, W, 3)
        Grey, palette and RGBA images are converted to RGB.

    Raises
    ------
    FileNotFoundError
        The file does not exist.
    OSError
        It is not a regular file, declares more pixels than the cap, or Pillow cannot
        decode it (the message names the file).
    ValueError
        It is not ``shape`` pixels (``"image <path> is HxW pixels, expected HxW"``).
    """
    from PIL import Image

    from gtcompile.errors import DisparityReadError
    from gtcompile.io import max_pixels
    from gtcompile.sources import open_regular

    name = os.fspath(path)
    if is_url(name):  # an image under a dataset root at a URL: one GET, as its map
        from gtcompile.sources import read_source

        try:
            f = io.BytesIO(read_source(name))
        except DisparityReadError as e:
            if e.reason == "no such file":
                raise FileNotFoundError(f"image {name} does not exist") from None
            raise OSError(f"image {name} cannot be read: {e.reason}") from None
    else:
        if not os.path.lexists(name):
            raise FileNotFoundError(f"image {name} does not exist")
        try:
            f = os.fdopen(open_regular(name), "rb")
        except DisparityReadError as e:
            raise OSError(f"image {name} cannot be read: {e.reason}") from None
    with f:
        try:
            img = Image.open(f)
        except (OSError, Image.DecompressionBombError) as e:
            raise OSError(f"image {name} cannot be read: {e}") from None
        with img:
            w, h = img.size  # from the header: nothing is decoded yet
            if w * h > max_pixels():
                raise OSError(f"image {name} cannot be read: it declares {h}x{w} pixels, "
                              f"more than the {max_pixels()} (gtcompile.io.MAX_PIXELS) "
                              f"that gtcompile decodes")
            if shape is not None and (h, w) != tuple(shape):
                raise ValueError(f"image {name} is {h}x{w} pixels, expected "
                                 f"{shape[0]}x{shape[1]}")
            try:
                rgb = img if img.mode == "RGB" else img.convert("RGB")
                return np.asarray(rgb)
            except (OSError, Image.DecompressionBombError) as e:
                raise OSError(f"image {name} cannot be read: {e}") from None


def resize_disparity(disparity: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize of a disparity map, values scaled with the width.

    Nearest sampling (pixel centres) never blends disparities across a depth edge
    (a bilinear resize would invent in-between depths and spread NaN), so the
    result is a valid ground truth of the resized pair.

    Parameters
    ----------
    disparity : float array (H, W)
        Disparity in pixels, NaN invalid.
    shape : (H', W')
        Output size.

    Returns
    -------
    numpy.ndarray, float32, shape (H', W')
        ``disparity[rows][:, cols] * W' / W`` (NaN stays NaN).
    """
    d = np.asarray(disparity, dtype=np.float32)
    H, W = d.shape
    Hn, Wn = (int(v) for v in shape)
    if Hn < 1 or Wn < 1:
        raise ValueError(f"shape must be positive (H', W'), got {shape!r}")
    rows = np.minimum(((np.arange(Hn) + 0.5) * (H / Hn)).astype(np.int64), H - 1)
    cols = np.minimum(((np.arange(Wn) + 0.5) * (W / Wn)).astype(np.int64), W - 1)
    return np.ascontiguousarray(d[rows][:, cols] * np.float32(Wn / W))


def _resize_image(img: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    from PIL import Image

    Hn, Wn = shape
    return np.asarray(Image.fromarray(img).resize((Wn, Hn), Image.BILINEAR))


def _pair(value, who: str) -> tuple[int, int] | None:
    if value is None:
        return None
    try:  # integers only (numpy ones too): a crop of 287.5 rows is a mistake
        h, w = (operator.index(v) for v in value)
    except (TypeError, ValueError):
        raise DatasetOptionError(f"{who} must be (height, width) of integers or None, "
                                 f"got {value!r}") from None
    if h < 1 or w < 1:
        raise DatasetOptionError(f"{who} must be positive (height, width), got {value!r}")
    return h, w


def _with_mode1(table: ModeTable, gt: np.ndarray) -> ModeTable:
    """``table`` (read from a store, so without mode-1 means) with them set to its
    ground truth ``gt`` (the crop, as presented); carries no disparity."""
    t = table.with_disparity(gt)
    return ModeTable(t.valid, t.index, t.offsets, t.mu, t.count, t.params, None, check=False)


def _scale_range(scale) -> tuple[float, float] | None:
    if scale is None:
        return None
    if isinstance(scale, (int, float)) and not isinstance(scale, bool):
        lo = hi = float(scale)
    else:
        try:
            lo, hi = (float(v) for v in scale)
        except (TypeError, ValueError):
            raise DatasetOptionError(f"scale must be a factor, a (low, high) range or None, "
                                     f"got {scale!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise DatasetOptionError(f"scale must be finite and > 0 with low <= high, "
                                 f"got {scale!r}")
    return lo, hi


def _store_path(store) -> str:
    from gtcompile.store import Store

    if isinstance(store, Store):
        return str(store.path)
    if isinstance(store, (str, os.PathLike)):
        return os.fspath(store)
    raise TypeError(f"store must be a path or a gtcompile Store, got {type(store).__name__}")


def _window(window) -> tuple[int, int]:
    try:
        return parse_window(window)
    except ValueError as e:
        raise DatasetOptionError(str(e)) from None


def _params_text(p: TableParams) -> str:
    return params_text(p, "prose")


def _first(items: Sequence[str], n: int = 3) -> str:
    shown = ", ".join(items[:n])
    return shown + (f", ... ({len(items)} in all)" if len(items) > n else "")


# --------------------------------------------------------------------------- options
@dataclasses.dataclass(frozen=True)
class ReadOptions:
    """Which samples :class:`StereoModesDataset` reads (given to
    :func:`~gtcompile.datasets.discover`, except ``pass_``).

    Attributes
    ----------
    split : {"all", "train", "test"}
    views : sequence of {"left", "right"}
        Which ground-truth files are samples (default: the left view only).
    pass_ : {"clean", "final"}
        SceneFlow render pass of the images.
    kitti_gt : {"occ", "noc"}
        KITTI ground truth (``disp_occ`` or ``disp_noc``).
    list_file, column, image_columns
        For ``dataset="list"``.
    """

    split: str = "all"
    views: Sequence[str] = ("left",)
    pass_: str = "clean"
    kitti_gt: str = "occ"
    list_file: Any = None
    column: int = 0
    image_columns: Any = None


@dataclasses.dataclass(frozen=True)
class AugmentOptions:
    """The geometric draws of :class:`StereoModesDataset`: ``crop``, ``hflip``,
    ``scale`` and the ``seed`` of the draws (see the dataset's parameters)."""

    crop: tuple[int, int] | None = (288, 576)
    hflip: float = 0.0
    scale: Any = None
    seed: int | None = None


@dataclasses.dataclass(frozen=True)
class TableOptions:
    """Where :class:`StereoModesDataset` takes the tables from and with which
    parameters: ``on_the_fly``, ``params``, ``window``, ``eps`` (see the dataset's
    parameters)."""

    on_the_fly: bool = False
    params: TableParams | None = None
    window: Any = None
    eps: float | None = None


@dataclasses.dataclass(frozen=True)
class OutputOptions:
    """What an item of :class:`StereoModesDataset` holds: ``with_modes``,
    ``image_dtype``, ``image_transform`` (see the dataset's parameters)."""

    with_modes: bool = True
    image_dtype: str = "float32"
    image_transform: Callable | None = None


#: The option groups, by the keyword that takes each.
_OPTION_GROUPS = {"read": ReadOptions, "augment": AugmentOptions, "tables": TableOptions,
                  "output": OutputOptions}


def _options(groups: dict, keywords: dict) -> dict:
    """``{group keyword: options instance}`` from the groups given and the single
    keywords (the 0.3 signature), each keyword in its group; a keyword given twice
    or unknown is a TypeError, as for a plain signature."""
    fields = {f.name: g for g, cls in _OPTION_GROUPS.items()
              for f in dataclasses.fields(cls)}
    out = {}
    for g, cls in _OPTION_GROUPS.items():
        value = groups[g]
        if value is not None and not isinstance(value, cls):
            raise TypeError(f"{g} must be {cls.__name__} or None, got "
                            f"{type(value).__name__}")
        out[g] = value
    by_group: dict[str, dict] = {g: {} for g in _OPTION_GROUPS}
    for name, value in keywords.items():
        if name not in fields:
            raise TypeError(f"StereoModesDataset.__init__() got an unexpected keyword "
                            f"argument {name!r}")
        g = fields[name]
        if out[g] is not None:
            raise TypeError(f"StereoModesDataset() got {name}= and {g}=; give {name} "
                            f"in one of them")
        by_group[g][name] = value
    return {g: out[g] if out[g] is not None else cls(**by_group[g])
            for g, cls in _OPTION_GROUPS.items()}


# --------------------------------------------------------------------------- dataset


class StereoModesDataset(torch.utils.data.Dataset):
    """Random crops of stereo pairs with their ground truth and mode tables.

    Every item is a *left-referenced* pair: the ground truth belongs to the
    presented left image. A sample of the right view (``views`` with ``"right"``)
    or a flipped sample is presented mirrored:
    ``(flip(right image), flip(left image), flip(right gt))`` with the right view's
    table mirrored by :meth:`ModeTable.flip_lr`, which is a valid left-referenced
    pair. A flip of a left-view sample therefore uses the *right* view's ground
    truth and table, and a flip of a right-view sample the left view's.

    The samples come from :func:`gtcompile.datasets.discover`, e.g. SceneFlow::

        root/
            FlyingThings3D/
                disparity/TRAIN/A/0000/left/0006.pfm   (and right/)
                frames_cleanpass/TRAIN/A/0000/left/0006.png   (and right/)
                frames_finalpass/...                   (pass_="final")
            Driving/  Monkaa/                          (same pattern)

    KITTI 2015 (``training/disp_occ_0``, ``image_2``, ``image_3``), KITTI 2012,
    Middlebury (``<scene>/disp0.pfm``, ``im0.png``, ``im1.png``), ETH3D and list files
    with ``image_columns`` work the same; see ``docs/datasets.md`` for every tree.

    The options after ``dataset`` come in four groups, each a dataclass:
    :class:`ReadOptions` (``split``, ``views``, ``pass_``, ``kitti_gt``,
    ``list_file``, ``column``, ``image_columns``), :class:`AugmentOptions` (``crop``,
    ``hflip``, ``scale``, ``seed``), :class:`TableOptions` (``on_the_fly``,
    ``params``, ``window``, ``eps``) and :class:`OutputOptions` (``with_modes``,
    ``image_dtype``, ``image_transform``). Give a group as ``read=``, ``augment=``,
    ``tables=`` or ``output=``, or its options one by one as keywords
    (``crop=(256, 512), hflip=0.5``); not both for one group. Each option is
    described below.

    Parameters
    ----------
    root : str or os.PathLike
        Dataset root (what the layout's tree calls ROOT).
    store : str, os.PathLike or gtcompile.store.Store, optional
        The mode store built from ``root`` (Zarr directory or HDF5 file). Only its
        path is kept; each process opens it lazily on first use and reopens it when
        its pid changes (forked workers), so the dataset pickles (spawn) and never
        shares an open file across a fork. None: tables are computed on the fly.
    dataset : str, optional
        Layout name (``"sceneflow"``, ``"kitti2015"``, ``"kitti2012"``,
        ``"middlebury"``, ``"eth3d"``, ``"list"``). None (the default) detects it
        from ``root``'s folders as ``gtcompile build`` does
        (:func:`~gtcompile.datasets.detect_dataset`; an ambiguous root is an error
        asking for it). Up to 0.4.0 the default was ``"sceneflow"``.
    split : {"all", "train", "test"}
        Passed to :func:`~gtcompile.datasets.discover`.
    views : sequence of {"left", "right"}
        Which ground-truth files are samples (default: the left view only).
    pass_ : {"clean", "final"}
        SceneFlow render pass of the images.
    crop : (h, w) or None
        Crop size in pixels; the top-left corner is uniform over the image. None
        returns whole images (a batch then needs images of one size).
    hflip : float in [0, 1]
        Probability of the horizontal flip (see above). Needs the other view's ground
        truth for every sample (and, with a store, its table in the store); checked
        here, not mid-epoch.
    scale : float, (low, high) or None
        Resize the pair by a factor (uniform in the range per item) before cropping;
        disparities are resized with :func:`resize_disparity` (nearest, times the
        factor). Changes the ground truth, so it needs ``on_the_fly=True`` or no store.
    seed : int, optional
        None: draws come from torch's RNG (seeded per worker and per epoch by the
        ``DataLoader``; reproducible with ``torch.manual_seed`` or the loader's
        ``generator``). An int: item ``i`` of epoch ``e`` uses
        ``numpy.random.default_rng([seed, e, i])``, whatever the worker count;
        :meth:`set_epoch` sets ``e`` (call it before each epoch; the loader's
        workers see it, persistent ones included).
    on_the_fly : bool
        Compute tables in the worker even when a store is given (with the store's
        parameters unless ``params`` is given).
    params : TableParams, optional
        With a store: the parameters you expect it to have (a mismatch raises
        :class:`~gtcompile.errors.StoreError`). On the fly: the clustering parameters
        (default ``TableParams()`` with ``window`` 3x9 for sparse layouts, else 1x9).
    window : (m, n), optional
        Expected window of the store (checked; else a StoreError) or, on the fly
        without ``params``, the window to use.
    eps : float, optional
        Like ``window``, for the DBSCAN threshold.
    with_modes : bool
        Return tables at all (False: images, ground truth and valid mask only).
    image_dtype : {"float32", "uint8"}
        ``"float32"``: values in [0, 1]; ``"uint8"``: raw 0..255 (a quarter of the
        bytes through the worker queues; normalise on the device).
    image_transform : callable, optional
        ``f(left, right) -> (left, right)`` on the image tensors (photometric
        augmentation; must keep the geometry). Must be picklable for spawn.
    kitti_gt, list_file, column, image_columns
        Passed to :func:`~gtcompile.datasets.discover`.

    Returns (per item)
    ------------------
    dict with
        ``left``, ``right`` : tensor (3, h, w), float32 in [0, 1] or uint8;
        ``gt`` : float32 tensor (h, w), disparity in pixels of the presented left
        image, **0 where invalid** (every pixel outside ``valid``);
        ``valid`` : bool tensor (h, w), finite, ``> 0`` and ``< max_disp`` of the
        table parameters (the tables' own mask);
        ``modes`` : :class:`~gtcompile.ModeTable` of the crop (if ``with_modes``);
        ``key`` : str, store key of the ground truth used;
        ``crop`` : int64 tensor (4,), ``(y0, y1, x0, x1)`` of the crop in the
        presented (mirrored if ``flipped``, scaled) full image;
        ``flipped`` : bool, the item is mirrored (its ground truth is a right view);
        ``scale`` : float, the factor the disparities were multiplied by (the
        width ratio of the resize; 1.0 without ``scale``).

    Raises
    ------
    DatasetOptionError
        An option is invalid or cannot be honoured (``hflip`` without the other
        views, ``scale`` with cached tables, a layout without images).
    KeyError
        A sample (or, for ``hflip``, its other view) is not in the store; the message
        names the key and the store.
    StoreError
        The store's parameters differ from ``params``/``window``/``eps``.
    FileNotFoundError
        An image is missing (the message names it).

    Notes
    -----
    Numba: items are computed with the serial kernel (``num_threads=1``), which
    never starts numba's thread pool, so forked workers are safe.
    """

    def __init__(self, root, store=None, dataset: str | None = None, *,
                 read: ReadOptions | None = None, augment: AugmentOptions | None = None,
                 tables: TableOptions | None = None, output: OutputOptions | None = None,
                 **options):
        from gtcompile.datasets import LAYOUTS, discover

        opts = _options({"read": read, "augment": augment, "tables": tables,
                         "output": output}, options)
        read, augment, tables, output = (opts[g] for g in _OPTION_GROUPS)
        split, views, pass_ = read.split, read.views, read.pass_
        kitti_gt, list_file, column = read.kitti_gt, read.list_file, read.column
        image_columns = read.image_columns
        crop, hflip, scale, seed = augment.crop, augment.hflip, augment.scale, augment.seed
        on_the_fly, params = tables.on_the_fly, tables.params
        window, eps = tables.window, tables.eps
        with_modes, image_dtype = output.with_modes, output.image_dtype
        image_transform = output.image_transform

        self.crop = _pair(crop, "crop")
        hflip = float(hflip)
        if not 0.0 <= hflip <= 1.0:
            raise DatasetOptionError(f"hflip must be a probability in [0, 1], got {hflip!r}")
        self.hflip = hflip
        self.scale = _scale_range(scale)
        if image_dtype not in IMAGE_DTYPES:
            raise DatasetOptionError(f"image_dtype must be one of {IMAGE_DTYPES}, "
                                     f"got {image_dtype!r}")
        self.image_dtype = image_dtype
        if seed is not None and (isinstance(seed, bool) or not isinstance(seed, (int, np.integer))):
            raise DatasetOptionError(f"seed must be an int or None, got {seed!r}")
        self.seed = None if seed is None else int(seed)
        # the epoch lives in shared memory: DataLoader workers (forked or spawned,
        # persistent or not) hold this same tensor, so set_epoch reaches them
        self._epoch = torch.zeros((), dtype=torch.int64).share_memory_()
        if image_transform is not None and not callable(image_transform):
            raise DatasetOptionError(f"image_transform must be callable, got {image_transform!r}")
        self.image_transform = image_transform
        if params is not None and not isinstance(params, TableParams):
            raise DatasetOptionError(f"params must be a TableParams, got "
                                     f"{type(params).__name__}")
        self.with_modes = bool(with_modes)
        root = os.fspath(root)
        self.root = root.rstrip("/") if is_url(root) else os.path.abspath(root)
        if dataset is None:
            from gtcompile.datasets import detect_dataset

            dataset = detect_dataset(root)
        self.dataset = dataset

        disc = {}
        if list_file is not None:
            disc["list_file"] = list_file
        if column != 0:
            disc["column"] = column
        if image_columns is not None:
            disc["image_columns"] = image_columns
        if kitti_gt != "occ":
            disc["kitti_gt"] = kitti_gt
        samples = discover(root, dataset, split=split, views=views, **disc)
        layout = LAYOUTS[dataset]
        if not layout.has_images:
            raise DatasetOptionError(f"dataset={dataset!r} carries no images; use a layout "
                                     "with images or dataset='list' with image_columns")
        if layout.no_flip_reason and (hflip > 0 or any(s.view == "right" for s in samples)):
            raise DatasetOptionError(f"hflip and views=('right',) are not supported for "
                                     f"{dataset}: {layout.no_flip_reason}")
        self.samples = samples
        # image paths checked now (a missing image fails here, not mid-epoch)
        self._images = [tuple(str(p) for p in s.image_paths(pass_)) for s in samples]
        self.pass_ = pass_

        need_other = hflip > 0
        if need_other:
            lacking = [s.key for s in samples if s.other_view_key is None]
            if lacking:
                raise DatasetOptionError(
                    f"hflip={hflip} needs the other view's ground truth of every sample "
                    f"(a flip swaps the views), but {len(lacking)} of {len(samples)} have "
                    f"none: {_first(lacking)}")

        self.store_path = None if store is None else _store_path(store)
        self.on_the_fly = bool(on_the_fly) or self.store_path is None
        if self.scale is not None and self.with_modes and not self.on_the_fly:
            raise DatasetOptionError(
                "scale changes the disparities, so the store's tables do not apply; pass "
                "on_the_fly=True (or no store) to compute tables of the scaled maps")
        win = None if window is None else _window(window)
        if params is not None and win is not None and win != params.window:
            raise DatasetOptionError(f"window={win[0]}x{win[1]} contradicts params.window="
                                     f"{params.window[0]}x{params.window[1]}; give one")
        if params is not None and eps is not None and float(eps) != params.eps:
            raise DatasetOptionError(f"eps={eps!r} contradicts params.eps={params.eps!r}; "
                                     f"give one")
        stored = None
        if self.store_path is not None and self.with_modes:
            stored = self._check_store(params, win, eps, need_other)
        if params is not None:
            self.params = params
        elif stored is not None:
            self.params = stored
        else:
            sparse = bool(samples) and all(s.sparse for s in samples)
            default = _SPARSE_WINDOW if sparse else _DENSE_WINDOW
            kw = {} if eps is None else {"eps": eps}
            self.params = TableParams(window=win or default, **kw)
        self._store = None
        self._store_pid = None
        self._warm_up()

    # ---------------------------------------------------------------- store
    def _warm_up(self) -> None:
        """Load the serial clustering kernel in this process (on the fly), so forked
        workers inherit it instead of each loading it again (about a second per worker
        and epoch); :meth:`_check_store` does the same for the store's decoder."""
        if not self.with_modes or not self.samples or not self.on_the_fly:
            return  # the store's decoder was loaded by _check_store
        from gtcompile.cluster import window_modes

        p = self.params
        window_modes(np.ones((p.window[0], p.window[1]), np.float32), window=p.window,
                     eps=p.eps, min_pts=p.min_pts, max_disp=p.max_disp,
                     semantics=p.semantics, num_threads=1)

    def _check_store(self, params, window, eps, need_other) -> TableParams:
        from gtcompile.store import open_store

        store = open_store(self.store_path, "r", params=params)
        try:
            sp = store.params
            if window is not None and tuple(window) != tuple(sp.window):
                raise StoreError(f"store {self.store_path} was built with window "
                                 f"{sp.window[0]}x{sp.window[1]}, you asked for "
                                 f"{window[0]}x{window[1]} ({_params_text(sp)})")
            if eps is not None and float(eps) != sp.eps:
                raise StoreError(f"store {self.store_path} was built with eps {sp.eps:g}, "
                                 f"you asked for {float(eps):g} ({_params_text(sp)})")
            if not self.on_the_fly:
                missing = [s.key for s in self.samples if s.key not in store]
                if missing:
                    raise KeyError(f"{missing[0]!r} is not in store {self.store_path} "
                                   f"({len(missing)} of {len(self.samples)} samples missing: "
                                   f"{_first(missing)}); build it with the same root, "
                                   f"dataset and views")
                if need_other:
                    missing = [s.other_view_key for s in self.samples
                               if s.other_view_key not in store]
                    if missing:
                        raise KeyError(
                            f"{missing[0]!r} is not in store {self.store_path}: hflip needs "
                            f"the other view's table of every sample ({len(missing)} "
                            f"missing: {_first(missing)}); build the store with "
                            f"views=('left', 'right')")
                if self.samples:  # load the decoder's kernels here, for forked workers
                    store.read(self.samples[0].key, crop=(0, 1, 0, 1))
        finally:
            store.close()
        return sp

    def _open_store(self):
        """The store of this process, opened on first use (reopened after a fork)."""
        pid = os.getpid()
        if self._store is None or self._store_pid != pid:
            from gtcompile.store import open_store

            self._store = open_store(self.store_path, "r")  # a forked copy is abandoned
            self._store_pid = pid
        return self._store

    def close(self) -> None:
        """Close this process's store handle (reopened if the dataset is used again)."""
        if self._store is not None and self._store_pid == os.getpid():
            self._store.close()
        self._store = None
        self._store_pid = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_store"] = None  # never pickle an open h5py/zarr handle
        state["_store_pid"] = None
        return state

    # ---------------------------------------------------------------- items
    def __len__(self) -> int:
        return len(self.samples)

    @property
    def epoch(self) -> int:
        """The epoch mixed into the draws when ``seed`` is set (:meth:`set_epoch`)."""
        return int(self._epoch)

    @epoch.setter
    def epoch(self, value: int) -> None:
        self.set_epoch(value)

    def set_epoch(self, epoch: int) -> None:
        """Epoch number mixed into the draws when ``seed`` is set. Call it before each
        epoch's ``iter(loader)``: the workers of a ``DataLoader`` see it too, those of
        ``persistent_workers=True`` included (the value is in shared memory)."""
        if isinstance(epoch, bool) or not isinstance(epoch, (int, np.integer)):
            raise DatasetOptionError(f"epoch must be an int, got {epoch!r}")
        self._epoch.fill_(int(epoch))

    def _draws(self, index: int) -> np.ndarray:
        """Four uniforms in [0, 1): flip, scale, crop y, crop x."""
        if self.seed is None:
            return torch.rand(4, dtype=torch.float64).numpy()
        return np.random.default_rng([self.seed, self.epoch, index]).random(4)

    def _other_sample(self, s):
        other = "right" if s.view == "left" else "left"
        root = s.root if s.root is not None else self.root
        if isinstance(root, str) and is_url(root):  # a URL root: its paths are strings
            path = f"{root.rstrip('/')}/{s.other_view_key}"
        else:
            path = Path(root) / s.other_view_key
        return dataclasses.replace(s, key=s.other_view_key, path=path,
                                   view=other, other_view_key=s.key)

    def __getitem__(self, index: int) -> dict[str, Any]:
        from gtcompile.datasets import load_disparity

        index = int(index)
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} out of range for {len(self)} samples")
        index %= len(self)
        s = self.samples[index]
        u = self._draws(index)
        flip = bool(u[0] < self.hflip)
        gs = self._other_sample(s) if flip else s  # the ground truth used
        mirrored = gs.view == "right"
        lp, rp = self._images[index]
        if self.with_modes and not self.on_the_fly:
            gt = self._stored_ground_truth(gs)
        else:
            gt = load_disparity(gs)
        try:  # each image's size is checked from its header, before it is decoded
            left, right = read_image(lp, gt.shape), read_image(rp, gt.shape)
        except ValueError as e:
            raise ValueError(f"{gs.key}: ground truth is {gt.shape[0]}x{gt.shape[1]} but "
                             f"{e}") from None
        if mirrored:
            left, right = right[:, ::-1], left[:, ::-1]
            gt = gt[:, ::-1]
        factor = 1.0
        if self.scale is not None:
            lo, hi = self.scale
            factor = lo + (hi - lo) * float(u[1])
            H, W = gt.shape
            shape = (max(1, round(H * factor)), max(1, round(W * factor)))
            factor = shape[1] / W  # what the disparities are multiplied by
            if shape != (H, W):
                left = _resize_image(np.ascontiguousarray(left), shape)
                right = _resize_image(np.ascontiguousarray(right), shape)
                gt = resize_disparity(gt, shape)
        H, W = gt.shape
        h, w = self.crop or (H, W)
        if h > H or w > W:
            raise ValueError(f"{gs.key}: crop {h}x{w} does not fit the "
                             f"{'scaled ' if factor != 1.0 else ''}image of size {H}x{W}")
        y0 = min(int(u[2] * (H - h + 1)), H - h)
        x0 = min(int(u[3] * (W - w + 1)), W - w)
        y1, x1 = y0 + h, x0 + w
        full, gt = gt, np.ascontiguousarray(gt[y0:y1, x0:x1], dtype=np.float32)

        table = None
        valid = valid_mask(gt, self.params.max_disp)
        if self.with_modes:
            if self.on_the_fly:
                table = self._compute(full, y0, y1, x0, x1)
            else:
                table = self._read(gs.key, mirrored, y0, y1, x0, x1, W)
                if not np.array_equal(table.valid, valid):
                    raise StoreError(f"store {self.store_path}: the table of {gs.key!r} does "
                                     f"not match {gs.path} (valid pixels differ; the file "
                                     f"changed since the build?); rebuild the store")
                table = _with_mode1(table, gt)
        gt = np.where(valid, gt, np.float32(0))

        lt = self._image_tensor(left[y0:y1, x0:x1])
        rt = self._image_tensor(right[y0:y1, x0:x1])
        if self.image_transform is not None:
            lt, rt = self.image_transform(lt, rt)
        item = {
            "left": lt,
            "right": rt,
            "gt": torch.from_numpy(gt),
            "valid": torch.from_numpy(np.ascontiguousarray(valid)),
            "key": gs.key,
            "crop": torch.tensor([y0, y1, x0, x1], dtype=torch.int64),
            "flipped": mirrored,
            "scale": factor,
        }
        if table is not None:
            item["modes"] = table
        return item

    def _stored_ground_truth(self, gs) -> np.ndarray:
        """The ground truth of ``gs``, checked against what the store's table of it was
        built from: the same content (the hash its provenance records, over the bytes
        decoded here: a dense map has every pixel valid, so only the hash tells a file
        of another dataset root, or one changed since the build, from the right one)
        and the same shape as the table (the part metadata's, which its checksum does
        not cover). A StoreError otherwise."""
        from gtcompile.datasets import load_disparity
        from gtcompile.errors import DisparityReadError
        from gtcompile.sources import (HASH_ALGORITHM, missing_reason, read_and_hash,
                                       recorded_hash)

        store = self._open_store()
        path = os.fspath(gs.path)
        rec = recorded_hash(store.provenance(gs.key))
        try:  # read once: hashed here, decoded below (a map over READ_WHOLE: read again)
            data, digest = read_and_hash(path, rec[0] if rec is not None else HASH_ALGORITHM)
        except FileNotFoundError:
            raise DisparityReadError(path, missing_reason(path)) from None
        except OSError as e:
            raise DisparityReadError(path, f"cannot read ({e.strerror or e})") from None
        if rec is not None and digest != rec[1]:
            raise StoreError(f"store {self.store_path}: the table of {gs.key!r} was not "
                             f"built from {path} (its {rec[0]} content hash differs: the "
                             f"file changed since the build, or the store was built from "
                             f"another dataset root); rebuild the store")
        gt = load_disparity(gs, data=data)  # data None: read again (and size-checked)
        del data
        stored = tuple(store.shape(gs.key))  # metadata only
        if stored != gt.shape:
            raise StoreError(f"store {self.store_path}: the table of {gs.key!r} is "
                             f"{stored[0]}x{stored[1]} but its ground truth {path} is "
                             f"{gt.shape[0]}x{gt.shape[1]}; rebuild the store")
        return gt

    def _image_tensor(self, img: np.ndarray) -> torch.Tensor:
        chw = img.transpose(2, 0, 1)
        if self.image_dtype == "float32":  # one pass: convert and scale
            return torch.from_numpy(np.divide(chw, np.float32(255), dtype=np.float32,
                                               order="C"))
        return torch.from_numpy(np.ascontiguousarray(chw))

    def _read(self, key: str, mirrored: bool, y0, y1, x0, x1, W) -> ModeTable:
        store = self._open_store()
        if mirrored:  # the crop's columns in the file's (unmirrored) frame
            table = store.read(key, crop=(y0, y1, W - x1, W - x0)).flip_lr()
        else:
            table = store.read(key, crop=(y0, y1, x0, x1))
        if table.params != self.params:  # the store was rebuilt (--overwrite) since
            raise StoreError(f"store {self.store_path} now holds tables built with "
                             f"{params_text(table.params)}, but this dataset was made for "
                             f"{params_text(self.params)} (the store was rebuilt since); "
                             f"make the dataset again")
        if table.shape != (y1 - y0, x1 - x0):
            raise StoreError(f"store {self.store_path}: the table of {key!r} is smaller than "
                             f"its ground truth (crop {table.shape}, expected "
                             f"{(y1 - y0, x1 - x0)}); rebuild the store")
        return table

    def _compute(self, d: np.ndarray, y0, y1, x0, x1) -> ModeTable:
        # from the full map as presented (mirrored, scaled); the modes of a pixel depend
        # only on its window, so the crop plus a halo of half a window gives the same
        # table as the full map cropped (tested)
        from gtcompile.cluster import window_modes

        H, W = d.shape
        p = self.params
        hy, hx = p.window[0] // 2, p.window[1] // 2
        Y0, Y1 = max(0, y0 - hy), min(H, y1 + hy)
        X0, X1 = max(0, x0 - hx), min(W, x1 + hx)
        t = window_modes(np.ascontiguousarray(d[Y0:Y1, X0:X1]), window=p.window, eps=p.eps,
                         min_pts=p.min_pts, max_disp=p.max_disp, semantics=p.semantics,
                         num_threads=1)
        t = t.crop(y0 - Y0, y1 - Y0, x0 - X0, x1 - X0)
        return ModeTable(t.valid, t.index, t.offsets, t.mu, t.count, t.params, None,
                         check=False)

    def __repr__(self) -> str:
        src = ("on the fly" if self.on_the_fly else f"store {self.store_path}") \
            if self.with_modes else "no tables"
        crop = "full" if self.crop is None else f"{self.crop[0]}x{self.crop[1]}"
        return (f"StereoModesDataset({self.dataset}, {len(self)} samples, crop {crop}, "
                f"hflip={self.hflip:g}, tables {src})")


# --------------------------------------------------------------------------- collate


def collate_stereo(items: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Batch the items of :class:`StereoModesDataset` (a ``DataLoader`` ``collate_fn``).

    Parameters
    ----------
    items : sequence of dict
        Items of one crop size.

    Returns
    -------
    dict with
        ``left``, ``right`` : tensor (B, 3, h, w); ``gt`` float32 (B, h, w);
        ``valid`` bool (B, h, w); ``crop`` int64 (B, 4); ``flipped`` bool (B,);
        ``scale`` float32 (B,); ``key`` list of B str; ``modes`` :class:`ModeBatch`
        of shape (B, h, w) when the items carry tables.

    A plain dict of tensors, strings and a ``ModeBatch`` (which has ``pin_memory``),
    so ``DataLoader(..., pin_memory=True)`` pins every tensor of it.

    Raises
    ------
    ValueError
        No items, or items of different sizes (use ``crop=``), or some with tables
        and some without.
    """
    from gtcompile.torch.batch import collate_modes

    items = list(items)
    if not items:
        raise ValueError("collate_stereo needs at least one item, got an empty batch")
    shape = tuple(items[0]["left"].shape)
    for i, it in enumerate(items[1:], start=1):
        if tuple(it["left"].shape) != shape:
            raise ValueError(f"items of a batch must share one size: item 0 is {shape}, "
                             f"item {i} is {tuple(it['left'].shape)}; pass crop=(h, w)")
    has = ["modes" in it for it in items]
    if any(has) and not all(has):
        raise ValueError("some items carry tables ('modes') and some do not")
    # default_collate stacks tensors straight into shared memory inside a worker (no
    # second copy when the batch is sent to the main process)
    stack = torch.utils.data.default_collate
    out: dict[str, Any] = {k: stack([it[k] for it in items])
                           for k in ("left", "right", "gt", "crop")}
    out["flipped"] = torch.tensor([bool(it["flipped"]) for it in items], dtype=torch.bool)
    out["scale"] = torch.tensor([float(it["scale"]) for it in items], dtype=torch.float32)
    out["key"] = [it["key"] for it in items]
    if all(has):
        modes = collate_modes([it["modes"] for it in items])
        out["modes"] = modes
        # the items' masks are their tables' masks: send one tensor, not two
        out["valid"] = modes.valid if all(
            torch.equal(it["valid"], modes.valid[b]) for b, it in enumerate(items)) \
            else stack([it["valid"] for it in items])
    else:
        out["valid"] = stack([it["valid"] for it in items])
    return out
