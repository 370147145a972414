"""Builds from a local dataset root against the same tree at a ``memory://`` URL
(not a test).

Run ``python benchmarks/bench_remote_roots.py [--n 60] [--rounds 3]``. It writes
``--n`` 540x960 ``sceneflow_like`` PFMs as a glob-layout tree, copies it into
``memory://``, and times, in interleaved rounds (medians): a fresh build with 2
worker threads from each root, and the no-op rebuild (plan only: a listing and a
stamp per source). ``memory://`` has no latency, so the difference is the cost of
the fsspec path itself (listing, ``fs.info``, one whole-object read per source);
on object storage add the requests' latency, hidden by the worker threads.
Comparing runs of this script on two versions of the code (``PYTHONPATH``) times
the local path before and after a change.
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import uuid
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=60, help="maps (default 60)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--local-only", action="store_true",
                    help="time only the local root (for code without URL roots)")
    args = ap.parse_args()

    import gtcompile
    from gtcompile import io as gio
    from gtcompile.build import build
    from gtcompile.synthetic import sceneflow_like

    tmp = Path(tempfile.mkdtemp(prefix="gtc-bench-roots-"))
    root = tmp / "maps"
    for i in range(args.n):
        p = root / f"s{i // 20:02d}" / f"{i:05d}.pfm"
        p.parent.mkdir(parents=True, exist_ok=True)
        gio.write_pfm(p, sceneflow_like(540, 960, seed=i))
    roots = {"local": str(root)}
    if not args.local_only:
        import fsspec

        fs = fsspec.filesystem("memory")
        url = f"memory://gtc-bench-{uuid.uuid4().hex[:8]}/maps"
        for p in root.rglob("*.pfm"):
            fs.pipe(f"/{url.split('://', 1)[1]}/{p.relative_to(root).as_posix()}",
                    p.read_bytes())
        roots["memory"] = url
    kw = dict(dataset="glob", pattern="**/*.pfm", workers=args.workers)
    build(str(root), tmp / "warm.zarr", **kw)  # numba compiled and cached
    fresh = {k: [] for k in roots}
    noop = {k: [] for k in roots}
    for r in range(args.rounds):
        for name, where in roots.items():
            store = tmp / f"{name}-{r}.zarr"
            t = time.perf_counter()
            s = build(where, store, **kw)
            fresh[name].append(time.perf_counter() - t)
            assert s.built == args.n, s
            t = time.perf_counter()
            s = build(where, store, **kw)
            noop[name].append(time.perf_counter() - t)
            assert s.skipped == args.n, s
    print(f"gtcompile {gtcompile.__version__} from {Path(gtcompile.__file__).parent}; "
          f"{args.n} maps 540x960, {args.workers} workers, {args.rounds} rounds (median)")
    for name in roots:
        f, n = statistics.median(fresh[name]), statistics.median(noop[name])
        print(f"  {name:<7} root: build {f:6.2f} s ({args.n / f:5.1f} maps/s), "
              f"no-op rebuild {1000 * n:7.1f} ms")


if __name__ == "__main__":
    main()
