"""The ``list`` layout: disparity files named in a list file."""
from __future__ import annotations

import os
import posixpath
from pathlib import Path

from gtcompile.datasets.layout import Layout, _subset_of
from gtcompile.datasets.tree import LOCAL, split_root
from gtcompile.errors import DatasetLayoutError, DatasetOptionError
from gtcompile.locations import is_url
from gtcompile.sources import read_text_url


#: What an image column holds on a line whose sample has no images.
NO_IMAGE = "-"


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



def _listed_image(tree, root: str, lf: str, lineno: int, side: str, raw: str):
    """The path of an image named on line ``lineno`` of list file ``lf``: under ROOT
    (by the disparity's rule) and an existing file, else a DatasetLayoutError naming
    the line. A list that names its images means them: none is silently dropped."""
    key = _key_of(tree, root, raw)
    if key is None:
        raise DatasetLayoutError(f"{lf}:{lineno}: {side} image path {raw!r} is not inside "
                                 f"the dataset root {root}")
    path = tree.join(root, key)
    if not tree.isfile(path):
        raise DatasetLayoutError(f"{lf}:{lineno}: listed {side} image {path} "
                                 f"{_not_a_file(tree, path)}")
    return tree.path(tree.abspath(path))


def _not_a_file(tree, path: str) -> str:
    """Why a listed ``path`` that is no file of the tree is not one: ``"is a
    directory"`` (as :func:`gtcompile.sources.not_regular_reason` words it) or ``"does
    not exist"``."""
    return "is a directory" if tree.isdir(path) else "does not exist"


def _list_location(lf) -> str:
    """A list file as a local path (``file://`` URLs become their path) or a URL."""
    if not is_url(lf):
        return os.fspath(lf)
    remote, where = split_root(lf)
    return where


def _read_list(lf: str) -> str:
    """The text of a list file, local or at a URL (a regular file or a pipe, at most
    :data:`gtcompile.sources.MAX_TEXT_BYTES`, a leading UTF-8 byte order mark
    dropped: :func:`gtcompile.sources.read_text_file`)."""
    if is_url(lf):
        return read_text_url(lf, "list file")
    return LOCAL.read_text(lf, "list file")


class ListLayout(Layout):
    """Disparity files named in a list file (the training lists people already have).

    Each non-blank line that does not start with ``#`` holds whitespace-separated
    paths relative to ROOT (or absolute paths under ROOT), e.g.::

        # left image                  right image                   disparity
        Driving/frames_cleanpass/.../left/0001.png  .../right/0001.png  Driving/disparity/.../left/0001.pfm

    ``column`` (0-based; negative counts from the end, ``-1`` = last) selects the
    disparity path; ``image_columns=(l, r)`` optionally names the columns of the
    left and right images. Every listed disparity file, and every listed image, must
    exist and lie under ROOT (the error names the list file, the line and the path);
    ``-`` in both image columns says that a line's sample has no images (a listed
    directory is an error saying so). A key listed twice is an error. The list file
    is UTF-8 (a leading byte order mark is dropped), a regular file or a pipe (a FIFO
    without a writer reads as empty; a device is refused), of at most
    :data:`gtcompile.sources.MAX_TEXT_BYTES`. Paths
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
            raise DatasetOptionError("list_file is required for dataset='list' (the CLI's "
                                     "--list FILE)")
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
                raise DatasetLayoutError(f"{lf}:{lineno}: listed disparity file {path} "
                                         f"{_not_a_file(tree, path)}")
            left = right = None
            if opts.image_columns:
                shown = [fields[c] for c in opts.image_columns]
                if shown.count(NO_IMAGE) == 1:
                    raise DatasetLayoutError(f"{lf}:{lineno}: one image column is "
                                             f"{NO_IMAGE!r} (no image) and the other is not: "
                                             f"{s!r}")
                if NO_IMAGE not in shown:
                    left, right = (_listed_image(tree, root, lf, lineno, side, raw)
                                   for side, raw in zip(("left", "right"), shown))
            out.append(self._sample(tree, root, root_path, key, "left", _subset_of(key), None,
                                    None, left, right, opts.sparse))
        if not out:
            raise DatasetLayoutError(f"list file {lf} lists no files (only blank or "
                                     f"# comment lines)")
        return out
