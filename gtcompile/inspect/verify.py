"""``gtcompile verify``: integrity of every sample, optionally its sources and a few
re-clustered tables."""
from __future__ import annotations

import dataclasses
import os
import time
from typing import Any, Sequence

import numpy as np

from gtcompile.errors import GtcompileError, StoreCorruptError, StoreError
from gtcompile.store import validate_key
from gtcompile.table import ModeTable
from gtcompile.inspect._common import (_close, _failures, _open, _recluster,
                                       _sample_from_provenance, _table_diff, one_line,
                                       recluster_keys)

__all__ = ["verify_store", "VerifyReport", "format_verify"]


@dataclasses.dataclass
class VerifyReport:
    """Result of :func:`verify_store`; ``problems`` is empty when all is well."""

    store: str
    samples: int = 0
    checked: int = 0
    sources_checked: int = 0
    sources_touched: int = 0
    reclustered: list = dataclasses.field(default_factory=list)
    problems: list = dataclasses.field(default_factory=list)
    elapsed: float = 0.0

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict[str, Any]:
        return {"store": self.store, "ok": self.ok, "samples": self.samples,
                "checked": self.checked, "sources_checked": self.sources_checked,
                "sources_touched": self.sources_touched, "reclustered": list(self.reclustered),
                "problems": list(self.problems), "elapsed_s": self.elapsed}


def verify_store(path, *, sources=None, recluster: int = 3) -> VerifyReport:
    """Check a store (read-only): integrity of every sample, optionally its sources.

    Parameters
    ----------
    path : path
        The store.
    sources : path or URL, optional
        Dataset root the store was built from (a local path, or an fsspec URL as
        ``gtcompile build`` takes it). Every sample's source must exist with the
        recorded size and mtime (at a URL: the stamp ``fs.info`` gives, see
        ``docs/datasets.md``), or else the recorded content hash (with its
        algorithm: XXH3-128, or SHA-256 in a format 3.0 store); sources the
        layout finds that the store lacks are reported; ``recluster`` samples are
        re-clustered and compared table for table.
    recluster : int
        How many samples to re-cluster (evenly spread over the sorted keys).

    Returns
    -------
    VerifyReport
    """
    from gtcompile.datasets import join, split_root
    from gtcompile.locations import is_url
    from gtcompile.sources import same_content, same_stamp, source_stamp

    t0 = time.perf_counter()
    rep = VerifyReport(store=os.fspath(path))
    store = _open(path)
    try:
        keys = sorted(store.keys())
        rep.samples = len(keys)
        params = store.params
        prov = store.provenance_all()
        for k, m in _failures(store):
            rep.problems.append(f"{k}: failed at build time: {m}")
        for k in keys:
            try:
                store.verify(k)
            except (StoreCorruptError, StoreError, ValueError, KeyError) as e:
                msg = str(e)
                rep.problems.append(msg if k in msg else f"{k}: corrupt: {msg}")
                continue
            rep.checked += 1
            if not prov.get(k):
                rep.problems.append(f"{k}: no provenance recorded")
        if sources is not None:
            remote, root = split_root(sources)
            if not remote:
                root = os.fspath(sources) if not is_url(sources) else root
            for k in keys:
                p = prov.get(k)
                if not p:
                    continue
                rel = p.get("source") or k
                try:  # the store's provenance names a file *under* the root, or nothing
                    validate_key(rel)
                except ValueError as e:
                    rep.problems.append(f"{k}: the store's provenance field source is not a "
                                        f"path under the root ({e}); not read")
                    continue
                src = join(root, rel) if remote else os.path.join(root, rel)
                rep.sources_checked += 1
                try:
                    stamp = source_stamp(src)  # os.stat, or fs.info at a URL
                except FileNotFoundError:
                    rep.problems.append(f"{k}: source {src} is missing")
                    continue
                except OSError as e:
                    if not remote:
                        rep.problems.append(f"{k}: source {src} is missing")
                    else:
                        rep.problems.append(f"{k}: cannot reach source {src} ({e})")
                    continue
                if same_stamp(p, stamp):
                    continue
                try:
                    same = bool(same_content(src, p))  # with the recorded algorithm
                except OSError as e:
                    rep.problems.append(f"{k}: cannot read source {src} ({e.strerror or e})")
                    continue
                except GtcompileError as e:  # an object at a URL that cannot be read
                    rep.problems.append(f"{k}: cannot read source: {e}")
                    continue
                if same:
                    rep.sources_touched += 1
                else:
                    rep.problems.append(f"{k}: source {src} changed since the build "
                                        f"(content hash differs; rebuild)")
            # a source whose build failed is reported as that failure, not as unbuilt
            # (rerunning the build would not help; fixing the source does)
            rep.problems += _unbuilt_sources(root, list(keys) + list(store.failures()), prov)
            for k in recluster_keys([k for k in keys if prov.get(k)], recluster):
                try:
                    fresh, d = _recluster(_sample_from_provenance(k, prov[k], root), params)
                    stored = store[k].with_disparity(d)
                except (GtcompileError, OSError, ValueError) as e:
                    rep.problems.append(f"{k}: cannot re-cluster: {e}")
                    continue
                rep.reclustered.append(k)
                if not _tables_equal(stored, fresh):
                    rep.problems.append(f"{k}: re-clustered table differs from the stored one: "
                                        f"{_table_diff(stored, fresh)}")
    finally:
        _close(store)
    rep.elapsed = time.perf_counter() - t0
    return rep


def _tables_equal(a: ModeTable, b: ModeTable) -> bool:
    return (a.shape == b.shape and np.array_equal(a.valid, b.valid)
            and np.array_equal(a.index, b.index) and np.array_equal(a.offsets, b.offsets)
            and np.array_equal(a.mu.view(np.uint32), b.mu.view(np.uint32))
            and np.array_equal(a.count, b.count) and a.params == b.params)


def _unbuilt_sources(root: str, keys: Sequence[str], prov: dict) -> list[str]:
    """Sources the layout finds under ``root`` (with the build's options) that are not
    in the store."""
    from gtcompile.datasets import discover

    opts = None
    for k in keys:
        p = prov.get(k) or {}
        if p.get("options"):
            opts = p["options"]
            break
    if not opts:
        return []
    try:
        samples = discover(root, opts.get("dataset"), split=opts.get("split", "all"),
                           views=tuple(opts.get("views") or ("left",)),
                           kitti_gt=opts.get("kitti_gt", "occ"),
                           list_file=opts.get("list_file"), column=opts.get("column", 0),
                           pattern=opts.get("pattern"))
    except GtcompileError as e:
        return [f"cannot list the sources under {root}: {e}"]
    have = set(keys)
    lacking = [s.key for s in samples if s.key not in have]
    if not lacking:
        return []
    shown = ", ".join(lacking[:5]) + (" ..." if len(lacking) > 5 else "")
    return [f"{len(lacking)} source(s) under {root} are not in the store (incomplete "
            f"build? rerun gtcompile build): {shown}"]


def format_verify(rep: VerifyReport) -> str:
    lines = [f"Verify {rep.store}: {rep.checked}/{rep.samples} samples intact"]
    if rep.sources_checked:
        lines.append(f"  sources    : {rep.sources_checked} checked"
                     + (f" ({rep.sources_touched} touched, same content)"
                        if rep.sources_touched else ""))
    if rep.reclustered:
        lines.append(f"  re-cluster : {len(rep.reclustered)} sample(s) compared: "
                     + ", ".join(rep.reclustered))
    for p in rep.problems:
        lines.append(f"  PROBLEM {p}")
    lines.append("OK" if rep.ok else f"{len(rep.problems)} problem(s)")
    # what the store says (keys, failure messages, provenance) stays on its line
    return "\n".join(map(one_line, lines))
