"""``gtcompile show``'s picture, drawn with Pillow (imported only here, on use)."""
from __future__ import annotations

import os
from typing import Any, Iterable

import numpy as np

from gtcompile.errors import GtcompileError, StoreError
from gtcompile.table import mode_weights
from gtcompile.inspect._common import _close, _open
from gtcompile.inspect.show import _LABELS, COLOURS, _source_disparity, colour_map, mixture

__all__ = ["render_show"]


def render_show(path, key: str | None, output, *, pixels: Iterable[tuple[int, int]] = (),
                alpha: float = 0.8, b: float = 0.8, sources=None) -> dict[str, Any]:
    """Write a PNG of a sample's mode-count map (and target plots of chosen pixels).

    Parameters
    ----------
    path : path
        The store.
    key : str or None
        Sample to show; None shows the first key.
    output : path
        PNG to write.
    pixels : iterable of (y, x)
        Pixels whose target mixture is plotted below the map.
    alpha, b : float
        Weight of mode 1 and Laplacian scale of the plotted mixtures.
    sources : path or URL, optional
        The dataset root the store was built from. The plotted pixels' mode 1 (a
        plain pixel's only mode) is the ground truth, which the store does not keep:
        with ``sources`` it is read from the sample's source under this root (a
        missing or changed source is an error); without it nothing outside the store
        is read and those means are not plotted (``ground_truth`` None). The root the
        store recorded is never used on its own: a store may come from someone else.

    Returns
    -------
    dict
        ``key``, ``shape``, ``counts`` (pixels per colour), ``multimodal_share``,
        ``ground_truth`` (the source read, or None), ``recorded_root`` (the root the
        store names, or None) and, per chosen pixel, its modes, weights and the
        mixture's argmax.
    """
    from PIL import Image, ImageDraw, ImageFont

    store = _open(path)
    try:
        keys = sorted(store.keys())
        if not keys:
            raise StoreError(f"store {os.fspath(path)} holds no sample")
        if key is None:
            key = keys[0]
        elif key not in set(keys):
            near = [k for k in keys if key in k][:3]
            hint = f"; did you mean {', '.join(near)}?" if near else \
                f"; its first keys are {', '.join(keys[:3])}"
            raise StoreError(f"store {os.fspath(path)} has no sample {key!r}{hint}")
        table = store[key]
        prov = store.provenance(key) if hasattr(store, "provenance") else None
        params = store.params
    finally:
        _close(store)
    H, W = table.shape
    for (y, x) in pixels:
        if not (0 <= y < H and 0 <= x < W):
            raise GtcompileError(f"--pixel {y},{x} is outside the {H}x{W} map of {key}")
    nm = table.num_modes()
    counts = np.bincount(np.minimum(nm, 4).reshape(-1), minlength=5)
    valid = int(counts[1:].sum())
    font = ImageFont.load_default()
    width = max(W, 520)
    legend_h = 22
    plot_h = 150
    img = Image.new("RGB", (width, H + legend_h + plot_h * len(pixels)), (255, 255, 255))
    img.paste(Image.fromarray(colour_map(nm)), (0, 0))
    draw = ImageDraw.Draw(img)
    x0 = 4
    for i, (col, lab) in enumerate(zip(COLOURS, _LABELS)):
        share = counts[i] / valid if (valid and i) else counts[0] / nm.size
        text = f"{lab}: {100 * share:.1f}%"
        draw.rectangle((x0, H + 5, x0 + 12, H + 17), fill=col, outline=(0, 0, 0))
        draw.text((x0 + 16, H + 6), text, fill=(0, 0, 0), font=font)
        x0 += 20 + int(draw.textlength(text, font=font)) + 10
    num_disp = int(params.max_disp) if params.max_disp is not None else 192
    read = None
    if pixels and sources is not None:
        disp, read = _source_disparity(key, prov, table.shape, sources)
        table = table.with_disparity(disp)
    plotted = []
    for j, (y, x) in enumerate(pixels):
        mu, cnt = table.modes(y, x)
        top = H + legend_h + j * plot_h
        # a mean not known (mode 1 without the ground truth) is None: JSON null, not NaN
        entry: dict[str, Any] = {"pixel": [y, x],
                                 "mu": [float(v) if np.isfinite(v) else None for v in mu],
                                 "count": [int(c) for c in cnt]}
        if mu.size == 0:
            draw.text((8, top + 8), f"pixel ({y}, {x}): invalid ground truth (no target)",
                      fill=(0, 0, 0), font=font)
            entry["weights"] = []
            plotted.append(entry)
            continue
        if cnt[0] == 0:  # plain pixel: one Laplacian at its own ground truth
            w = np.ones(1)
        else:
            w = mode_weights(cnt, np.array([0, cnt.size]), params.semantics, alpha)
        entry["weights"] = [float(v) for v in w]
        if not np.all(np.isfinite(mu)):
            what = "uni-modal at its ground truth" if cnt[0] == 0 else \
                f"K={mu.size}, mode 1 at its ground truth"
            draw.text((8, top + 8), f"pixel ({y}, {x}): {what} (the store does not keep "
                      f"the ground truth: --sources ROOT plots it)",
                      fill=(0, 0, 0), font=font)
            plotted.append(entry)
            continue
        p = mixture(mu, w, b=b, num_disp=num_disp)
        entry["argmax"] = int(np.argmax(p))
        _plot(draw, font, p, mu, w, (8, top + 4, width - 8, top + plot_h - 6),
              f"pixel ({y}, {x}): K={mu.size}  " + "  ".join(
                  f"mu={m:.2f} w={v:.3f}" for m, v in zip(mu, w)))
        plotted.append(entry)
    out = os.fspath(output)
    parent = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(parent):
        raise GtcompileError(f"cannot write {out}: folder {parent} does not exist")
    img.save(out, format="PNG")
    return {"key": key, "output": out, "shape": [H, W],
            "counts": {lab: int(c) for lab, c in zip(_LABELS, counts)},
            "multimodal_share": float(counts[2:].sum() / valid) if valid else 0.0,
            "ground_truth": read,
            "recorded_root": (prov or {}).get("root") if isinstance(prov, dict) else None,
            "pixels": plotted}


def _plot(draw, font, p, mu, w, box, title) -> None:
    """Line plot of ``p`` over d in ``box`` (x0, y0, x1, y1) with mode markers."""
    x0, y0, x1, y1 = box
    draw.text((x0, y0), title[:140], fill=(0, 0, 0), font=font)
    ax0, ay0, ax1, ay1 = x0 + 30, y0 + 16, x1, y1 - 12
    draw.rectangle((ax0, ay0, ax1, ay1), outline=(120, 120, 120))
    n = p.size
    pmax = float(p.max()) or 1.0
    xs = ax0 + (ax1 - ax0) * np.arange(n) / max(n - 1, 1)
    ys = ay1 - (ay1 - ay0) * p / pmax
    for m in mu:
        mx = ax0 + (ax1 - ax0) * float(m) / max(n - 1, 1)
        draw.line((mx, ay0, mx, ay1), fill=(200, 200, 255))
    draw.line(list(zip(xs.tolist(), ys.tolist())), fill=(200, 30, 30), width=2)
    draw.text((ax0 - 28, ay0 - 2), f"{pmax:.2f}", fill=(0, 0, 0), font=font)
    draw.text((ax0, ay1 + 1), "0", fill=(0, 0, 0), font=font)
    draw.text((ax1 - 24, ay1 + 1), f"{n - 1}", fill=(0, 0, 0), font=font)
    draw.text(((ax0 + ax1) // 2 - 4, ay1 + 1), "d", fill=(0, 0, 0), font=font)
