"""Dataset layouts: find the ground-truth disparity files of a stereo dataset.

:func:`discover` walks a dataset ROOT laid out as one of :data:`LAYOUTS` and returns
one :class:`Sample` per disparity file, sorted by key. The key (the disparity
file's path relative to ROOT, ``/``-separated) is the name a sample gets in a
store. Files are paired (left/right view, RGB images) by *name*, never by sorted
position, so a missing file cannot shift the pairs of the others.

Discovery never opens a disparity file; :func:`load_disparity` reads one with
:func:`gtcompile.io.read_disparity` and applies the layout's convention.

Typical use::

    from gtcompile.datasets import discover, load_disparity
    samples = discover("/data/SceneFlow", "sceneflow", split="train")
    d = load_disparity(samples[0])          # float32 (H, W), NaN invalid

Walking rules common to every layout: symbolic links are followed (a link back to
one of its own ancestors is not entered twice), names starting with ``.`` are
ignored, and nothing is guessed: a ROOT that does not match raises
:class:`~gtcompile.errors.DatasetLayoutError` saying what was expected and what was
found, and an option the layout cannot honour raises :class:`DatasetOptionError`.
The trees of all layouts are in ``docs/datasets.md`` and in each layout's docstring
(``help(LAYOUTS["kitti2015"])``).
"""
from __future__ import annotations

import dataclasses
import fnmatch
import os
import posixpath
import re
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from gtcompile.errors import DatasetLayoutError, DatasetOptionError, GtcompileError  # noqa: F401

__all__ = [
    "discover",
    "load_disparity",
    "Sample",
    "Layout",
    "LAYOUTS",
    "DatasetOptionError",
    "SPLITS",
    "VIEWS",
]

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
        if self.dataset == "sceneflow":
            left, right = _sceneflow_images(self, pass_)
        else:
            if pass_ != "clean":
                raise DatasetOptionError(
                    f"pass_={pass_!r} applies to sceneflow only; {self.dataset} has one "
                    f"set of images (use pass_='clean')")
            left, right = self.left_image, self.right_image
            if left is None or right is None:
                raise FileNotFoundError(
                    f"no left/right images known for {self.key} ({self.dataset}): "
                    f"{_layout_images_hint(self.dataset)}")
        for p in (left, right):
            if not _is_file(p):
                raise FileNotFoundError(f"image {p} of {self.key} does not exist")
        return left, right


def _is_file(p) -> bool:
    """A local path or a URL names an existing file."""
    if isinstance(p, str) and "://" in p:
        from gtcompile import _fs

        try:
            return _fs.source_stamp(p)["size"] is not None
        except OSError:
            return False
    return Path(p).is_file()


def _layout_images_hint(dataset: str) -> str:
    layout = LAYOUTS.get(dataset)
    return layout.images if layout is not None else "unknown layout"


def _sceneflow_images(sample: Sample, pass_: str) -> tuple[Path, Path]:
    parts = sample.key.split("/")
    if sample.root is None or "disparity" not in parts:
        raise FileNotFoundError(f"cannot derive the images of {sample.key}: not a "
                                f"SceneFlow key (no disparity/ component) or no root")
    i = parts.index("disparity")
    name = posixpath.splitext(parts[-1])[0] + ".png"
    if isinstance(sample.root, str):  # a root at a URL
        from gtcompile._fs import join

        base = join(sample.root, *parts[:i], f"frames_{pass_}pass", *parts[i + 1:-2])
        return join(base, "left", name), join(base, "right", name)
    base = sample.root.joinpath(*parts[:i], f"frames_{pass_}pass", *parts[i + 1:-2])
    return base / "left" / name, base / "right" / name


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


# --------------------------------------------------------------------------- walking

# Building 40k+ Paths from strings dominates discovery time (pathlib re-parses every
# component); a child of an existing Path from one plain name skips that. pathlib's
# own iterdir/glob use this helper; where a Python lacks it, ``/`` gives the same Path.
_make_child = getattr(Path, "_make_child_relpath", None) or Path.__truediv__


def _child(base: Path, name: str) -> Path:
    """``base / name`` for a single path component ``name`` (a directory entry)."""
    return _make_child(base, name)



def _listing(path: str) -> tuple[list[str], list[str]]:
    """Non-hidden (dirs, files) directly in ``path`` (symlinks followed), each sorted;
    ([], []) if ``path`` is not a directory."""
    dirs: list[str] = []
    files: list[str] = []
    try:
        it = os.scandir(path)
    except (FileNotFoundError, NotADirectoryError):
        return dirs, files
    except OSError as err:
        raise DatasetLayoutError(f"cannot list {path}: {err.strerror or err}") from None
    with it:
        for e in it:
            if e.name.startswith("."):
                continue
            try:
                if e.is_dir():
                    dirs.append(e.name)
                elif e.is_file():
                    files.append(e.name)
            except OSError:
                continue  # vanished while listing
    dirs.sort()
    files.sort()
    return dirs, files


def _walk(top: str) -> Iterator[tuple[tuple[str, ...], list[str]]]:
    """Yield ``(relative dir parts, non-hidden file names)`` for every directory under
    ``top`` (``top`` itself first as ``()``). Follows symlinks; a symlink to one of
    its own ancestors is not entered."""
    st = os.stat(top)
    stack = [(top, (), ((st.st_dev, st.st_ino),))]
    while stack:
        path, rel, chain = stack.pop()
        files: list[str] = []
        subdirs = []
        try:
            it = os.scandir(path)
        except OSError as err:
            raise DatasetLayoutError(f"cannot list {path}: {err.strerror or err}") from None
        with it:
            for e in it:
                if e.name.startswith("."):
                    continue
                try:
                    if e.is_dir():
                        subdirs.append(e)
                    elif e.is_file():
                        files.append(e.name)
                except OSError:
                    continue
        yield rel, files
        dev = chain[-1][0]
        for e in subdirs:
            try:
                if e.is_symlink():
                    s = e.stat()
                    ident = (s.st_dev, s.st_ino)
                else:
                    ident = (dev, e.inode())
            except OSError:
                continue
            if ident in chain:
                continue  # a link back to an ancestor: its files are already walked
            stack.append((e.path, rel + (e.name,), chain + (ident,)))


def _found(tree, path: str, limit: int = 8) -> str:
    """``"found: a/, b.txt (2 entries)"`` for the non-hidden entries of ``path``."""
    dirs, files = tree.listing(path)
    names = sorted([d + "/" for d in dirs] + files)
    if not names:
        return "found: nothing (empty folder)"
    shown = ", ".join(names[:limit]) + (", ..." if len(names) > limit else "")
    n = len(names)
    return f"found: {shown} ({n} entr{'y' if n == 1 else 'ies'})"


def _local_entries(path: str, keep) -> list[tuple[str, str | None]]:
    """``(name, "dir" | "file" | None)`` of the entries of ``path`` (hidden ones too,
    symlinks followed) whose name passes ``keep``; only those are classified."""
    try:
        it = list(os.scandir(path))
    except OSError:
        return []
    out = []
    for e in it:
        if not keep(e.name):
            continue
        try:
            kind = "dir" if e.is_dir() else "file" if e.is_file() else None
        except OSError:
            kind = None
        out.append((e.name, kind))
    return out


def _local_ident(path: str):
    """``(st_dev, st_ino)`` of ``path`` (symlinks followed), None if it cannot be
    stat-ed."""
    try:
        s = os.stat(path)
    except OSError:
        return None
    return (s.st_dev, s.st_ino)


class _LocalTree:
    """Discovery's view of a local dataset root: the operating system's calls (the
    interface :class:`gtcompile._fs.RemoteTree` gives a root at a URL). Sample paths
    are :class:`pathlib.Path` objects."""

    remote = False
    join = staticmethod(os.path.join)
    listing = staticmethod(_listing)
    walk = staticmethod(_walk)
    entries = staticmethod(_local_entries)
    ident = staticmethod(_local_ident)
    isdir = staticmethod(os.path.isdir)
    isfile = staticmethod(os.path.isfile)
    exists = staticmethod(os.path.exists)
    basename = staticmethod(os.path.basename)
    dirname = staticmethod(os.path.dirname)
    abspath = staticmethod(os.path.abspath)
    path = staticmethod(Path)
    child = staticmethod(_child)

    @staticmethod
    def realname(path: str) -> str:
        return os.path.basename(os.path.realpath(path))

    @staticmethod
    def stamp(path) -> dict:
        from gtcompile._fs import source_stamp

        return source_stamp(os.fspath(path))

    @staticmethod
    def read_text(path: str, what: str) -> str:
        try:
            with open(path, encoding="utf-8") as f:
                return f.read()
        except FileNotFoundError:
            raise DatasetLayoutError(f"{what} {path} does not exist") from None
        except IsADirectoryError:
            raise DatasetLayoutError(f"{what} {path} is a directory") from None
        except UnicodeDecodeError as err:
            raise DatasetLayoutError(f"{what} {path} is not UTF-8 text: {err}") from None
        except OSError as err:
            raise DatasetLayoutError(f"cannot read {what} {path}: {err.strerror or err}") \
                from None


_LOCAL = _LocalTree()


def _tree_for(root) -> tuple[object, str]:
    """``(tree, root)``: the local tree and the absolute path of a local root (or a
    ``file://`` URL), or a :class:`gtcompile._fs.RemoteTree` and the URL."""
    from gtcompile import _fs

    if not _fs.is_url(root):
        return _LOCAL, os.path.abspath(os.fspath(root))
    remote, where = _fs.split_root(root)
    if not remote:
        return _LOCAL, where
    return _fs.RemoteTree(where), where


def _glob_match(tree, top: str, pattern: str) -> list[tuple[str, ...]]:
    """Relative parts of the files under ``top`` matching ``pattern`` (``/``-separated,
    ``*``/``?``/``[...]`` within a component, ``**`` for zero or more directories).
    Symlinks followed, hidden names skipped (unless the pattern component itself
    starts with ``.``)."""
    segs = [s for s in pattern.split("/") if s not in ("", ".")]
    out: set[tuple[str, ...]] = set()
    seen: set[tuple[int, tuple[str, ...]]] = set()

    def rec(path: str, rel: tuple[str, ...], i: int, chain: tuple) -> None:
        if (i, rel) in seen:
            return
        seen.add((i, rel))
        seg = segs[i]
        last = i == len(segs) - 1
        if seg == "**":
            if last:  # a trailing ** matches every file below
                for sub, files in tree.walk(path):
                    for f in files:
                        out.add(rel + sub + (f,))
                return
            rec(path, rel, i + 1, chain)
            dirs, _ = tree.listing(path)
            for d in dirs:
                p = tree.join(path, d)
                ident = tree.ident(p)
                if ident is not None and ident not in chain:
                    rec(p, rel + (d,), i, chain + (ident,))
            return
        if not any(c in seg for c in "*?["):
            p = tree.join(path, seg)
            if last:
                if tree.isfile(p):
                    out.add(rel + (seg,))
            elif tree.isdir(p):
                rec(p, rel + (seg,), i + 1, chain + (tree.ident(p),))
            return
        keep = lambda name: ((not name.startswith(".") or seg.startswith("."))  # noqa: E731
                             and fnmatch.fnmatchcase(name, seg))
        for name, kind in tree.entries(path, keep):
            if last:
                if kind == "file":
                    out.add(rel + (name,))
            elif kind == "dir":
                p = tree.join(path, name)
                ident = tree.ident(p)
                if ident is not None and ident not in chain:
                    rec(p, rel + (name,), i + 1, chain + (ident,))

    if segs:
        rec(top, (), 0, (tree.ident(top),))
    return sorted(out)


# --------------------------------------------------------------------------- layouts


class _Options:
    """Validated options of one :func:`discover` call."""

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

    def find(self, root: str, opts: _Options) -> list[Sample]:  # pragma: no cover
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r}: {self.summary}>"

    def _sample(self, tree, root: str, root_path: Path, key: str, view: str, subset: str,
                split: str | None, other: str | None, left: Path | None,
                right: Path | None, sparse: bool | None = None) -> Sample:
        return Sample(key=key, path=tree.path(root, key), dataset=self.name, view=view,
                      subset=subset, split=split, other_view_key=other, left_image=left,
                      right_image=right, sparse=self.sparse if sparse is None else sparse,
                      root=root_path)


_SCENEFLOW_PARTS = {"flyingthings3d": "FlyingThings3D", "driving": "Driving",
                    "monkaa": "Monkaa"}
_FT3D_SPLITS = {"TRAIN": "train", "TEST": "test"}


class SceneFlowLayout(Layout):
    """SceneFlow (FlyingThings3D, Driving, Monkaa), dense PFM ground truth.

    ROOT holds any of the three parts (folder names matched case-insensitively)::

        ROOT/
            FlyingThings3D/
                disparity/
                    TRAIN/                     split "train" (TRAIN/TEST: any case)
                        A/ B/ C/
                            0000/
                                left/  0006.pfm ... 0015.pfm
                                right/ 0006.pfm ... 0015.pfm
                    TEST/                      split "test"
                        A/ B/ C/ ...
                frames_cleanpass/              optional: images, same tree, .png
                    TRAIN/A/0000/left/0006.png, right/0006.png, ...
                frames_finalpass/              optional, same tree
            Driving/                           split "train" only
                disparity/35mm_focallength/scene_forwards/fast/left/0001.pfm
                frames_cleanpass/35mm_focallength/scene_forwards/fast/left/0001.png
            Monkaa/                            split "train" only
                disparity/<scene>/left/0048.pfm
                frames_cleanpass/<scene>/left/0048.png

    or ROOT is one part itself (ROOT named ``FlyingThings3D``, ``Driving`` or
    ``Monkaa``, containing ``disparity/``); its keys then start at ``disparity/``.

    Disparity files are ``disparity/**/{left,right}/*.pfm``. Every part present
    must contribute files for each view and split asked for, and every
    FlyingThings3D file must lie under ``TRAIN/`` or ``TEST/``. The other view is
    the same name under the sibling ``right/`` (``left/``) folder; the images are
    the same relative path below ``frames_cleanpass/`` (else ``frames_finalpass/``)
    with ``.png``.

    Honours ``split`` (``"train"``, ``"test"``, ``"all"``) and ``views``.
    :func:`load_disparity` returns absolute values.
    """

    name = "sceneflow"
    summary = "FlyingThings3D/, Driving/, Monkaa/ with disparity/**/{left,right}/*.pfm"
    views = ("left", "right")
    splits = ("train", "test")
    absolute_values = True
    expected = "FlyingThings3D/, Driving/ or Monkaa/ with disparity/**/{views}/*.pfm"
    images = "frames_cleanpass/ or frames_finalpass/ mirroring disparity/ with .png"

    def _parts(self, tree, root: str, views_glob: str) -> list[tuple[tuple[str, ...], str]]:
        dirs, _ = tree.listing(root)
        parts: dict[str, str] = {}
        for d in dirs:
            canon = _SCENEFLOW_PARTS.get(d.lower())
            if canon is None:
                continue
            if canon in parts:
                raise DatasetLayoutError(
                    f"{root} holds both {parts[canon]}/ and {d}/; keep one {canon} folder")
            parts[canon] = d
        if parts:
            return [((d,), canon) for canon, d in sorted(parts.items())]
        expected = self.expected.format(views=views_glob)
        if "disparity" in dirs:
            names = [tree.basename(root), tree.realname(root)]
            for n in names:
                canon = _SCENEFLOW_PARTS.get(n.lower())
                if canon is not None:
                    return [((), canon)]
            raise DatasetLayoutError(
                f"expected {expected} under {root}; found disparity/ directly in it, but "
                f"a single SceneFlow part is recognised by the folder name, and "
                f"{tree.basename(root)!r} is none of FlyingThings3D, Driving, Monkaa "
                f"(pass the folder above it, or name it after its part)")
        raise DatasetLayoutError(f"expected {expected} under {root}; {_found(tree, root)}")

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        views_glob = opts.views[0] if len(opts.views) == 1 else "{left,right}"
        out: list[Sample] = []
        for prefix, canon in self._parts(tree, root, views_glob):
            base = tree.join(root, *prefix)
            pre = "/".join(prefix + ("disparity",)) + "/"
            where = pre.rstrip("/")
            disp = tree.join(base, "disparity")
            if not tree.isdir(disp):
                raise DatasetLayoutError(
                    f"expected {where}/ (SceneFlow ground truth) under {root}; "
                    f"in {'/'.join(prefix) or '.'}/ {_found(tree, base)}")
            leaves: dict[tuple[str, ...], set[str]] = {}
            for rel, files in tree.walk(disp):
                if rel and rel[-1] in VIEWS:
                    names = {f for f in files if f.endswith(".pfm")}
                    if names:
                        leaves[rel] = names
            if tree.isdir(tree.join(base, "frames_cleanpass")):
                img_root = tree.join(base, "frames_cleanpass")
            elif tree.isdir(tree.join(base, "frames_finalpass")):
                img_root = tree.join(base, "frames_finalpass")
            else:
                img_root = None
            img_cache: dict[tuple[str, ...], set[str]] = {}
            pairs: dict[tuple[tuple[str, ...], str], tuple[Path, Path]] = {}
            seq_paths: dict[tuple[str, ...], tuple[Path, Path | None]] = {}

            def images(rel_dir):
                got = img_cache.get(rel_dir)
                if got is None:
                    got = set(tree.listing(tree.join(img_root, *rel_dir))[1])
                    img_cache[rel_dir] = got
                return got

            disp_path = tree.path(disp)

            counts = {v: 0 for v in opts.views}
            for rel in sorted(leaves):
                view = rel[-1]
                if canon == "FlyingThings3D":
                    split = _FT3D_SPLITS.get(rel[0].upper()) if len(rel) > 1 else None
                    if split is None:
                        raise DatasetLayoutError(
                            f"{pre}{'/'.join(rel)}/ under {root}: FlyingThings3D "
                            f"disparities must lie under {pre}TRAIN/ or {pre}TEST/, "
                            f"found {rel[0]!r} instead")
                else:
                    split = "train"
                if view not in opts.views or (opts.split != "all" and split != opts.split):
                    continue
                other_rel = rel[:-1] + ("right" if view == "left" else "left",)
                other_names = leaves.get(other_rel, ())
                reldir = "/".join(rel)
                other_dir = "/".join(other_rel)
                seq = seq_paths.get(rel[:-1])
                if seq is None:  # left/ and right/ share their parent's parsed Path
                    seq = (tree.path(disp_path, *rel[:-1]),
                           None if img_root is None else tree.path(img_root, *rel[:-1]))
                    seq_paths[rel[:-1]] = seq
                leaf = tree.child(seq[0], view)
                if img_root is not None:
                    img_l = images(rel[:-1] + ("left",))
                    img_r = images(rel[:-1] + ("right",))
                    img_l_dir = tree.child(seq[1], "left")
                    img_r_dir = tree.child(seq[1], "right")
                for name in leaves[rel]:
                    other = f"{pre}{other_dir}/{name}" if name in other_names else None
                    left = right = None
                    if img_root is not None:
                        png = name[:-4] + ".png"
                        if png in img_l and png in img_r:
                            # both views' samples share one pair of Path objects
                            pair = pairs.get((rel[:-1], png))
                            if pair is None:
                                pair = (tree.child(img_l_dir, png), tree.child(img_r_dir, png))
                                pairs[(rel[:-1], png)] = pair
                            left, right = pair
                    out.append(Sample(f"{pre}{reldir}/{name}", tree.child(leaf, name),
                                      self.name, view, canon, split, other, left, right,
                                      False, root_path))
                    counts[view] += 1
            if opts.split == "test" and canon != "FlyingThings3D":
                continue  # Driving and Monkaa have no test split
            for view, n in counts.items():
                if n == 0:
                    sub = {"all": "", "train": "TRAIN/", "test": "TEST/"}[opts.split] \
                        if canon == "FlyingThings3D" else ""
                    raise DatasetLayoutError(
                        f"no SceneFlow disparity files for split={opts.split!r}, "
                        f"view {view!r}: {pre}{sub}**/{view}/*.pfm matched nothing "
                        f"under {root}")
        if not out:
            raise DatasetLayoutError(
                f"no SceneFlow disparity files for split={opts.split!r} under {root}: "
                f"FlyingThings3D/disparity/TEST/**/{views_glob}/*.pfm matched nothing "
                f"(Driving and Monkaa have no test split)")
        return out


class _KittiLayout(Layout):
    sparse = True
    splits = ("train",)
    options = frozenset({"kitti_gt"})
    gt_dirs: dict[tuple[str, str], str] = {}
    image_dirs = ("", "")
    other_dirs: tuple[str, ...] = ()
    other_name = ""

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        training = tree.join(root, "training")
        first = self.gt_dirs[(opts.kitti_gt, opts.views[0])]
        if not tree.isdir(training):
            hint = ""
            dirs, _ = tree.listing(root)
            if first in dirs:
                hint = " (ROOT looks like the training/ folder itself: pass its parent)"
            raise DatasetLayoutError(f"expected training/{first}/*_10.png under {root} "
                                     f"({self.summary}); {_found(tree, root)}{hint}")
        train_dirs, _ = tree.listing(training)
        gt: dict[str, set[str]] = {}
        for (kind, view), d in self.gt_dirs.items():
            if kind == opts.kitti_gt:
                gt[view] = {f for f in tree.listing(tree.join(training, d))[1]
                            if fnmatch.fnmatchcase(f, "*_10.png")}
        for view in opts.views:
            d = self.gt_dirs[(opts.kitti_gt, view)]
            if d not in train_dirs:
                hint = ""
                if any(x in train_dirs for x in self.other_dirs):
                    hint = f" (this looks like {self.other_name}: use dataset=" \
                           f"{self.other_name.lower().replace(' ', '')!r})"
                raise DatasetLayoutError(
                    f"expected training/{d}/*_10.png under {root} ({self.summary}); "
                    f"in training/ {_found(tree, training)}{hint}")
            if not gt[view]:
                raise DatasetLayoutError(f"no KITTI ground truth under {root}: "
                                         f"training/{d}/*_10.png matched nothing")
        img_l = set(tree.listing(tree.join(training, self.image_dirs[0]))[1])
        img_r = set(tree.listing(tree.join(training, self.image_dirs[1]))[1])
        out = []
        for view in opts.views:
            d = self.gt_dirs[(opts.kitti_gt, view)]
            other_view = "right" if view == "left" else "left"
            od = self.gt_dirs.get((opts.kitti_gt, other_view))
            for name in gt[view]:
                other = f"training/{od}/{name}" if od and name in gt.get(other_view, ()) \
                    else None
                left = right = None
                if name in img_l and name in img_r:
                    left = tree.path(training, self.image_dirs[0], name)
                    right = tree.path(training, self.image_dirs[1], name)
                out.append(self._sample(tree, root, root_path, f"training/{d}/{name}", view,
                                        "training", "train", other, left, right))
        return out


class Kitti2015Layout(_KittiLayout):
    """KITTI 2015 scene flow, sparse 16-bit PNG ground truth (``value / 256``, 0 invalid).

    ROOT holds the ``training/`` folder (``testing/`` has no ground truth)::

        ROOT/
            training/
                disp_occ_0/  000000_10.png ...   left view, all pixels (default)
                disp_noc_0/  000000_10.png ...   left view, non-occluded (kitti_gt="noc")
                disp_occ_1/  000000_10.png ...   views=("left", "right"): see the note below
                disp_noc_1/  000000_10.png ...
                image_2/     000000_10.png 000000_11.png ...   left images
                image_3/     000000_10.png 000000_11.png ...   right images

    Only ``*_10.png`` frames have ground truth; ``_11`` files are never matched. A
    pair's images are the same file name in ``image_2/`` and ``image_3/``.

    Honours ``kitti_gt`` (``"occ"``, ``"noc"``) and ``views``. Samples have
    subset ``"training"``, split ``"train"`` and ``sparse=True``.

    ``disp_*_1`` is what ``views=("left", "right")`` adds; KITTI's devkit defines it
    as the second frame's (t+1) disparity mapped into the reference frame, not a
    right-view disparity, so it is no flip target (the training loader refuses
    flips for this layout).
    """

    name = "kitti2015"
    summary = "KITTI 2015: training/disp_{occ,noc}_{0,1}/*_10.png"
    views = ("left", "right")
    gt_dirs = {("occ", "left"): "disp_occ_0", ("noc", "left"): "disp_noc_0",
               ("occ", "right"): "disp_occ_1", ("noc", "right"): "disp_noc_1"}
    image_dirs = ("image_2", "image_3")
    other_dirs = ("disp_occ", "disp_noc", "colored_0")
    other_name = "KITTI 2012"
    images = "training/image_2/ and training/image_3/, same file name"
    no_flip_reason = ("disp_occ_1/ holds the disparity of the second frame (t+1), not the "
                      "right view's")


class Kitti2012Layout(_KittiLayout):
    """KITTI 2012 stereo, sparse 16-bit PNG ground truth (``value / 256``, 0 invalid).

    ROOT holds the ``training/`` folder::

        ROOT/
            training/
                disp_occ/    000000_10.png ...   all pixels (default)
                disp_noc/    000000_10.png ...   non-occluded (kitti_gt="noc")
                colored_0/   000000_10.png 000000_11.png ...   left images
                colored_1/   000000_10.png 000000_11.png ...   right images

    Only ``*_10.png`` frames have ground truth; ``_11`` files are never matched.
    KITTI 2012 has no right-view ground truth: ``views`` must be ``("left",)``.

    Honours ``kitti_gt`` (``"occ"``, ``"noc"``). Samples have subset
    ``"training"``, split ``"train"`` and ``sparse=True``.
    """

    name = "kitti2012"
    summary = "KITTI 2012: training/disp_{occ,noc}/*_10.png"
    views = ("left",)
    gt_dirs = {("occ", "left"): "disp_occ", ("noc", "left"): "disp_noc"}
    image_dirs = ("colored_0", "colored_1")
    other_dirs = ("disp_occ_0", "disp_noc_0", "image_2")
    other_name = "KITTI 2015"
    images = "training/colored_0/ and training/colored_1/, same file name"


class _SceneFolderLayout(Layout):
    """Scene folders directly below ROOT, one pair each."""

    gt_names: tuple[tuple[str, str | None], ...] = ()

    def _image_dir(self, tree, root: str, scenes_dir: str, pre: str, scene: str) -> str:
        return tree.join(scenes_dir, scene)

    def _scan_root(self, tree, root: str) -> tuple[str, str]:
        """(directory holding the scene folders, key prefix)."""
        return root, ""

    def _hint(self, tree, root: str, dirs: list[str]) -> str:
        return ""

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        scenes_dir, pre = self._scan_root(tree, root)
        dirs, _ = tree.listing(scenes_dir)
        left_names = " or ".join(g[0] for g in self.gt_names)
        out = []
        no_gt = []
        n_scenes = 0
        found_views = {v: 0 for v in opts.views}
        for scene in dirs:
            _, files = tree.listing(tree.join(scenes_dir, scene))
            have = [g for g in self.gt_names if g[0] in files]
            if len(have) > 1:
                raise DatasetLayoutError(
                    f"{tree.join(scenes_dir, scene)} holds both "
                    f"{' and '.join(g[0] for g in have)}; keep one ground truth per scene")
            if not have:
                if "im0.png" in files:
                    no_gt.append(scene)
                continue
            n_scenes += 1
            gl, gr = have[0]
            exists = {"left": gl, "right": gr if gr in files else None}
            img_dir = self._image_dir(tree, root, scenes_dir, pre, scene)
            _, img_files = tree.listing(img_dir)
            left = right = None
            if "im0.png" in img_files and "im1.png" in img_files:
                left, right = tree.path(img_dir, "im0.png"), tree.path(img_dir, "im1.png")
            for view in opts.views:
                fname = exists[view]
                if fname is None:
                    continue
                oname = exists["right" if view == "left" else "left"]
                other = f"{pre}{scene}/{oname}" if oname else None
                out.append(self._sample(tree, root, root_path, f"{pre}{scene}/{fname}", view,
                                        scene, None, other, left, right))
                found_views[view] += 1
        if n_scenes == 0:
            images_only = (f"; {len(no_gt)} of them have im0.png but no {left_names}"
                           if no_gt else "")
            raise DatasetLayoutError(
                f"expected {self.expected} under {scenes_dir}; "
                f"{_found(tree, scenes_dir)}{images_only}{self._hint(tree, root, dirs)}")
        if no_gt:
            shown = ", ".join(s + "/" for s in no_gt[:8]) + (", ..." if len(no_gt) > 8 else "")
            raise DatasetLayoutError(
                f"{len(no_gt)} scene folder(s) under {scenes_dir} have im0.png but no "
                f"{left_names} ground truth: {shown} (test scenes? point ROOT at a "
                f"folder of training scenes only)")
        for view, n in found_views.items():
            if n == 0:
                names = " or ".join(f"*/{g[1]}" for g in self.gt_names if g[1])
                raise DatasetLayoutError(
                    f"no {view}-view ground truth under {scenes_dir}: {names} "
                    f"matched nothing")
        return out


class MiddleburyLayout(_SceneFolderLayout):
    """Middlebury (2014 scenes or MiddEval3), dense PFM ground truth (``inf`` invalid).

    ROOT holds scene folders directly, e.g. the 2014 scenes or one MiddEval3
    resolution folder (``MiddEval3/trainingH``)::

        ROOT/                          ROOT = MiddEval3/trainingH/ (or F, Q)
            Adirondack-perfect/            Adirondack/
                disp0.pfm  (left)              disp0GT.pfm  (left)
                disp1.pfm  (right)             disp1GT.pfm  (right, if present)
                im0.png im1.png                im0.png im1.png
            Motorcycle-imperfect/          Motorcycle/
                ...                            ...

    A scene holds ``disp0.pfm`` or ``disp0GT.pfm`` (both is an error); the right
    view is ``disp1.pfm`` / ``disp1GT.pfm`` beside it. A folder with ``im0.png``
    but no ground truth (a test scene) is an error; folders with neither are not
    scenes and are ignored. Subset = scene folder name; split None.

    Honours ``views``.
    """

    name = "middlebury"
    summary = "Middlebury: <Scene>/disp0.pfm or <Scene>/disp0GT.pfm (+ disp1*)"
    views = ("left", "right")
    gt_names = (("disp0.pfm", "disp1.pfm"), ("disp0GT.pfm", "disp1GT.pfm"))
    expected = "scene folders with disp0.pfm or disp0GT.pfm (e.g. Adirondack-perfect/disp0.pfm)"
    images = "im0.png and im1.png in the scene folder"

    def _hint(self, tree, root, dirs):
        res = [d for d in dirs if re.fullmatch(r"training[FQH]", d)]
        if res:
            return (" (ROOT looks like MiddEval3/ itself: pass one resolution folder, "
                    + " or ".join(tree.join(root, d) for d in res) + ")")
        return ""


class Eth3dLayout(_SceneFolderLayout):
    """ETH3D two-view stereo, PFM ground truth (``inf`` invalid), left view only.

    ROOT holds scene folders with ``disp0GT.pfm`` (and the images beside them), or
    is ``two_view_training_gt/`` next to ``two_view_training/`` (images there), or
    holds those two folders (the archives unpacked side by side)::

        ROOT/                      ROOT/                     (ROOT = ETH3D/)
            delivery_area_1l/          two_view_training_gt/
                disp0GT.pfm                delivery_area_1l/disp0GT.pfm
                im0.png im1.png        two_view_training/
            electro_1l/                    delivery_area_1l/im0.png im1.png
                ...

    Keys of the last form start with ``two_view_training_gt/``. Subset = scene
    name; split None. Honours no option (``views`` must be ``("left",)``).
    """

    name = "eth3d"
    summary = "ETH3D: <scene>/disp0GT.pfm"
    gt_names = (("disp0GT.pfm", None),)
    expected = "scene folders with disp0GT.pfm (e.g. delivery_area_1l/disp0GT.pfm)"
    images = "im0.png and im1.png in the scene folder (or in two_view_training/<scene>/)"

    def _scan_root(self, tree, root):
        dirs, _ = tree.listing(root)
        if "two_view_training_gt" in dirs and not any(
                tree.isfile(tree.join(root, d, "disp0GT.pfm")) for d in dirs):
            return tree.join(root, "two_view_training_gt"), "two_view_training_gt/"
        return root, ""

    def _image_dir(self, tree, root, scenes_dir, pre, scene):
        if pre:
            return tree.join(root, "two_view_training", scene)
        if tree.basename(root) == "two_view_training_gt":
            sib = tree.join(tree.dirname(root), "two_view_training",
                               scene)
            if tree.isdir(sib):
                return sib
        return tree.join(root, scene)

    def _hint(self, tree, root, dirs):
        if "two_view_training" in dirs or tree.basename(root) == "two_view_training":
            return (" (two_view_training/ holds only images; the ground truth ships "
                    "separately as two_view_training_gt/)")
        return ""


def _key_of(tree, root: str, raw: str) -> str | None:
    """Normalised POSIX key of a path given relative to (or absolute under) ROOT, or
    (a root at a URL) a URL under ROOT; None if it leaves ROOT."""
    if tree.remote:
        if "://" in raw:
            if not raw.startswith(root.rstrip("/") + "/"):
                return None
            raw = raw[len(root.rstrip("/")) + 1:]
        elif raw.startswith("/"):
            return None
        p = raw
    else:
        p = raw.replace(os.sep, "/") if os.sep != "/" else raw
        if os.path.isabs(raw):
            try:
                p = Path(os.path.abspath(raw)).relative_to(root).as_posix()
            except ValueError:
                return None
    p = posixpath.normpath(p)
    if p in (".", "") or p == ".." or p.startswith("../") or p.startswith("/"):
        return None
    return p


def _subset_of(key: str) -> str:
    return key.split("/", 1)[0] if "/" in key else "."


def _list_location(lf) -> str:
    """A list file as a local path (``file://`` URLs become their path) or a URL."""
    from gtcompile import _fs

    if not _fs.is_url(lf):
        return os.fspath(lf)
    remote, where = _fs.split_root(lf)
    return where


def _read_list(lf: str) -> str:
    """The text of a list file, local or at a URL."""
    from gtcompile import _fs

    if _fs.is_url(lf):
        return _fs.read_text_url(lf, "list file")
    return _LOCAL.read_text(lf, "list file")


class ListLayout(Layout):
    """Disparity files named in a list file (the training lists people already have).

    Each non-blank line that does not start with ``#`` holds whitespace-separated
    paths relative to ROOT (or absolute paths under ROOT), e.g.::

        # left image                  right image                   disparity
        Driving/frames_cleanpass/.../left/0001.png  .../right/0001.png  Driving/disparity/.../left/0001.pfm

    ``column`` (0-based; negative counts from the end, ``-1`` = last) selects the
    disparity path; ``image_columns=(l, r)`` optionally names the columns of the
    left and right images. Every listed disparity file must exist (the error names
    the list file, the line and the path); a key listed twice is an error. Paths
    with spaces are not supported. Keys are the listed paths normalised (``a/./b``
    -> ``a/b``); subset = first path component of the key; view ``"left"``; split
    None; ``sparse`` as given (default False). No value convention is applied by
    :func:`load_disparity`.

    Honours ``list_file`` (required), ``column``, ``image_columns``, ``sparse``.
    """

    name = "list"
    summary = "paths listed in a text file (list_file=, column=)"
    options = frozenset({"list_file", "column", "image_columns", "sparse"})
    images = "the image_columns of the list file"

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        lf = opts.list_file
        if lf is None:
            raise DatasetOptionError("list_file is required for dataset='list'")
        lf = _list_location(lf)
        lines = _read_list(lf).splitlines()
        cols = [opts.column] + list(opts.image_columns or ())
        first_line: dict[str, int] = {}
        out = []
        for lineno, line in enumerate(lines, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            fields = s.split()
            for c in cols:
                if not -len(fields) <= c < len(fields):
                    raise DatasetLayoutError(
                        f"{lf}:{lineno}: line has {len(fields)} column(s), column {c} "
                        f"(0-based) does not exist: {s!r}")
            raw = fields[opts.column]
            key = _key_of(tree, root, raw)
            if key is None:
                raise DatasetLayoutError(f"{lf}:{lineno}: path {raw!r} is not inside the "
                                         f"dataset root {root}")
            if key in first_line:
                raise DatasetLayoutError(f"{lf}:{lineno}: duplicate disparity key {key} "
                                         f"(first listed on line {first_line[key]})")
            first_line[key] = lineno
            path = tree.join(root, key)
            if not tree.isfile(path):
                raise DatasetLayoutError(f"{lf}:{lineno}: listed disparity file {path} does "
                                         f"not exist")
            left = right = None
            if opts.image_columns:
                li, ri = (fields[c] if tree.remote and "://" in fields[c]
                          else tree.join(root, fields[c]) for c in opts.image_columns)
                if tree.isfile(li) and tree.isfile(ri):
                    left, right = tree.path(tree.abspath(li)), tree.path(tree.abspath(ri))
            out.append(self._sample(tree, root, root_path, key, "left", _subset_of(key), None,
                                    None, left, right, opts.sparse))
        if not out:
            raise DatasetLayoutError(f"list file {lf} lists no files (only blank or "
                                     f"# comment lines)")
        return out


class GlobLayout(Layout):
    """Disparity files matching a glob pattern relative to ROOT.

    ``pattern`` uses pathlib glob syntax: ``*``, ``?`` and ``[...]`` within one
    path component, ``**`` for zero or more directories, e.g.
    ``"**/disp0GT.pfm"`` or ``"*/disparity/*.png"``; a trailing ``**`` matches every
    file below (pathlib would give directories). Only files match; symlinks
    are followed; names starting with ``.`` are skipped unless the pattern
    component starts with ``.``. Keys are the matched paths relative to ROOT;
    subset = first path component; view ``"left"``; split None; ``sparse`` as
    given (default False); no value convention is applied.

    Honours ``pattern`` (required) and ``sparse``.
    """

    name = "glob"
    summary = "files matching a glob pattern under ROOT (pattern=)"
    options = frozenset({"pattern", "sparse"})
    images = "none (glob samples carry no images)"
    has_images = False

    def find(self, root, opts):
        tree = opts.tree
        root_path = tree.path(root)
        pat = opts.pattern
        if not isinstance(pat, str) or not pat.strip():
            raise DatasetOptionError(f"pattern is required for dataset='glob' (a glob "
                                     f"relative to ROOT, e.g. '**/*.pfm'), got {pat!r}")
        pat = pat.replace("\\", "/") if os.sep == "\\" else pat
        if pat.startswith("/") or os.path.isabs(pat):
            raise DatasetOptionError(f"pattern must be relative to ROOT, got {pat!r}")
        if ".." in pat.split("/"):
            raise DatasetOptionError(f"pattern must stay inside ROOT (no '..'), got {pat!r}")
        out = []
        for parts in _glob_match(tree, root, pat):
            key = "/".join(parts)
            out.append(self._sample(tree, root, root_path, key, "left", _subset_of(key), None,
                                    None, None, None, opts.sparse))
        if not out:
            raise DatasetLayoutError(f"pattern {pat!r} matched no files under {root}")
        return out


#: Layout name -> layout object (docstring = expected tree and options).
LAYOUTS: dict[str, Layout] = {
    lay.name: lay for lay in (SceneFlowLayout(), Kitti2015Layout(), Kitti2012Layout(),
                              MiddleburyLayout(), Eth3dLayout(), ListLayout(), GlobLayout())
}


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
    samples, _tree = _discover(root, dataset, split=split, views=views, kitti_gt=kitti_gt,
                               list_file=list_file, column=column, pattern=pattern,
                               image_columns=image_columns, sparse=sparse)
    return samples


def _discover(root, dataset: str = "sceneflow", *, split: str = "all",
              views: Iterable[str] = ("left",), kitti_gt: str = "occ", list_file=None,
              column: int = 0, pattern: str | None = None, image_columns=None,
              sparse: bool | None = None, tree=None):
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
                                 f" {have}; use split='all'")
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
    if isinstance(column, bool) or not isinstance(column, (int, np.integer)):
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
    if sparse is not None and not isinstance(sparse, (bool, np.bool_)):
        raise DatasetOptionError(f"sparse must be True, False or None, got {sparse!r}")
    opts = _Options(split=split, views=vs, kitti_gt=kitti_gt, list_file=list_file,
                    column=int(column), pattern=pattern, image_columns=image_columns,
                    sparse=None if sparse is None else bool(sparse))

    tree_root, root_s = _tree_for(root)
    tree = tree_root if tree is None else tree
    opts.tree = tree
    if not tree.isdir(root_s):
        if tree.exists(root_s):
            raise DatasetLayoutError(f"dataset root {root_s} is not a directory")
        raise DatasetLayoutError(f"dataset root {root_s} does not exist")
    samples = layout.find(root_s, opts)
    samples.sort(key=lambda s: s.key)
    return samples, tree
