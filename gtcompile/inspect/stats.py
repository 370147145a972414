"""``gtcompile stats``: the paper's mode-count table of a store."""
from __future__ import annotations

import collections
import os
from typing import Any

import numpy as np

from gtcompile.inspect._common import _close, _open, one_line

__all__ = ["mode_stats", "format_stats", "group_of"]


def group_of(key: str, prov: dict | None = None) -> dict[str, str]:
    """Subset (top-level folder), split (TRAIN/TEST in the key, else the recorded
    split) and view (a ``left``/``right`` folder in the key, else the recorded view)."""
    parts = key.split("/")
    fields = (prov or {}).get("sample") or {}
    subset = fields.get("subset") or (parts[0] if len(parts) > 1 else ".")
    upper = [p.upper() for p in parts[:-1]]
    if "TRAIN" in upper:
        split = "train"
    elif "TEST" in upper:
        split = "test"
    else:
        split = fields.get("split") or "-"
    lower = [p.lower() for p in parts[:-1]]
    if "left" in lower:
        view = "left"
    elif "right" in lower:
        view = "right"
    else:
        view = fields.get("view") or "-"
    return {"subset": subset, "split": split, "view": view}


def _num_modes(store, key) -> np.ndarray:
    nm = getattr(store, "num_modes", None)
    if callable(nm):
        return np.asarray(nm(key))
    return store[key].num_modes()


def mode_stats(path) -> dict[str, Any]:
    """The paper's mode-count table for a store's ground truth: the share of valid
    pixels with 1, 2 and >= 3 modes, overall and per subset, split and view."""
    store = _open(path)
    try:
        keys = sorted(store.keys())
        prov = store.provenance_all()
        groups: dict[tuple[str, str], np.ndarray] = collections.defaultdict(
            lambda: np.zeros(5, np.int64))
        maps: collections.Counter = collections.Counter()
        for k in keys:
            nm = _num_modes(store, k)
            c = np.bincount(nm.reshape(-1), minlength=5).astype(np.int64)
            c = np.concatenate([c[:4], [c[4:].sum()]])
            c[0] = nm.size  # slot 0 holds the pixel count
            g = group_of(k, prov.get(k))
            for name in (("all", "all"), ("subset", g["subset"]), ("split", g["split"]),
                         ("view", g["view"])):
                groups[name] += c
                maps[name] += 1
    finally:
        _close(store)

    def row(name, c):
        valid = int(c[1:].sum())
        share = (lambda n: n / valid if valid else 0.0)
        return {"group": name[0], "name": name[1], "maps": maps[name], "pixels": int(c[0]),
                "valid": valid, "k1": share(int(c[1])), "k2": share(int(c[2])),
                "k3plus": share(int(c[3] + c[4])),
                "counts": {"1": int(c[1]), "2": int(c[2]), "3": int(c[3]), ">=4": int(c[4])}}

    order = {"all": 0, "subset": 1, "split": 2, "view": 3}
    rows = [row(n, c) for n, c in sorted(groups.items(), key=lambda kv: (order[kv[0][0]],
                                                                          kv[0][1]))]
    return {"store": os.fspath(path), "samples": len(keys), "rows": rows}


def format_stats(data: dict) -> str:
    lines = [f"Mode counts of {data['store']} ({data['samples']} maps; shares of valid "
             f"pixels)",
             f"  {'group':<28} {'maps':>6} {'valid px':>12} {'K=1':>7} {'K=2':>7} {'K>=3':>7}"]
    for r in data["rows"]:
        name = "all" if r["group"] == "all" else f"{r['group']}={r['name']}"
        lines.append(f"  {name:<28} {r['maps']:>6} {r['valid']:>12,} {100 * r['k1']:>6.2f}% "
                     f"{100 * r['k2']:>6.2f}% {100 * r['k3plus']:>6.2f}%")
    # what the store says (keys, failure messages, provenance) stays on its line
    return "\n".join(map(one_line, lines))
