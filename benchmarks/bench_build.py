"""What a build costs beyond reading and clustering (issue 12), in one run (not a test).

Run ``python benchmarks/bench_build.py [--quick]``. Maps are 540x960
``sceneflow_like`` PFMs (2 MB each) cached under ``--cache``. It measures, in this
order, on whatever else the machine is doing (each figure is a ratio of two things
timed in the same run, so the machine's speed cancels):

1. **bare pipeline**: CPU per map of ``read_disparity`` + ``window_modes(num_threads=1)``
   (one thread), and its maps/s on as many threads as cores (one map per thread),
   under the malloc settings the CLI build gives its own process
   (``gtcompile.pipeline.memory.tune_malloc``; before it, the same loop with this
   process's default malloc is printed as information: glibc may map, fault in and
   unmap each map-sized buffer, ~1,000 page faults per map, or not, depending on the
   process's history, which moved this baseline by 1.3-4.4 ms per map between runs);
2. **per-map CPU split** of ``process_sample`` (read, hash, decode, cluster, encode,
   checksum, compress), from a profile of the library call over the small set, and
   the CPU of committing those results (the store writer's ``put_encoded``, flushes
   and close);
3. **CLI builds** (``gtcompile build``, a subprocess, warm kernel cache) of the small
   and the big set with ``--workers 1``: *marginal* CPU per map = (CPU of the big
   build - CPU of the small one) / (maps between them), so start-up cancels, divided
   by the bare pipeline's CPU per map (target <= 1.75x); and the same two builds with
   ``--workers 2``: marginal maps/s divided by the bare pipeline's (target >= 0.6);
4. **first run**: ``gtcompile sample DIR`` and the README's SceneFlow build, with
   ``NUMBA_CACHE_DIR`` at an empty folder, against the same build warm (target
   <= 4x), and whether the build printed "compiling kernels, first run only"; and
   ``import gtcompile`` + the first ``window_modes`` with an empty cache (<= 5 s);
5. **hashing share** of the build's marginal CPU per map (the build's algorithm on
   each map's bytes, timed alone);
6. ``gtcompile verify --sources`` over the verify set with every source touched
   (new mtime, same bytes: each one is hashed) minus the same with none touched:
   hashing CPU per GB of sources.

Every CLI figure is CPU from ``getrusage(RUSAGE_CHILDREN)`` unless it says wall.
``--quick``: 20/260/100 maps (a few minutes on a 2-core machine); default 40/320/500.
The first-run figures keep the better of two runs, each into its own empty cache
(``--cold-rounds``), and say how many cores were idle just before (what decides
whether a compile helper process starts).
The CLI builds run ``--rounds`` times (default 5); in each round the bare figure
of a ratio is measured right before and right after the two builds it divides
(their mean is the round's baseline), so its ratios compare what ran in the same
seconds, and the targets take the median round.
"""
from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

H, W = 540, 960


def log(msg: str = "") -> None:
    print(msg, flush=True)


def make_maps(cache: str, n: int) -> list[str]:
    from gtcompile.io import write_pfm
    from gtcompile.synthetic import sceneflow_like

    d = os.path.join(cache, f"maps-{H}x{W}")
    os.makedirs(d, exist_ok=True)
    paths, made, t0 = [], 0, time.perf_counter()
    for i in range(n):
        p = os.path.join(d, f"{i:05d}.pfm")
        if not os.path.exists(p):
            write_pfm(p, sceneflow_like(H, W, seed=i))
            made += 1
        paths.append(p)
    if made:
        log(f"wrote {made} maps to {d} in {time.perf_counter() - t0:.1f} s")
    return paths


def root_of(paths, n, where) -> str:
    """A glob-layout root holding the first ``n`` maps (hard links: no symlink for
    the discovery to refuse, no copy)."""
    root = os.path.join(where, f"root{n}")
    os.makedirs(root, exist_ok=True)
    for p in paths[:n]:
        q = os.path.join(root, os.path.basename(p))
        if not os.path.exists(q):
            try:
                os.link(p, q)
            except OSError:
                shutil.copy2(p, q)
    return root


def cli(args, env=None) -> tuple[float, float, str, int]:
    """(wall s, CPU s, stderr, page faults) of ``gtcompile ARGS`` in a subprocess (``-m``
    so that a PYTHONPATH pointing at another checkout is honoured)."""
    r0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "gtcompile_cli.main"] + list(args),
                       capture_output=True, text=True, env=env)
    dt = time.perf_counter() - t0
    r1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode not in (0, 1) or (p.returncode == 1 and "verify" not in args):
        raise SystemExit(f"gtcompile {' '.join(args)} failed:\n{p.stderr[-2000:]}")
    return (dt, (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime), p.stderr,
            r1.ru_minflt - r0.ru_minflt)


def cli_build(root, store, workers, env=None) -> tuple[float, float, str, int]:
    shutil.rmtree(store, ignore_errors=True)
    return cli(["build", root, "-o", store, "--dataset", "glob", "--pattern", "*.pfm",
                "--workers", str(workers), "-q"], env=env)


# ------------------------------------------------------------------- bare pipeline
def bare_cpu(paths) -> tuple[float, float]:
    """(CPU ms, page faults) per map of read_disparity + window_modes(num_threads=1),
    one thread."""
    import gtcompile
    from gtcompile.io import read_disparity

    gtcompile.window_modes(read_disparity(paths[0]), num_threads=1)  # cache load
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    c0 = time.process_time()
    for p in paths:
        gtcompile.window_modes(read_disparity(p), num_threads=1)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
    return (time.process_time() - c0) / len(paths) * 1e3, faults / len(paths)


def bare_rate(paths, threads: int) -> float:
    """maps/s of read + window_modes(num_threads=1) on ``threads`` threads."""
    import gtcompile
    from gtcompile.io import read_disparity

    def one(p):
        gtcompile.window_modes(read_disparity(p), num_threads=1)

    with ThreadPoolExecutor(threads) as ex:
        list(ex.map(one, paths[:threads]))
        t0 = time.perf_counter()
        list(ex.map(one, paths))
    return len(paths) / (time.perf_counter() - t0)


# ---------------------------------------------------------------------- CPU split
SPLIT = [  # (label, [builtin-name substrings or (file, function)]); cumulative CPU summed
    ("read file", ["'read' of '_io.BufferedReader'"]),
    ("hash source", ["openssl_sha256", "xxh3_128_hexdigest"]),
    ("decode", [("datasets.py", "load_disparity"), ("discovery.py", "load_disparity")]),
    ("cluster", [("__init__.py", "window_modes"), ("__init__.py", "window_modes_tallied"),
                 ("__init__.py", "window_modes_rows")]),
    ("encode", [("_codec.py", "encode_table"), ("_codec.py", "encode_rows")]),
    ("checksum", [("_codec.py", "segment_checksum")]),
    ("compress", [("_parts.py", "encode")]),
]
#: The writer's side of a build (the store writer's thread): what ``put_encoded`` and
#: the flushes (part files, manifest) cost per map.
COMMIT = [("_store.py", "put_encoded"), ("_store.py", "flush"), ("_store.py", "close")]


def _matches(key, pats) -> bool:
    file, _line, fn = key
    for p in pats:
        if isinstance(p, str):
            if file == "~" and p in fn:
                return True
        elif os.path.basename(file) == p[0] and fn == p[1]:
            return True
    return False


def cpu_split(paths, where, fmt="zarr") -> tuple[float, list, float]:
    """(ms per map of process_sample, [(label, ms per map)], commit ms per map) from
    a profile of the library call (1 thread), then of committing its results into a
    store of ``fmt`` under ``where`` (``put_encoded`` + the flushes a build makes,
    every 64 maps here, and the close): where a map's CPU goes."""
    from gtcompile.build import process_sample
    from gtcompile.datasets import discover
    from gtcompile.store import chunk_codec, open_store
    from gtcompile.table import TableParams

    root = os.path.dirname(paths[0])
    names = {os.path.basename(p) for p in paths}
    samples = [s for s in discover(root, "glob", pattern="*.pfm")
               if os.path.basename(os.fspath(s.path)) in names]
    params, codec = TableParams(), chunk_codec(fmt)
    process_sample(samples[0], params, root=root, num_threads=1, codec=codec)
    prof = cProfile.Profile(time.process_time)  # CPU, not wall: the machine is shared
    results = []
    c0 = time.process_time()
    prof.enable()
    for s in samples:
        r = process_sample(s, params, root=root, num_threads=1, codec=codec)
        assert r.ok, r.error
        results.append(r)
    prof.disable()
    total = (time.process_time() - c0) / len(samples) * 1e3
    st = pstats.Stats(prof)
    rows = []
    for label, pats in SPLIT:
        ms = 0.0
        for key, (_cc, _nc, _tt, ct, _callers) in st.stats.items():
            if _matches(key, pats):
                ms += ct
        rows.append((label, ms / len(samples) * 1e3))
    store = os.path.join(where, f"split.{fmt}")
    shutil.rmtree(store, ignore_errors=True)
    w = open_store(store, mode="a", params=params, format=fmt)
    c0 = time.process_time()
    for i, r in enumerate(results):
        w.put_encoded(r.encoded)
        if i % 64 == 63:
            w.flush()
    w.close(compact="auto")
    commit = (time.process_time() - c0) / len(samples) * 1e3
    shutil.rmtree(store, ignore_errors=True)
    return total, rows, commit


# ------------------------------------------------------------------------ helpers
def hash_cpu(paths) -> tuple[str, float]:
    """(algorithm, CPU ms per map) of the build's content hash over the maps' bytes."""
    try:
        from gtcompile.sources import HASH_ALGORITHM, hash_bytes
    except ImportError:
        try:  # gtcompile 0.4
            from gtcompile._fs import HASH_ALGORITHM, hash_bytes
        except ImportError:  # gtcompile 0.3: sha256
            import hashlib

            HASH_ALGORITHM = "sha256"

            def hash_bytes(b):
                return hashlib.sha256(b).hexdigest()
    blobs = [open(p, "rb").read() for p in paths[:40]]
    c0 = time.process_time()
    for _ in range(3):
        for b in blobs:
            hash_bytes(b)
    return HASH_ALGORITHM, (time.process_time() - c0) / (3 * len(blobs)) * 1e3


def first_call_cold() -> tuple[float, float]:
    """(wall, CPU) s of ``import gtcompile`` + the first window_modes (1x9, all
    threads, a SceneFlow-size map) in a fresh process with an empty kernel cache;
    CPU includes the helper process that compiles a kernel meanwhile.
    The map is loaded from a .npy made beforehand, so nothing else is counted."""
    with tempfile.TemporaryDirectory(prefix="gtc-cold-") as cache:
        from gtcompile.synthetic import sceneflow_like

        npy = os.path.join(cache, "map.npy")
        np.save(npy, sceneflow_like(H, W, seed=0))
        code = ("import time, resource; t = time.perf_counter()\n"
                "import numpy as np, gtcompile\n"
                f"d = np.load({npy!r})\n"
                "gtcompile.window_modes(d, window=(1, 9), eps=3)\n"
                "r = resource.getrusage(resource.RUSAGE_SELF)\n"
                "c = resource.getrusage(resource.RUSAGE_CHILDREN)\n"  # a compile helper
                "print(time.perf_counter() - t, r.ru_utime + r.ru_stime + c.ru_utime"
                " + c.ru_stime)\n")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                             env=dict(os.environ, NUMBA_CACHE_DIR=cache), check=True)
    wall, cpu = (float(v) for v in out.stdout.split())
    return wall, cpu


def sample_cold_warm(where) -> tuple[float, float, float, float, bool]:
    """The README's SceneFlow build of the bundled sample: (cold wall, warm wall,
    cold CPU, warm CPU, printed the compiling line)."""
    sample = os.path.join(where, "sample")
    if not os.path.isdir(sample):
        cli(["sample", sample])
    store = os.path.join(where, "sample.zarr")
    args = ["build", os.path.join(sample, "sceneflow"), "-o", store, "--dataset", "sceneflow",
            "--window", "1x9", "--eps", "3"]
    with tempfile.TemporaryDirectory(prefix="gtc-cold-") as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        shutil.rmtree(store, ignore_errors=True)
        cold, cold_cpu, err, _ = cli(args, env=env)
        said = "compiling kernels, first run only" in err
        warm = warm_cpu = float("inf")
        for _ in range(2):  # the better of two warm runs
            shutil.rmtree(store, ignore_errors=True)
            w, c, _, _ = cli(args, env=env)
            warm, warm_cpu = min(warm, w), min(warm_cpu, c)
    return cold, warm, cold_cpu, warm_cpu, said


def verify_hashing(paths, where) -> tuple[float, float, float, float]:
    """``verify --sources`` over ``paths`` with every source touched (new mtime, same
    bytes, so each is read and hashed): (hashing CPU s per GB: the content-hash
    calls, file reads included, from a CPU-clock profile of the library's
    verify_store; CLI CPU s untouched; CLI CPU s touched; GB)."""
    from gtcompile.report import verify_store

    root = root_of(paths, len(paths), where)
    store = os.path.join(where, "verify.zarr")
    cli_build(root, store, 2)
    files = sorted(os.path.join(root, f) for f in os.listdir(root))
    gb = sum(os.path.getsize(f) for f in files) / 1e9
    stamps = {f: os.stat(f) for f in files}
    _w, plain, _, _ = cli(["verify", store, "--sources", root])
    try:
        for f, st in stamps.items():
            os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        _w, touched, _, _ = cli(["verify", store, "--sources", root])
        prof = cProfile.Profile(time.process_time)
        prof.enable()
        rep = verify_store(store, sources=root, recluster=0)
        prof.disable()
        assert rep.ok and rep.sources_touched == len(files), rep.problems[:3]
    finally:
        for f, st in stamps.items():
            os.utime(f, ns=(st.st_atime_ns, st.st_mtime_ns))
    pats = [(f, fn) for f in ("sources.py", "_fs.py")  # the hash's home, and 0.4's
            for fn in ("source_hash", "source_sha256")]
    st = pstats.Stats(prof).stats
    hashing = max(ct for key, (_cc, _nc, _tt, ct, _c) in st.items() if _matches(key, pats))
    return hashing / gb, plain, touched, gb


def idle_now() -> str:
    """Idle cores right now, as the build's compile-helper decision reads them
    (gtcompile.jit.idle_cores; the load average where that does not exist)."""
    try:
        from gtcompile.jit import idle_cores
    except ImportError:  # gtcompile before 0.5
        return f"load average {os.getloadavg()[0]:.2f}"
    return f"{idle_cores(0.5):.1f} of {len(os.sched_getaffinity(0))}"


def verdict(ok: bool) -> str:
    return "PASS" if ok else "FAIL"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="20/260/100 maps: a few minutes")
    ap.add_argument("--small", type=int, help="maps of the small build (default 40)")
    ap.add_argument("--big", type=int, help="maps of the big build (default 160)")
    ap.add_argument("--verify", type=int, help="maps of the verify run (default 500)")
    ap.add_argument("--rounds", type=int, default=5, help="rounds of the CLI builds")
    ap.add_argument("--cold-rounds", type=int, default=2,
                    help="runs of each first-run figure (each into an empty cache)")
    ap.add_argument("--cache", default=os.path.join("bench-out", "cache"),
                    help="where the synthetic maps are kept between runs")
    args = ap.parse_args(argv)
    small = args.small or (20 if args.quick else 40)
    big = args.big or (260 if args.quick else 320)
    nver = args.verify or (100 if args.quick else 500)
    import gtcompile

    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    log(f"bench_build: gtcompile {gtcompile.__version__} ({os.path.dirname(gtcompile.__file__)}),"
        f" {cores} cores, maps {H}x{W}; small {small}, big {big}, verify {nver}")
    paths = make_maps(args.cache, max(big, nver))
    work = tempfile.mkdtemp(prefix="gtc-bench-", dir=os.path.dirname(args.cache) or None)
    try:
        # the bare loop as this process's malloc first runs it (information), then under
        # the malloc settings the CLI build gives its own process, which the baseline of
        # every ratio below uses: with glibc's defaults a loop of equal map-sized
        # buffers can map, fault in and unmap each one (~1,000 faults per map, 1.3-4.4 ms
        # on this project's VM), or not, depending on what the process did before
        from gtcompile.pipeline.memory import tune_malloc

        bc0, f0 = bare_cpu(paths[:min(big, 60)])
        tuned = tune_malloc()
        bc, fb = bare_cpu(paths[:big])
        log(f"bare pipeline: {bc:.1f} ms CPU/map, {fb:.0f} page faults/map (1 thread, {big} "
            f"maps, malloc as the CLI build sets it: {tuned}); before that, with this "
            f"process's default malloc: {bc0:.1f} ms, {f0:.0f} faults/map")
        total, rows, commit = cpu_split(paths[:small], work)
        log(f"process_sample CPU split ({small} maps, 1 thread, profiled): {total:.1f} ms/map,"
            f" then the commit")
        for label, ms in rows:
            log(f"  {label:<12} {ms:6.2f} ms")
        log(f"  {'other':<12} {total - sum(ms for _, ms in rows):6.2f} ms")
        log(f"  {'commit':<12} {commit:6.2f} ms   (put_encoded + flushes + close, not profiled)")
        log(f"  {'= total':<12} {total + commit:6.2f} ms per map = "
            f"{(total + commit) / bc:.2f}x the bare pipeline (profiled: an upper bound)")

        rs, rb = root_of(paths, small, work), root_of(paths, big, work)
        st = os.path.join(work, "b.zarr")
        # Each round measures the bare pipeline (CPU per map, and its rate on every
        # core), then the CLI builds of the small and the big set, back to back: a
        # round's figures are ratios of what ran in the same minute, and the report is
        # the median over rounds (the load of a shared machine, and even an idle VM's
        # memory management, move a build's CPU by 20-30% from one run to the next:
        # the difference of two best-of-N minima is not robust to that).
        # The bare figure of each ratio brackets the two builds it divides: measured
        # right before and right after them, and averaged (this VM's speed drifts
        # within seconds: a baseline taken 10 s earlier, before the other pair of
        # builds, moved the 2-worker ratio of one round between 0.33 and 0.96).
        rows = []
        for rnd in range(args.rounds):
            got = {}
            bare = {}
            for workers in (1, 2):
                def base():
                    return (bare_cpu(paths[:min(big, 60)])[0] if workers == 1
                            else bare_rate(paths[:big], cores))
                before = base()
                for n, root in ((small, rs), (big, rb)):
                    wall, cpu, _err, flt = cli_build(root, st, workers)
                    got[(workers, n)] = (wall, cpu, flt)
                bare[workers] = (before + base()) / 2
            rows.append((bare[1], bare[2], got))
        med = statistics.median
        m1 = [(g[(1, big)][1] - g[(1, small)][1]) / (big - small) * 1e3 for _b, _r, g in rows]
        rate2 = [(big - small) / max(g[(2, big)][0] - g[(2, small)][0], 1e-9)
                 for _b, _r, g in rows]
        r1s = [m / b for m, (b, _r, _g) in zip(m1, rows)]
        r2s = [r / br_ for r, (_b, br_, _g) in zip(rate2, rows)]
        for workers in (1, 2):
            cs = [g[(workers, small)][1] for _b, _r, g in rows]
            cb = [g[(workers, big)][1] for _b, _r, g in rows]
            log(f"CLI build --workers {workers} ({args.rounds} rounds, median): {small} maps "
                f"{med(cs):.2f} s CPU; {big} maps {med(cb):.2f} s CPU")
        flt1 = [(g[(1, big)][2] - g[(1, small)][2]) / (big - small) for _b, _r, g in rows]
        log(f"page faults per map, marginal CLI build (1 worker): median {med(flt1):.0f} "
            f"(the bare pipeline: {fb:.0f})")
        log("per round: bare ms CPU/map " + ", ".join(f"{b:.2f}" for b, _r, _g in rows)
            + "; marginal CLI ms CPU/map (1 worker) " + ", ".join(f"{m:.2f}" for m in m1))
        log("per round: marginal / bare " + ", ".join(f"{r:.2f}x" for r in r1s)
            + "; 2-worker maps/s / bare " + ", ".join(f"{r:.2f}" for r in r2s))
        bc = med([b for b, _r, _g in rows])
        br = med([r for _b, r, _g in rows])
        log(f"bare pipeline on {cores} threads (median of {args.rounds}, bracketing the builds): "
            f"{br:.1f} maps/s")
        t_noop = c_noop = float("inf")
        for _ in range(3):
            w, c, _, _ = cli(["build", rb, "-o", st, "--dataset", "glob", "--pattern", "*.pfm",
                           "-q"])
            t_noop, c_noop = min(t_noop, w), min(c_noop, c)
        log(f"CLI no-op rebuild of the {big}-map store (best of 3): {t_noop:.2f} s wall, "
            f"{c_noop:.2f} s CPU")
        marg_cpu, marg_rate = med(m1), med(rate2)
        plain_rate = med([big / g[(2, big)][0] for _b, _r, g in rows])

        log(f"idle cores before the first-run figures: {idle_now()}")
        cold = warm = cold_cpu = warm_cpu = fw = fc = float("inf")
        said = True
        for _ in range(args.cold_rounds):
            c, w, cc, wc, s_ = sample_cold_warm(work)
            if c < cold:
                cold, cold_cpu = c, cc
            warm, warm_cpu, said = min(warm, w), min(warm_cpu, wc), said and s_
        log(f"sample build (4 maps, best of {args.cold_rounds}): empty kernel cache {cold:.2f} s "
            f"wall ({cold_cpu:.2f} s CPU), warm {warm:.2f} s wall ({warm_cpu:.2f} s CPU); "
            f"compiling line printed: {said}")
        for _ in range(args.cold_rounds):
            w, c = first_call_cold()
            if w < fw:
                fw, fc = w, c
        log(f"import gtcompile + first window_modes, empty cache (best of {args.cold_rounds}): "
            f"{fw:.2f} s wall, {fc:.2f} s CPU")
        alg, hms = hash_cpu(paths)
        log(f"content hash {alg}: {hms:.3f} ms CPU per 2 MB map")
        per_gb, vplain, vtouched, gb = verify_hashing(paths[:nver], work)
        log(f"verify --sources, {nver} maps ({gb:.2f} GB): CLI {vplain:.2f} s CPU untouched, "
            f"{vtouched:.2f} s CPU all touched; content hashing (reads included) "
            f"{per_gb:.2f} s CPU per GB")

        log()
        log("targets (ratios of figures measured in this run)")
        r1 = med(r1s)
        log(f"  marginal CLI CPU/map (1 worker) / bare : median {r1:.2f}x of rounds "
            f"({marg_cpu:.1f} / {bc:.1f} ms) (<= 1.75)  {verdict(r1 <= 1.75)}")
        r2 = med(r2s)
        log(f"  2-worker CLI maps/s / bare             : median {r2:.2f} of rounds "
            f"({marg_rate:.1f} / {br:.1f}) (>= 0.6)  {verdict(r2 >= 0.6)}   [start-up "
            f"included: {plain_rate:.1f} maps/s = {plain_rate / br:.2f}]")
        r3 = cold / warm
        log(f"  sample build cold / warm (wall)        : {cold:.2f} / {warm:.2f} s = {r3:.1f}x "
            f"(<= 4)  {verdict(r3 <= 4)}   [CPU: {cold_cpu / warm_cpu:.1f}x]")
        log(f"  import + first window_modes, cold      : {fw:.2f} s wall (<= 5)  {verdict(fw <= 5)}"
            f"   [CPU {fc:.2f} s]")
        log(f"  compiling line on a cold build         : {verdict(said)}")
        log(f"  CLI start-up (no-op rebuild)           : {c_noop:.2f} s CPU (<= 0.5)  "
            f"{verdict(c_noop <= 0.5)}")
        log(f"  hashing share of the build's CPU       : {hms:.2f} / {marg_cpu:.1f} ms = "
            f"{hms / marg_cpu:.1%}")
        log(f"  verify --sources hashing               : {per_gb:.2f} s CPU per GB (reads "
            f"included; the hash alone {hms / 1e3 / (os.path.getsize(paths[0]) / 1e9):.3f} s/GB)")
        log(f"  information: bare {bc:.1f} ms CPU/map, CLI 1 worker {marg_cpu:.1f} ms CPU/map, "
            f"CLI 2 workers {marg_rate:.1f} maps/s")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
