"""Build throughput, store size and crop reads, against the targets (not a test).

Run ``python benchmarks/bench_build.py [--n 500] [--quick]``. In one run it measures:

* the bare pipeline: read + ``window_modes`` per map, one process, all threads;
* the full build (``gtcompile.build``) with 1 and 2 workers, Zarr and HDF5;
* store size in bytes per pixel, against a naive dense cache (float16
  ``K_max x 2 x H x W`` per image in a compressed ``.npz``);
* crop reads (288x576 crop tables, median ms) from both backends against loading
  the dense cache of one image, in alternating rounds (the machine's load moves);
* the CLI: 240 maps built by a ``gtcompile build`` subprocess (wall time, start-up
  included), then the no-op rebuild of the complete store;

and prints the ratios, the targets and an extrapolation to 40,000 maps. Maps are
540x960 ``sceneflow_like`` PFMs with different seeds, cached under ``--cache``.

Every rate is printed with the CPU time per map next to it (this process's threads,
or the CLI child's): on a shared, loaded machine the wall-time ratios move with the
load, the CPU times much less. ``--workers`` picks the worker counts to time.
``--executor dask`` times the Dask executor against the local one instead
(``benchmarks/bench_dask.py``).
"""
from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

H, W = 540, 960
CROP = (288, 576)


def log(msg: str) -> None:
    print(msg, flush=True)


def make_maps(cache: str, n: int) -> list[str]:
    from gtcompile.io import write_pfm
    from gtcompile.synthetic import sceneflow_like

    d = os.path.join(cache, f"maps-{H}x{W}")
    os.makedirs(d, exist_ok=True)
    paths = []
    t0 = time.perf_counter()
    made = 0
    for i in range(n):
        p = os.path.join(d, f"{i:05d}.pfm")
        if not os.path.exists(p):
            write_pfm(p, sceneflow_like(H, W, seed=i))
            made += 1
        paths.append(p)
    if made:
        log(f"wrote {made} maps to {d} in {time.perf_counter() - t0:.1f} s")
    return paths


def bare_pipeline(paths) -> float:
    import gtcompile
    from gtcompile.io import read_disparity

    gtcompile.window_modes(read_disparity(paths[0]))  # compile / load the cache
    c0, t0 = time.process_time(), time.perf_counter()
    for p in paths:
        gtcompile.window_modes(read_disparity(p))
    cpu = (time.process_time() - c0) / len(paths) * 1e3
    return len(paths) / (time.perf_counter() - t0), cpu


def list_root(paths, n, where) -> tuple[str, str]:
    """A dataset root holding the first ``n`` maps (symlinks) for the glob layout."""
    root = os.path.join(where, f"root{n}")
    os.makedirs(root, exist_ok=True)
    for p in paths[:n]:
        q = os.path.join(root, os.path.basename(p))
        if not os.path.exists(q):
            os.symlink(os.path.abspath(p), q)
    return root, "*.pfm"


def full_build(root, pattern, store, workers) -> tuple[float, float, object]:
    """(maps/s wall, CPU ms per map, summary)."""
    from gtcompile.build import build

    shutil.rmtree(store, ignore_errors=True)
    if os.path.isfile(store):
        os.remove(store)
    c0, t0 = time.process_time(), time.perf_counter()
    s = build(root, store, dataset="glob", pattern=pattern, workers=workers)
    dt = time.perf_counter() - t0
    return s.built / dt, (time.process_time() - c0) / max(s.built, 1) * 1e3, s


def dense_cache(paths, where, count: int = 5) -> tuple[float, list, int]:
    """(bytes per pixel, files, K_max) of the naive per-image dense cache of the first
    ``count`` maps."""
    import gtcompile
    from gtcompile.io import read_disparity

    sizes, files, kmax = [], [], 0
    for i, p in enumerate(paths[:count]):
        t = gtcompile.window_modes(read_disparity(p))
        dense = t.to_dense()
        kmax = max(kmax, t.kmax)
        arr = np.stack([dense["mu"], dense["weight"]], axis=0).astype(np.float16)
        arr = np.moveaxis(arr, 3, 0)  # (K, 2, H, W)
        f = os.path.join(where, f"dense{i}.npz")
        np.savez_compressed(f, targets=arr)
        sizes.append(os.path.getsize(f) / (H * W))
        files.append(f)
    return float(np.mean(sizes)), files, kmax


def dense_loads(files) -> list[float]:
    """Wall ms of loading each dense cache file once (``z["targets"]`` reads and
    inflates the whole member into an array; nothing more is timed)."""
    out = []
    for f in files:
        t0 = time.perf_counter()
        with np.load(f) as z:
            a = z["targets"]
        out.append((time.perf_counter() - t0) * 1000)
        assert a.ndim == 4
    return out


def crop_reads(store, keys, reps: int, rng) -> tuple[list, list]:
    """Wall and CPU ms of ``reps`` random crops' tables (random keys and offsets)."""
    from gtcompile.store import open_store

    s = open_store(store, mode="r")
    times, cpus = [], []
    try:
        for k in keys[:5]:  # open handles, warm the allocator after other work
            s.read(k, crop=(0, CROP[0], 0, CROP[1]))
        for _ in range(reps):
            k = keys[int(rng.integers(len(keys)))]
            y0 = int(rng.integers(0, H - CROP[0] + 1))
            x0 = int(rng.integers(0, W - CROP[1] + 1))
            c0, t0 = time.process_time(), time.perf_counter()
            t = s.read(k, crop=(y0, y0 + CROP[0], x0, x0 + CROP[1]))
            times.append((time.perf_counter() - t0) * 1000)
            cpus.append((time.process_time() - c0) * 1000)
            assert t.shape == CROP
    finally:
        s.close()
    return times, cpus


def crops_vs_dense(stores: dict, keys, files, rounds: int = 6, reps: int = 40):
    """Crop reads of every store and dense-cache loads in alternating rounds (so that
    the machine's load, which moves, falls on both): ``({fmt: (median wall ms, median
    CPU ms)}, median dense load ms)``."""
    rng = np.random.default_rng(0)
    wall = {fmt: [] for fmt in stores}
    cpu = {fmt: [] for fmt in stores}
    dense: list = []
    dense_loads(files)  # page cache
    for _ in range(rounds):
        dense += dense_loads(files)
        for fmt, store in stores.items():
            w, c = crop_reads(store, keys, reps, rng)
            wall[fmt] += w
            cpu[fmt] += c
    return ({fmt: (statistics.median(wall[fmt]), statistics.median(cpu[fmt])) for fmt in stores},
            statistics.median(dense))


def cli(args, **kw):
    exe = os.path.join(os.path.dirname(sys.executable), "gtcompile")
    cmd = [exe] if os.path.exists(exe) else [sys.executable, "-m", "gtcompile_cli.main"]
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    subprocess.run(cmd + list(args), check=True, **kw)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    return dt, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=500, help="maps to build (>= 500 for the report)")
    ap.add_argument("--quick", action="store_true", help="60 maps, CLI run of 60: a smoke run")
    ap.add_argument("--cache", default=os.path.join("bench-out", "cache"),
                    help="where the synthetic maps are kept between runs")
    ap.add_argument("--workers", default="1,2", help="worker counts to time (comma list)")
    ap.add_argument("--executor", choices=["local", "dask"], default="local",
                    help="dask: time the Dask executor against the local one instead "
                         "(benchmarks/bench_dask.py, default 200 maps)")
    args = ap.parse_args(argv)
    if args.executor == "dask":
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from bench_dask import run as run_dask

        n = 40 if args.quick else (args.n if "--n" in (argv or sys.argv) else 200)
        run_dask(n, args.cache, workers=tuple(int(w) for w in args.workers.split(",")))
        return 0
    n = 60 if args.quick else args.n
    n_cli = min(240, n) if not args.quick else 60
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    log(f"bench_build: {n} maps of {H}x{W}, {cores} cores")
    paths = make_maps(args.cache, max(n, n_cli))
    work = tempfile.mkdtemp(prefix="gtc-bench-", dir=os.path.dirname(args.cache) or None)
    try:
        root, pattern = list_root(paths, n, work)
        bare, bare_cpu = bare_pipeline(paths[:n])
        log(f"bare pipeline (read + window_modes, 1 process, all threads): {bare:.1f} maps/s "
            f"({bare_cpu:.1f} ms CPU/map)")
        results = {}
        counts = [int(w) for w in args.workers.split(",")]
        for fmt, suffix in (("zarr", ".zarr"), ("hdf5", ".h5")):
            for workers in counts:
                store = os.path.join(work, f"b{workers}{suffix}")
                rate, cpu, s = full_build(root, pattern, store, workers)
                results[(fmt, workers)] = (rate, s, store)
                log(f"full build {fmt:<4} workers={workers}: {rate:6.1f} maps/s "
                    f"({rate / bare:.0%} of bare), {cpu:.1f} ms CPU/map "
                    f"({bare_cpu / cpu:.0%} of bare's CPU efficiency), "
                    f"{s.bytes_on_disk / s.pixels:.3f} bytes/px")
        best = max(r[0] for r in results.values())
        dense_bpp, files, kmax = dense_cache(paths, work)
        keys = sorted(os.path.basename(p) for p in paths[:n])
        timed, dense_ms = crops_vs_dense({fmt: results[(fmt, counts[0])][2]
                                          for fmt in ("zarr", "hdf5")}, keys, files)
        log(f"dense cache (float16 K_max x 2 x H x W, npz): {dense_bpp:.3f} bytes/px, "
            f"load {dense_ms:.1f} ms median (K_max={kmax})")
        crops = {}
        for fmt in ("zarr", "hdf5"):
            crops[fmt], ccpu = timed[fmt]
            log(f"crop read {CROP[0]}x{CROP[1]} {fmt:<4}: {crops[fmt]:.2f} ms median "
                f"({ccpu:.2f} ms CPU; {dense_ms / crops[fmt]:.0f}x faster than the dense load)")
        # CLI: n_cli maps in a subprocess, start-up included, then the no-op rebuild
        croot, cpat = list_root(paths, n_cli, work)
        cstore = os.path.join(work, "cli.zarr")
        t, t_cpu = cli(["build", croot, "-o", cstore, "--dataset", "glob", "--pattern", cpat,
                        "-q"])
        cli_rate = n_cli / t
        log(f"CLI build of {n_cli} maps: {t:.2f} s wall = {cli_rate:.1f} maps/s "
            f"({t_cpu:.2f} s CPU)")
        t_noop, _ = cli(["build", croot, "-o", cstore, "--dataset", "glob", "--pattern", cpat,
                         "-q"])
        log(f"CLI no-op rebuild: {t_noop:.2f} s (limit max(3 s, 0.3 x {t:.1f} s) = "
            f"{max(3.0, 0.3 * t):.2f} s)")

        zs, hs = results[("zarr", counts[0])][1], results[("hdf5", counts[0])][1]
        zbpp, hbpp = zs.bytes_on_disk / zs.pixels, hs.bytes_on_disk / hs.pixels
        log("")
        log("targets")
        log(f"  full build >= 60% of bare        : best {best:.1f} / {bare:.1f} maps/s = "
            f"{best / bare:.0%}  {verdict(best >= 0.6 * bare)}")
        log(f"  CLI {n_cli} maps >= 60 maps/s        : {cli_rate:.1f}  {verdict(cli_rate >= 60)}")
        log(f"  <= 0.3 bytes/px, < dense cache   : zarr {zbpp:.3f}, hdf5 {hbpp:.3f}, dense "
            f"{dense_bpp:.3f}  {verdict(max(zbpp, hbpp) <= 0.3 and max(zbpp, hbpp) < dense_bpp)}")
        worst = max(crops.values())
        log(f"  crop read <= 2 ms, >= 20x dense  : zarr {crops['zarr']:.2f} ms, hdf5 "
            f"{crops['hdf5']:.2f} ms, {dense_ms / worst:.0f}x  "
            f"{verdict(worst <= 2.0 and dense_ms / worst >= 20)}")
        log(f"  no-op rebuild                    : {t_noop:.2f} s  "
            f"{verdict(t_noop <= max(3.0, 0.3 * t))}")
        log(f"  40,000 maps at the best rate     : {40000 / best / 60:.1f} min "
            f"({40000 * H * W * max(zbpp, hbpp) / 2**30:.2f} GiB)")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
