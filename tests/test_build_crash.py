"""A real ``gtcompile build`` process killed with SIGKILL at several moments, again
and again, then resumed: after every kill the store holds only complete, intact
samples, and the finished store equals an uninterrupted build's, sample for sample."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from gtcompile.errors import StoreError
from gtcompile.store import open_store

from fake_trees import make_sceneflow
from stored import same_table as _same

pytestmark = pytest.mark.slow


def _cli() -> list[str]:
    exe = os.path.join(os.path.dirname(sys.executable), "gtcompile")
    return [exe] if os.path.exists(exe) else [sys.executable, "-m", "gtcompile_cli.main"]


def _cmd(root, store, workers):
    return _cli() + ["build", str(root), "-o", str(store), "--dataset", "sceneflow",
                     "--workers", str(workers), "--commit-interval", "0.05", "--quiet"]


def _tables(path):
    s = open_store(path, mode="r")
    try:
        keys = sorted(s.keys())
        for k in keys:
            s.verify(k)
        return {k: s[k] for k in keys}, dict(s.provenance_all())
    finally:
        getattr(s, "close", lambda: None)()


def _committed(path) -> int:
    """Samples committed so far (-1 while there is no readable store yet)."""
    try:
        s = open_store(path, mode="r")
    except Exception:  # noqa: BLE001 - not created yet
        return -1
    try:
        return len(s)
    finally:
        s.close()


def _kill_when(p, store, *, after: float | None = None, more_than: int | None = None,
               limit: float = 60.0, before_kill=None) -> bool:
    """SIGKILL build ``p`` after ``after`` seconds, or as soon as the store holds more
    than ``more_than`` committed samples (calling ``before_kill()`` first, while the
    build is alive). False if the build ended first."""
    t0 = time.monotonic()
    while p.poll() is None:
        elapsed = time.monotonic() - t0
        if after is not None and elapsed >= after:
            break
        if more_than is not None and _committed(store) > more_than:
            break
        if elapsed > limit:
            break
        time.sleep(0.01)
    if p.poll() is not None:
        return False
    if before_kill is not None:
        os.kill(p.pid, signal.SIGSTOP)  # frozen, it cannot finish (and let go of the lock)
        if p.poll() is None:            # while before_kill() runs
            before_kill()
    os.kill(p.pid, signal.SIGKILL)  # kill -9 the build itself; its workers are orphaned
    p.wait()
    return True


@pytest.mark.parametrize("fmt,workers", [("zarr", 2), ("hdf5", 1)])
def test_kill9_repeatedly_then_resume(tmp_path, fmt, workers):
    from gtcompile.build import build
    from gtcompile.errors import StoreLockedError

    tree = make_sceneflow(tmp_path / "sf", n=128, size=(256, 480), views=("left",),
                          with_images=False)
    n = len(tree.keys())
    suffix = ".zarr" if fmt == "zarr" else ".h5"
    ref, store = tmp_path / f"ref{suffix}", tmp_path / f"crash{suffix}"
    build(tree.root, ref, dataset="sceneflow", workers=1)  # uninterrupted
    ref_tables, ref_prov = _tables(ref)
    assert len(ref_tables) == n

    # two kills at fixed times (start-up, early), then kills right after commits,
    # each one as soon as the resumed build has committed something new
    refused = []

    def second_build():  # a build into a store that a live build is writing
        # (one with work to do whatever the live build has committed: an up-to-date
        # store needs no lock; an --overwrite with other parameters would wipe it)
        with pytest.raises(StoreLockedError):
            build(tree.root, store, dataset="sceneflow", workers=1, window=(1, 5),
                  overwrite=True)
        refused.append(True)

    # ("more_than": None = more than the store held when that build started)
    plan = [{"after": 0.3}, {"after": 0.6}, {"more_than": None, "before_kill": second_build},
            {"more_than": None}]
    procs, kills, seen, grew, history = [], 0, 0, 0, []
    t_start = time.monotonic()
    try:
        for when in plan:
            if "more_than" in when and when["more_than"] is None:
                when = dict(when, more_than=seen)
            p = subprocess.Popen(_cmd(tree.root, store, workers), start_new_session=True,
                                 stderr=subprocess.PIPE)
            procs.append(p)
            if not _kill_when(p, store, **when):
                assert p.returncode == 0, p.stderr.read()
                break
            kills += 1
            if not store.exists():
                continue
            try:
                got, prov = _tables(store)
            except StoreError as e:
                if "no store there yet" not in str(e):
                    raise AssertionError(f"store unreadable after kill {kills}: {e!r}") from e
                continue  # killed while creating it, before its first commit
            except Exception as e:  # noqa: BLE001 - say when it broke
                raise AssertionError(f"store unreadable after kill {kills}: {e!r}") from e
            for k, t in got.items():  # every committed sample is complete and right
                assert _same(t, ref_tables[k]), (kills, k)
                assert prov[k]["hash"] == ref_prov[k]["hash"]
            grew += len(got) > seen
            seen = len(got)
            history.append((round(time.monotonic() - t_start, 2), seen))
        print(f"{fmt}: {kills} kills, committed after each: {history}")
        assert kills >= 3, f"only {kills} kills landed before the build finished"
        assert refused, "the second build was never tried against a live one"
        assert grew >= 2, "kills never landed between commits: the test proved nothing"
        assert seen < n
        subprocess.run(_cmd(tree.root, store, workers), check=True, timeout=120)
        got, prov = _tables(store)
        assert sorted(got) == sorted(ref_tables)
        for k in ref_tables:
            assert _same(got[k], ref_tables[k]), k
            assert prov[k]["hash"] == ref_prov[k]["hash"]
    finally:
        for p in procs:  # orphaned workers of killed builds
            try:
                os.killpg(p.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
