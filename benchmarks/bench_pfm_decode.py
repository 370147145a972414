"""PFM decode time and peak memory against a naive decoder, in one run (not a test).

Run ``python benchmarks/bench_pfm_decode.py [--h 540 --w 960]``. The naive decoder is
what a reader without the checks would do (read the file, ``BytesIO``, slice out the
data, flip, convert, mask the non-finite values); ``gtcompile.io`` checks the header
against the file and the pixel cap first, reads the bytes once and makes one copy.
Peaks are ``tracemalloc`` peaks in multiples of the float32 map.
"""
from __future__ import annotations

import argparse
import io
import os
import tempfile
import time
import tracemalloc

import numpy as np

import gtcompile.io as gio


def naive_read(path):
    with open(path, "rb") as f:
        data = f.read()
    f = io.BytesIO(data)
    assert f.readline().strip() == b"Pf"
    w, h = (int(v) for v in f.readline().split())
    scale = float(f.readline())
    raw = f.read(4 * w * h)
    a = np.frombuffer(raw, "<f4" if scale < 0 else ">f4").reshape(h, w)[::-1].astype(np.float32)
    a[~np.isfinite(a)] = np.nan
    return a


def best_ms(fn, n=30):
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return 1e3 * min(ts)


def peak(fn, nbytes):
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1] / nbytes
    finally:
        tracemalloc.stop()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--h", type=int, default=540)
    ap.add_argument("--w", type=int, default=960)
    args = ap.parse_args()
    d = np.random.default_rng(0).random((args.h, args.w), dtype=np.float32) * 192
    d[::7, ::5] = np.inf
    with tempfile.TemporaryDirectory() as tmp:
        p = os.path.join(tmp, "d.pfm")
        gio.write_pfm(p, d)
        data = open(p, "rb").read()
        np.testing.assert_array_equal(naive_read(p), gio.read_disparity(p))
        rows = {
            "naive read": lambda: naive_read(p),
            "read_disparity": lambda: gio.read_disparity(p),
            "decode_disparity (bytes in memory)": lambda: gio.decode_disparity(data, name=p),
        }
        base = None
        for name, fn in rows.items():
            ms = best_ms(fn)
            base = base or ms
            print(f"{name:36s} {ms:7.2f} ms  ({ms / base:4.2f}x naive)  "
                  f"peak {peak(fn, d.nbytes):.2f}x the map")


if __name__ == "__main__":
    main()
