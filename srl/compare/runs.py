"""Find and load run directories, pick each task's comparison frame, and turn eval rows into scores."""
from __future__ import annotations

import os
import sys
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
import pandas as pd
from omegaconf import OmegaConf

from srl.config import BOOKKEEPING
from srl.tasks import OWN_DMC_REWARDS

COLUMNS = {"return": "episode_reward", "success": "success_rate"}
DMC_EPISODE_FRAMES = 1000  # dm_control's episode, for a config.yaml without task.episode_frames
META_SUFFIX = "@meta"  # on the task of a meta-RL run (meta.rollouts > 0)
FEW_RUNS = 5  # below this many runs a percentile bootstrap CI covers the mean far less often than 95%


class CompareError(Exception):
    """A problem with the inputs that the user can fix; the CLI prints it without a traceback."""


@dataclass
class Run:
    """One training run: its identity from config.yaml and its eval rows (one per eval point)."""

    path: Path
    task: str
    method: str
    seed: int
    planned_frames: int
    eval_every_frames: int
    evals: pd.DataFrame  # eval.csv rows plus `point`, the eval_every_frames grid frame they belong to
    settings: dict  # the flattened config.yaml without the keys that cannot change results (BOOKKEEPING)
    episode_frames: Optional[int] = None  # simulator steps per episode (DMC's maximum return)
    duplicate_of: Optional[Path] = None  # set when another run of the same task, method and seed is kept instead
    differs_from_kept: list[str] = field(default_factory=list)  # duplicate: the settings it and the kept run differ in

    @property
    def last_frame(self) -> Optional[int]:
        return int(self.evals["frame"].iloc[-1]) if len(self.evals) else None

    @property
    def status(self) -> str:
        if self.last_frame is None:
            return "not evaluated" if self.settings.get("num_eval_episodes") == 0 else "crashed"
        if self.duplicate_of is not None:
            return "duplicate"
        # The trainer evaluates once more when training ends, so a finished run's last eval is at >= planned.
        return "complete" if self.last_frame >= self.planned_frames else "incomplete"

    @property
    def included(self) -> bool:
        return self.last_frame is not None and self.duplicate_of is None


def find_run_dirs(paths: Sequence[Path]) -> list[Path]:
    """Every directory holding a config.yaml under `paths`; hidden folders (.hydra, .submitit) are skipped."""
    found = []
    for root in paths:
        if not root.exists():
            raise CompareError(f"{root} does not exist.")
        for dirpath, dirnames, filenames in os.walk(root):
            if "config.yaml" in filenames:
                found.append(Path(dirpath).resolve())
                dirnames.clear()  # a run dir holds videos and checkpoints, never further runs
            else:
                if "eval.csv" in filenames:
                    print(f"warning: {dirpath} holds eval.csv but no config.yaml, which names a run's method, task "
                          f"and seed: left out.", file=sys.stderr)
                dirnames[:] = sorted(d for d in dirnames if not d.startswith("."))
    if not found:
        raise CompareError(f"no runs found in {', '.join(map(str, paths))}: searched (recursively, skipping hidden "
                           f"folders) for run directories holding config.yaml and eval.csv.")
    return sorted(set(found))


def _read_evals(path: Path, eval_every: int) -> pd.DataFrame:
    csv = path / "eval.csv"
    if not csv.is_file() or csv.stat().st_size == 0:
        return pd.DataFrame(columns=["frame", "episode_reward", "point"])
    evals = pd.read_csv(csv)
    missing = {"frame", "episode_reward"} - set(evals.columns)
    if missing:
        raise CompareError(f"{csv} lacks the column(s) {', '.join(sorted(missing))}.")
    # A row cut short by a crash mid-write is not an evaluation: it lacks the line break every written row ends
    # with (its reward may be cut to fewer digits), or its reward.
    if not csv.read_bytes().endswith(b"\n"):
        evals = evals.iloc[:-1]
    for column in ("frame", "episode_reward"):
        values = pd.to_numeric(evals[column], errors="coerce")
        if (bad := values.isna() & evals[column].notna()).any():  # the row after the header is line 2
            raise CompareError(f"{csv} line {bad.to_numpy().argmax() + 2}: its {column} "
                               f"{evals[column][bad].iloc[0]!r} is not a number. Restore the file, or delete that "
                               f"line.")
        evals[column] = values
    evals = evals.dropna(subset=["frame", "episode_reward"]).sort_values("frame", kind="stable")
    # The trainer evaluates at the first episode end past each multiple of eval_every_frames, so runs whose
    # episodes end early disagree on exact frames; snapping to the grid lines them up. The latest eval wins a tie.
    evals["point"] = (evals["frame"] // eval_every * eval_every).astype(int)
    return evals.drop_duplicates("point", keep="last").reset_index(drop=True)


def _defines_method(key: str, group_by: Sequence[str]) -> bool:
    """Whether a flattened config key is part of the method label: a group's key, or a named dotted key."""
    return any(key == g or ("." not in g and key.startswith(f"{g}.")) for g in group_by)


def load_run(path: Path, group_by: Sequence[str] = ("aux",)) -> Run:
    """Read one run directory; `group_by` lists config groups (their `.name` labels the method) and dotted keys
    (`aux.horizon`: labelled `aux.horizon=2`), joined by '+'."""
    cfg = OmegaConf.load(path / "config.yaml")

    def get(key: str):
        value = OmegaConf.select(cfg, key, default=None)
        if value is None:
            raise CompareError(f"{path / 'config.yaml'} has no `{key}`.")
        return value

    planned = OmegaConf.select(cfg, "num_train_frames", default=None) or get("task.num_train_frames")
    eval_every = int(OmegaConf.select(cfg, "eval_every_frames", default=None) or 1)  # absent: exact frames
    episode_frames = OmegaConf.select(cfg, "task.episode_frames", default=None)
    settings = _settings(cfg)
    labels = []
    for g in group_by:
        if "." not in g:
            labels.append(str(get(f"{g}.name")))
        elif g in settings:
            labels.append(f"{g}={settings[g]}")
        elif (group := g.split(".", 1)[0]) not in group_by:
            # A dotted key the run lacks (aux.horizon of an aux=none run): its group's name labels it instead, so
            # runs of other losses stay methods of their own (with the group listed too, the name is there).
            name = OmegaConf.select(cfg, f"{group}.name", default=None)
            labels.append(f"{group}={name}" if name is not None else f"{g}=-")
    method = "+".join(dict.fromkeys(labels))
    # A meta-RL run scores the last rollout of its test tasks: another problem than its task's plain runs solve.
    task = str(get("task.name")) + (META_SUFFIX if OmegaConf.select(cfg, "meta.rollouts", default=0) else "")
    return Run(path=path, task=task, method=method,
               seed=int(get("seed")), planned_frames=int(planned), eval_every_frames=eval_every,
               evals=_read_evals(path, eval_every), settings=settings,
               episode_frames=int(episode_frames) if episode_frames is not None else None)


def _settings(cfg) -> dict:
    """Flattened config, the schemas' defaults filled in (a key newer than a run is no difference)."""
    from srl.config import typed_config

    try:
        cfg = typed_config(OmegaConf.to_yaml(cfg))
    except Exception:  # noqa: BLE001 - not an srl config (or one too old to type): compare it as written
        pass
    flat = pd.json_normalize(OmegaConf.to_container(cfg, resolve=False)).iloc[0].to_dict()
    return {k: v for k, v in flat.items() if not k.startswith(BOOKKEEPING)}


def setting_conflicts(runs: Sequence[Run]) -> dict[tuple[str, str], list[str]]:
    """Per (task, method): 'key (value | value ...)' for each setting its included runs disagree on."""
    groups: dict[tuple[str, str], list[Run]] = defaultdict(list)
    for run in runs:
        if run.included:
            groups[(run.task, run.method)].append(run)
    conflicts = {}
    for key, group in groups.items():
        names = sorted(set().union(*(r.settings for r in group)))
        differ = [n for n in names if len({repr(r.settings.get(n)) for r in group}) > 1]
        conflicts[key] = [f"{n} ({' | '.join(sorted({str(r.settings.get(n)) for r in group}))})" for n in differ]
    return conflicts


def method_differences(runs: Sequence[Run], group_by: Sequence[str] = ("aux",)) -> dict[str, list[str]]:
    """Per task: 'key (method: value | ...)' for each setting outside the `group_by` groups that differs between
    its methods (e.g. eval_policy or agent.nstep): a confound of the comparison, not a difference of methods."""
    out = {}
    for task in sorted({r.task for r in runs if r.included}):
        group = [r for r in runs if r.included and r.task == task]
        names = sorted(n for n in set().union(*(r.settings for r in group)) if not _defines_method(n, group_by))
        methods = sorted({r.method for r in group})
        out[task] = []
        for name in names:
            values = {m: ", ".join(sorted({str(r.settings.get(name)) for r in group if r.method == m}))
                      for m in methods}
            if len(set(values.values())) > 1:
                out[task].append(f"{name} ({' | '.join(f'{m}: {v}' for m, v in values.items())})")
    return out


def _mark_duplicates(runs: list[Run]) -> None:
    """Keep one run per (task, method, seed), the one that got furthest (then the last by path); mark the rest."""
    groups: dict[tuple[str, str, int], list[Run]] = defaultdict(list)
    for run in runs:
        if run.last_frame is not None:
            groups[(run.task, run.method, run.seed)].append(run)
    for group in groups.values():
        kept = max(group, key=lambda r: (r.last_frame, str(r.path)))
        for run in group:
            if run is not kept:
                run.duplicate_of = kept.path
                run.differs_from_kept = [k for k in sorted(set(run.settings) | set(kept.settings))
                                         if repr(run.settings.get(k)) != repr(kept.settings.get(k))]


def load_runs(paths: Sequence[Path | str], group_by: Sequence[str] = ("aux",)) -> list[Run]:
    """All runs found under `paths` (run or sweep directories), crashed ones and duplicate seeds included."""
    runs = [load_run(p, group_by) for p in find_run_dirs([Path(p) for p in paths])]
    for key in group_by:
        if "." in key and runs and not any(key in r.settings for r in runs):
            raise CompareError(f"no run's config.yaml has `{key}` (--group-by): check its spelling.")
    _mark_duplicates(runs)
    return runs


def eval_grid(runs: Sequence[Run], frame: Optional[int] = None) -> dict[str, np.ndarray]:
    """Per task, the eval points every included run of it reached (up to `frame`); the last is the comparison frame."""
    grids = {}
    for task in sorted({r.task for r in runs if r.included}):
        common = set.intersection(*(set(r.evals["point"]) for r in runs if r.included and r.task == task))
        if frame is not None:
            common = {p for p in common if p <= frame}
        if not common:
            limit = f" at or before frame {frame}" if frame is not None else ""
            raise CompareError(f"task {task}: its runs share no eval point{limit}; check eval_every_frames.")
        grids[task] = np.array(sorted(common))
    return grids


def task_bounds(runs: Sequence[Run], metric: str, normalize: str,
                overrides: Optional[dict[str, tuple[float, float]]] = None) -> dict[str, tuple[float, float]]:
    """Per task (lo, hi) so that score = (value - lo) / (hi - lo); raw and success leave values unchanged."""
    overrides = overrides or {}
    if overrides and normalize != "minmax":
        raise CompareError(f"--bounds sets min-max bounds: use it with --normalize minmax, not {normalize}.")
    tasks = sorted({r.task for r in runs if r.included})
    unknown = set(overrides) - set(tasks)
    if unknown:
        raise CompareError(f"--bounds names task(s) {', '.join(sorted(unknown))} that no run has; "
                           f"tasks: {', '.join(tasks)}.")
    bounds = {}
    for task in tasks:
        if normalize != "minmax":
            lo, hi = 0.0, 1.0
        elif task in overrides:
            lo, hi = overrides[task]
        elif metric == "success":
            lo, hi = 0.0, 1.0
        elif task.split("/", 1)[0] == "dmc" and task.removesuffix(META_SUFFIX) not in OWN_DMC_REWARDS:
            # dm_control pays at most 1 per simulator step: the maximum return is the episode's length in frames.
            lengths = {r.episode_frames or DMC_EPISODE_FRAMES for r in runs if r.included and r.task == task}
            if len(lengths) > 1:
                raise CompareError(f"task {task}: its runs' task.episode_frames are {sorted(lengths)}, so their "
                                   f"maximum returns differ; compare runs of one episode length, or pass "
                                   f"--bounds {task}=LO:HI.")
            lo, hi = 0.0, float(lengths.pop())
        elif task.startswith("gridworld/") and \
                {r.settings.get("task.reward_mode") for r in runs if r.included and r.task == task} == {"sparse"}:
            lo, hi = 0.0, 1.0  # 1 for reaching the goal, which ends the episode (in meta-RL, the rollout)
        else:
            values = pd.concat([r.evals[COLUMNS[metric]] for r in runs if r.included and r.task == task])
            lo, hi = float(values.min()), float(values.max())
        if not hi > lo:
            raise CompareError(f"task {task}: min-max bounds [{lo}, {hi}] are empty; pass --bounds {task}=LO:HI.")
        bounds[task] = (lo, hi)
    return bounds


def score_curves(runs: Sequence[Run], grids: dict[str, np.ndarray], metric: str,
                 bounds: dict[str, tuple[float, float]]) -> dict[str, dict[str, np.ndarray]]:
    """Per task and method, normalised scores of shape (runs, eval points); column -1 is the final score."""
    column = COLUMNS[metric]
    curves, lacking = {}, []
    for task, grid in grids.items():
        lo, hi = bounds[task]
        rows: dict[str, list[np.ndarray]] = defaultdict(list)
        for run in sorted((r for r in runs if r.included and r.task == task), key=lambda r: (r.method, r.seed)):
            values = run.evals.set_index("point").reindex(grid).get(column, pd.Series(np.nan, grid))
            if values.isna().any():
                lacking.append(str(run.path))
            rows[run.method].append(values.to_numpy(dtype=float))
        curves[task] = {m: (np.array(v) - lo) / (hi - lo) for m, v in rows.items()}
    if lacking:
        shown = ", ".join(lacking[:3]) + (f" and {len(lacking) - 3} more" if len(lacking) > 3 else "")
        raise CompareError(f"--metric {metric} needs a `{column}` value in eval.csv at every compared eval point "
                           f"(Meta-World and Adroit log success_rate); {len(lacking)} of the runs lack it: {shown}.")
    return curves


def final_scores(curves: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, np.ndarray]]:
    """Per task and method, the score of each run at the task's comparison frame, shape (runs,)."""
    return {task: {m: c[:, -1] for m, c in by_method.items()} for task, by_method in curves.items()}


def seed_report(runs: Sequence[Run]) -> dict[str, dict[str, tuple[list[int], list[int], list[int]]]]:
    """Per task and method: included seeds, seeds other methods have but this one lacks, and duplicated seeds (of
    which one run each is included)."""
    report = {}
    for task in sorted({r.task for r in runs}):
        included = [r for r in runs if r.included and r.task == task]
        all_seeds = {r.seed for r in included}
        report[task] = {}
        for method in sorted({r.method for r in runs if r.task == task}):
            seeds = sorted(r.seed for r in included if r.method == method)
            dupes = sorted({r.seed for r in runs if r.task == task and r.method == method and r.duplicate_of})
            report[task][method] = (seeds, sorted(all_seeds - set(seeds)), dupes)
    return report
