"""Export a mode store as plain dense arrays that zarr-python (or numpy) alone reads.

:func:`export` is what ``gtcompile export`` runs. A store keeps sparse mode tables in
a compact segment format (``docs/format.md`` §5) that only gtcompile (or a
re-implementation of the spec, see ``docs/reference_decoder.py``) decodes. An export
trades size for reach: per sample, three dense arrays

=============  ======================  =========  =========================================
``num_modes``  ``(y, x)``              uint8      0 invalid, 1 uni-modal, K multi-modal
``mu``         ``(mode, y, x)``        float32    mode means, mode 1 first; NaN padding
``count``      ``(mode, y, x)``        uint16     cluster sizes; 0 padding
=============  ======================  =========  =========================================

``mode`` has the length ``K`` of the store's largest mode count, for every sample.
Mode 1 is the pixel's own ground truth (read from the dataset root, since the store
does not repeat it), so ``mu[0]`` equals the disparity map at every valid pixel and is
NaN elsewhere. ``count[0]`` is 0 at the *plain* pixels (uni-modal pixels whose
target is the Laplacian at their ground truth; the store keeps no cluster size for
them, and their weight is 1) and the size of Omega_1 at the others.

Two layouts (``format``):

``"zarr"``
    OUT is a Zarr v3 group; each sample is the subgroup at its key (``OUT/<key>/``,
    e.g. ``OUT/FlyingThings3D/disparity/TRAIN/A/0000/left/0006.pfm/mu``), holding the
    three arrays with ``dimension_names`` set (xarray's ``open_zarr`` names the axes
    ``mode``, ``y``, ``x``). The root group's attributes ``gtcompile_export`` record
    the parameters, the store, the sources, ``K`` and, once complete, the keys.
``"npz"``
    One dense ``OUT/<key>.npz`` per image (``numpy.load(path)``, no pickle), holding
    the same three arrays plus ``meta``, a JSON string (key, shape, source hash,
    parameters); ``OUT/export.json`` holds what the Zarr root's attributes hold.
    The authors' repository (xxxupeng/ADL) publishes no cache file layout to copy:
    its loss clusters every batch on the fly (``losses/gt_distribution.py``), so
    "one dense file per image, mirroring the dataset tree" is our choice, with the
    arrays and axis order of the Zarr layout so that code reads either.

Bounded memory: one sample at a time (``6 K H W`` bytes of dense arrays at most).
Resumable like ``build``: a sample is written under a temporary name and moved into
place (Zarr: its three arrays, then its group's ``zarr.json``, which carries
``"complete": true``; npz: the file); a rerun skips the samples that are complete
and whose store provenance (source hash, shape) is unchanged, redoes a sample
half-written by a killed export, and removes the samples an earlier export wrote that
the store no longer holds (pruned since; the keys OUT's root metadata lists, each
checked like a store key, so a tampered list names nothing outside OUT).

Keys come from the store, which may come from someone else: every key goes through
:func:`gtcompile.store.validate_key` (no absolute path, no ``..``) plus the rules of
the export layout (no hidden ``.`` component, no ``zarr.json`` component, no
component named like an array of another key's group), and no path below OUT is
followed through a symbolic link. Sources are read only inside the dataset root.
"""
from __future__ import annotations

import dataclasses
import json
import os
import secrets
import shutil
import time
from typing import Any, Callable

import numpy as np

from gtcompile.errors import GtcompileError
from gtcompile.progress import ProgressEvent, format_duration

__all__ = ["export", "ExportSummary", "ExportError", "ExportInterrupted", "FORMATS",
           "ARRAYS", "EXPORT_FORMAT", "export_key_problem"]

#: Output layouts.
FORMATS = ("zarr", "npz")
#: The arrays of every exported sample.
ARRAYS = ("num_modes", "mu", "count")
#: Value of ``format`` in the root metadata of an export.
EXPORT_FORMAT = "gtcompile-export"
#: Version of the export layout (``1``: the layout described in the module docstring).
EXPORT_VERSION = 1
#: Dimension names of the arrays (Zarr ``dimension_names``).
DIMS = {"num_modes": ("y", "x"), "mu": ("mode", "y", "x"), "count": ("mode", "y", "x")}

_TMP = ".gtcompile-tmp"       # temporary files of a running export (removed at the end)
_NPZ_META = "export.json"     # npz layout: the root metadata
_CHUNK = 1024                 # Zarr chunks: one mode plane, at most 1024 x 1024 pixels


class ExportError(GtcompileError):
    """An export cannot be done as asked (bad key, changed source, foreign OUT, ...)."""


class ExportInterrupted(KeyboardInterrupt):
    """Ctrl-C during :func:`export`; ``saved`` samples of OUT are complete (a rerun
    resumes), ``total`` the store's samples."""

    def __init__(self, saved: int, total: int, out: str):
        self.saved, self.total, self.out = saved, total, out
        super().__init__(f"export interrupted: {saved} of {total} samples of {out} are "
                         f"complete; rerun the same command to resume")


@dataclasses.dataclass
class ExportSummary:
    """What :func:`export` did."""

    out: str
    format: str
    store: str
    sources: str
    samples: int = 0          # samples of the store (all complete in OUT at the end)
    exported: int = 0         # written by this run
    skipped: int = 0          # complete from an earlier run and unchanged
    kmax: int = 1             # length of the mode axis
    pixels: int = 0           # pixels (H * W summed) written by this run
    removed: int = 0          # samples of an earlier export the store no longer has
    elapsed: float = 0.0

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def as_text(self) -> str:
        gone = f"; {self.removed} no longer in the store removed" if self.removed else ""
        return (f"exported {self.exported} sample(s) to {self.out} ({self.format}; "
                f"{self.skipped} already complete{gone}; {self.samples} in all; mode axis "
                f"K={self.kmax}) in {format_duration(self.elapsed)}")


# ------------------------------------------------------------------------ keys
def export_key_problem(key: str, fmt: str) -> str | None:
    """Why ``key`` cannot name a sample of an export in layout ``fmt`` (None if it can).

    Beyond :func:`gtcompile.store.validate_key`: no component may be hidden (start
    with ``.``: the export's temporary folder, editors' and Zarr v2's metadata
    files), be ``zarr.json`` (a group's metadata) or start with ``__`` (reserved
    by Zarr v3).
    """
    from gtcompile.store import validate_key

    try:
        validate_key(key)
    except ValueError as e:
        return str(e)
    for part in key.split("/"):
        if part.startswith("."):
            return f"sample key {key!r} has a hidden component {part!r}"
        if fmt == "zarr" and (part == "zarr.json" or part.startswith("__")):
            return (f"sample key {key!r} has a component {part!r} that Zarr v3 reserves "
                    f"for its own metadata")
    return None


def _check_keys(keys: list[str], fmt: str, store) -> None:
    """Every key valid, and no two keys' outputs collide (a key's array or file path
    being another key's folder)."""
    for k in keys:
        problem = export_key_problem(k, fmt)
        if problem:
            raise ExportError(f"store {store}: {problem}; cannot export it")
    dirs = set()
    for k in keys:
        parts = k.split("/")
        for i in range(1, len(parts) + (fmt == "zarr")):
            dirs.add("/".join(parts[:i]))
    for k in keys:
        own = [f"{k}/{a}" for a in ARRAYS] if fmt == "zarr" else [f"{k}.npz"]
        for p in own:
            if p in dirs:
                raise ExportError(f"store {store}: sample key {k!r} and a key under "
                                  f"{p!r} would both be written to {p!r} of the export; "
                                  f"cannot export this store")


def _no_links(out: str, rel: str) -> None:
    """Refuse a path below ``out`` that goes through a symbolic link (something in OUT
    put there by someone else must not redirect a write)."""
    p = out
    for part in rel.split("/"):
        p = os.path.join(p, part)
        if os.path.islink(p):
            raise ExportError(f"{p} is a symbolic link; an export never writes through "
                              f"links (remove it or export to a fresh folder)")


def _stale_keys(old, keys) -> list[str]:
    """Keys an earlier export into OUT wrote (its root metadata's ``keys``, and the
    ``stale`` of a run interrupted before it removed them) that the store no longer
    holds. OUT may come from someone else: a name that is not a store key is
    ignored, never a path to remove."""
    from gtcompile.store import validate_key

    if not isinstance(old, dict):
        return []
    have = set(keys)
    out = set()
    for field in ("keys", "stale"):
        listed = old.get(field)
        for k in listed if isinstance(listed, list) else ():
            try:
                if isinstance(k, str) and validate_key(k) == k and k not in have:
                    out.add(k)
            except ValueError:
                continue
    return sorted(out)


def _remove_empty_parents(out: str, path: str, group_meta: bool) -> None:
    """Remove the folders between ``path`` and ``out`` that held nothing else than the
    removed sample (a Zarr group folder: nothing but its own ``zarr.json``)."""
    d = os.path.dirname(path)
    while os.path.abspath(d) != os.path.abspath(out):
        try:
            names = os.listdir(d)
        except OSError:
            return
        if group_meta and names == ["zarr.json"]:
            os.unlink(os.path.join(d, "zarr.json"))
        elif names:
            return
        os.rmdir(d)
        d = os.path.dirname(d)


# ----------------------------------------------------------------- small files
def _atomic_write(path: str, data: bytes, tmpdir: str) -> None:
    tmp = os.path.join(tmpdir, f"f-{secrets.token_hex(8)}")
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def _read_json(path: str) -> dict | None:
    """The JSON object in ``path``; None if missing, unreadable or not an object (a
    file torn by a killed export)."""
    try:
        with open(path, "rb") as f:
            raw = f.read(16 << 20)
        obj = json.loads(raw)
    except (OSError, ValueError):
        return None
    return obj if isinstance(obj, dict) else None


def _group_json(attributes: dict) -> bytes:
    return json.dumps({"zarr_format": 3, "node_type": "group",
                       "attributes": attributes}, indent=2).encode()


def _overlaps(a: str, b: str) -> bool:
    a, b = os.path.realpath(a), os.path.realpath(b)
    return a == b or a.startswith(b.rstrip(os.sep) + os.sep) or \
        b.startswith(a.rstrip(os.sep) + os.sep)


# -------------------------------------------------------------------- sources
def _dataset_of(prov: dict) -> str | None:
    for where in (prov.get("sample"), prov.get("options")):
        if isinstance(where, dict) and isinstance(where.get("dataset"), str):
            return where["dataset"]
    return None


def _load_source(key: str, prov: dict, root: str, remote: bool, store) -> np.ndarray:
    """The ground truth of ``key`` under ``root`` with the layout's convention, after
    checking it is the file the store was built from (the content hash its provenance
    records, with the algorithm it names)."""
    from gtcompile.datasets import LAYOUTS, Sample, join, load_disparity
    from gtcompile.sources import HASH_ALGORITHM, read_and_hash, recorded_hash

    rec = recorded_hash(prov)
    alg = rec[0] if rec is not None else HASH_ALGORITHM
    if remote:
        path = join(root, key)
        data, digest = read_and_hash(path, alg)
    else:
        path = os.path.join(root, *key.split("/"))
        real, real_root = os.path.realpath(path), os.path.realpath(root)
        if not real.startswith(real_root.rstrip(os.sep) + os.sep):
            raise ExportError(f"{path}: the source of {key!r} resolves to {real}, outside "
                              f"the dataset root {root}; an export reads sources only "
                              f"inside --sources")
        try:
            data, digest = read_and_hash(path, alg)
        except FileNotFoundError:
            raise ExportError(f"{path}: source of {key!r} is missing under --sources "
                              f"{root} (is it the root the store was built from?)") from None
        except OSError as e:
            raise ExportError(f"{path}: cannot read ({e.strerror or e})") from None
    if rec is not None and digest != rec[1]:
        raise ExportError(f"{path}: source of {key!r} changed since store {store} was "
                          f"built (content hash differs); rebuild the store first")
    dataset = _dataset_of(prov)
    sample = Sample(key=key, path=path, dataset=dataset if dataset in LAYOUTS else "glob",
                    view="left", subset=".", split=None)
    return load_disparity(sample, data=data)


# ----------------------------------------------------------------- dense arrays
def dense_arrays(table, disparity: np.ndarray, kmax: int) -> dict[str, np.ndarray]:
    """``num_modes``, ``mu``, ``count`` of a table (mode-1 means from ``disparity``),
    the mode axis padded to ``kmax`` with NaN / 0."""
    H, W = table.shape
    if table.kmax > kmax:
        raise ExportError(f"a table has {table.kmax} modes, more than the store's "
                          f"largest mode count {kmax} found before")
    mu = np.full((kmax, H * W), np.nan, np.float32)
    count = np.zeros((kmax, H * W), np.uint16)
    valid = table.valid.reshape(-1)
    mu[0, valid] = disparity.reshape(-1)[valid]
    k = np.diff(table.offsets)
    pix = np.repeat(table.index, k)
    rank = np.arange(table.offsets[-1], dtype=np.int64) - np.repeat(table.offsets[:-1], k)
    mu[rank, pix] = table.mu
    count[rank, pix] = table.count
    return {"num_modes": table.num_modes(), "mu": mu.reshape(kmax, H, W),
            "count": count.reshape(kmax, H, W)}


# ----------------------------------------------------------------- writers
class _ZarrOut:
    """The Zarr v3 layout (see the module docstring)."""

    fmt = "zarr"

    def __init__(self, out: str):
        self.out = out
        self.tmp = os.path.join(out, _TMP)

    def root_meta(self) -> dict | None:
        g = _read_json(os.path.join(self.out, "zarr.json"))
        if g is None:
            return None
        attrs = g.get("attributes")
        meta = attrs.get("gtcompile_export") if isinstance(attrs, dict) else None
        return meta if isinstance(meta, dict) else None

    def write_root(self, meta: dict) -> None:
        _atomic_write(os.path.join(self.out, "zarr.json"),
                      _group_json({"gtcompile_export": meta}), self.tmp)

    def sample_meta(self, key: str) -> dict | None:
        g = _read_json(os.path.join(self.out, *key.split("/"), "zarr.json"))
        attrs = g.get("attributes") if g else None
        meta = attrs.get("gtcompile_export_sample") if isinstance(attrs, dict) else None
        return meta if isinstance(meta, dict) else None

    def _ensure_parents(self, key: str) -> None:
        parts = key.split("/")
        d = self.out
        for part in parts[:-1]:
            d = os.path.join(d, part)
            os.makedirs(d, exist_ok=True)
            meta = os.path.join(d, "zarr.json")
            if _read_json(meta) is None:  # missing, or torn by a killed export
                _atomic_write(meta, _group_json({}), self.tmp)
        os.makedirs(os.path.join(d, parts[-1]), exist_ok=True)

    def write_sample(self, key: str, arrays: dict, meta: dict) -> None:
        import zarr

        _no_links(self.out, key)
        self._ensure_parents(key)
        gdir = os.path.join(self.out, *key.split("/"))
        gmeta = os.path.join(gdir, "zarr.json")
        # not complete while its arrays are replaced (a kill here: redone on resume)
        _atomic_write(gmeta, _group_json({}), self.tmp)
        for name in ARRAYS:
            a = arrays[name]
            stage = os.path.join(self.tmp, f"a-{secrets.token_hex(8)}")
            chunks = tuple(min(n, _CHUNK) for n in a.shape)
            if a.ndim == 3:
                chunks = (1,) + chunks[1:]
            z = zarr.create_array(store=zarr.storage.LocalStore(stage), shape=a.shape,
                                  dtype=a.dtype, chunks=chunks, dimension_names=DIMS[name],
                                  fill_value=np.nan if a.dtype.kind == "f" else 0,
                                  zarr_format=3)
            z[...] = a
            dest = os.path.join(gdir, name)
            if os.path.lexists(dest):
                if os.path.islink(dest) or not os.path.isdir(dest):
                    os.unlink(dest)
                else:
                    shutil.rmtree(dest)
            os.rename(stage, dest)
        _atomic_write(gmeta, _group_json({"gtcompile_export_sample": meta}), self.tmp)


    def remove_sample(self, key: str) -> None:
        """Delete the group of a sample the store no longer holds (and the parent
        groups left empty)."""
        _no_links(self.out, key)
        gdir = os.path.join(self.out, *key.split("/"))
        if os.path.isdir(gdir) and self.sample_meta(key) is not None:
            shutil.rmtree(gdir)
            _remove_empty_parents(self.out, gdir, group_meta=True)


class _NpzOut:
    """One ``.npz`` per sample (see the module docstring)."""

    fmt = "npz"

    def __init__(self, out: str):
        self.out = out
        self.tmp = os.path.join(out, _TMP)

    def root_meta(self) -> dict | None:
        meta = _read_json(os.path.join(self.out, _NPZ_META))
        return meta if meta is not None and meta.get("format") == EXPORT_FORMAT else meta

    def write_root(self, meta: dict) -> None:
        _atomic_write(os.path.join(self.out, _NPZ_META),
                      json.dumps(meta, indent=2).encode(), self.tmp)

    def _path(self, key: str) -> str:
        return os.path.join(self.out, *key.split("/")) + ".npz"

    def sample_meta(self, key: str) -> dict | None:
        path = self._path(key)
        if os.path.islink(path) or not os.path.isfile(path):
            return None
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"][()]))
        except Exception:  # noqa: BLE001 - a broken file is redone, whatever is wrong
            return None
        return meta if isinstance(meta, dict) else None

    def remove_sample(self, key: str) -> None:
        """Delete the file of a sample the store no longer holds (and the folders left
        empty)."""
        _no_links(self.out, key + ".npz")
        path = self._path(key)
        if os.path.isfile(path):
            os.unlink(path)
            _remove_empty_parents(self.out, path, group_meta=False)

    def write_sample(self, key: str, arrays: dict, meta: dict) -> None:
        _no_links(self.out, key + ".npz")
        path = self._path(key)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        stage = os.path.join(self.tmp, f"n-{secrets.token_hex(8)}.npz")
        np.savez_compressed(stage, meta=np.array(json.dumps(meta)), **arrays)
        os.replace(stage, path)


# -------------------------------------------------------------------- export
def export(store, out, *, sources, format: str = "zarr", overwrite: bool = False,
           progress: Callable[[ProgressEvent], None] | None = None) -> ExportSummary:
    """Write the tables of ``store`` as dense arrays to the folder ``out``.

    Parameters
    ----------
    store : path or URL
        A mode store (opened read-only).
    out : path
        Local output folder: created, or an earlier export of the same store
        parameters (resumed), or an empty folder.
    sources : path or URL
        The dataset root the store was built from: mode 1 of every pixel is its
        ground truth, read from ``sources/<key>`` (checked against the sha256 the
        store recorded).
    format : {"zarr", "npz"}
    overwrite : bool
        Delete an earlier export at ``out`` first (one of other parameters, or
        of a store whose largest mode count changed, is otherwise refused).
    progress : callable, optional
        Called with a :class:`~gtcompile.progress.ProgressEvent` after each sample
        written (``total`` = samples to write in this run).

    Returns
    -------
    ExportSummary

    Raises
    ------
    ExportError
        A key cannot be exported, a source is missing or changed, ``out`` is not an
        export, overlaps the store or the sources, or belongs to other parameters.
    ExportInterrupted
        KeyboardInterrupt (Ctrl-C) during the export; completed samples stay.
    """
    from gtcompile.datasets import split_root
    from gtcompile.locations import is_url
    from gtcompile.sources import recorded_hash
    from gtcompile.version import __version__
    from gtcompile.store import open_store

    t0 = time.perf_counter()
    if format not in FORMATS:
        raise ExportError(f"format must be one of {', '.join(FORMATS)}, got {format!r}")
    if is_url(out):
        raise ExportError(f"{out}: an export is written to a local folder (not a URL)")
    out = os.path.abspath(os.fspath(out))
    remote, root = split_root(sources)
    store_loc = os.fspath(store)
    if not is_url(store_loc):
        store_loc = os.path.abspath(store_loc)
        if _overlaps(out, store_loc):
            raise ExportError(f"{out}: the export folder must not be, hold or be inside "
                              f"the store {store_loc}")
    if not remote:
        if not os.path.isdir(root):
            raise ExportError(f"--sources {root} does not exist or is not a folder")
        if _overlaps(out, root):
            raise ExportError(f"{out}: the export folder must not be, hold or be inside "
                              f"the dataset root {root}")
    w = _ZarrOut(out) if format == "zarr" else _NpzOut(out)
    summary = ExportSummary(out=out, format=format, store=store_loc, sources=root)

    reader = open_store(store, mode="r")
    try:
        params = reader.params.to_dict()
        keys = reader.keys()
        _check_keys(keys, format, store_loc)
        prov_all = reader.provenance_all()
        info = reader.info()
        state = [info.get("generation"), info.get("created"), info.get("updated")]
        old = w.root_meta() if os.path.isdir(out) else None
        if (not overwrite and isinstance(old, dict) and old.get("store_state") == state
                and old.get("store") == store_loc and isinstance(old.get("kmax"), int)):
            kmax = old["kmax"]  # same committed state as the last run: no second scan
        else:
            kmax = 1
            for k in keys:  # the mode axis of every sample: the store's largest mode count
                nm = reader.num_modes(k)
                if nm.size:
                    kmax = max(kmax, int(nm.max()))
        if kmax >= 255:
            raise ExportError(f"store {store_loc}: a pixel has {kmax} modes; num_modes "
                              f"(uint8) holds at most 254")
        summary.samples, summary.kmax = len(keys), kmax
        meta = {"format": EXPORT_FORMAT, "version": EXPORT_VERSION, "layout": format,
                "params": params, "kmax": kmax, "store": store_loc, "sources": root,
                "store_format_version": reader.format_version, "store_state": state,
                "gtcompile_version": __version__, "arrays": {a: list(DIMS[a]) for a in ARRAYS},
                "complete": False}
        _prepare(w, meta, overwrite=overwrite)
        stale = [] if overwrite else _stale_keys(old, keys)
        w.write_root(dict(meta, stale=stale) if stale else meta)  # kept if interrupted
        for k in stale:  # samples an earlier export wrote that the store no longer has
            w.remove_sample(k)
        summary.removed = len(stale)

        todo = []
        for k in keys:
            p = prov_all.get(k) or {}
            rec = recorded_hash(p)  # a list, as the JSON it is compared with holds
            want = {"key": k, "hash": list(rec) if rec else None, "shape": list(reader.shape(k)),
                    "params": params, "kmax": kmax}
            have = w.sample_meta(k)
            if have is not None and have.get("complete") is True and all(
                    have.get(f) == v for f, v in want.items()):
                summary.skipped += 1
            else:
                todo.append((k, p, want))
        t_proc = time.perf_counter()
        done = 0
        try:
            for k, p, want in todo:
                d = _load_source(k, p, root, remote, store_loc)
                if d.shape != tuple(want["shape"]):
                    raise ExportError(f"the source of {k!r} is {d.shape[0]}x{d.shape[1]} but "
                                      f"its table in store {store_loc} is {want['shape'][0]}x"
                                      f"{want['shape'][1]}; rebuild the store")
                table = reader.read(k, disparity=d)
                arrays = dense_arrays(table, d, kmax)
                del table
                w.write_sample(k, arrays, dict(want, complete=True))
                done += 1
                summary.exported = done
                summary.pixels += int(d.size)
                if progress is not None:
                    progress(ProgressEvent(done=done, total=len(todo), pixels=summary.pixels,
                                           elapsed=time.perf_counter() - t_proc))
        except KeyboardInterrupt:
            raise ExportInterrupted(summary.skipped + done, len(keys), out) from None
        if progress is not None and todo:
            progress(ProgressEvent(done=done, total=len(todo), pixels=summary.pixels,
                                   elapsed=time.perf_counter() - t_proc, final=True))
        w.write_root(dict(meta, complete=True, samples=len(keys), keys=keys))
        shutil.rmtree(w.tmp, ignore_errors=True)
    finally:
        reader.close()
    summary.elapsed = time.perf_counter() - t0
    return summary


def _prepare(w, meta: dict, *, overwrite: bool) -> None:
    """Create OUT, or check that the export there can be resumed (or delete it when
    ``overwrite``)."""
    out = w.out
    if os.path.islink(out):
        raise ExportError(f"{out} is a symbolic link; export to a real folder")
    if os.path.exists(out) and not os.path.isdir(out):
        raise ExportError(f"{out} exists and is not a folder")
    if os.path.isdir(out) and os.listdir(out):
        old = w.root_meta()
        if old is None or old.get("format") != EXPORT_FORMAT:
            other = (_NpzOut if w.fmt == "zarr" else _ZarrOut)(out).root_meta()
            if other is not None and other.get("format") == EXPORT_FORMAT:
                raise ExportError(f"{out} holds a {other.get('layout')} export, not "
                                  f"{w.fmt}; export to another folder")
            raise ExportError(f"{out} exists and is not a gtcompile export; export to a "
                              f"new or empty folder")
        same = old.get("params") == meta["params"] and old.get("kmax") == meta["kmax"]
        if not same and not overwrite:
            why = ("other parameters" if old.get("params") != meta["params"] else
                   f"a mode axis of {old.get('kmax')} (the store's is now {meta['kmax']})")
            raise ExportError(f"{out} is an export with {why}; pass --overwrite to "
                              f"replace it, or export to another folder")
        if overwrite:
            shutil.rmtree(out)
    os.makedirs(out, exist_ok=True)
    if os.path.islink(w.tmp):  # never follow a planted link
        os.unlink(w.tmp)
    shutil.rmtree(w.tmp, ignore_errors=True)  # left by a killed export
    os.makedirs(w.tmp)
