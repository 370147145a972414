"""kill -9 a store writer at many moments, again and again, resuming in between.

A subprocess writes samples with frequent flushes (so parts, manifest commits,
compactions and, for HDF5, the consolidation all happen) and is SIGKILLed either
right before its K-th file-system mutation or fsync (K random: deterministic crash
points inside commits) or after a random delay. After every kill the store, opened
read-only, lists only complete samples, each equal to what was put and passing
``verify``; the next writer resumes (the stale lock does not block it). The
finished store equals an uninterrupted build sample for sample.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from gtcompile.errors import StoreError
from gtcompile.store import open_store
from stored import same_table

pytestmark = pytest.mark.slow

N_SAMPLES = 45

# Shared by the writer subprocess and the test (exec'd in both).
TABLES = textwrap.dedent("""
    import numpy as np
    from gtcompile import ModeTable, TableParams
    PARAMS = TableParams(window=(1, 9), eps=3.0)

    def key_of(i):
        return f"seq{i % 4}/{i:03d}.pfm"

    def make_table(i):
        rng = np.random.default_rng(1000 + i)
        H, W = 12 + i % 5, 20 + i % 7
        valid = rng.random((H, W)) < 0.9
        vidx = np.flatnonzero(valid)
        P = int(rng.integers(0, vidx.shape[0] + 1)) if vidx.shape[0] else 0
        index = np.sort(rng.choice(vidx, P, replace=False))
        k = rng.integers(1, 4, P)
        offsets = np.concatenate([[0], np.cumsum(k)]).astype(np.int64)
        mu = rng.uniform(0, 190, int(offsets[-1])).astype(np.float32)
        count = rng.integers(1, 10, int(offsets[-1])).astype(np.uint16)
        return ModeTable(valid, index, offsets, mu, count, PARAMS)

    def provenance_of(i):
        return {"source": key_of(i), "i": i}
""")

WRITER = TABLES + textwrap.dedent("""
    import os, shutil, signal, sys
    from gtcompile.store import open_store

    path, n, kill_at, phase = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
    counting = [phase == "run"]
    if kill_at > 0:  # die right before the kill_at-th mutation / fsync (of the phase)
        calls = [0]

        def hook(fn):
            def wrapped(*a, **kw):
                if counting[0]:
                    calls[0] += 1
                    if calls[0] == kill_at:
                        os.kill(os.getpid(), signal.SIGKILL)
                return fn(*a, **kw)
            return wrapped

        for name in ("replace", "rename", "unlink", "rmdir", "fsync"):
            setattr(os, name, hook(getattr(os, name)))
        shutil.rmtree = hook(shutil.rmtree)

    w = open_store(path, "a", params=PARAMS, part_samples=6)
    done = set(w.keys())
    todo = [i for i in range(n) if key_of(i) not in done]
    for j, i in enumerate(todo):
        w.put(key_of(i), make_table(i), provenance_of(i))
        if i % 9 == 4:
            w.record_failure(f"failed/{i}", "could not read it")
        if i % 11 == 5:  # a replaced sample leaves dead entries for compaction
            w.put(key_of(i - 1) if i else key_of(0), make_table(i - 1 if i else 0),
                  provenance_of(i - 1 if i else 0))
        if j % 2 == 1:
            w.flush()
    counting[0] = True  # phase "close": compaction, consolidation (HDF5), lock release
    w.close()
    print("done", flush=True)
""")


def _expected():
    ns: dict = {}
    exec(TABLES, ns)
    return ns


def _run_writer(path, kill_at=0, delay=None, phase="run"):
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(N_SAMPLES), str(kill_at),
                          phase],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = p.communicate(timeout=delay)
    except subprocess.TimeoutExpired:
        os.kill(p.pid, signal.SIGKILL)
        out, err = p.communicate()
    assert p.returncode in (0, -signal.SIGKILL), err
    return p.returncode == 0


def _check_complete(path, ns):
    """Every listed sample is complete and intact; returns {key: table}."""
    try:
        s = open_store(path)
    except StoreError as e:  # killed while creating the store: nothing committed yet
        assert "no store there yet" in str(e) or "no such store" in str(e), e
        return {}, {}
    with s:
        keys = s.keys()
        assert s.verify_all() == {}
        prov = s.provenance_all()
        by_key = {ns["key_of"](i): i for i in range(N_SAMPLES)}
        out = {}
        for k in keys:
            i = by_key[k]
            t = s[k]
            assert same_table(t, ns["make_table"](i)), k
            assert prov[k] == ns["provenance_of"](i), k
            out[k] = t
        failures = s.failures()
    assert all(msg == "could not read it" for msg in failures.values())
    return out, failures


@pytest.mark.parametrize("fmt", ["zarr", "hdf5"])
def test_kill9_at_any_moment_then_resume(tmp_path, fmt):
    ns = _expected()
    suffix = ".zarr" if fmt == "zarr" else ".h5"
    ref, path = tmp_path / f"ref{suffix}", tmp_path / f"crash{suffix}"
    assert _run_writer(ref)  # uninterrupted build
    ref_tables, ref_failures = _check_complete(ref, ns)
    assert len(ref_tables) == N_SAMPLES

    rng = np.random.default_rng(42 if fmt == "zarr" else 43)
    seen = []
    # crash points: the store's creation (small K), commits and compactions during the
    # run, then compaction/consolidation/lock release inside close(); then timer kills
    plan = [("run", int(k)) for k in rng.integers(1, 12, 2)]
    plan += [("run", int(k)) for k in rng.integers(12, 160, 3)]
    plan += [("close", int(k)) for k in rng.integers(1, 36, 3)]
    plan += [("time", float(d)) for d in rng.uniform(0.5, 1.2, 2)]
    for phase, arg in plan:
        if phase == "time":
            _run_writer(path, delay=arg)  # finished or killed: both are checked below
        else:
            _run_writer(path, kill_at=arg, phase=phase)
        tables, _ = _check_complete(path, ns)
        seen.append(len(tables))
    assert _run_writer(path)  # resume to the end
    final, failures = _check_complete(path, ns)
    assert sorted(final) == sorted(ref_tables)
    assert all(final[k] == ref_tables[k] for k in final)
    assert failures == ref_failures
    with open_store(path) as s, open_store(ref) as r:
        assert s.provenance_all() == r.provenance_all()
    if fmt == "hdf5":
        assert sorted(os.listdir(tmp_path)) == ["crash.h5", "ref.h5"]
    else:
        n_files = sum(len(f) for _, _, f in os.walk(path))
        assert n_files <= N_SAMPLES / 50 + 40
    print("samples after each kill:", seen)
    assert any(n > 0 for n in seen), seen  # some kills happened after commits
