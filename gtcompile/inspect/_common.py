"""Helpers shared by the inspection commands: opening a store read-only, its recorded
failures, and re-clustering a sample from its provenance."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from gtcompile.errors import StoreCorruptError
from gtcompile.store import validate_key
from gtcompile.params import params_text
from gtcompile.table import ModeTable, TableParams

__all__ = ["recluster_keys", "one_line"]


def _open(path):
    from gtcompile.store import open_store
    return open_store(path, mode="r")


def _close(obj) -> None:
    close = getattr(obj, "close", None)
    if callable(close):
        close()


def _params_text(p: TableParams) -> str:
    return params_text(p, "prose")


def _failures(store) -> list[tuple[str, str]]:
    """The store's recorded failures as ``[(key, message)]`` whatever its container."""
    f = store.failures()
    if isinstance(f, dict):
        items = list(f.items())
    else:
        items = []
        for x in f:
            if isinstance(x, dict):
                items.append((x.get("key"), x.get("error") or x.get("message") or str(x)))
            else:
                k, m = x
                items.append((k, m))
    out = []
    for k, m in items:
        if isinstance(m, dict):
            m = m.get("error") or m.get("message") or str(m)
        out.append((str(k), str(m)))
    return sorted(out)


def one_line(text) -> str:
    """``text`` with every character that is not printable (line breaks, carriage
    returns, terminal escape sequences, Unicode line and paragraph separators) written
    as ``repr`` writes it (``\\n``, ``\\x1b``, ``\\u2028``), the way the store's
    messages quote keys: a failure message or a key read from a store is shown as
    what it is, on its line, and can print no line (or colour) of its own."""
    text = str(text)
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _sample_from_provenance(key: str, prov: dict, root):
    """A :class:`gtcompile.datasets.Sample` for ``key`` under ``root`` (to reload and
    re-cluster the source) from the fields the build recorded."""
    from pathlib import Path

    from gtcompile.datasets import Sample, join, split_root

    fields = dict(prov.get("sample") or {})
    source = prov.get("source") or key
    try:  # a path under the root, never one a hostile store picks
        validate_key(source)
    except ValueError as e:
        raise StoreCorruptError(f"sample {key!r}: the store's provenance field source is "
                                f"not a path under the root ({e})") from None
    remote, where = split_root(root)
    if remote:  # a root at a URL: the sample's path is the URL ROOT/<source>
        root, path = where, join(where, source)
    else:
        root = Path(where)
        path = root / source
    return Sample(key=key, path=path, dataset=fields.get("dataset") or "glob",
                  view=fields.get("view") or "left", subset=fields.get("subset") or ".",
                  split=fields.get("split"), other_view_key=fields.get("other_view_key"),
                  sparse=bool(fields.get("sparse", False)), root=root)


def _recluster(sample, params: TableParams) -> tuple[ModeTable, np.ndarray]:
    """(fresh table, the disparity map it was built from)."""
    from gtcompile.cluster import window_modes
    from gtcompile.datasets import load_disparity

    d = load_disparity(sample)
    t = window_modes(d, window=params.window, eps=params.eps, min_pts=params.min_pts,
                     max_disp=params.max_disp, semantics=params.semantics)
    return ModeTable(t.valid, t.index, t.offsets, t.mu, t.count, t.params, None,
                     check=False), d


def recluster_keys(keys: Sequence[str], n: int) -> list[str]:
    """``n`` keys spread evenly over the sorted ``keys`` (first and last included):
    a deterministic choice that covers the subsets of a sorted store."""
    keys = sorted(keys)
    if n <= 0 or not keys:
        return []
    if n >= len(keys):
        return keys
    idx = np.unique(np.round(np.linspace(0, len(keys) - 1, n)).astype(int))
    return [keys[i] for i in idx]


def _table_diff(a: ModeTable, b: ModeTable) -> str:
    """Why two tables differ, in a few words."""
    if a.params != b.params:
        return f"parameters differ ({_params_text(a.params)} vs {_params_text(b.params)})"
    if a.shape != b.shape:
        return f"shapes differ ({a.shape} vs {b.shape})"
    if not np.array_equal(a.valid, b.valid):
        return f"valid masks differ at {int((a.valid != b.valid).sum())} pixels"
    if not np.array_equal(a.index, b.index):
        return f"kept pixels differ ({a.num_kept} stored vs {b.num_kept} re-clustered)"
    if not np.array_equal(a.offsets, b.offsets):
        return "mode counts per pixel differ"
    if not np.array_equal(a.count, b.count):
        return "cluster sizes differ"
    return "mode means differ"
