"""Benchmark of the window clustering kernel (``gtcompile.window_modes``).

Times the public ``window_modes`` end to end against a straightforward numba
kernel measured in the same run (prange over rows; per pixel: gather the window's
valid values, insertion sort, split where a gap exceeds eps; write the modes of
multi-modal pixels), on a synthetic 540x960 SceneFlow-like map and on the real
Middlebury Motorcycle map, for 1x9 and 3x9 windows with 1 and 2 threads. Prints
Mpx/s of both and their ratio, and the compile / cache-load times separately.

Run:  .venv/bin/python benchmarks/bench_cluster.py [--repeat 15] [--maps sceneflow]
      [--windows 1x9] [--no-ref]
Both kernels are timed in alternating rounds and each keeps its fastest round, so
load from other processes falls on both alike.
Targets (ratio to the straightforward kernel, 2 threads): >= 3.75x for 1x9 and
>= 5.5x for 3x9 (dbscan semantics). Rows marked (ref) time
``semantics="reference"`` against the same baseline (no target).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

import numba
import numpy as np
from numba import njit, prange

import gtcompile
from gtcompile.synthetic import sceneflow_like

TARGETS = {(1, 9): 3.75, (3, 9): 5.5}


@njit(parallel=True, cache=True)
def straightforward(clean, m, n, eps, num_modes, mu_out, cnt_out):
    """The baseline: every valid pixel gathers, sorts and splits its window."""
    H, W = clean.shape
    r, c = m // 2, n // 2
    for y in prange(H):
        vals = np.empty(m * n, np.float32)
        for x in range(W):
            cv = clean[y, x]
            if cv != cv:
                num_modes[y, x] = 0
                continue
            nv = 0
            for yy in range(max(0, y - r), min(H, y + r + 1)):
                for xx in range(max(0, x - c), min(W, x + c + 1)):
                    v = clean[yy, xx]
                    if v == v:
                        # insertion sort while gathering
                        j = nv
                        while j > 0 and vals[j - 1] > v:
                            vals[j] = vals[j - 1]
                            j -= 1
                        vals[j] = v
                        nv += 1
            K = 1
            start = 0
            s = 0.0
            for j in range(nv):
                if j > 0 and np.float64(vals[j]) - np.float64(vals[j - 1]) > eps:
                    mu_out[y, x, K - 1] = s / (j - start)
                    cnt_out[y, x, K - 1] = j - start
                    K += 1
                    start = j
                    s = 0.0
                s += vals[j]
            num_modes[y, x] = K
            if K >= 2:
                mu_out[y, x, K - 1] = s / (nv - start)
                cnt_out[y, x, K - 1] = nv - start


def run_baseline(clean, m, n, eps=3.0):
    H, W = clean.shape
    nm = np.empty((H, W), np.uint8)
    mu = np.empty((H, W, m * n), np.float32)
    cnt = np.empty((H, W, m * n), np.uint16)
    straightforward(clean, m, n, eps, nm, mu, cnt)
    return nm


def min_time(fn, repeat):
    fn()  # warm-up (compile / cache load / page faults)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return float(np.min(ts))  # min: robust to other load on the machine


def paired_min_times(fa, fb, repeat):
    """Min times of ``fa`` and ``fb`` timed in alternation (a, b, a, b, ...), so that
    load from other processes, which comes and goes, falls on both alike."""
    fa()
    fb()
    ta, tb = [], []
    for _ in range(repeat):
        for fn, ts in ((fa, ta), (fb, tb)):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
    return float(np.min(ta)), float(np.min(tb))


def cold_import_time():
    """Time of a fresh process's first window_modes call (cached compile load)."""
    code = ("import time,numpy as np;t=time.perf_counter();import gtcompile;"
            "gtcompile.window_modes(np.ones((8,16),np.float32));"
            "gtcompile.window_modes(np.ones((8,16),np.float32),num_threads=1);"
            "print(time.perf_counter()-t)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=15,
                    help="timed rounds per row (baseline and window_modes alternate)")
    ap.add_argument("--maps", nargs="+", choices=["sceneflow", "motorcycle"],
                    default=["sceneflow", "motorcycle"], help="maps to time")
    ap.add_argument("--windows", nargs="+", default=["1x9", "3x9"], help="windows to time")
    ap.add_argument("--no-ref", action="store_true",
                    help="skip the rows of the reference semantics")
    args = ap.parse_args(argv)

    from skimage.data import stereo_motorcycle

    maps = {}
    if "sceneflow" in args.maps:
        maps["sceneflow-like 540x960"] = sceneflow_like(540, 960, seed=0)
    if "motorcycle" in args.maps:
        maps["Motorcycle 500x741"] = np.ascontiguousarray(stereo_motorcycle()[2], np.float32)
    windows = [gtcompile.cluster.parse_window(w) for w in args.windows]
    t = time.perf_counter()
    gtcompile.window_modes(np.ones((8, 16), np.float32))
    first = time.perf_counter() - t
    print(f"first call in this process (compile or cache load): {first:.2f} s")
    print(f"fresh process, import + first calls (cached):        {cold_import_time():.2f} s")
    try:  # gtcompile's kernels start no numba pool; the baseline's prange does
        layer = numba.threading_layer()
    except ValueError:
        layer = "not started (gtcompile runs its nogil kernels on plain threads)"
    print(f"numba threading layer: {layer}, cores: {os.cpu_count()}")
    print()
    hdr = f"{'map':24s} {'window':6s} {'thr':>3s} {'baseline Mpx/s':>15s} " \
          f"{'window_modes Mpx/s':>19s} {'ratio':>6s} {'target':>7s} {'kept':>6s}"
    print(hdr)
    print("-" * len(hdr))
    for name, d in maps.items():
        valid = gtcompile.cluster.valid_mask(d)
        clean = np.where(valid, d, np.nan).astype(np.float32)
        for window in windows:
            m, n = window
            table = gtcompile.window_modes(d, window=window)
            # sanity: both agree on which pixels are multi-modal (min_pts=1)
            nm_base = run_baseline(clean, m, n)
            assert np.array_equal(np.where(nm_base >= 2, nm_base, valid),
                                  table.num_modes()), "baseline disagrees"
            for threads in (1, 2):
                numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
                tb, tw = paired_min_times(lambda: run_baseline(clean, m, n),
                                          lambda: gtcompile.window_modes(d, window=window),
                                          args.repeat)
                mpx = d.size / 1e6
                ratio = tb / tw
                tgt = TARGETS.get(window) if threads == 2 else None
                mark = "" if tgt is None else (f">={tgt:g} " + ("ok" if ratio >= tgt else "MISS"))
                print(f"{name:24s} {m}x{n:<4d} {threads:3d} {mpx / tb:15.1f} {mpx / tw:19.1f} "
                      f"{ratio:6.2f} {mark:>7s} {table.num_kept / d.size:6.1%}")
            numba.set_num_threads(numba.config.NUMBA_NUM_THREADS)
            if args.no_ref:
                continue
            # the reference semantics (authors' code), same baseline, 2 threads
            tb, tr = paired_min_times(
                lambda: run_baseline(clean, m, n),
                lambda: gtcompile.window_modes(d, window=window, semantics="reference"),
                args.repeat)
            print(f"{name:24s} {m}x{n:<4d} {2:3d} {d.size / 1e6 / tb:15.1f} "
                  f"{d.size / 1e6 / tr:19.1f} {tb / tr:6.2f} {'(ref)':>7s}")


if __name__ == "__main__":
    main()
