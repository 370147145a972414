"""Dataset trees: discovery's view of a dataset ROOT.

Every layout walks its ROOT through one small interface, :class:`Tree`, so that one
layout's code serves local folders and fsspec URLs (``s3://``, ``gs://``,
``memory://``, ...) alike:

- :class:`LocalTree` (one instance, :data:`LOCAL`): the operating system's calls.
  Sample paths are :class:`pathlib.Path` objects; symbolic links are followed (a
  link back to one of its own ancestors is not entered twice, and a walk that
  reaches one directory by more than :data:`MAX_LINK_PATHS` paths is refused:
  :class:`LinkPaths`).
- :class:`RemoteTree`: one fsspec file system. Everything a layout handles for a
  remote root is a URL string (the ROOT URL as given, ``/``-joined with the names
  below it), so error messages, ``Sample.path`` and the provenance name the object
  as the user would. Source stamps come from what ``fs.info``/``fs.ls`` report
  (:func:`gtcompile.sources.remote_stamp`).

Names starting with ``.`` are skipped by both. :func:`open_tree` picks the tree of a
root; ``file://`` (and ``local://``) URLs are local paths: they take the local tree,
with its symlink handling and nanosecond mtimes (see :func:`split_root`).
"""
from __future__ import annotations

import os
import posixpath
from pathlib import Path
from typing import Callable, Iterator, Protocol

from gtcompile.errors import DatasetLayoutError
from gtcompile.locations import LOCAL_PROTOCOLS, is_url, url_protocol
from gtcompile.sources import (fs_read_text, read_text_file, remote_stamp, source_stamp,
                               url_fs)

__all__ = ["Tree", "LocalTree", "RemoteTree", "LOCAL", "open_tree", "split_root", "join",
           "LinkPaths", "MAX_LINK_PATHS"]

#: The most paths by which one walk may reach the same real directory
#: ``(st_dev, st_ino)`` through symbolic links. A folder linked into a dataset under a
#: few names is walked under each of them (its samples are found once per name); but
#: links that fan out (every level linking the next twice) multiply the paths at
#: each level, so a tree of a few KB would take hours: a walk that reaches one
#: directory by more paths than this is a :class:`DatasetLayoutError` (never a
#: silently shortened walk). It bounds every walk to this many times the tree's real
#: directories.
MAX_LINK_PATHS = 8


class Tree(Protocol):
    """What a layout may ask of a dataset tree (:class:`LocalTree`,
    :class:`RemoteTree`). A location ``loc`` is a local path string or a URL string.

    Attributes
    ----------
    remote : bool
        True for a root at a URL (locations are URL strings, no symbolic links).
    """

    remote: bool

    def join(self, base: str, *names: str) -> str:
        """``base`` and ``names`` joined (a location)."""

    def path(self, base, *names: str):
        """The location as a :class:`Sample` records it (a Path, or a URL string)."""

    def child(self, base, name: str):
        """:meth:`path` of the single component ``name`` below ``base`` (fast)."""

    def basename(self, loc: str) -> str:
        """The last component of ``loc``."""

    def realname(self, loc: str) -> str:
        """The last component of ``loc`` after following links."""

    def dirname(self, loc: str) -> str:
        """The folder holding ``loc``."""

    def abspath(self, loc: str) -> str:
        """``loc`` made absolute."""

    def listing(self, loc: str) -> tuple[list[str], list[str]]:
        """Non-hidden ``(dirs, files)`` directly in ``loc``, each sorted; ``([], [])``
        if it is not a directory. A *file* is any entry that is not a directory after
        following links: a broken link, a FIFO or a socket too, so that a layout
        takes it as a sample like any other and reading it says what is wrong,
        instead of the sample silently missing from the build."""

    def entries(self, loc: str, keep: Callable[[str], bool]) -> list[tuple[str, str]]:
        """``(name, "dir" | "file")`` of the entries of ``loc`` (hidden ones too) whose
        name passes ``keep`` (a file as in :meth:`listing`)."""

    def walk(self, top: str) -> Iterator[tuple[tuple[str, ...], list[str]]]:
        """``(relative dir parts, non-hidden file names)`` of every non-hidden
        directory under ``top`` (``()`` first)."""

    def ident(self, loc: str):
        """A hashable identity of the directory ``loc`` (to stop at link cycles), or
        None."""

    def isdir(self, loc: str) -> bool: ...

    def isfile(self, loc: str) -> bool:
        """``loc`` is an entry that is not a directory (a *file* of :meth:`listing`)."""

    def exists(self, loc: str) -> bool: ...

    def stamp(self, loc) -> dict:
        """The source stamp of a file (:func:`gtcompile.sources.source_stamp`)."""

    def read_text(self, loc: str, what: str) -> str:
        """The UTF-8 text of a small file (a list file); ``what`` names it in errors."""


# ---------------------------------------------------------------------- local tree

# Building 40k+ Paths from strings dominates discovery time (pathlib re-parses every
# component); a child of an existing Path from one plain name skips that. pathlib's
# own iterdir/glob use this helper; where a Python lacks it, ``/`` gives the same Path.
_make_child = getattr(Path, "_make_child_relpath", None) or Path.__truediv__


def _child(base: Path, name: str) -> Path:
    """``base / name`` for a single path component ``name`` (a directory entry)."""
    return _make_child(base, name)


def _is_dir(e: os.DirEntry) -> bool:
    """The entry is a directory after following links. A link that cannot be
    followed (a loop, no permission) is not: it is listed as a file, and reading it
    names the error."""
    try:
        return e.is_dir()
    except OSError:
        return False


def _listing(path: str) -> tuple[list[str], list[str]]:
    """Non-hidden (dirs, files) directly in ``path`` (symlinks followed), each sorted;
    ([], []) if ``path`` is not a directory. Every entry that is not a directory is a
    file, broken links and FIFOs included (:meth:`Tree.listing`)."""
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
            (dirs if _is_dir(e) else files).append(e.name)
    dirs.sort()
    files.sort()
    return dirs, files


class LinkPaths:
    """The paths by which one walk of ``top`` reached each real directory.

    :meth:`enter` counts one more path to a directory; more than
    :data:`MAX_LINK_PATHS` paths to one is a :class:`DatasetLayoutError` naming it
    and two of its paths (symbolic links that fan out), so that no walk does more
    than ``MAX_LINK_PATHS`` times the work of the tree's real directories.

    Parameters
    ----------
    top : str
        The walk's top (a local path), as the message names it.
    """

    __slots__ = ("top", "limit", "first", "count")

    def __init__(self, top: str):
        self.top = top
        self.limit = MAX_LINK_PATHS
        self.first: dict = {}
        self.count: dict = {}

    def enter(self, key, rel: tuple[str, ...], path: str) -> None:
        """One more path ``rel`` (parts below ``top``; ``path`` the location) to the
        directory ``key`` (its identity, e.g. ``(st_dev, st_ino)``)."""
        n = self.count.get(key, 0) + 1
        self.count[key] = n
        if n == 1:
            self.first[key] = rel
        elif n > self.limit:
            first = os.path.join(self.top, *self.first[key])
            raise DatasetLayoutError(
                f"symbolic links under {self.top} lead to the directory "
                f"{os.path.realpath(path)} by more than {self.limit} paths ({first}, "
                f"{path}, ...): links that fan out multiply the paths at every level; "
                f"link a directory into the tree at most {self.limit} times "
                f"(gtcompile.datasets.tree.MAX_LINK_PATHS)")


def _walk(top: str) -> Iterator[tuple[tuple[str, ...], list[str]]]:
    """Yield ``(relative dir parts, non-hidden file names)`` for every directory under
    ``top`` (``top`` itself first as ``()``). Follows symlinks; a symlink to one of
    its own ancestors is not entered, and reaching one directory by more than
    :data:`MAX_LINK_PATHS` paths is an error (:class:`LinkPaths`)."""
    st = os.stat(top)
    paths = LinkPaths(top)
    paths.enter((st.st_dev, st.st_ino), (), top)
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
                if _is_dir(e):
                    subdirs.append(e)
                else:  # broken links and FIFOs too (see _listing)
                    files.append(e.name)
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
            paths.enter(ident, rel + (e.name,), e.path)
            stack.append((e.path, rel + (e.name,), chain + (ident,)))



def _local_entries(path: str, keep) -> list[tuple[str, str]]:
    """``(name, "dir" | "file")`` of the entries of ``path`` (hidden ones too,
    symlinks followed) whose name passes ``keep``; only those are classified. ``[]``
    if ``path`` is not a directory; one that cannot be listed (permissions) is a
    :class:`DatasetLayoutError`, as in :func:`_listing`, never an empty folder."""
    try:
        with os.scandir(path) as scan:
            it = list(scan)
    except (FileNotFoundError, NotADirectoryError):
        return []
    except OSError as err:
        raise DatasetLayoutError(f"cannot list {path}: {err.strerror or err}") from None
    out = []
    for e in it:
        if not keep(e.name):
            continue
        out.append((e.name, "dir" if _is_dir(e) else "file"))
    return out


def _local_ident(path: str):
    """``(st_dev, st_ino)`` of ``path`` (symlinks followed), None if it cannot be
    stat-ed."""
    try:
        s = os.stat(path)
    except OSError:
        return None
    return (s.st_dev, s.st_ino)


def _local_isfile(path: str) -> bool:
    """``path`` is an entry that is not a directory after following links (a broken
    link or a FIFO too: :meth:`Tree.listing`'s files)."""
    return os.path.lexists(path) and not os.path.isdir(path)


class LocalTree:
    """Discovery's view of a local dataset root: the operating system's calls (the
    interface :class:`RemoteTree` gives a root at a URL). Sample paths
    are :class:`pathlib.Path` objects."""

    remote = False
    join = staticmethod(os.path.join)
    listing = staticmethod(_listing)
    walk = staticmethod(_walk)
    entries = staticmethod(_local_entries)
    ident = staticmethod(_local_ident)
    isdir = staticmethod(os.path.isdir)
    isfile = staticmethod(_local_isfile)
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
        return source_stamp(os.fspath(path))

    @staticmethod
    def read_text(path: str, what: str) -> str:
        """:func:`gtcompile.sources.read_text_file`: a regular file or a pipe, never a
        device; a FIFO without a writer reads as empty; at most
        :data:`~gtcompile.sources.MAX_TEXT_BYTES`."""
        return read_text_file(path, what)



#: The local tree (it holds no state).
LOCAL = LocalTree()


# -------------------------------------------------------------------------- URLs
def split_root(root) -> tuple[bool, str]:
    """``(True, url)`` for a dataset root at a URL of a non-local file system, else
    ``(False, absolute local path)`` (``file://`` URLs become their path)."""
    if not is_url(root):
        return False, os.path.abspath(os.fspath(root))
    if url_protocol(root) in LOCAL_PROTOCOLS and "::" not in root:
        _fs, local = url_fs(root)
        return False, os.path.abspath(local)
    url = root.rstrip("/")
    if url.endswith(":/") or url.endswith(":"):  # "memory://" itself
        url = root
    return True, url


def join(base: str, *names: str) -> str:
    """``base`` and ``/``-separated ``names`` joined with ``/`` (URLs)."""
    parts = [base.rstrip("/")]
    for n in names:
        parts += [p for p in str(n).split("/") if p not in ("", ".")]
    return "/".join(parts)


def _basename(loc: str) -> str:
    return loc.rstrip("/").rsplit("/", 1)[-1]


# --------------------------------------------------------------------- remote tree
class RemoteTree:
    """Discovery's view of a dataset root at a URL (the interface of
    :class:`LocalTree`), over one fsspec file system.

    Every directory is listed at most once (``fs.ls`` with details; :meth:`walk` uses
    one recursive ``fs.find``, which object stores page through in 1,000-key
    requests), and the entries' details are kept, so the stamps of the discovered
    sources cost no request of their own (:meth:`stamp`). Names starting with ``.``
    are skipped as in a local walk. Object stores have no symbolic links.

    Parameters
    ----------
    url : str
        The root URL (no trailing ``/``).
    """

    remote = True

    def __init__(self, url: str):
        self.url = url
        self.fs, native = url_fs(url)
        self.native = native.rstrip("/") if native not in ("", "/") else native
        self._dirs: dict[str, dict | None] = {}

    # ---- locations
    def _nat(self, loc: str) -> str:
        if loc == self.url:
            return self.native
        if loc.startswith(self.url + "/"):
            rest = loc[len(self.url) + 1:]
            return rest if self.native == "" else f"{self.native.rstrip('/')}/{rest}"
        return self.fs._strip_protocol(loc).rstrip("/")

    join = staticmethod(join)
    path = staticmethod(join)

    @staticmethod
    def child(base: str, name: str) -> str:
        return f"{base}/{name}"

    basename = staticmethod(_basename)
    realname = staticmethod(_basename)

    @staticmethod
    def dirname(loc: str) -> str:
        head = loc.rstrip("/").rsplit("/", 1)[0]
        return loc if head.endswith(":/") or "://" not in head else head

    @staticmethod
    def abspath(loc: str) -> str:
        return loc

    # ---- listings
    def _listdir(self, loc: str) -> dict | None:
        """``{name: info}`` of the entries directly in ``loc``, None if it is not a
        directory."""
        nat = self._nat(loc)
        if nat in self._dirs:
            return self._dirs[nat]
        try:
            entries = self.fs.ls(nat, detail=True)
        except (FileNotFoundError, NotADirectoryError):
            entries = None
        except (OSError, ValueError) as e:  # permissions, credentials, network
            raise DatasetLayoutError(f"cannot list {loc}: {e}") from None
        out: dict | None
        if entries is None:
            out = None
        elif (len(entries) == 1 and entries[0].get("type") != "directory"
              and entries[0]["name"].rstrip("/") == nat):
            out = None  # ls of a file gives the file itself
        elif not entries and not self.fs.isdir(nat):
            out = None
        else:
            out = {}
            for e in entries:
                name = _basename(e["name"])
                if name and e["name"].rstrip("/") != nat:
                    out[name] = e
        self._dirs[nat] = out
        return out

    def listing(self, loc: str) -> tuple[list[str], list[str]]:
        """Non-hidden ``(dirs, files)`` directly in ``loc``, each sorted; ``([], [])``
        if it is not a directory."""
        d = self._listdir(loc)
        if not d:
            return [], []
        dirs = sorted(n for n, e in d.items()
                      if not n.startswith(".") and e.get("type") == "directory")
        files = sorted(n for n, e in d.items()
                       if not n.startswith(".") and e.get("type") != "directory")
        return dirs, files

    def entries(self, loc: str, keep) -> list[tuple[str, str | None]]:
        """``(name, "dir" | "file")`` of every entry of ``loc`` (hidden ones too) whose
        name passes ``keep``."""
        d = self._listdir(loc) or {}
        return [(n, "dir" if e.get("type") == "directory" else "file")
                for n, e in sorted(d.items()) if keep(n)]

    def _entry(self, loc: str) -> dict | None:
        parent, name = self.dirname(loc), _basename(loc)
        if parent == loc:
            return None
        d = self._listdir(parent)
        return None if d is None else d.get(name)

    def isdir(self, loc: str) -> bool:
        return self._listdir(loc) is not None

    def isfile(self, loc: str) -> bool:
        e = self._entry(loc)
        return e is not None and e.get("type") != "directory"

    def exists(self, loc: str) -> bool:
        return self.isfile(loc) or self.isdir(loc)

    def ident(self, loc: str):
        return loc

    def walk(self, top: str) -> Iterator[tuple[tuple[str, ...], list[str]]]:
        """``(relative dir parts, non-hidden file names)`` of every non-hidden
        directory under ``top`` (``()`` first), from one recursive listing."""
        nat = self._nat(top)
        try:
            found = self.fs.find(nat, withdirs=True, detail=True)
        except FileNotFoundError:
            found = {}
        except (OSError, ValueError) as e:
            raise DatasetLayoutError(f"cannot list {top}: {e}") from None
        base = nat.rstrip("/")
        dirs: dict[tuple[str, ...], dict] = {(): {}}
        for name, info in found.items():
            name = name.rstrip("/")
            if name == base or not name.startswith(base + "/" if base else ""):
                continue
            rel = tuple(name[len(base) + 1 if base else 0:].split("/"))
            for i in range(len(rel)):  # every ancestor is a directory
                dirs.setdefault(rel[:i], {})
            if info.get("type") == "directory":
                dirs.setdefault(rel, {})
                dirs[rel[:-1]].setdefault(rel[-1], {"name": name, "type": "directory"})
            else:
                dirs[rel[:-1]][rel[-1]] = info
        for rel in dirs:  # directories known only as ancestors
            if rel:
                dirs[rel[:-1]].setdefault(rel[-1], {"name": join(base, *rel),
                                                    "type": "directory"})
        for rel, d in dirs.items():
            self._dirs.setdefault(posixpath.join(base, *rel) if rel else nat, d)
        for rel in sorted(dirs):
            if any(p.startswith(".") for p in rel):
                continue
            yield rel, [n for n, e in dirs[rel].items()
                        if not n.startswith(".") and e.get("type") != "directory"]

    # ---- files
    def stamp(self, loc: str) -> dict:
        """:func:`remote_stamp` of a file, from the listing when it was listed."""
        e = self._entry(loc)
        if e is None or e.get("type") == "directory":
            return source_stamp(loc)
        return remote_stamp(e)

    def read_text(self, loc: str, what: str) -> str:
        """The UTF-8 text of a small file (a list file)."""
        return fs_read_text(self.fs, self._nat(loc), loc, what)


def open_tree(root) -> tuple[Tree, str]:
    """``(tree, root)``: :data:`LOCAL` and the absolute path of a local root (or a
    ``file://`` URL), or a :class:`RemoteTree` and the URL."""
    if not is_url(root):
        return LOCAL, os.path.abspath(os.fspath(root))
    remote, where = split_root(root)
    if not remote:
        return LOCAL, where
    return RemoteTree(where), where
