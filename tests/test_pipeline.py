"""The build pipeline's pieces (gtcompile/pipeline/): the options are build()'s keywords,
the 0.3/0.4 import paths still lead to them, and the one commit loop both executors use
keeps the build's commit rules (docs/build.md: results in key order, a broken source
stops the build after what came before it, keep_going records it instead)."""
from __future__ import annotations

import dataclasses
import importlib
import inspect
import pathlib
import subprocess
import sys
import types

import pytest

from gtcompile.pipeline import options as o
from gtcompile.pipeline.commit import Committer
from gtcompile.pipeline.options import CommitOptions
from gtcompile.pipeline.sample import SampleResult
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.table import TableParams

GROUPS = (o.Selection, o.TableOptions, o.StoreOptions, o.CommitOptions, o.Execution,
          o.Callbacks)


def keyword_defaults(fn) -> dict:
    return {n: p.default for n, p in inspect.signature(fn).parameters.items()
            if p.kind is p.KEYWORD_ONLY}


def test_the_option_groups_are_the_build_keywords_with_their_defaults():
    import gtcompile
    from gtcompile.distributed import build_dask

    fields = {}
    for g in GROUPS:
        for f in dataclasses.fields(g):
            assert f.name not in fields, f.name  # each keyword in one group
            fields[f.name] = f.default
    assert keyword_defaults(gtcompile.build) == fields
    dask = keyword_defaults(build_dask)
    assert dask == {k: v for k, v in fields.items() if k != "executor"}
    assert len(fields) == 26


def test_the_selection_records_what_0_4_recorded():
    sel = o.Selection(split="train", views=("left", "right"), list_file=pathlib.Path("a/l.txt"),
                      column=2, pattern="*.pfm")
    rec = sel.recorded("list")
    # the provenance's key order is part of the store's JSON
    assert list(rec) == ["dataset", "split", "views", "kitti_gt", "pattern", "list_file",
                         "column"]
    assert rec == {"dataset": "list", "split": "train", "views": ["left", "right"],
                   "kitti_gt": "occ", "pattern": "*.pfm", "list_file": "a/l.txt",
                   "column": 2}


def test_the_0_4_import_paths_lead_to_the_pipeline():
    code = ("import gtcompile, gtcompile.pipeline as p, gtcompile.distributed as d; "
            "import gtcompile.build; "
            "from gtcompile.build import (build, plan_build, process_sample, BuildSummary, "
            "BuildPlan, SampleResult, DATASETS, detect_dataset, store_format, file_sha256, "
            "default_workers, store_location, dataset_root, build_params, save_and_release, "
            "disk_usage, MAX_DISP_WARN_SHARE); "
            "from gtcompile.distributed import (build_dask, BatchResult, run_batch, "
            "default_batch_size, EXECUTORS, TUNE_MALLOC, CONNECT_TIMEOUT); "
            "print(gtcompile.build is build is p.build, d is p.dask, "
            "plan_build is p.plan_build, build_dask is p.build_dask)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "True True True True"


def test_a_setting_of_gtcompile_distributed_reaches_the_executor(monkeypatch):
    import gtcompile.distributed as gd

    monkeypatch.setattr(gd, "TUNE_MALLOC", False)
    assert importlib.import_module("gtcompile.pipeline.dask").TUNE_MALLOC is False


# ---------------------------------------------------------------------- the committer
class RecordingWriter:
    """A store writer that records the calls made to it."""

    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return lambda *a, **k: self.calls.append((name,) + a)


def plan_of(changed=()):
    return types.SimpleNamespace(changed=[types.SimpleNamespace(key=k) for k in changed])


def summary():
    return BuildSummary(store="s", format="zarr", dataset="sceneflow", params=TableParams())


def built(key, valid=3):
    return SampleResult(key=key, path=f"/{key}.pfm", encoded=f"enc-{key}", provenance={},
                        pixels=4, valid=valid, hist=(valid, 0, 0, 0))


def broken(key):
    return SampleResult(key=key, path=f"/{key}.pfm", error=f"/{key}.pfm: cannot read")


def names(writer):
    return [c[0] for c in writer.calls]


@pytest.mark.parametrize("background", [False, True])
def test_a_broken_source_stops_the_commit_after_what_came_before(background):
    w, s, stopped = RecordingWriter(), summary(), []
    c = Committer(w, plan_of(), s, CommitOptions(), total=4, background=background,
                  on_first_error=lambda: stopped.append(True))
    err = c.run([((built("a"),), None), ((broken("b"),), None), ((built("c"),), None)])
    assert err == "/b.pfm: cannot read" and stopped == [True]
    assert [c for c in w.calls if c[0] == "put_encoded"] == [("put_encoded", "enc-a")]
    assert names(w)[-1] == "close" and "record_failure" not in names(w)
    assert (s.built, s.failed, c.done) == (1, [("b", "/b.pfm: cannot read")], 2)


def test_keep_going_records_the_failure_and_deletes_a_stale_table():
    w, s = RecordingWriter(), summary()
    c = Committer(w, plan_of(changed=["b"]), s, CommitOptions(keep_going=True), total=3)
    assert c.run([((built("a"),), None), ((broken("b"),), None), ((built("c"),), None)]) is None
    assert names(w) == ["put_encoded", "delete", "record_failure", "put_encoded", "close"]
    assert (s.built, s.rebuilt, len(s.failed)) == (2, 0, 1)


def test_results_of_a_part_are_counted_not_put_and_refreshes_rewrite_provenance():
    w, s = RecordingWriter(), summary()
    part = object()
    refreshed = SampleResult(key="r", path="/r.pfm", provenance={"x": 1}, refreshed=True)
    c = Committer(w, plan_of(changed=["b"]), s, CommitOptions(), total=3)
    c.run([((built("a"), built("b", valid=0), refreshed), part)], to_prune=["gone"])
    assert w.calls[0] == ("commit_part", part)
    assert "put_encoded" not in names(w) and ("delete", "gone") in w.calls
    assert (s.built, s.rebuilt, s.refreshed, s.empty, s.pruned) == (1, 1, 1, ["b"], ["gone"])


def test_it_flushes_every_flush_every_samples():
    w = RecordingWriter()
    c = Committer(w, plan_of(), summary(), CommitOptions(flush_every=2, flush_interval=1e9),
                  total=5)
    c.run([((built(k),), None) for k in "abcde"])
    assert names(w) == ["put_encoded", "put_encoded", "flush", "put_encoded", "put_encoded",
                        "flush", "put_encoded", "close"]


def test_an_error_commits_what_came_before_and_releases_the_store():
    w, aborted = RecordingWriter(), []

    def units():
        yield (built("a"),), None
        raise OSError(28, "No space left on device")

    c = Committer(w, plan_of(), summary(), CommitOptions(), total=2, background=True)
    with pytest.raises(OSError):
        c.run(units(), on_abort=lambda: aborted.append(True))
    assert aborted == [True]
    assert names(w) == ["put_encoded", "flush", "close"]
    assert w.calls[-1] == ("close",)
