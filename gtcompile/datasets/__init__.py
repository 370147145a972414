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
one of its own ancestors is not entered twice; a walk that reaches one real directory
by more than :data:`~gtcompile.datasets.tree.MAX_LINK_PATHS` paths, links fanning
out, is an error, never a shortened walk), names starting with ``.`` are
ignored, and nothing is guessed: a ROOT that does not match raises
:class:`~gtcompile.errors.DatasetLayoutError` saying what was expected and what was
found, and an option the layout cannot honour raises :class:`DatasetOptionError`.
The trees of all layouts are in ``docs/datasets.md`` and in each layout's docstring
(``help(LAYOUTS["kitti2015"])``).

The package: :mod:`~gtcompile.datasets.layout` (``Sample``, the ``Layout`` base,
``LAYOUTS``), one module per layout (``sceneflow``, ``kitti``, ``middlebury``,
``eth3d``, ``listfile``, ``glob``), :mod:`~gtcompile.datasets.registry` (the list of
layouts), :mod:`~gtcompile.datasets.discovery` (``discover``, ``detect_dataset``,
``load_disparity``) and :mod:`~gtcompile.datasets.tree` (the ``Tree`` interface, the
local and fsspec trees, ``open_tree``).
"""
from __future__ import annotations

from gtcompile.errors import DatasetLayoutError, DatasetOptionError, GtcompileError  # noqa: F401
from gtcompile.datasets.layout import (  # noqa: F401
    KITTI_GT, LAYOUTS, PASSES, SPLITS, VIEWS, Layout, Options, Sample)
from gtcompile.datasets.registry import (  # noqa: F401  (fills LAYOUTS; the classes' 0.4 names)
    Eth3dLayout, GlobLayout, Kitti2012Layout, Kitti2015Layout, ListLayout, MiddleburyLayout,
    SceneFlowLayout)
from gtcompile.datasets.tree import (  # noqa: F401
    LOCAL, LocalTree, RemoteTree, Tree, join, open_tree, split_root)
from gtcompile.datasets.discovery import (detect_dataset, detect_with_tree, discover,
                                         discover_with_tree, load_disparity)

__all__ = [
    "discover",
    "load_disparity",
    "Sample",
    "Layout",
    "LAYOUTS",
    "DatasetOptionError",
    "SPLITS",
    "VIEWS",
    "open_tree",
    "discover_with_tree",
    "detect_dataset",
    "detect_with_tree",
]
