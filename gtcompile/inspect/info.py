"""``gtcompile info``: parameters, counts, sizes, provenance and failures of a store."""
from __future__ import annotations

import collections
import os
from typing import Any

from gtcompile.progress import format_bytes
from gtcompile.table import TableParams
from gtcompile.inspect._common import _close, _failures, _open, _params_text, one_line
from gtcompile.inspect.stats import group_of

__all__ = ["store_info", "format_info"]


def store_info(path) -> dict[str, Any]:
    """Parameters, counts, sizes, provenance summary and failures of a store."""
    from gtcompile.store import bytes_on_disk

    store = _open(path)
    try:
        keys = sorted(store.keys())
        prov = store.provenance_all()
        failures = _failures(store)
        raw = store.info()
        params = store.params
    finally:
        _close(store)
    datasets = collections.Counter()
    versions = collections.Counter()
    subsets = collections.Counter()
    built = []
    source_bytes = 0
    for k in keys:
        p = prov.get(k) or {}
        s = p.get("sample") or {}
        datasets[s.get("dataset") or "?"] += 1
        subsets[s.get("subset") or group_of(k, p)["subset"]] += 1
        versions[p.get("gtcompile_version") or "?"] += 1
        if p.get("built_at"):
            built.append(p["built_at"])
        source_bytes += int(p.get("size") or 0)
    roots = sorted({p.get("root") for p in prov.values() if p and p.get("root")})
    return {
        "store": os.fspath(path),
        "params": params.to_dict(),
        "samples": len(keys),
        "failures": [{"key": k, "error": m} for k, m in failures],
        "bytes_on_disk": bytes_on_disk(path),
        "source_bytes": source_bytes,
        "provenance": {
            "datasets": dict(sorted(datasets.items())),
            "subsets": dict(sorted(subsets.items())),
            "gtcompile_versions": dict(sorted(versions.items())),
            "built_first": min(built) if built else None,
            "built_last": max(built) if built else None,
            "roots": roots,
            "without_provenance": sum(1 for k in keys if not prov.get(k)),
        },
        "store_info": raw,
    }


def format_info(data: dict) -> str:
    p = TableParams.from_dict(data["params"])
    pv = data["provenance"]
    lines = [f"Store {data['store']}",
             f"  parameters : {_params_text(p)}",
             f"  samples    : {data['samples']}"
             + (f" ({len(data['failures'])} failed)" if data["failures"] else ""),
             f"  on disk    : {format_bytes(data['bytes_on_disk'])} "
             f"(sources {format_bytes(data['source_bytes'])})"]
    if pv["datasets"]:
        lines.append("  datasets   : " + ", ".join(f"{k} ({v})" for k, v in pv["datasets"].items()))
        lines.append("  subsets    : " + ", ".join(f"{k} ({v})" for k, v in pv["subsets"].items()))
    if pv["built_first"]:
        lines.append(f"  built      : {pv['built_first']} .. {pv['built_last']} with gtcompile "
                     + ", ".join(pv["gtcompile_versions"]))
    if pv["roots"]:
        lines.append("  sources    : " + ", ".join(pv["roots"]))
    if pv["without_provenance"]:
        lines.append(f"  WARNING    : {pv['without_provenance']} sample(s) without provenance")
    raw = data.get("store_info") or {}
    if raw:
        lines.append(f"  format     : {raw.get('backend', '?')} store, format version "
                     f"{raw.get('format_version', '?')}, {raw.get('parts', '?')} part(s), "
                     f"updated {raw.get('updated', '?')}")
    for f in data["failures"]:
        lines.append(f"  FAILED {f['key']}: {f['error']}")
    # what the store says (keys, failure messages, provenance) stays on its line
    return "\n".join(map(one_line, lines))
