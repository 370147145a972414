"""Dask executor throughput against the local executor, on the same maps (not a test).

Run ``python benchmarks/bench_dask.py [--n 200] [--quick]`` (or
``python benchmarks/bench_build.py --executor dask``). In one run, on the same
``--n`` synthetic 540x960 ``sceneflow_like`` PFMs (cached under ``--cache``), into
fresh Zarr stores, it measures maps/s of:

* the local executor (``gtcompile.build``, default: one worker thread per core), in
  a new process (numba's kernels load during the build) and in a warm one;
* the Dask executor on a ``LocalCluster`` of 1 and of 2 one-thread worker processes
  that is already running (what ``--scheduler`` gives): a first build on fresh
  workers (they load numba's kernels during it), then a second build on the same,
  now warm, workers;
* the Dask executor as ``gtcompile build --executor dask`` runs it without
  ``--scheduler``: starting its own ``LocalCluster`` (start-up included);

in ``--repeat`` interleaved rounds, and prints the medians against the target: the
distributed build on 2 workers reaches >= 0.8x the local executor's throughput
(fresh workers against a new process, warm against warm). Every Dask store is checked to hold the same keys and checksums as
the local one. CPU time per map is printed next to each rate (the local process;
the Dask client plus its workers): on a shared, loaded machine the wall-time ratios
move with the load, the CPU times much less.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from bench_build import H, W, make_maps  # noqa: E402  (the same cached maps)

TARGET = 0.8


def log(msg: str) -> None:
    print(msg, flush=True)


def glob_root(paths, where) -> str:
    """A dataset root (layout ``glob``, ``*.pfm``) of symlinks to ``paths``."""
    root = os.path.join(where, f"root{len(paths)}")
    os.makedirs(root, exist_ok=True)
    for p in paths:
        q = os.path.join(root, os.path.basename(p))
        if not os.path.exists(q):
            os.symlink(os.path.abspath(p), q)
    return root


def _fresh(store: str) -> str:
    shutil.rmtree(store, ignore_errors=True)
    return store


def _checksums(store) -> dict:
    from gtcompile.store import open_store

    with open_store(store) as s:
        out = {}
        for k in s.keys():
            name, slot = s._locate(k)
            out[k] = s._meta(name).checksum[slot]
        return out


def _cpu() -> float:
    """CPU seconds (user + system) of this process, all its threads."""
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _workers_cpu(address) -> float:
    """CPU seconds of every worker process of the cluster at ``address``."""
    from distributed import Client

    with Client(address) as c:
        return sum(c.run(_cpu).values())


def timed_local(root, store) -> tuple[float, float, object]:
    """``(wall s, CPU s, summary)`` of a local build."""
    from gtcompile.build import build

    c0, t0 = _cpu(), time.perf_counter()
    s = build(root, _fresh(store), dataset="glob", pattern="*.pfm")
    return time.perf_counter() - t0, _cpu() - c0, s


def timed_dask(root, store, scheduler, **kw) -> tuple[float, float | None, object]:
    """``(wall s, CPU s of the client and the workers or None, summary)``."""
    from gtcompile.distributed import build_dask

    w0 = _workers_cpu(scheduler) if scheduler is not None else None
    c0, t0 = _cpu(), time.perf_counter()
    s = build_dask(root, _fresh(store), dataset="glob", pattern="*.pfm", scheduler=scheduler,
                   **kw)
    wall, cpu = time.perf_counter() - t0, _cpu() - c0
    if w0 is not None:
        cpu += _workers_cpu(scheduler) - w0
    else:
        cpu = None  # its workers are gone with its own cluster
    return wall, cpu, s


def cold_local(root, store) -> float:
    """maps/s of a local build in a new process (numba's kernels loaded during the
    build, as in a fresh Dask worker; the interpreter start is not counted)."""
    import subprocess

    code = ("import sys, time; from gtcompile.build import build; t = time.perf_counter(); "
            "s = build(sys.argv[1], sys.argv[2], dataset='glob', pattern='*.pfm'); "
            "print(s.built / (time.perf_counter() - t))")
    out = subprocess.run([sys.executable, "-c", code, root, _fresh(store)], check=True,
                         capture_output=True, text=True).stdout
    return float(out.strip().splitlines()[-1])


def run(n: int = 200, cache: str = os.path.join("bench-out", "cache"),
        workers=(1, 2), repeat: int = 3) -> dict:
    """Measure (``repeat`` interleaved rounds, medians) and print; returns
    ``{label: median maps/s}``."""
    import statistics

    from distributed import LocalCluster

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    log(f"bench_dask: {n} maps of {H}x{W}, {cores} cores, Zarr stores, {repeat} rounds "
        f"(medians)")
    paths = make_maps(cache, n)
    work = tempfile.mkdtemp(prefix="gtc-bench-dask-", dir=os.path.dirname(cache) or None)
    rates: dict[str, list] = {}
    cpus: dict[str, list] = {}

    def note(label, rate, cpu=None):
        rates.setdefault(label, []).append(rate)
        if cpu is not None:
            cpus.setdefault(label, []).append(cpu)

    try:
        root = glob_root(paths, work)
        ref_store = os.path.join(work, "local.zarr")
        timed_local(root, ref_store)  # warms this process (kernels loaded)
        ref = _checksums(ref_store)
        for rnd in range(repeat):
            note("local-cold", cold_local(root, os.path.join(work, "cold.zarr")))
            dt, cpu, s = timed_local(root, ref_store)
            note("local-warm", s.built / dt, 1000 * cpu / s.built)
            for nw in workers:
                t0 = time.perf_counter()
                cluster = LocalCluster(n_workers=nw, threads_per_worker=1, processes=True,
                                       dashboard_address=None, silence_logs=40)
                note(f"start{nw}", time.perf_counter() - t0)
                try:
                    for label in ("fresh", "warm"):
                        store = os.path.join(work, f"dask{nw}-{label}.zarr")
                        dt, cpu, s = timed_dask(root, store, cluster.scheduler_address)
                        note(f"dask{nw}-{label}", s.built / dt, 1000 * cpu / s.built)
                        if _checksums(store) != ref:
                            raise SystemExit("a dask store differs from the local one")
                finally:
                    cluster.close()
            log(f"round {rnd + 1}: " + ", ".join(f"{k} {v[-1]:.1f}" for k, v in rates.items()
                                                if not k.startswith("start")))
        nw = max(workers)
        dt, _c, s = timed_dask(root, os.path.join(work, "dask-own.zarr"), None, workers=nw)
        note("dask-own", s.built / dt)
        med = {k: statistics.median(v) for k, v in rates.items()}
        cpu = {k: statistics.median(v) for k, v in cpus.items()}
        log("")
        log("maps/s (median)                                   CPU ms/map")
        rows = [("local executor, new process (kernels load)", "local-cold"),
                ("local executor, warm process", "local-warm")]
        for w in workers:
            rows += [(f"dask {w} worker(s), fresh workers", f"dask{w}-fresh"),
                     (f"dask {w} worker(s), warm workers", f"dask{w}-warm")]
        rows.append((f"dask, own LocalCluster of {nw} (start-up incl.)", "dask-own"))
        for text, k in rows:
            c = f"{cpu[k]:8.1f}" if k in cpu else "        "
            log(f"  {text:<46} {med[k]:6.1f}  {c}")
        starts = ", ".join(f"{w} worker(s) {med['start' + str(w)]:.1f} s" for w in workers)
        log(f"  (LocalCluster start: {starts}; not counted in the rows above it)")
        log("")
        log("targets (every Dask store equals the local one, checksum for checksum)")
        for a, b, what in ((f"dask{nw}-fresh", "local-cold", "fresh workers vs new process"),
                           (f"dask{nw}-warm", "local-warm", "warm workers vs warm process")):
            r = med[a] / med[b]
            log(f"  dask {nw} workers >= {TARGET}x local, {what:<30}: {med[a]:.1f} / "
                f"{med[b]:.1f} = {r:.2f}x  {'PASS' if r >= TARGET else 'FAIL'}")
        if 1 in workers and nw > 1:
            log(f"  scaling 1 -> {nw} dask workers (warm): "
                f"{med[f'dask{nw}-warm'] / med['dask1-warm']:.2f}x")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return {k: statistics.median(v) for k, v in rates.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=200, help="maps to build")
    ap.add_argument("--quick", action="store_true", help="40 maps: a smoke run")
    ap.add_argument("--cache", default=os.path.join("bench-out", "cache"),
                    help="where the synthetic maps are kept between runs")
    ap.add_argument("--repeat", type=int, default=3, help="interleaved rounds (medians)")
    args = ap.parse_args(argv)
    run(40 if args.quick else args.n, args.cache, repeat=1 if args.quick else args.repeat)
    return 0


if __name__ == "__main__":
    sys.exit(main())
