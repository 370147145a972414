"""``gtcompile modes``: the modes of one disparity file, clustered on the fly."""
from __future__ import annotations

import math
import os
import time
from typing import Any, Iterable

import numpy as np

from gtcompile.errors import GtcompileError
from gtcompile.table import TableParams, mode_weights
from gtcompile.inspect._common import _params_text

__all__ = ["modes_summary", "format_modes"]


def modes_summary(path, *, window=(1, 9), eps: float = 3.0, min_pts: int = 1,
                  max_disp: float | None = 192.0, semantics: str = "dbscan",
                  pixels: Iterable[tuple[int, int]] = (), alpha: float = 0.8) -> dict:
    """Cluster one disparity file and summarise the table (``gtcompile modes``)."""
    from gtcompile.cluster import window_modes
    from gtcompile.io import read_disparity

    d = read_disparity(path)
    t0 = time.perf_counter()
    try:
        table = window_modes(d, window=window, eps=eps, min_pts=min_pts, max_disp=max_disp,
                             semantics=semantics)
    except ValueError as e:
        raise GtcompileError(f"{os.fspath(path)}: {e}") from None
    seconds = time.perf_counter() - t0
    nm = table.num_modes()
    c = np.bincount(nm.reshape(-1), minlength=5)
    valid = int(c[1:].sum())
    H, W = table.shape
    out: dict[str, Any] = {
        "file": os.fspath(path), "shape": [H, W], "params": table.params.to_dict(),
        "valid": valid, "kept": table.num_kept, "kmax": table.kmax,
        "k_hist": {"1": int(c[1]), "2": int(c[2]), "3": int(c[3]), ">=4": int(c[4:].sum())},
        "multimodal_share": float(c[2:].sum() / valid) if valid else 0.0,
        "seconds": seconds, "pixels": []}
    for (y, x) in pixels:
        if not (0 <= y < H and 0 <= x < W):
            raise GtcompileError(f"--pixel {y},{x} is outside the {H}x{W} map {path}")
        mu, cnt = table.modes(y, x)
        if mu.size == 0:
            w = np.zeros(0)
        elif cnt[0] == 0:
            w = np.ones(1)
        else:
            w = mode_weights(cnt, np.array([0, cnt.size]), table.params.semantics, alpha)
        dv = float(d[y, x])  # an invalid pixel's NaN is null (JSON has no NaN)
        out["pixels"].append({"pixel": [y, x], "disparity": dv if math.isfinite(dv) else None,
                              "mu": [float(v) for v in mu], "count": [int(v) for v in cnt],
                              "weights": [float(v) for v in w]})
    return out


def format_modes(data: dict) -> str:
    p = TableParams.from_dict(data["params"])
    H, W = data["shape"]
    v = data["valid"]
    h = data["k_hist"]
    share = (lambda n: f"{100 * n / v:.2f}%" if v else "-")
    lines = [f"{data['file']}: {H}x{W}, {v:,} valid pixels ({100 * v / (H * W):.1f}%)",
             f"  parameters : {_params_text(p)}",
             f"  modes      : K=1 {share(h['1'])}, K=2 {share(h['2'])}, K=3 {share(h['3'])}, "
             f"K>=4 {share(h['>=4'])} ({100 * data['multimodal_share']:.2f}% multi-modal, "
             f"kmax {data['kmax']})",
             f"  kept       : {data['kept']:,} pixels stored with their modes; clustered in "
             f"{data['seconds'] * 1000:.0f} ms"]
    for e in data["pixels"]:
        y, x = e["pixel"]
        if not e["mu"]:
            lines.append(f"  pixel ({y}, {x}): invalid")
            continue
        if e["count"][0] == 0:
            lines.append(f"  pixel ({y}, {x}): d={e['disparity']:.3f}, uni-modal (plain)")
            continue
        modes = ", ".join(f"mu={m:.3f} n={c} w={w:.4f}"
                          for m, c, w in zip(e["mu"], e["count"], e["weights"]))
        lines.append(f"  pixel ({y}, {x}): d={e['disparity']:.3f}, K={len(e['mu'])}: {modes}")
    return "\n".join(lines)
