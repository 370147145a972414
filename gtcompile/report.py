"""What ``gtcompile info``, ``verify``, ``stats``, ``show`` and ``modes`` compute.

Each command has a function returning plain data (what ``--json`` prints) and a
``format_*`` function for the human-readable text. None of them writes to a store:
stores are opened read-only.
"""
from __future__ import annotations

import collections
import dataclasses
import os
import time
from typing import Any, Iterable, Sequence

import numpy as np

from gtcompile.errors import GtcompileError, StoreCorruptError, StoreError
from gtcompile.progress import format_bytes
from gtcompile.store._keys import validate_key
from gtcompile.params import params_text
from gtcompile.targets import mixture_np
from gtcompile.table import ModeTable, TableParams, mode_weights

__all__ = ["store_info", "format_info", "verify_store", "VerifyReport", "format_verify",
           "mode_stats", "format_stats", "group_of", "mixture", "render_show",
           "modes_summary", "format_modes", "recluster_keys"]


# ----------------------------------------------------------------------- helpers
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


def _sample_from_provenance(key: str, prov: dict, root):
    """A :class:`gtcompile.datasets.Sample` for ``key`` under ``root`` (to reload and
    re-cluster the source) from the fields the build recorded."""
    from pathlib import Path

    from gtcompile.datasets import Sample

    from gtcompile import _fs

    fields = dict(prov.get("sample") or {})
    source = prov.get("source") or key
    try:  # a path under the root, never one a hostile store picks
        validate_key(source)
    except ValueError as e:
        raise StoreCorruptError(f"sample {key!r}: the store's provenance field source is "
                                f"not a path under the root ({e})") from None
    remote, where = _fs.split_root(root)
    if remote:  # a root at a URL: the sample's path is the URL ROOT/<source>
        root, path = where, _fs.join(where, source)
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


# -------------------------------------------------------------------------- info
def store_info(path) -> dict[str, Any]:
    """Parameters, counts, sizes, provenance summary and failures of a store."""
    from gtcompile.build import disk_usage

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
        "bytes_on_disk": disk_usage(path),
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
    return "\n".join(lines)


# ------------------------------------------------------------------------ verify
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
    from gtcompile import _fs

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
            remote, root = _fs.split_root(sources)
            if not remote:
                root = os.fspath(sources) if not _fs.is_url(sources) else root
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
                src = _fs.join(root, rel) if remote else os.path.join(root, rel)
                rep.sources_checked += 1
                try:
                    stamp = _fs.source_stamp(src)  # os.stat, or fs.info at a URL
                except FileNotFoundError:
                    rep.problems.append(f"{k}: source {src} is missing")
                    continue
                except OSError as e:
                    if not remote:
                        rep.problems.append(f"{k}: source {src} is missing")
                    else:
                        rep.problems.append(f"{k}: cannot reach source {src} ({e})")
                    continue
                if _fs.same_stamp(p, stamp):
                    continue
                try:
                    same = bool(_fs.same_content(src, p))  # with the recorded algorithm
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
            rep.problems += _unbuilt_sources(root, keys, prov)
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
    return "\n".join(lines)


# ------------------------------------------------------------------------- stats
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
    return "\n".join(lines)


# -------------------------------------------------------------------------- show
#: Colours of the mode-count picture: invalid, K=1, K=2, K=3, K>=4.
COLOURS = ((0, 0, 0), (64, 64, 64), (255, 140, 0), (0, 200, 90), (230, 40, 230))
_LABELS = ("invalid", "K=1", "K=2", "K=3", "K>=4")


def mixture(mu, weights, *, b: float = 0.8, num_disp: int = 192) -> np.ndarray:
    """The discretised target ``p_gt(d) = sum_k w_k softmax_d(-|d - mu_k| / b)``.

    Parameters
    ----------
    mu, weights : array_like (K,)
        Mode means (pixels of disparity) and weights.
    b : float
        Laplacian scale (pixels).
    num_disp : int
        Candidates ``d = 0..num_disp-1``.

    Returns
    -------
    numpy.ndarray float64 (num_disp,)
        Sums to ``sum(weights)``.
    """
    return mixture_np(np.reshape(mu, -1), np.reshape(weights, -1), num_disp, b=b)


def colour_map(nm: np.ndarray) -> np.ndarray:
    """uint8 ``(H, W, 3)`` picture of a mode-count map (:data:`COLOURS`)."""
    lut = np.array(COLOURS, np.uint8)
    return lut[np.minimum(np.asarray(nm), 4)]


def _source_disparity(prov: dict | None, shape) -> np.ndarray | None:
    """The sample's ground truth, if its recorded source is still on disk."""
    if not prov or not prov.get("root") or not prov.get("source"):
        return None
    try:
        d = _load_for(prov)
    except (GtcompileError, OSError, ValueError, TypeError):
        return None
    return d if d.shape == tuple(shape) else None


def _load_for(prov: dict) -> np.ndarray:
    from gtcompile.datasets import load_disparity
    sample = _sample_from_provenance(prov.get("key", ""), prov, prov["root"])
    return load_disparity(sample)


def render_show(path, key: str | None, output, *, pixels: Iterable[tuple[int, int]] = (),
                alpha: float = 0.8, b: float = 0.8) -> dict[str, Any]:
    """Write a PNG of a sample's mode-count map (and target plots of chosen pixels).

    Parameters
    ----------
    path : path
        The store.
    key : str or None
        Sample to show; None shows the first key.
    output : path
        PNG to write.
    pixels : iterable of (y, x)
        Pixels whose target mixture is plotted below the map.
    alpha, b : float
        Weight of mode 1 and Laplacian scale of the plotted mixtures.

    Returns
    -------
    dict
        ``key``, ``shape``, ``counts`` (pixels per colour), ``multimodal_share`` and,
        per chosen pixel, its modes, weights and the mixture's argmax.
    """
    from PIL import Image, ImageDraw, ImageFont

    store = _open(path)
    try:
        keys = sorted(store.keys())
        if not keys:
            raise StoreError(f"store {os.fspath(path)} holds no sample")
        if key is None:
            key = keys[0]
        elif key not in set(keys):
            near = [k for k in keys if key in k][:3]
            hint = f"; did you mean {', '.join(near)}?" if near else \
                f"; its first keys are {', '.join(keys[:3])}"
            raise StoreError(f"store {os.fspath(path)} has no sample {key!r}{hint}")
        table = store[key]
        prov = store.provenance(key) if hasattr(store, "provenance") else None
        params = store.params
    finally:
        _close(store)
    H, W = table.shape
    for (y, x) in pixels:
        if not (0 <= y < H and 0 <= x < W):
            raise GtcompileError(f"--pixel {y},{x} is outside the {H}x{W} map of {key}")
    nm = table.num_modes()
    counts = np.bincount(np.minimum(nm, 4).reshape(-1), minlength=5)
    valid = int(counts[1:].sum())
    font = ImageFont.load_default()
    width = max(W, 520)
    legend_h = 22
    plot_h = 150
    img = Image.new("RGB", (width, H + legend_h + plot_h * len(pixels)), (255, 255, 255))
    img.paste(Image.fromarray(colour_map(nm)), (0, 0))
    draw = ImageDraw.Draw(img)
    x0 = 4
    for i, (col, lab) in enumerate(zip(COLOURS, _LABELS)):
        share = counts[i] / valid if (valid and i) else counts[0] / nm.size
        text = f"{lab}: {100 * share:.1f}%"
        draw.rectangle((x0, H + 5, x0 + 12, H + 17), fill=col, outline=(0, 0, 0))
        draw.text((x0 + 16, H + 6), text, fill=(0, 0, 0), font=font)
        x0 += 20 + int(draw.textlength(text, font=font)) + 10
    num_disp = int(params.max_disp) if params.max_disp is not None else 192
    disp = _source_disparity(prov, table.shape) if pixels else None
    if disp is not None:
        table = table.with_disparity(disp)
    plotted = []
    for j, (y, x) in enumerate(pixels):
        mu, cnt = table.modes(y, x)
        top = H + legend_h + j * plot_h
        entry: dict[str, Any] = {"pixel": [y, x], "mu": [float(v) for v in mu],
                                 "count": [int(c) for c in cnt]}
        if mu.size == 0:
            draw.text((8, top + 8), f"pixel ({y}, {x}): invalid ground truth (no target)",
                      fill=(0, 0, 0), font=font)
            entry["weights"] = []
            plotted.append(entry)
            continue
        if cnt[0] == 0:  # plain pixel: one Laplacian at its own ground truth
            w = np.ones(1)
        else:
            w = mode_weights(cnt, np.array([0, cnt.size]), params.semantics, alpha)
        entry["weights"] = [float(v) for v in w]
        if not np.all(np.isfinite(mu)):
            what = "uni-modal at its ground truth" if cnt[0] == 0 else \
                f"K={mu.size}, mode 1 at its ground truth"
            draw.text((8, top + 8), f"pixel ({y}, {x}): {what} (the store does not keep "
                      f"the ground truth and the source is not available to plot it)",
                      fill=(0, 0, 0), font=font)
            plotted.append(entry)
            continue
        p = mixture(mu, w, b=b, num_disp=num_disp)
        entry["argmax"] = int(np.argmax(p))
        _plot(draw, font, p, mu, w, (8, top + 4, width - 8, top + plot_h - 6),
              f"pixel ({y}, {x}): K={mu.size}  " + "  ".join(
                  f"mu={m:.2f} w={v:.3f}" for m, v in zip(mu, w)))
        plotted.append(entry)
    out = os.fspath(output)
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise GtcompileError(f"cannot write {out}: folder {parent} does not exist")
    img.save(out, format="PNG")
    return {"key": key, "output": out, "shape": [H, W],
            "counts": {lab: int(c) for lab, c in zip(_LABELS, counts)},
            "multimodal_share": float(counts[2:].sum() / valid) if valid else 0.0,
            "pixels": plotted}


def _plot(draw, font, p, mu, w, box, title) -> None:
    """Line plot of ``p`` over d in ``box`` (x0, y0, x1, y1) with mode markers."""
    x0, y0, x1, y1 = box
    draw.text((x0, y0), title[:140], fill=(0, 0, 0), font=font)
    ax0, ay0, ax1, ay1 = x0 + 30, y0 + 16, x1, y1 - 12
    draw.rectangle((ax0, ay0, ax1, ay1), outline=(120, 120, 120))
    n = p.size
    pmax = float(p.max()) or 1.0
    xs = ax0 + (ax1 - ax0) * np.arange(n) / max(n - 1, 1)
    ys = ay1 - (ay1 - ay0) * p / pmax
    for m in mu:
        mx = ax0 + (ax1 - ax0) * float(m) / max(n - 1, 1)
        draw.line((mx, ay0, mx, ay1), fill=(200, 200, 255))
    draw.line(list(zip(xs.tolist(), ys.tolist())), fill=(200, 30, 30), width=2)
    draw.text((ax0 - 28, ay0 - 2), f"{pmax:.2f}", fill=(0, 0, 0), font=font)
    draw.text((ax0, ay1 + 1), "0", fill=(0, 0, 0), font=font)
    draw.text((ax1 - 24, ay1 + 1), f"{n - 1}", fill=(0, 0, 0), font=font)
    draw.text(((ax0 + ax1) // 2 - 4, ay1 + 1), "d", fill=(0, 0, 0), font=font)


# ------------------------------------------------------------------------- modes
def modes_summary(path, *, window=(1, 9), eps: float = 3.0, min_pts: int = 1,
                  max_disp: float | None = 192.0, semantics: str = "dbscan",
                  pixels: Iterable[tuple[int, int]] = (), alpha: float = 0.8) -> dict:
    """Cluster one disparity file and summarise the table (``gtcompile modes``)."""
    from gtcompile.cluster import window_modes
    from gtcompile.io import read_disparity

    d = read_disparity(path)
    t0 = time.perf_counter()
    try:
        table = window_modes(d, window=window, eps=eps, min_pts=min_pts, max_disp=max_disp,
                             semantics=semantics)
    except ValueError as e:
        raise GtcompileError(f"{os.fspath(path)}: {e}") from None
    seconds = time.perf_counter() - t0
    nm = table.num_modes()
    c = np.bincount(nm.reshape(-1), minlength=5)
    valid = int(c[1:].sum())
    H, W = table.shape
    out: dict[str, Any] = {
        "file": os.fspath(path), "shape": [H, W], "params": table.params.to_dict(),
        "valid": valid, "kept": table.num_kept, "kmax": table.kmax,
        "k_hist": {"1": int(c[1]), "2": int(c[2]), "3": int(c[3]), ">=4": int(c[4:].sum())},
        "multimodal_share": float(c[2:].sum() / valid) if valid else 0.0,
        "seconds": seconds, "pixels": []}
    for (y, x) in pixels:
        if not (0 <= y < H and 0 <= x < W):
            raise GtcompileError(f"--pixel {y},{x} is outside the {H}x{W} map {path}")
        mu, cnt = table.modes(y, x)
        if mu.size == 0:
            w = np.zeros(0)
        elif cnt[0] == 0:
            w = np.ones(1)
        else:
            w = mode_weights(cnt, np.array([0, cnt.size]), table.params.semantics, alpha)
        out["pixels"].append({"pixel": [y, x], "disparity": float(d[y, x]),
                              "mu": [float(v) for v in mu], "count": [int(v) for v in cnt],
                              "weights": [float(v) for v in w]})
    return out


def format_modes(data: dict) -> str:
    p = TableParams.from_dict(data["params"])
    H, W = data["shape"]
    v = data["valid"]
    h = data["k_hist"]
    share = (lambda n: f"{100 * n / v:.2f}%" if v else "-")
    lines = [f"{data['file']}: {H}x{W}, {v:,} valid pixels ({100 * v / (H * W):.1f}%)",
             f"  parameters : {_params_text(p)}",
             f"  modes      : K=1 {share(h['1'])}, K=2 {share(h['2'])}, K=3 {share(h['3'])}, "
             f"K>=4 {share(h['>=4'])} ({100 * data['multimodal_share']:.2f}% multi-modal, "
             f"kmax {data['kmax']})",
             f"  kept       : {data['kept']:,} pixels stored with their modes; clustered in "
             f"{data['seconds'] * 1000:.0f} ms"]
    for e in data["pixels"]:
        y, x = e["pixel"]
        if not e["mu"]:
            lines.append(f"  pixel ({y}, {x}): invalid")
            continue
        if e["count"][0] == 0:
            lines.append(f"  pixel ({y}, {x}): d={e['disparity']:.3f}, uni-modal (plain)")
            continue
        modes = ", ".join(f"mu={m:.3f} n={c} w={w:.4f}"
                          for m, c, w in zip(e["mu"], e["count"], e["weights"]))
        lines.append(f"  pixel ({y}, {x}): d={e['disparity']:.3f}, K={len(e['mu'])}: {modes}")
    return "\n".join(lines)
