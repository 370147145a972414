"""What every layout shares: :class:`Sample`, the :class:`Layout` base, the options
of one discovery and the registry :data:`LAYOUTS` (filled by
:mod:`gtcompile.datasets.registry`)."""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from gtcompile.errors import DatasetOptionError
from gtcompile.sources import not_regular_reason, source_stamp

#: Values of ``split`` accepted by :func:`discover`.
SPLITS = ("train", "test", "all")
#: The two views.
VIEWS = ("left", "right")
#: Values of ``kitti_gt``.
KITTI_GT = ("occ", "noc")
#: Values of ``pass_`` in :meth:`Sample.image_paths` (SceneFlow render passes).
PASSES = ("clean", "final")


# --------------------------------------------------------------------------- Sample


@dataclasses.dataclass(frozen=True, slots=True)
class Sample:
    """One ground-truth disparity file of a dataset.

    Attributes
    ----------
    key : str
        The disparity file's path relative to ROOT with ``/`` separators; unique
        within a discovery and used as the store key.
    path : pathlib.Path or str
        Absolute path of the disparity file (``root / key``); for a ROOT at a URL,
        the URL string ``ROOT/<key>``.
    dataset : str
        Layout name (a key of :data:`LAYOUTS`).
    view : {"left", "right"}
        Which camera's ground truth the file holds.
    subset : str
        Top-level grouping for statistics: ``"FlyingThings3D"``, ``"Driving"``,
        ``"Monkaa"`` (SceneFlow), ``"training"`` (KITTI), the scene name
        (Middlebury, ETH3D), the first path component of the key (``list``,
        ``glob``; ``"."`` for a file directly in ROOT).
    split : {"train", "test"} or None
        Dataset split where the layout defines one, else None.
    other_view_key : str or None
        Key of the other view's disparity file of the same pair when it exists on
        disk (whether or not that view was asked for), else None.
    left_image, right_image : pathlib.Path, str or None
        The RGB images of this stereo pair (URL strings for a ROOT at a URL) (the same two for the left and the right
        view's sample). None when the layout has no images for the pair or they are
        not on disk; never needed to build tables. SceneFlow gives the
        ``frames_cleanpass`` images (``frames_finalpass`` when only that exists);
        see :meth:`image_paths` to choose.
    sparse : bool
        The ground truth is sparse (KITTI's LiDAR): build tables with a taller
        window (e.g. 3x9).
    root : pathlib.Path, str or None
        Absolute ROOT the key is relative to (the URL string for a ROOT at a URL).
    """

    key: str
    path: Path | str
    dataset: str
    view: str
    subset: str
    split: str | None
    other_view_key: str | None = None
    left_image: Path | str | None = None
    right_image: Path | str | None = None
    sparse: bool = False
    root: Path | str | None = None

    def image_paths(self, pass_: str = "clean") -> tuple[Path, Path]:
        """The ``(left, right)`` RGB images of this pair.

        Parameters
        ----------
        pass_ : {"clean", "final"}
            SceneFlow render pass (``frames_cleanpass`` / ``frames_finalpass``,
            mirroring the disparity path with ``.png``). Other layouts have one
            set of images and accept only ``"clean"``.

        Returns
        -------
        (pathlib.Path, pathlib.Path)
            Absolute paths (URL strings for a ROOT at a URL) of the left and right
        image; both exist.

        Raises
        ------
        FileNotFoundError
            An image is not on disk (the message names its path) or the layout
            has no images for this sample.
        DatasetOptionError
            ``pass_`` is not one of ``"clean"``, ``"final"``, or ``"final"`` for a
            layout without render passes.
        """
        if pass_ not in PASSES:
            raise DatasetOptionError(f"pass_ must be one of {PASSES}, got {pass_!r}")
        left, right = LAYOUTS.get(self.dataset, _UNKNOWN).pair_images(self, pass_)
        for p in (left, right):
            problem = _image_problem(p)
            if problem is not None:
                raise FileNotFoundError(f"image {p} of {self.key} {problem}")
        return left, right


def _image_problem(p) -> str | None:
    """Why the image ``p`` (a local path or a URL) cannot be read, or None: "does not
    exist", or (local) :func:`gtcompile.sources.not_regular_reason`'s: a dangling link
    with its target, a directory, a FIFO or a device."""
    if isinstance(p, str) and "://" in p:
        try:
            return None if source_stamp(p)["size"] is not None else "does not exist"
        except OSError:
            return "does not exist"
    if not os.path.lexists(p):
        return "does not exist"
    return not_regular_reason(p)


# --------------------------------------------------------------------------- layouts


class Options:
    """Validated options of one :func:`~gtcompile.datasets.discover` call, as
    :meth:`Layout.find` gets them: ``split``, ``views`` (a tuple in ``VIEWS`` order),
    ``kitti_gt``, ``list_file``, ``column``, ``pattern``, ``image_columns``,
    ``sparse`` and the ``tree`` to walk (:class:`gtcompile.datasets.tree.Tree`)."""

    __slots__ = ("split", "views", "kitti_gt", "list_file", "column", "pattern",
                 "image_columns", "sparse", "tree")

    def __init__(self, **kw):
        for k, v in kw.items():
            setattr(self, k, v)


class Layout:
    """Base of the dataset layouts in :data:`LAYOUTS`.

    Attributes
    ----------
    name : str
        The ``dataset`` value that selects it.
    summary : str
        One line for ``--help`` texts.
    sparse : bool
        Its ground truth is sparse (KITTI).
    views : tuple of str
        Views with ground truth in this layout.
    splits : tuple of str
        Splits its samples carry (empty: samples have ``split=None`` and only
        ``split="all"`` is accepted).
    options : frozenset of str
        The :func:`discover` options beyond ``split``/``views`` it honours; passing
        any other option with a non-default value is an error.
    absolute_values : bool
        :func:`load_disparity` takes absolute values (SceneFlow).
    expected : str
        What ROOT must contain, as quoted in error messages.
    images : str
        Where the RGB images are looked for.
    has_images : bool
        Its samples carry a left and right image (what a training dataset needs).
    no_flip_reason : str
        Empty when its ``"right"`` view is the right camera's ground truth at the same
        instant, so swapping the views (a horizontal flip) gives a valid stereo pair;
        else why not, as quoted in error messages.
    passes : tuple of str
        The values of ``pass_`` that :meth:`Sample.image_paths` takes for its samples
        (render passes; one set of images is ``("clean",)``).
    detected_by : str
        What :func:`~gtcompile.datasets.detect_dataset` recognises it by (its row
        of that function's table; lines after the first continue the row), or empty
        for a layout that is never detected (it must then be named).
    """

    name = ""
    summary = ""
    sparse = False
    views: tuple[str, ...] = ("left",)
    splits: tuple[str, ...] = ()
    options: frozenset[str] = frozenset()
    absolute_values = False
    expected = ""
    images = ""
    has_images = True
    no_flip_reason = ""
    passes: tuple[str, ...] = ("clean",)
    detected_by = ""

    def find(self, root: str, opts: Options) -> list[Sample]:  # pragma: no cover
        raise NotImplementedError

    def detects(self, tree, root: str, names: list[str], base: str) -> bool:
        """Whether ROOT looks like this layout (what :attr:`detected_by` says).

        ``names`` are the non-hidden entries directly in ROOT, sorted; ``base`` is
        ROOT's folder name. Only looks at folder and file names, never reads a file.
        """
        return False

    def pair_images(self, sample: Sample, pass_: str) -> tuple:
        """The ``(left, right)`` images of ``sample`` for the render pass ``pass_``
        (one of :data:`PASSES`), not checked for existence (see
        :meth:`Sample.image_paths`): by default the sample's own ``left_image`` and
        ``right_image``, for ``pass_="clean"`` only."""
        if pass_ not in self.passes:
            users = [n for n, lay in LAYOUTS.items() if pass_ in lay.passes]
            raise DatasetOptionError(
                f"pass_={pass_!r} applies to {' / '.join(users)} only; {sample.dataset} "
                f"has one set of images (use pass_='clean')")
        left, right = sample.left_image, sample.right_image
        if left is None or right is None:
            raise FileNotFoundError(
                f"no left/right images known for {sample.key} ({sample.dataset}): "
                f"{self.images}")
        return left, right

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}: {self.summary}>"

    def _sample(self, tree, root: str, root_path: Path, key: str, view: str, subset: str,
                split: str | None, other: str | None, left: Path | None,
                right: Path | None, sparse: bool | None = None) -> Sample:
        return Sample(key=key, path=_key_path(tree, root, root_path, key), dataset=self.name,
                      view=view, subset=subset, split=split, other_view_key=other,
                      left_image=left, right_image=right,
                      sparse=self.sparse if sparse is None else sparse, root=root_path)


def _key_path(tree, root: str, root_path, key: str):
    """``tree.path(root, key)``, built from ``root_path`` (``tree.path(root)``) one
    component at a time with ``tree.child`` when every component of ``key`` is a plain
    name (parsing ``root`` and ``key`` again for each of many samples cost more than
    the rest of a local discovery)."""
    parts = key.split("/")
    if "" in parts or "." in parts or ".." in parts:
        return tree.path(root, key)
    p = root_path
    for part in parts:
        p = tree.child(p, part)
    return p


def _found(tree, path: str, limit: int = 8) -> str:
    """``"found: a/, b.txt (2 entries)"`` for the non-hidden entries of ``path``."""
    dirs, files = tree.listing(path)
    names = sorted([d + "/" for d in dirs] + files)
    if not names:
        return "found: nothing (empty folder)"
    shown = ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")
    n = len(names)
    return f"found: {shown} ({n} entr{'y' if n == 1 else 'ies'})"


def _subset_of(key: str) -> str:
    return key.split("/", 1)[0] if "/" in key else "."


#: Layout name -> layout object (docstring = expected tree and options), in the order
#: of :mod:`gtcompile.datasets.registry`, which fills it when :mod:`gtcompile.datasets`
#: is imported (so that this module, which every layout imports, imports no layout).
LAYOUTS: dict[str, Layout] = {}
#: What :meth:`Sample.image_paths` asks for a sample of a dataset name not in LAYOUTS.
_UNKNOWN = Layout()
_UNKNOWN.images = "unknown layout"
