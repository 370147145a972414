"""A build's plan: which samples are new, changed, up to date or gone, found by
comparing the sources with the store's provenance without clustering anything."""
from __future__ import annotations

import collections
import dataclasses
import os
from typing import Any, Sequence

from gtcompile.datasets import LAYOUTS
from gtcompile.errors import BuildError, DatasetLayoutError
from gtcompile.locations import store_format
from gtcompile.pipeline.paths import _relpath_under, _root_text, dataset_root, store_location
from gtcompile.pipeline.summary import _params_text
from gtcompile.store import validate_key
from gtcompile.params import TableParams

__all__ = ["plan_build", "BuildPlan"]


@dataclasses.dataclass
class _Todo:
    sample: Any
    expect_hash: tuple | None  # (algorithm, hex) of changed samples whose old hash is known

    @property
    def expect_sha256(self) -> str | None:  # the 0.3 attribute
        h = self.expect_hash
        return h[1] if h is not None and h[0] == "sha256" else None
    changed: bool


@dataclasses.dataclass
class BuildPlan:
    """What a build would do (see :func:`plan_build`).

    Attributes
    ----------
    new : list of Sample
        Not in the store (or previously failed).
    changed : list of Sample
        In the store, but the source's relative path, size or mtime differ from the
        provenance (content hash compared when built).
    up_to_date : list of str
        Keys whose source matches the provenance.
    missing : list of str
        Store keys whose recorded source file no longer exists.
    params : TableParams
    store_exists : bool
    store_params : TableParams or None
        The existing store's parameters.
    other : int
        Store samples outside this selection whose source still exists (another
        split, view, ...): left alone, never pruned.
    old_hash : dict
        Stored content hash ``(algorithm, hex)`` of each changed sample (to skip
        re-clustering a file that was only touched; a format 3.0 record is SHA-256).
    sparse : bool
        Some sample has sparse ground truth (KITTI).
    foreign : dict
        The missing keys whose provenance names a dataset root other than ``root``
        (key -> that root): samples of another dataset, not gone from this one.
    store_at_rest : bool
        False for an HDF5 store whose newest state is still in its sidecar (a build
        that stopped before consolidating): a build with nothing to do consolidates it.
    """

    root: str
    store: str
    format: str
    dataset: str
    params: TableParams
    new: list = dataclasses.field(default_factory=list)
    changed: list = dataclasses.field(default_factory=list)
    up_to_date: list = dataclasses.field(default_factory=list)
    missing: list = dataclasses.field(default_factory=list)
    other: int = 0
    store_exists: bool = False
    store_params: TableParams | None = None
    overwrite: bool = False
    old_hash: dict = dataclasses.field(default_factory=dict, repr=False)
    sparse: bool = False
    foreign: dict = dataclasses.field(default_factory=dict, repr=False)
    store_at_rest: bool = True

    @property
    def todo(self) -> list[_Todo]:
        out = [_Todo(s, None, False) for s in self.new]
        out += [_Todo(s, self.old_hash.get(s.key), True) for s in self.changed]
        out.sort(key=lambda t: t.sample.key)
        return out


def _close(obj) -> None:
    close = getattr(obj, "close", None)
    if callable(close):
        close()


def plan_build(root, store, *, dataset: str | None = None, params: TableParams | None = None,
               split: str = "all", views: Sequence[str] = ("left",), kitti_gt: str = "occ",
               list_file=None, column: int = 0, pattern: str | None = None,
               format: str | None = None, overwrite: bool = False) -> BuildPlan:
    """Compare the sources with the store without clustering anything.

    Raises
    ------
    DatasetLayoutError
        Missing root, unknown layout, or no sample found.
    BuildError
        The store exists with other parameters and ``overwrite`` is False.
    """
    from gtcompile.datasets import detect_with_tree, discover_with_tree, open_tree
    from gtcompile.sources import recorded_hash, same_stamp
    from gtcompile.store import store_exists

    params = params or TableParams()
    root = dataset_root(root)
    store = store_location(store)
    tree, where = open_tree(root)
    if tree.remote:
        root = where
    if not tree.isdir(root):
        raise DatasetLayoutError(f"dataset root {root!r} does not exist or is not a folder")
    if dataset is None:
        dataset = detect_with_tree(tree, root)
    if dataset not in LAYOUTS:
        raise ValueError(f"dataset must be one of {', '.join(LAYOUTS)}; got {dataset!r}")
    fmt = store_format(store, format)
    samples, tree = discover_with_tree(root, dataset, split=split, views=tuple(views),
                              kitti_gt=kitti_gt, list_file=list_file, column=column,
                              pattern=pattern, tree=tree)
    if not samples:
        raise DatasetLayoutError(f"no {dataset} sample found under {root!r}")
    if not tree.remote:
        _refuse_the_stores_own_files(samples, store, root)
    keys = [s.key for s in samples]
    if len(set(keys)) != len(keys):
        dup = sorted(k for k, c in collections.Counter(keys).items() if c > 1)
        raise DatasetLayoutError(f"{root!r}: several sources map to the same key, e.g. {dup[0]!r}")
    plan = BuildPlan(root=root, store=store, format=fmt, dataset=dataset, params=params,
                     overwrite=overwrite)
    plan.sparse = any(bool(getattr(s, "sparse", False)) for s in samples)
    prov_all: dict = {}
    failed: list = []  # keys with a failure record and no table
    if store_exists(store):
        from gtcompile.store import open_store
        plan.store_exists = True
        reader = open_store(store, mode="r")
        try:
            plan.store_at_rest = reader.at_rest
            if format is not None and reader.backend != format:
                raise BuildError(f"store {store!r} is a {reader.backend} store, but the build "
                                 f"asks for format {format!r}; build into another path, or "
                                 f"leave the format out to extend this store")
            plan.store_params = reader.params
            if reader.params != params and not overwrite:
                raise BuildError(
                    f"store {store!r} was built with other parameters (store: "
                    f"{_params_text(reader.params)}; asked: {_params_text(params)}); pass "
                    f"--overwrite to rebuild it from scratch, or build into another store")
            if not overwrite:
                prov_all = reader.provenance_all(copy=False)  # read, never changed
                for k in reader.keys():
                    prov_all.setdefault(k, None)
                failed = [k for k in reader.failures() if k not in prov_all]
        finally:
            _close(reader)
    seen = set()
    relpath = _relpath_under(root)
    here = _root_text(root)
    for s in samples:
        seen.add(s.key)
        p = prov_all.get(s.key)
        if p is None:
            plan.new.append(s)
            continue
        same_source = p.get("source") == relpath(s.path)
        if tree.remote:  # the stamp the listing gave (size, mtime, etag)
            try:
                same = same_stamp(p, tree.stamp(s.path))
            except OSError:
                plan.changed.append(s)  # process_sample reports the read error
                continue
        else:
            try:
                st = os.stat(s.path)
            except OSError:
                plan.changed.append(s)  # process_sample reports the read error
                continue
            same = p.get("size") == st.st_size and p.get("mtime_ns") == st.st_mtime_ns
        if same_source and same:
            plan.up_to_date.append(s.key)
        else:
            plan.changed.append(s)
            rec = recorded_hash(p) if same_source else None
            if rec is not None:
                plan.old_hash[s.key] = rec
    def gone(src) -> bool:
        # a source named outside ROOT is not looked for; a folder where it was is gone
        return not _under_root(src) or not tree.isfile(tree.join(root, src))

    for k, p in prov_all.items():
        if k in seen:
            continue
        if gone((p or {}).get("source")):
            plan.missing.append(k)
            recorded = (p or {}).get("root")
            if isinstance(recorded, str) and recorded != here:
                plan.foreign[k] = recorded
        else:
            plan.other += 1
    for k in failed:  # a failure record names its key, the source's path under ROOT
        if k in seen:
            continue
        if gone(k):
            plan.missing.append(k)  # --prune drops the record with the rest
        else:
            plan.other += 1
    plan.missing.sort()
    return plan


def _refuse_the_stores_own_files(samples, store, root) -> None:
    """A store inside its dataset root whose files a selection matches (a glob of
    ``**``) would be read as sources on the next build ("unknown disparity format"
    naming a manifest): refuse such a plan up front, naming the store. Costs nothing
    (no sample is resolved) when the store is outside the root, the usual case."""
    from gtcompile.locations import is_url

    if is_url(store):
        return
    real = os.path.realpath(store)
    top = os.path.realpath(root)
    if not real.startswith(top.rstrip(os.sep) + os.sep):
        return
    own = (real, real + ".parts", real + ".lock")  # HDF5: the file, its sidecar and lock
    inside = [s for s in samples
              if any(p == o or p.startswith(o + os.sep)
                     for p in (os.path.realpath(s.path),) for o in own)]
    if inside:
        raise DatasetLayoutError(
            f"{len(inside)} selected source(s) are files of the output store {store!r} "
            f"(e.g. {os.fspath(inside[0].path)!r}): the store lies inside the dataset root "
            f"and the selection matches its files; put the store outside the root, or "
            f"narrow the selection (e.g. --pattern '**/*.pfm')")


def _under_root(source) -> bool:
    """Whether a store's provenance field ``source`` names a path under the dataset
    root (a relative POSIX path without ``.``/``..`` components, what builds record),
    so that the planner may look for it there. The store may come from someone else:
    a source like ``../../x`` is never stat'ed."""
    try:
        validate_key(source)
    except ValueError:
        return False
    return True
