"""The steps of a build around its executor: plan and start the summary, then the
end-of-build size, time and warnings (both executors)."""
from __future__ import annotations

import time

from gtcompile.store import bytes_on_disk
from gtcompile.errors import BuildError
from gtcompile.pipeline.options import BuildOptions
from gtcompile.pipeline.plan import BuildPlan, plan_build
from gtcompile.pipeline.summary import BuildSummary
from gtcompile.params import TableParams

__all__ = ["drive", "MAX_DISP_WARN_SHARE"]


#: Share of otherwise-valid pixels dropped by ``max_disp`` above which a build warns.
MAX_DISP_WARN_SHARE = 0.01


def _plan_and_summary(root, store, params: TableParams, select: dict, *, overwrite: bool,
                      prune: bool, dry_run: bool, warn, t_start: float,
                      executor: str = "local") -> tuple[BuildPlan, BuildSummary, bool]:
    """Plan, start the summary, warn about the plan. ``finished`` is True when there is
    nothing to run (a dry run, or an up-to-date store): the summary is then complete.
    Shared by the local and the Dask executor."""
    plan = plan_build(root, store, params=params, overwrite=overwrite, **select)
    summary = BuildSummary(store=plan.store, format=plan.format, dataset=plan.dataset,
                           params=params, dry_run=dry_run, skipped=len(plan.up_to_date),
                           missing=list(plan.missing), other=plan.other, executor=executor)
    if plan.sparse and params.window[0] == 1:
        warn(f"{plan.dataset} ground truth is sparse and the window has 1 row "
             f"({params.window[0]}x{params.window[1]}): the paper uses 3x9 for sparse "
             f"ground truth (--window 3x9)")
    if plan.foreign and not prune:
        key, other = min(plan.foreign.items())
        raise BuildError(
            f"store {plan.store!r} holds {len(plan.foreign)} sample(s) built from another "
            f"dataset root ({other!r}, e.g. {key!r}) that are not under {plan.root!r}; "
            f"building would mix the two datasets in one store. Build into another store, "
            f"or pass --prune to remove those samples (--overwrite to start over)")
    if plan.missing and not prune:
        warn(f"{len(plan.missing)} store sample(s) have no source any more (e.g. "
             f"{plan.missing[0]!r}); --prune removes them")
    finished = False
    if dry_run:
        summary.plan = {"new": sorted(s.key for s in plan.new),
                        "changed": sorted(s.key for s in plan.changed),
                        "up_to_date": sorted(plan.up_to_date),
                        "missing": list(plan.missing)}
        finished = True
    elif not plan.todo and not (prune and plan.missing) and not (
            overwrite and plan.store_exists and plan.store_params != params) and (
            plan.store_at_rest):  # else open and close the writer: it consolidates
        finished = True
    if finished:
        summary.bytes_on_disk = bytes_on_disk(plan.store) if plan.store_exists else 0
        summary.elapsed = time.perf_counter() - t_start
    return plan, summary, finished


def _finish(summary: BuildSummary, params: TableParams, plan: BuildPlan, *, warn,
            t_start: float, warnings_seen: list) -> None:
    """Time, size and the end-of-build warnings (both executors)."""
    summary.elapsed = time.perf_counter() - t_start
    summary.bytes_on_disk = bytes_on_disk(plan.store)
    if summary.empty:
        warn(f"{len(summary.empty)} map(s) have no valid pixel and were stored as empty "
             f"tables: {', '.join(summary.empty[:5])}" + (" ..." if len(summary.empty) > 5 else ""))
    if params.max_disp is not None and summary.over_max:
        share = summary.over_max / (summary.valid_pixels + summary.over_max)
        if share > MAX_DISP_WARN_SHARE:
            warn(f"max_disp={params.max_disp:g} drops {100 * share:.1f}% of the otherwise "
                 f"valid pixels (disparity >= {params.max_disp:g}); full-resolution "
                 f"Middlebury/ETH3D need a larger --max-disp (or --max-disp none)")
    summary.warnings = warnings_seen


def _first_error(error: str, summary: BuildSummary) -> BuildError:
    n = summary.clustered + summary.refreshed
    what = "no sample was built before it" if n == 0 else (
        f"the {n} sample{'s' if n != 1 else ''} built before it {'are' if n != 1 else 'is'} saved")
    return BuildError(f"{error} ({what}; --keep-going builds the rest)")


class _Warnings:
    """Passes each warning on (to ``warn``, else ``log.warning``) and keeps it for the
    summary."""

    def __init__(self, warn, log):
        self.warn = warn
        self.log = log
        self.seen: list[str] = []

    def __call__(self, msg: str) -> None:
        self.seen.append(msg)
        (self.warn or self.log.warning)(msg)


def drive(opts: BuildOptions, params: TableParams, t_start: float, execute, *,
          executor: str, log) -> BuildSummary:
    """The build around an executor: plan and start the summary; unless that is all
    (a dry run, an up-to-date store), ``execute(plan, summary, options)`` builds
    (``options``: the discovery options to record) and returns the first broken
    source's error or None; then the end-of-build size, time and warnings, and the
    first error raised (its samples before it are committed)."""
    warn = _Warnings(opts.callbacks.warn, log)
    out = opts.output
    plan, summary, finished = _plan_and_summary(
        opts.root, opts.store, params, dict(opts.selection.discovery(), format=out.format),
        overwrite=out.overwrite, prune=out.prune, dry_run=out.dry_run, warn=warn,
        t_start=t_start, executor=executor)
    if finished:
        return summary
    first_error = execute(plan, summary, opts.selection.recorded(plan.dataset))
    _finish(summary, params, plan, warn=warn, t_start=t_start, warnings_seen=warn.seen)
    if first_error is not None:
        raise _first_error(first_error, summary)
    return summary
