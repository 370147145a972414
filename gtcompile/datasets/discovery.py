"""Discovery over the registry: :func:`discover` (and :func:`discover_with_tree`, which
also returns the tree it walked), :func:`detect_dataset` (and :func:`detect_with_tree`)
and :func:`load_disparity`."""
from __future__ import annotations

import os
import sys
from typing import Iterable

from gtcompile.lazy import on_first_use
from gtcompile.datasets.layout import KITTI_GT, SPLITS, VIEWS, Options, Sample
from gtcompile.datasets.registry import LAYOUTS
from gtcompile.datasets.tree import open_tree
from gtcompile.errors import DatasetLayoutError, DatasetOptionError
from gtcompile.locations import is_url

np = on_first_use("numpy", globals(), "np")


def _numpy_types(name: str) -> tuple:
    """``(numpy.<name>,)`` once numpy is imported, else ``()``: a numpy scalar cannot
    exist before that, and checking an option's type must not import numpy (an
    up-to-date rebuild needs none)."""
    numpy = sys.modules.get("numpy")
    return (getattr(numpy, name),) if numpy is not None else ()


# --------------------------------------------------------------------------- loading


def load_disparity(sample: Sample, *, data: bytes | None = None) -> np.ndarray:
    """Read a sample's ground truth with the layout's convention applied.

    Parameters
    ----------
    sample : Sample
        Its ``path`` is a local path or a URL.
    data : bytes, optional
        The file's bytes, already read (a build fetches a remote source once, to
        hash and to decode it): decoded with :func:`gtcompile.io.decode_disparity`
        under the sample's path instead of reading the file.

    Returns
    -------
    numpy.ndarray, float32, shape (H, W)
        Disparity in pixels, invalid pixels NaN. SceneFlow: absolute values (some
        conversions store the right view's disparities negative). KITTI 16-bit PNG:
        ``value / 256`` with 0 invalid; Middlebury/ETH3D PFM: ``inf`` invalid (both
        done by :func:`gtcompile.io.read_disparity`).

    Raises
    ------
    gtcompile.errors.DisparityReadError
        The file is missing or broken.
    """
    from gtcompile import io

    if not isinstance(sample, Sample):
        raise TypeError(f"load_disparity expects a Sample, got {type(sample).__name__}")
    if data is None:
        d = io.read_disparity(sample.path)
    else:
        d = io.decode_disparity(data, name=os.fspath(sample.path))
    layout = LAYOUTS.get(sample.dataset)
    if layout is not None and layout.absolute_values:
        d = np.abs(d)
    return np.ascontiguousarray(d, dtype=np.float32)


# --------------------------------------------------------------------------- discover


def _views(views) -> tuple[str, ...]:
    if isinstance(views, str):
        views = (views,)
    try:
        vs = tuple(views)
    except TypeError:
        raise DatasetOptionError(f"views must be ('left',), ('right',) or ('left', "
                                 f"'right'), got {views!r}") from None
    if not vs or any(v not in VIEWS for v in vs) or len(set(vs)) != len(vs):
        raise DatasetOptionError(f"views must be a non-empty selection of {VIEWS} without "
                                 f"repeats, got {views!r}")
    return tuple(v for v in VIEWS if v in vs)


def discover(root, dataset: str = "sceneflow", *, split: str = "all",
             views: Iterable[str] = ("left",), kitti_gt: str = "occ", list_file=None,
             column: int = 0, pattern: str | None = None, image_columns=None,
             sparse: bool | None = None) -> list[Sample]:
    """Find the ground-truth disparity files of a dataset.

    Parameters
    ----------
    root : str or os.PathLike
        Dataset root (what the layout's tree calls ROOT). Keys are relative to it.
        A local path, or an fsspec URL (``s3://bucket/SceneFlow``, ``gs://...``,
        ``memory://...``; ``file://`` URLs are local paths): the tree is then listed
        through fsspec and the samples' ``path``, ``root`` and images are URL
        strings (``ROOT/<key>``) instead of :class:`pathlib.Path` objects.
    dataset : str
        Layout name, one of :data:`LAYOUTS`: ``"sceneflow"``, ``"kitti2015"``,
        ``"kitti2012"``, ``"middlebury"``, ``"eth3d"``, ``"list"``, ``"glob"``.
    split : {"all", "train", "test"}
        Keep only samples of this split. Layouts whose samples carry no split
        (Middlebury, ETH3D, list, glob) accept only ``"all"``.
    views : sequence of {"left", "right"}
        Views to return; ``("left", "right")`` gives one sample per file of either
        view. Asking for a view the layout has no ground truth for is an error.
    kitti_gt : {"occ", "noc"}
        KITTI ground truth: all pixels (``disp_occ*``) or non-occluded ones
        (``disp_noc*``). KITTI layouts only.
    list_file : str or os.PathLike, optional
        ``list`` layout: the text file naming the disparity files (a local path or
        a URL, whatever ROOT is).
    column : int
        ``list`` layout: 0-based column of the disparity path (negative counts
        from the end).
    pattern : str, optional
        ``glob`` layout: glob relative to ROOT (``**`` allowed).
    image_columns : (int, int), optional
        ``list`` layout: columns of the left and right image paths.
    sparse : bool, optional
        ``list``/``glob`` layouts: mark the samples' ground truth sparse
        (default False).

    Returns
    -------
    list of Sample
        Sorted by key; deterministic for a given tree.

    Raises
    ------
    gtcompile.errors.DatasetLayoutError
        ROOT does not exist or does not match the layout (the message says what
        was expected and what was found), a URL's file system is not installed
        (the message names the extra: ``pip install 'gtcompile[s3]'``) or cannot be
        listed, or nothing matches the split/views (the
        message names the glob that matched nothing), or a list file is wrong.
    DatasetOptionError
        An option is invalid or not honoured by the layout.
    """
    samples, _tree = discover_with_tree(root, dataset, split=split, views=views, kitti_gt=kitti_gt,
                                        list_file=list_file, column=column,
                                        pattern=pattern, image_columns=image_columns,
                                        sparse=sparse)
    return samples


def discover_with_tree(root, dataset: str = "sceneflow", *, split: str = "all",
                       views: Iterable[str] = ("left",), kitti_gt: str = "occ",
                       list_file=None, column: int = 0, pattern: str | None = None,
                       image_columns=None, sparse: bool | None = None, tree=None):
    """:func:`discover`, also returning the tree it walked (``(samples, tree)``): a
    build takes the sources' stamps from the tree's listings. ``tree``: the tree of
    ``root`` to walk (default: a new one)."""
    if not isinstance(dataset, str) or dataset not in LAYOUTS:
        raise DatasetOptionError(f"dataset must be one of {', '.join(LAYOUTS)}; "
                                 f"got {dataset!r}")
    layout = LAYOUTS[dataset]
    if split not in SPLITS:
        raise DatasetOptionError(f"split must be one of {SPLITS}, got {split!r}")
    if split != "all" and split not in layout.splits:
        have = (f"its samples carry only split {' / '.join(map(repr, layout.splits))}"
                if layout.splits else "its samples carry no split")
        raise DatasetOptionError(f"split={split!r} cannot be used with dataset={dataset!r}:"
                                 f" {have}; use split='all' (the CLI's --split all, its default)")
    vs = _views(views)
    missing = [v for v in vs if v not in layout.views]
    if missing:
        raise DatasetOptionError(
            f"views={tuple(vs)!r}: {dataset} has no {missing[0]}-view ground truth "
            f"(available: {', '.join(layout.views)})")
    if kitti_gt not in KITTI_GT:
        raise DatasetOptionError(f"kitti_gt must be one of {KITTI_GT}, got {kitti_gt!r}")
    given = {"kitti_gt": kitti_gt != "occ", "list_file": list_file is not None,
             "column": column != 0, "pattern": pattern is not None,
             "image_columns": image_columns is not None, "sparse": sparse is not None}
    for opt, is_set in given.items():
        if is_set and opt not in layout.options:
            users = [n for n, lay in LAYOUTS.items() if opt in lay.options]
            raise DatasetOptionError(f"{opt} applies to dataset {' / '.join(users)} only, "
                                     f"not {dataset!r}")
    if isinstance(column, bool) or not isinstance(column, (int, *_numpy_types("integer"))):
        raise DatasetOptionError(f"column must be an integer (0-based), got {column!r}")
    if image_columns is not None:
        try:
            ic = tuple(int(c) for c in image_columns)
        except (TypeError, ValueError):
            ic = ()
        if len(ic) != 2:
            raise DatasetOptionError(f"image_columns must be two integers (left, right), "
                                     f"got {image_columns!r}")
        image_columns = ic
    if sparse is not None and not isinstance(sparse, (bool, *_numpy_types("bool_"))):
        raise DatasetOptionError(f"sparse must be True, False or None, got {sparse!r}")
    opts = Options(split=split, views=vs, kitti_gt=kitti_gt, list_file=list_file,
                   column=int(column), pattern=pattern, image_columns=image_columns,
                   sparse=None if sparse is None else bool(sparse))

    tree_root, root_s = open_tree(root)
    tree = tree_root if tree is None else tree
    opts.tree = tree
    if not tree.isdir(root_s):
        if tree.exists(root_s):
            raise DatasetLayoutError(f"dataset root {root_s} is not a directory")
        raise DatasetLayoutError(f"dataset root {root_s} does not exist")
    samples = layout.find(root_s, opts)
    samples.sort(key=lambda s: s.key)
    return samples, tree


# --------------------------------------------------------------------------- detect


def detect_dataset(root) -> str:
    tree, where = open_tree(root)
    return detect_with_tree(tree, where if tree.remote or is_url(root) else os.fspath(root))


def _detection_table() -> str:
    """The rows of :func:`detect_dataset`'s table, from each layout's ``detected_by``."""
    rule = "    " + "=" * 12 + "  " + "=" * 69
    rows = []
    for name, lay in LAYOUTS.items():
        lines = lay.detected_by.split("\n") if lay.detected_by else []
        for i, line in enumerate(lines):
            rows.append(f"    {name if i == 0 else '':<12}  {line}")
    return "\n".join([rule, *rows, rule])


detect_dataset.__doc__ = f"""Tell the dataset layout of ``root`` from its folders, when unambiguous.

{_detection_table()}

    Scene folders holding only ``disp0GT.pfm`` could be MiddEval3 or ETH3D: pass
    ``dataset=`` there (and for ``list``/``glob``, which are never detected).
    ``root`` may be a URL (the folders are listed through fsspec).

    Raises
    ------
    DatasetLayoutError
        ``root`` is missing, or matches none or several layouts.
    """


def detect_with_tree(tree, root: str) -> str:
    """:func:`detect_dataset` over a discovery tree (local or remote): each layout of
    :data:`LAYOUTS` says whether ROOT looks like it (:meth:`Layout.detects`)."""
    if not tree.isdir(root):
        raise DatasetLayoutError(f"dataset root {root} does not exist or is not a directory")
    if tree.remote:
        names = sorted(n for n, _k in tree.entries(root, lambda n: not n.startswith(".")))
    else:
        try:
            names = sorted(e.name for e in os.scandir(root) if not e.name.startswith("."))
        except OSError as e:
            raise DatasetLayoutError(f"cannot list dataset root {root}: "
                                     f"{e.strerror or e}") from None
    base = tree.basename(root.rstrip("/") if tree.remote
                         else os.path.normpath(os.path.abspath(root)))
    found = [name for name, lay in LAYOUTS.items() if lay.detects(tree, root, names, base)]
    if len(found) != 1:
        what = "none of them" if not found else " and ".join(found)
        raise DatasetLayoutError(
            f"cannot tell the dataset layout of {root} (it looks like {what}); pass "
            f"--dataset (dataset= in Python), one of {', '.join(LAYOUTS)}")
    return found[0]
