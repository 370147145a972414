"""What a build did: :class:`BuildSummary` (what ``gtcompile build`` prints, and its
``--json``)."""
from __future__ import annotations

import dataclasses
from typing import Any

from gtcompile.params import params_text
from gtcompile.progress import format_bytes, format_duration
from gtcompile.params import TableParams

__all__ = ["BuildSummary"]


def _params_text(p: TableParams) -> str:
    return params_text(p, "options")


@dataclasses.dataclass
class BuildSummary:
    """Outcome of :func:`build` (``to_dict()`` is what ``--json`` prints).

    Counts are samples; ``pixels``/``valid_pixels``/``k_hist`` cover the samples
    clustered in this run. ``k_hist`` counts valid pixels with K = 1, 2, 3, >= 4.
    """

    store: str
    format: str
    dataset: str
    params: TableParams
    dry_run: bool = False
    built: int = 0
    rebuilt: int = 0
    refreshed: int = 0
    skipped: int = 0
    pruned: list = dataclasses.field(default_factory=list)
    missing: list = dataclasses.field(default_factory=list)
    failed: list = dataclasses.field(default_factory=list)   # [(key, message)]
    other: int = 0   # store samples outside this selection (another split, ...), untouched
    pixels: int = 0
    valid_pixels: int = 0
    over_max: int = 0
    k_hist: list = dataclasses.field(default_factory=lambda: [0, 0, 0, 0])
    empty: list = dataclasses.field(default_factory=list)
    bytes_on_disk: int = 0
    elapsed: float = 0.0
    compute_seconds: float = 0.0
    workers: int = 1
    executor: str = "local"    # "local" or "dask"
    dashboard: str | None = None  # the Dask dashboard of the build, if there was one
    warnings: list = dataclasses.field(default_factory=list)
    plan: dict | None = None   # dry run: key lists per category

    @property
    def clustered(self) -> int:
        return self.built + self.rebuilt

    @property
    def multimodal_share(self) -> float:
        return sum(self.k_hist[1:]) / self.valid_pixels if self.valid_pixels else 0.0

    @property
    def maps_per_s(self) -> float:
        return self.clustered / self.elapsed if self.elapsed > 0 else 0.0

    @property
    def mpx_per_s(self) -> float:
        return self.pixels / 1e6 / self.elapsed if self.elapsed > 0 else 0.0

    @property
    def ok(self) -> bool:
        return not self.failed

    def add_built(self, res, changed_keys) -> None:
        """Count one clustered sample (a :class:`SampleResult`, from either executor)."""
        self.compute_seconds += res.seconds
        self.pixels += res.pixels
        self.valid_pixels += res.valid
        self.over_max += res.over_max
        for i in range(4):
            self.k_hist[i] += res.hist[i]
        if res.valid == 0:
            self.empty.append(res.key)
        if res.key in changed_keys:
            self.rebuilt += 1
        else:
            self.built += 1

    def to_dict(self) -> dict[str, Any]:
        d = {
            "store": self.store, "format": self.format, "dataset": self.dataset,
            "params": self.params.to_dict(), "dry_run": self.dry_run,
            "samples": {"built": self.built, "rebuilt": self.rebuilt,
                        "refreshed": self.refreshed, "up_to_date": self.skipped,
                        "failed": len(self.failed), "pruned": len(self.pruned),
                        "missing": len(self.missing), "other": self.other},
            "failures": [{"key": k, "error": m} for k, m in self.failed],
            "pruned": list(self.pruned), "missing": list(self.missing),
            "pixels": self.pixels, "valid_pixels": self.valid_pixels,
            "multimodal_share": self.multimodal_share,
            "k_hist": {"1": self.k_hist[0], "2": self.k_hist[1], "3": self.k_hist[2],
                       ">=4": self.k_hist[3]},
            "max_disp_dropped_pixels": self.over_max,
            "empty_maps": list(self.empty),
            "bytes_on_disk": self.bytes_on_disk,
            "bytes_per_pixel": self.bytes_on_disk / self.pixels if self.pixels else None,
            "elapsed_s": self.elapsed, "workers": self.workers,
            "executor": self.executor, "dashboard": self.dashboard,
            "maps_per_s": self.maps_per_s, "mpx_per_s": self.mpx_per_s,
            "warnings": list(self.warnings),
        }
        if self.plan is not None:
            d["plan"] = self.plan
        return d

    def as_text(self) -> str:
        """Human-readable multi-line summary."""
        p = self.params
        if self.dry_run:
            pl = self.plan or {}
            lines = [f"Dry run: {self.store} ({self.format}, {_params_text(p)})"]
            for name in ("new", "changed", "up_to_date", "missing"):
                keys = pl.get(name, [])
                label = name.replace("_", "-")
                lines.append(f"  {label:<10}: {len(keys)}")
                if name != "up_to_date":
                    lines += [f"    {k}" for k in keys[:20]]
                    if len(keys) > 20:
                        lines.append(f"    ... and {len(keys) - 20} more")
            lines.append("nothing written")
            return "\n".join(lines)
        lines = [f"Store {self.store} ({self.format}, {self.dataset}, {_params_text(p)})"]
        lines.append(
            f"  samples   : {self.built} built, {self.skipped} up to date, {self.rebuilt} "
            f"rebuilt (changed), {self.refreshed} refreshed (touched, same content), "
            f"{len(self.failed)} failed, {len(self.pruned)} pruned"
            + (f", {len(self.missing)} missing from sources" if self.missing else "")
            + (f"; {self.other} other samples in the store (outside this selection) left "
               f"as they are" if self.other else ""))
        if self.clustered:
            vp = self.valid_pixels
            h = self.k_hist
            share = lambda n: f"{100.0 * n / vp:.1f}%" if vp else "-"  # noqa: E731
            vshare = 100.0 * vp / self.pixels if self.pixels else 0.0
            lines.append(f"  pixels    : {self.pixels / 1e6:.2f} Mpx, {vp / 1e6:.2f} M valid "
                         f"({vshare:.1f}%)")
            lines.append(f"  modes     : {100 * self.multimodal_share:.1f}% multi-modal; "
                         f"K=1 {share(h[0])}, K=2 {share(h[1])}, K=3 {share(h[2])}, "
                         f"K>=4 {share(h[3])}")
        bpp = f" ({self.bytes_on_disk / self.pixels:.3f} bytes/pixel built)" \
            if self.pixels and self.skipped == 0 and not self.refreshed else ""
        lines.append(f"  on disk   : {format_bytes(self.bytes_on_disk)}{bpp}")
        rate = (f", {self.maps_per_s:.1f} maps/s, {self.mpx_per_s:.1f} Mpx/s"
                f" ({self.workers}{' Dask' if self.executor == 'dask' else ''} "
                f"worker{'s' if self.workers != 1 else ''})"
                if self.clustered else "")
        lines.append(f"  elapsed   : {format_duration(self.elapsed)} ({self.elapsed:.2f} s){rate}")
        if not self.clustered and not self.refreshed and not self.failed and not self.pruned:
            lines.append("  nothing to build: the store is up to date")
        for k, m in self.failed:
            lines.append(f"  FAILED {k}: {m}")
        return "\n".join(lines)
