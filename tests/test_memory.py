"""glibc malloc tuning of a building process (gtcompile.pipeline.memory): map-sized
buffers are recycled on the heap instead of being mapped, faulted in and unmapped for
every map; the CLI's local build tunes its own process, the library leaves the
caller's alone."""
from __future__ import annotations

import platform
import subprocess
import sys
import textwrap

import pytest
from click.testing import CliRunner

import gtcompile
from gtcompile.pipeline import memory
from gtcompile_cli.main import main

from fake_trees import fake_disparity

#: Allocates three 2 MiB buffers, touches and frees them, ten times; prints the page
#: faults per round (glibc trims the 6 MiB of free heap top each time by default).
_ROUNDS = textwrap.dedent("""
    import resource, sys
    import numpy as np
    if sys.argv[1] == "tuned":
        from gtcompile.pipeline.memory import tune_malloc
        assert tune_malloc() and tune_malloc()  # the second call: already done
    def one():
        bufs = [np.empty(2 << 20, np.uint8) for _ in range(3)]
        for b in bufs:
            b.fill(1)
    one(); one()
    f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        one()
    print((resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0) / 10)
""")


def _faults(mode: str) -> float:
    r = subprocess.run([sys.executable, "-c", _ROUNDS, mode], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    return float(r.stdout)


@pytest.mark.skipif(platform.libc_ver()[0] != "glibc", reason="mallopt is glibc's")
def test_tuned_malloc_recycles_map_sized_buffers():
    default = _faults("default")
    if default < 1000:  # (3 x 512 pages a round on glibc 2.x)
        pytest.skip(f"this libc keeps the buffers by default ({default} faults a round)")
    assert _faults("tuned") < 16


def _tree(tmp_path):
    root = tmp_path / "maps"
    root.mkdir()
    for i in range(2):
        gtcompile.io.write_pfm(root / f"m{i}.pfm", fake_disparity((16, 24), i))
    return root


def test_cli_local_build_tunes_its_process_library_build_does_not(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(memory, "tune_malloc", lambda: calls.append(1) or True)
    root = _tree(tmp_path)
    gtcompile.build(root, tmp_path / "lib.zarr", dataset="glob", pattern="*.pfm")
    assert calls == []  # the caller's process is not the library's to tune
    r = CliRunner().invoke(main, ["build", str(root), "-o", str(tmp_path / "cli.zarr"),
                                  "--dataset", "glob", "--pattern", "*.pfm", "-q"])
    assert r.exit_code == 0, r.output
    assert calls == [1]
    assert sorted(gtcompile.open_store(tmp_path / "cli.zarr").keys()) == ["m0.pfm", "m1.pfm"]
