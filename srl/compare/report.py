"""Run the whole comparison and write summary.md, summary.csv, curves.png and profiles.png."""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Optional, Sequence

import matplotlib
import matplotlib.pyplot as plt
from matplotlib.ticker import EngFormatter
import numpy as np
import pandas as pd
import seaborn as sns
from rliable import plot_utils

from srl.atomic import atomic_write, atomic_write_text
from srl.compare.runs import (COLUMNS, FEW_RUNS, CompareError, Run, eval_grid, final_scores, load_runs,
                              method_differences, score_curves, seed_report, setting_conflicts, task_bounds)
from srl.compare.stats import (AGGREGATES, ALL_TASKS, aggregate, common_tasks, mean_curves, method_order,
                               performance_profiles, probability_of_improvement, tau_range)

matplotlib.use("Agg")  # files only, never a window; switching after pyplot's import is fine before any figure

HEADERS = {"mean": "mean", "median": "median", "iqm": "IQM", "optimality_gap": "optimality gap"}


def _table(header: Sequence[str], rows: Sequence[Sequence[object]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def _runs_section(runs: Sequence[Run], base: str) -> str:
    def note(run: Run) -> str:
        if run.duplicate_of is not None:
            differs = run.differs_from_kept  # e.g. belief.name: another method, which --group-by would tell apart
            shown = f"; it differs in {', '.join(differs[:4])}{' ...' if len(differs) > 4 else ''}" if differs else ""
            return f"**excluded**: seed {run.seed} again (kept: {os.path.relpath(run.duplicate_of, base)}{shown})"
        return "" if run.included else "**excluded**: no eval rows"

    rows = [(os.path.relpath(r.path, base), r.method, r.task, r.seed, r.last_frame if r.last_frame is not None
             else "-", r.planned_frames, r.status, note(r))
            for r in sorted(runs, key=lambda r: (r.task, r.method, r.seed, str(r.path)))]
    return "\n".join(["## Runs", "", f"Run directories are relative to `{base}`. A run is complete when its last eval "
                      "is at or past its planned frames.", "",
                      _table(["run", "method", "task", "seed", "last eval frame", "planned frames", "status", "note"],
                             rows)])


def _frames_section(runs: Sequence[Run], base: str, grids: dict[str, np.ndarray],
                    bounds: Optional[dict[str, tuple[float, float]]], group_by: Sequence[str]) -> str:
    frame_rows = []
    for task, grid in grids.items():
        # Name the incomplete runs that hold the frame back, so one can rerun them or leave them out.
        limiting = [os.path.relpath(r.path, base) for r in runs if r.task == task and r.status == "incomplete"
                    and r.evals["point"].iloc[-1] == grid[-1]]
        span = f"[{bounds[task][0]:g}, {bounds[task][1]:g}]" if bounds else "not normalised"
        shown = f"{int(grid[-1])} **(before any training: the runs share no later eval point)**" if grid[-1] == 0 \
            else int(grid[-1])
        frame_rows.append((task, shown, span, ", ".join(limiting) or "-"))
    seed_rows = []
    conflicts = setting_conflicts(runs)
    for task, by_method in seed_report(runs).items():
        for method, (seeds, missing, dupes) in by_method.items():
            differ = conflicts.get((task, method), [])
            flags = ([f"**missing seeds {missing}**"] if missing else []) + \
                    ([f"**duplicate seeds {dupes}**"] if dupes else []) + \
                    ([f"**settings differ: {'; '.join(differ[:4])}" + (f"; and {len(differ) - 4} more" if
                                                                      len(differ) > 4 else "") + "**"]
                     if differ else [])
            seed_rows.append((task, method, len(seeds), ", ".join(map(str, seeds)) or "-", "; ".join(flags)))
    confounds = [f"- **{task}**: {'; '.join(diffs)}" for task, diffs in method_differences(runs, group_by).items()
                 if diffs]
    if confounds:
        confounds = ["", f"**Settings that differ between methods** (beyond {', '.join(group_by)}, the groups that "
                     "define them): the comparison confounds these with the methods.", "", *confounds]
    return "\n".join([
        "## Comparison frame and seeds", "",
        "Per task, runs are compared at the largest eval point (a multiple of eval_every_frames; the eval itself "
        "comes at the first episode end past it) that every included run of the task reached.", "",
        _table(["task", "comparison frame", "min-max bounds [lo, hi]", "held back by (incomplete)"], frame_rows), "",
        _table(["task", "method", "runs", "seeds", "flag"], seed_rows), *confounds])


def _fmt(value: float, lo: float, hi: float, digits: int) -> str:
    return f"{value:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _aggregate_section(table: pd.DataFrame, names: Sequence[str], digits: int, shared: Sequence[str],
                       final: dict[str, dict[str, np.ndarray]], across_tasks: bool) -> str:
    rows = []
    for (task, method), group in table.groupby(["task", "method"], sort=False):
        by_metric = group.set_index("metric")
        cells = [_fmt(*by_metric.loc[n, ["value", "lo", "hi"]], digits) for n in names]
        rows.append((task, method, int(by_metric.loc["n_runs", "value"]), *cells))
    rows.sort(key=lambda r: (r[0] == ALL_TASKS, r[0], r[1]))  # the across-task rows come last
    if across_tasks:
        scope = (f"`{ALL_TASKS}` aggregates over the tasks every method has ({', '.join(shared) or 'none'}); the "
                 f"performance profile (profiles.png) uses the same tasks. Median: across runs per task, of the task "
                 f"means in `{ALL_TASKS}`.")
    else:
        scope = "No across-task rows or profile: raw returns of different tasks lie on different scales."
    notes = []
    methods = method_order(final)
    for task in sorted(set(final) - set(shared) if across_tasks and len(final) > 1 else ()):
        lacking = [m for m in methods if m not in final[task]]
        notes.append(f"- **{task} is left out of `{ALL_TASKS}`**: {', '.join(lacking)} "
                     f"{'has' if len(lacking) == 1 else 'have'} no runs on it.")
    few = [f"{task}/{m} ({len(s)})" for task, by_method in final.items() for m, s in by_method.items()
           if len(s) < FEW_RUNS]
    if few:
        notes.append(f"- **Fewer than {FEW_RUNS} runs**: {', '.join(few)}. Bootstrap CIs from so few runs are too "
                     "narrow (a 95% percentile interval covers the mean about 72% of the time at 3 runs, 85% at 5), "
                     "and below 4 runs the IQM is the mean.")
    if across_tasks:
        uneven = [m for m in methods if len({len(final[t][m]) for t in shared}) > 1]
        if uneven:
            notes.append(f"- **Uneven runs per task** ({', '.join(uneven)}): `{ALL_TASKS}`'s IQM, optimality gap and "
                         "profile pool runs, so tasks with more runs weigh more there.")
    return "\n".join(["## Aggregate scores", "", scope, "", _table(["task", "method", "runs",
                                                                    *(HEADERS[n] for n in names)], rows),
                      *([""] + notes if notes else [])])


def _improvement_section(poi: pd.DataFrame, methods: Sequence[str]) -> str:
    if poi.empty:
        return "## Probability of improvement\n\nNeeds two methods with runs on a common task."
    text = ["## Probability of improvement", "",
            "P(X > Y): the chance that a run of X (row) scores above a run of Y (column) on a task, averaged over "
            f"the tasks the two share (`{ALL_TASKS}`); ties count 1/2.", ""]
    for task in [ALL_TASKS] + sorted(set(poi["task"]) - {ALL_TASKS}):
        cells = poi[poi["task"] == task].set_index(["x", "y"])
        if cells.empty:
            continue
        rows = [(x, *(_fmt(*cells.loc[(x, y), ["value", "lo", "hi"]], 2) if (x, y) in cells.index else "-"
                      for y in methods)) for x in methods]
        text += [f"### {task}", "", _table(["X \\ Y", *methods], rows), ""]
    return "\n".join(text).rstrip()


def _tidy(table: pd.DataFrame, poi: pd.DataFrame) -> pd.DataFrame:
    if poi.empty:
        return table
    poi = poi.assign(method=poi["x"], metric="prob_improvement_over_" + poi["y"])
    return pd.concat([table, poi[["task", "method", "metric", "value", "lo", "hi"]]], ignore_index=True)


def _digits(final: dict[str, dict[str, np.ndarray]]) -> int:
    """Decimals for raw scores by their largest magnitude: 3 below 1 (a gridworld's 0.167), 2 below 10, else 1."""
    largest = max(float(np.abs(scores).max()) for methods in final.values() for scores in methods.values())
    return 3 if largest < 1 else 2 if largest < 10 else 1


def _plot_curves(path: Path, grids: dict[str, np.ndarray], curve_stats: dict, colors: dict, ylabel: str) -> None:
    ncols = min(len(grids), 3)
    nrows = math.ceil(len(grids) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.5 * ncols, 4.2 * nrows), squeeze=False)
    for ax, (task, grid) in zip(axes.flat, grids.items()):
        stats = curve_stats[task]
        plot_utils.plot_sample_efficiency_curve(
            grid, {m: s[0] for m, s in stats.items()}, {m: s[1] for m, s in stats.items()},
            algorithms=sorted(stats), colors=colors, ax=ax, xlabel="frames", ylabel=ylabel,
            labelsize="large", ticklabelsize="medium", marker="", legend=True, legendsize="medium")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 250k, 1.5M: short runs too
        ax.set_title(task)
    for ax in axes.flat[len(grids):]:
        ax.set_visible(False)
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=120, format="png"))
    plt.close(fig)


def _plot_profiles(path: Path, taus: np.ndarray, profiles: dict, cis: dict, colors: dict, xlabel: str,
                   tasks: Sequence[str]) -> None:
    fig, ax = plt.subplots(figsize=(7, 4.5))
    plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=cis, colors=colors, ax=ax,
                                         xlabel=xlabel, labelsize="large", ticklabelsize="medium", legend=True,
                                         legendsize="medium")
    ax.set_title(f"Performance profile over {', '.join(tasks)}")
    fig.tight_layout()
    atomic_write(path, lambda f: fig.savefig(f, dpi=120, format="png"))
    plt.close(fig)


def compare(paths: Sequence[Path | str], out: Optional[Path | str] = None, metric: str = "return",
            normalize: str = "minmax", bounds: Optional[dict[str, tuple[float, float]]] = None, reps: int = 1000,
            frame: Optional[int] = None, group_by: Sequence[str] = ("aux",), seed: int = 0) -> str:
    """Load the runs under `paths`, write the four report files to `out` and return summary.md's text."""
    if metric not in COLUMNS or normalize not in ("raw", "minmax", "success"):
        raise CompareError(f"unknown metric {metric!r} or normalisation {normalize!r}: metric is return or success, "
                           f"normalize is raw, minmax or success.")
    if normalize == "success" and metric != "success":
        raise CompareError("--normalize success scores the success_rate column: use it with --metric success.")
    if reps < 1:
        raise CompareError(f"--reps must be at least 1, got {reps}.")
    out = Path(out) if out is not None else Path(paths[0]) / "compare"
    if out.exists() and not out.is_dir():
        raise CompareError(f"--out {out} is a file: name a directory for the report (created if missing).")
    runs = load_runs(paths, group_by)
    if not any(r.included for r in runs):
        raise CompareError(f"all {len(runs)} runs found have no eval rows (crashed before their first eval).")
    grids = eval_grid(runs, frame)
    task_range = task_bounds(runs, metric, normalize, bounds)
    curves = score_curves(runs, grids, metric, task_range)
    final = final_scores(curves)
    # The optimality gap (distance below a score of 1) only means something on a [0, 1] scale.
    unit = normalize != "raw" or metric == "success"
    names = AGGREGATES if unit else tuple(n for n in AGGREGATES if n != "optimality_gap")
    across_tasks = unit or len(final) == 1
    table = aggregate(final, reps, seed, across_tasks)
    table = table[table["metric"].isin(("n_runs", *names))]
    poi = probability_of_improvement(final, reps, seed)
    methods, shared = method_order(final), common_tasks(final) if across_tasks else []

    score_name = {("return", "raw"): "return", ("return", "minmax"): "min-max normalised return"}.get(
        (metric, normalize), "success rate")
    digits = 3 if unit else _digits(final)
    base = os.path.commonpath([str(r.path.parent) for r in runs])
    md = "\n\n".join([
        f"# Comparison: {', '.join(methods)}",
        f"Score per run: `{COLUMNS[metric]}` (mean over the eval episodes) at the comparison frame, as {score_name}. "
        f"Intervals are 95% stratified-bootstrap CIs ({reps} resamples, rliable); curves show the mean across runs.",
        _runs_section(runs, base),
        _frames_section(runs, base, grids, None if normalize == "raw" else task_range, group_by),
        _aggregate_section(table, names, digits, shared, final, across_tasks),
        _improvement_section(poi, methods),
    ]) + "\n"

    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise CompareError(f"cannot create the report directory {out}: {e.strerror}. Choose another with --out.") from e
    atomic_write_text(out / "summary.md", md)
    atomic_write_text(out / "summary.csv", _tidy(table, poi).to_csv(index=False))
    colors = dict(zip(methods, sns.color_palette("colorblind", len(methods))))
    _plot_curves(out / "curves.png", grids, mean_curves(curves, reps, seed), colors, score_name)
    if shared:
        taus = tau_range(final, unit)
        profiles, cis = performance_profiles(final, taus, reps, seed)
        _plot_profiles(out / "profiles.png", taus, profiles, cis, colors, f"{score_name} (τ)", shared)
    else:
        (out / "profiles.png").unlink(missing_ok=True)  # a stale profile from an earlier report would mislead
    return md
