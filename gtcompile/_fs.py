"""Dataset roots behind fsspec URLs (``s3://``, ``gs://``, ``memory://``, ...).

Discovery (:mod:`gtcompile.datasets`) walks a dataset ROOT through a small *tree*
interface; local roots get the operating system's calls (``gtcompile.datasets``'
own, unchanged), a root at a URL gets :class:`RemoteTree` here. Everything a layout
handles for a remote root is a URL string (the ROOT URL as given, ``/``-joined with
the names below it), so error messages, ``Sample.path`` and the provenance name the
object as the user would.

``file://`` (and ``local://``) URLs are local paths: they take the local code, with
its symlink handling and nanosecond mtimes (see :func:`split_root`).

Source stamps (change detection without reading a file) come from what
``fs.info``/``fs.ls`` report, see :func:`remote_stamp`.
"""
from __future__ import annotations

import os
import posixpath
from typing import Iterator

from gtcompile.errors import DatasetLayoutError
from gtcompile.locations import LOCAL_PROTOCOLS, is_url, url_protocol
from gtcompile.sources import (  # noqa: F401  (alias for other branches; removed after merge)
    EXTRAS, ETAG_FIELDS, HASH_ALGORITHM, HASH_ALGORITHMS, MTIME_FIELDS, fs_read_text,
    hash_bytes, open_regular, read_source, read_text_url, recorded_hash, remote_stamp,
    same_content, same_stamp, source_hash, source_sha256, source_stamp, url_fs)

__all__ = ["is_url", "split_root", "RemoteTree", "remote_stamp", "source_stamp",
           "read_source", "source_sha256", "source_hash", "hash_bytes", "recorded_hash",
           "same_content", "HASH_ALGORITHM", "url_fs", "join"]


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


# ---------------------------------------------------------------------------- tree
class RemoteTree:
    """Discovery's view of a dataset root at a URL (the interface of
    ``gtcompile.datasets._LocalTree``), over one fsspec file system.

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
