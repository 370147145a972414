"""Mode store size and speed against the targets (a benchmark, not a test).

Run ``python benchmarks/bench_store.py [--maps 16] [--prov 40000] [--out DIR]``.
Measures, for both backends:

* bytes on disk per pixel of ``1x9``/``eps=3`` tables of 540x960 ``sceneflow_like``
  maps (~10% kept pixels, K mostly 2), with the share of each field of the sample
  segment (target: <= 0.3 B/px);
* median / p90 time of ``store.read(key, crop=...)`` for random 288x576 crops
  (target: <= 2 ms) and of a full ``store[key]``, against ``ModeTable.crop`` of a
  table already in memory;
* write throughput (put + flush + close);
* open + ``provenance_all()`` of a store of ``--prov`` tiny samples with
  build-like provenance (target: well under 1 s for 40,000);
* files in the Zarr store (budget ``N/50 + 40``).
"""
from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

import numpy as np

H, W = 540, 960
CROP = (288, 576)


def log(msg: str) -> None:
    print(msg, flush=True)


def tables(n: int):
    import gtcompile
    from gtcompile.synthetic import sceneflow_like

    t0 = time.perf_counter()
    out = [gtcompile.window_modes(sceneflow_like(H, W, seed=i), window=(1, 9), eps=3.0)
           for i in range(n)]
    kept = np.mean([t.num_kept / t.valid.size for t in out])
    k = np.bincount(np.concatenate([t.k for t in out]))
    log(f"{n} maps {H}x{W}: kept {kept:.1%} of pixels, K histogram {k[1:6].tolist()} "
        f"({time.perf_counter() - t0:.1f} s to build)")
    return out


def field_shares(tabs) -> dict:
    from gtcompile.store._codec import encode_table, field_bytes
    from gtcompile.store._parts import ChunkCodec, ZSTD_LEVEL

    codec = ChunkCodec("zstd", ZSTD_LEVEL)
    tot: dict = {}
    for t in tabs:
        seg, m = encode_table(t)
        for f, data in field_bytes(seg, m).items():
            tot[f] = tot.get(f, 0) + sum(len(c) for c in codec.encode(data))
    npx = sum(t.valid.size for t in tabs)
    return {f: v / npx for f, v in tot.items()}


def timed(fn, n: int) -> tuple[float, float, float]:
    """``(median wall ms, p90 wall ms, median CPU ms)``; the CPU time of this process
    is what to compare on a shared, loaded machine."""
    ts, cs = [], []
    for _ in range(n):
        c0, t0 = time.process_time(), time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        cs.append(time.process_time() - c0)
    ts.sort()
    return (statistics.median(ts) * 1e3, ts[int(0.9 * (len(ts) - 1))] * 1e3,
            statistics.median(cs) * 1e3)


def bench_tables(tabs, out: str, reads: int) -> None:
    from gtcompile.store import open_store

    npx = sum(t.valid.size for t in tabs)
    rng = np.random.default_rng(0)
    for suffix in (".zarr", ".h5"):
        path = os.path.join(out, "maps" + suffix)
        t0 = time.perf_counter()
        with open_store(path, "a", params=tabs[0].params, overwrite=True) as w:
            for i, t in enumerate(tabs):
                w.put(f"TRAIN/A/{i:04d}/left/0006.pfm", t, {"i": i})
        wt = time.perf_counter() - t0
        with open_store(path) as s:
            keys = s.keys()
            info = s.info()
            s[keys[0]]  # compile the decode kernel and open the part

            def crop():
                k = keys[int(rng.integers(len(keys)))]
                y0 = int(rng.integers(0, H - CROP[0] + 1))
                x0 = int(rng.integers(0, W - CROP[1] + 1))
                s.read(k, crop=(y0, y0 + CROP[0], x0, x0 + CROP[1]))

            cmed, cp90, ccpu = timed(crop, reads)
            fmed, _, fcpu = timed(lambda: s[keys[int(rng.integers(len(keys)))]],
                                  max(10, reads // 10))
        log(f"{suffix[1:]:5s}: {info['bytes_on_disk'] / npx:.3f} B/px on disk "
            f"(target <= 0.3); crop {CROP[0]}x{CROP[1]} median {cmed:.2f} ms wall "
            f"({ccpu:.2f} ms CPU), p90 {cp90:.2f} ms (target <= 2 ms); full read "
            f"{fmed:.1f} ms ({fcpu:.1f} ms CPU); write {len(tabs) / wt:.1f} maps/s")
        if suffix == ".zarr":
            nfiles = sum(len(f) for _, _, f in os.walk(path))
            log(f"       files in the Zarr store: {nfiles} (budget {len(tabs) / 50 + 40:.0f})")
    t = tabs[0]
    mmed, _, mcpu = timed(lambda: t.crop(100, 100 + CROP[0], 200, 200 + CROP[1]), reads)
    log(f"in-memory ModeTable.crop of the same size: median {mmed:.2f} ms ({mcpu:.2f} ms CPU)")


def bench_provenance(n: int, out: str) -> None:
    from gtcompile import ModeTable, TableParams
    from gtcompile.store import open_store

    params = TableParams(window=(1, 9), eps=3.0)
    t = ModeTable.empty(np.ones((4, 4), bool), params)
    for suffix in (".zarr", ".h5"):
        path = os.path.join(out, "prov" + suffix)
        t0 = time.perf_counter()
        with open_store(path, "a", params=params, overwrite=True) as w:
            for i in range(n):
                key = f"TRAIN/{'ABC'[i % 3]}/{i // 30:04d}/left/{i % 30:04d}.pfm"
                w.put(key, t, {"source": f"disparity/{key}", "size": 4150000 + i,
                               "mtime_ns": 1700000000000000000 + i, "sha256": f"{i:064x}",
                               "built_at": "2026-01-05T10:00:00+00:00", "gtcompile": "0.1.0"})
        wt = time.perf_counter() - t0
        t0 = time.perf_counter()
        with open_store(path) as s:
            t_open = time.perf_counter() - t0
            prov = s.provenance_all()
        tp = time.perf_counter() - t0
        assert len(prov) == n
        nfiles = (sum(len(f) for _, _, f in os.walk(path)) if suffix == ".zarr" else 1)
        log(f"{suffix[1:]:5s}: {n} samples written in {wt:.1f} s; open {t_open * 1e3:.0f} ms, "
            f"open + provenance_all {tp * 1e3:.0f} ms (target well under 1 s); "
            f"{nfiles} files (budget {n / 50 + 40:.0f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--maps", type=int, default=16, help="540x960 maps to store")
    ap.add_argument("--reads", type=int, default=300, help="timed crop reads per backend")
    ap.add_argument("--prov", type=int, default=40000, help="samples of the provenance store")
    ap.add_argument("--out", default=None, help="work directory (default: a temp dir)")
    args = ap.parse_args()
    out = args.out or tempfile.mkdtemp(prefix="bench_store-")
    os.makedirs(out, exist_ok=True)
    try:
        tabs = tables(args.maps)
        shares = field_shares(tabs)
        log("compressed bytes per pixel by field: " +
            ", ".join(f"{k} {v:.3f}" for k, v in shares.items()) +
            f"; total {sum(shares.values()):.3f}")
        bench_tables(tabs, out, args.reads)
        bench_provenance(args.prov, out)
    finally:
        if args.out is None:
            shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
