"""rliable statistics: aggregate metrics, probability of improvement, curves and profiles, with bootstrap CIs."""
from __future__ import annotations

import functools
import itertools
import warnings

import numpy as np
import pandas as pd
from rliable import library, metrics

AGGREGATES = ("mean", "median", "iqm", "optimality_gap")
ALL_TASKS = "all"


def _bootstrap(score_dict: dict, func, reps: int, seed: int) -> tuple[dict, dict]:
    """rliable's stratified bootstrap; its resampling draws from NumPy's global RNG, so seed that (and restore it):
    its random_state argument goes to arch's, which is deprecated (FutureWarning)."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            # Mann-Whitney on resamples where every score ties (e.g. all successes) warns about its p-value; PoI uses
            # only the U statistic.
            warnings.simplefilter("ignore", RuntimeWarning)
            return library.get_interval_estimates(score_dict, func, reps=reps)
    finally:
        np.random.set_state(state)


def _column(scores: np.ndarray) -> np.ndarray:
    """One task's run scores as the (runs, 1) matrix rliable expects."""
    return np.asarray(scores, dtype=float).reshape(-1, 1)


def _task_summary(scores: np.ndarray) -> list[float]:
    """Mean, median, IQM and optimality gap of one task's (runs, 1) scores."""
    # rliable's median is over task means, which for one task is just the mean: use the median across runs.
    return [metrics.aggregate_mean(scores), float(np.median(scores)), metrics.aggregate_iqm(scores),
            metrics.aggregate_optimality_gap(scores)]


def _across_summary(*task_scores: np.ndarray) -> list[float]:
    """Mean, median, IQM and optimality gap over tasks given as (runs, 1) arrays, which may differ in runs."""
    # rliable's mean and median are over per-task means; IQM and the gap pool all runs of all tasks. Written this
    # way they equal rliable's on a (runs, tasks) matrix and also accept tasks with different seed counts.
    task_means = np.array([[metrics.aggregate_mean(s) for s in task_scores]])
    pooled = np.concatenate(task_scores)
    return [metrics.aggregate_mean(task_means), metrics.aggregate_median(task_means),
            metrics.aggregate_iqm(pooled), metrics.aggregate_optimality_gap(pooled)]


def _summaries(*task_scores: np.ndarray, across: list[int]) -> np.ndarray:
    """Each task's four metrics, then (if `across` names tasks) the four over those tasks, flattened."""
    per_task = [_task_summary(s) for s in task_scores]
    return np.concatenate(per_task + ([_across_summary(*(task_scores[i] for i in across))] if across else []))


def _improvements(*scores: np.ndarray, across: list[int]) -> np.ndarray:
    """P(X > Y) per task from X's task arrays followed by Y's, then (if `across`) its mean over those tasks."""
    n = len(scores) // 2
    per_task = [metrics.probability_of_improvement(scores[i], scores[n + i]) for i in range(n)]
    return np.array(per_task + ([np.mean([per_task[i] for i in across])] if across else []))


def method_order(final: dict[str, dict[str, np.ndarray]]) -> list[str]:
    """Methods sorted by name, which keeps colours and rows stable between reports."""
    return sorted({m for by_method in final.values() for m in by_method})


def common_tasks(final: dict[str, dict[str, np.ndarray]]) -> list[str]:
    """Tasks that every method has runs on: the ones across-task aggregates use."""
    methods = set(method_order(final))
    return [t for t, by_method in final.items() if set(by_method) == methods]


def aggregate(final: dict[str, dict[str, np.ndarray]], reps: int = 1000, seed: int = 0,
              across_tasks: bool = True) -> pd.DataFrame:
    """Tidy table (task, method, metric, value, lo, hi) of n_runs and the four aggregates per task and, with
    `across_tasks`, over the tasks every method has."""
    shared = common_tasks(final) if across_tasks else []
    rows = []
    for method in method_order(final):
        tasks = [t for t in final if method in final[t]]
        arrays = [_column(final[t][method]) for t in tasks]
        across = [i for i, t in enumerate(tasks) if t in shared]

        # One bootstrap gives every task's metrics and the across-task ones from the same resamples.
        point, ci = _bootstrap({method: arrays}, functools.partial(_summaries, across=across), reps, seed)
        labels = tasks + ([ALL_TASKS] if across else [])
        n_runs = [len(a) for a in arrays] + ([sum(len(arrays[i]) for i in across)] if across else [])
        values, (lo, hi) = point[method].reshape(-1, len(AGGREGATES)), ci[method].reshape(2, -1, len(AGGREGATES))
        for k, task in enumerate(labels):
            rows.append((task, method, "n_runs", n_runs[k], np.nan, np.nan))
            rows += [(task, method, name, values[k, j], lo[k, j], hi[k, j]) for j, name in enumerate(AGGREGATES)]
    return pd.DataFrame(rows, columns=["task", "method", "metric", "value", "lo", "hi"])


def probability_of_improvement(final: dict[str, dict[str, np.ndarray]], reps: int = 1000,
                               seed: int = 0) -> pd.DataFrame:
    """Tidy table (task, x, y, value, lo, hi) of P(X > Y) for every ordered pair, per task and over the tasks the
    pair shares (a method that ran fewer tasks leaves the other pairs' averages alone)."""
    rows = []
    for x, y in itertools.combinations(method_order(final), 2):
        tasks = [t for t in final if x in final[t] and y in final[t]]
        if not tasks:
            continue
        across = list(range(len(tasks)))
        # Rounded: two means of the same values summed in another order differ by ~1e-16 and must count as a tie.
        arrays = [_column(np.round(final[t][m], 9)) for m in (x, y) for t in tasks]
        point, ci = _bootstrap({f"{x},{y}": arrays}, functools.partial(_improvements, across=across), reps, seed)
        labels = [*tasks, ALL_TASKS]
        for k, task in enumerate(labels):
            value, lo, hi = point[f"{x},{y}"][k], ci[f"{x},{y}"][0, k], ci[f"{x},{y}"][1, k]
            rows.append((task, x, y, value, lo, hi))
            # Mann-Whitney U counts ties as 1/2, so P(Y > X) = 1 - P(X > Y) on every resample: the reverse pair
            # (and its percentile CI) follows exactly without a second bootstrap.
            rows.append((task, y, x, 1 - value, 1 - hi, 1 - lo))
    return pd.DataFrame(rows, columns=["task", "x", "y", "value", "lo", "hi"])


def mean_curves(curves: dict[str, dict[str, np.ndarray]], reps: int = 1000,
                seed: int = 0) -> dict[str, dict[str, tuple[np.ndarray, np.ndarray]]]:
    """Per task and method, the mean score across runs at each eval point and its (2, points) bootstrap CI."""
    out: dict[str, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    for task, by_method in curves.items():
        # (runs, 1 task, points): aggregate_mean then averages runs at each point in one vectorised call.
        point, ci = _bootstrap({m: c[:, None, :] for m, c in by_method.items()}, metrics.aggregate_mean, reps, seed)
        out[task] = {m: (point[m], ci[m]) for m in by_method}
    return out


def performance_profiles(final: dict[str, dict[str, np.ndarray]], taus: np.ndarray, reps: int = 1000,
                         seed: int = 0) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Score distributions (fraction of runs scoring > tau, over the common tasks) with bootstrap CIs."""
    shared = common_tasks(final)
    # Per-task arrays (not one matrix) because methods may miss seeds on some tasks; each task is resampled apart.
    score_dict = {m: [_column(final[t][m]) for t in shared] for m in method_order(final)}
    return _bootstrap(score_dict, lambda *a: library.score_distributions(np.concatenate(a), taus), reps, seed)


def tau_range(final: dict[str, dict[str, np.ndarray]], unit: bool, num: int = 51) -> np.ndarray:
    """Profile thresholds: [0, 1] for normalised scores (widened to cover all scores), else the scores' range."""
    scores = np.concatenate([s for by_method in final.values() for s in by_method.values()])
    lo, hi = (min(0.0, scores.min()), max(1.0, scores.max())) if unit else (scores.min(), scores.max())
    return np.linspace(lo, hi, num)



