"""The registry: every dataset layout, in the order :data:`LAYOUTS` lists them.

A new layout is one file of this package (a :class:`~gtcompile.datasets.layout.Layout`
subclass with its docstring tree, attributes, discovery and detection), and here
its import and one entry in the list. :data:`LAYOUTS` (and so ``--dataset``'s
choice and help, ``build.DATASETS`` and detection) follow by themselves.
"""
from __future__ import annotations

from gtcompile.datasets.eth3d import Eth3dLayout
from gtcompile.datasets.glob import GlobLayout
from gtcompile.datasets.kitti import Kitti2012Layout, Kitti2015Layout
from gtcompile.datasets.layout import LAYOUTS
from gtcompile.datasets.listfile import ListLayout
from gtcompile.datasets.middlebury import MiddleburyLayout
from gtcompile.datasets.sceneflow import SceneFlowLayout

__all__ = ["LAYOUTS", "SceneFlowLayout", "Kitti2015Layout", "Kitti2012Layout",
           "MiddleburyLayout", "Eth3dLayout", "ListLayout", "GlobLayout"]

LAYOUTS.update((lay.name, lay) for lay in (
    SceneFlowLayout(),
    Kitti2015Layout(),
    Kitti2012Layout(),
    MiddleburyLayout(),
    Eth3dLayout(),
    ListLayout(),
    GlobLayout(),
))
