"""The ``glob`` layout: disparity files matching a glob pattern under ROOT."""
from __future__ import annotations

import fnmatch
import os

from gtcompile.datasets.layout import Layout, _subset_of
from gtcompile.datasets.tree import LinkPaths
from gtcompile.errors import DatasetLayoutError, DatasetOptionError


def _glob_match(tree, top: str, pattern: str) -> list[tuple[str, ...]]:
    """Relative parts of the files under ``top`` matching ``pattern`` (``/``-separated,
    ``*``/``?``/``[...]`` within a component, ``**`` for zero or more directories).
    Symlinks followed, hidden names skipped (unless the pattern component itself
    starts with ``.``); reaching one directory at one pattern component by more than
    :data:`~gtcompile.datasets.tree.MAX_LINK_PATHS` paths is an error
    (:class:`~gtcompile.datasets.tree.LinkPaths`)."""
    segs: list[str] = []
    for s in pattern.split("/"):
        if s not in ("", ".") and not (s == "**" and segs[-1:] == ["**"]):
            segs.append(s)  # "**/**" matches what "**" does
    out: set[tuple[str, ...]] = set()
    seen: set[tuple[int, tuple[str, ...]]] = set()
    paths = LinkPaths(top)

    def rec(path: str, rel: tuple[str, ...], i: int, chain: tuple) -> None:
        if (i, rel) in seen:
            return
        seen.add((i, rel))
        if chain[-1] is not None:  # one path per (component, directory) without links
            paths.enter((i, chain[-1]), rel, path)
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
            raise DatasetOptionError(f"pattern is required for dataset='glob' (the CLI's "
                                     f"--pattern: a glob relative to ROOT, e.g. '**/*.pfm'), "
                                     f"got {pat!r}")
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
