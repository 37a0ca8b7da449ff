"""Valid `suite/task` names and their presets, read from cfgs/suites/<suite>.yaml."""
from __future__ import annotations

import difflib
import functools
from pathlib import Path

import yaml

SUITES_DIR = Path(__file__).resolve().parents[2] / "cfgs" / "suites"
# suite -> module with make(task, render, seed) and whether it renders with OpenGL
SUITES = {"dmc": ("srl.envs.dmc", True), "metaworld": ("srl.envs.metaworld", True),
          "adroit": ("srl.envs.adroit", True), "gridworld": ("srl.envs.gridworld", False),
          "gym": ("srl.envs.gym", True)}


def needs_gl(suite: str) -> bool:
    """Whether the suite renders with OpenGL (MuJoCo); the gridworld draws with numpy."""
    return SUITES[suite][1]


class UnknownTaskError(ValueError):
    """A task name that no suite knows."""


@functools.cache
def suite_config(suite: str) -> dict:
    """The parsed cfgs/suites/<suite>.yaml."""
    with open(SUITES_DIR / f"{suite}.yaml") as f:
        return yaml.safe_load(f)


def _gym_ids() -> set[str]:
    import gymnasium as gym

    return set(gym.registry)


def _suites(suite: str | None) -> list[str]:
    suites = [suite] if suite else list(SUITES)
    for name in suites:
        if name not in SUITES:
            raise UnknownTaskError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    return suites


@functools.cache
def meta_tasks(suite: str) -> dict[str, dict]:
    """The suite's meta-RL task envs (yaml `meta_tasks`) -> their preset overrides. A key holding "<task>"
    stands for one name per entry of `tasks` (metaworld's ml1-<task>), with that task's settings under its own."""
    cfg = suite_config(suite)
    out = {}
    for key, overrides in (cfg.get("meta_tasks") or {}).items():
        if "<task>" in key:
            for task, own in cfg["tasks"].items():
                out[key.replace("<task>", task)] = {**(own or {}), **(overrides or {})}
        else:
            out[key] = dict(overrides or {})
    return out


def task_names(suite: str | None = None, meta: bool = False) -> list[str]:
    """Every listed name `suite/task` (of one suite, or all); gym/<id> also accepts unlisted Gymnasium ids. meta=True
    adds the meta-RL task envs, valid names too but not suite tasks of their own (gridworld/<N> is listed already)."""
    suites = _suites(suite)
    names = [f"{s}/{t}" for s in suites for t in suite_config(s)["tasks"]]
    return names + meta_task_names(suite) if meta else names  # e.g. dmc/cheetah_vel, metaworld/ml1-<task>, ml10


def meta_task_names(suite: str | None = None) -> list[str]:
    """The valid names of meta-RL task envs (yaml `meta_tasks`, patterns expanded)."""
    return [f"{s}/{t}" for s in _suites(suite) for t in meta_tasks(s)]


def _all_spellings() -> list[str]:
    aliases = [f"{s}/{a}" for s in SUITES for a in suite_config(s).get("aliases", {})]
    return task_names(meta=True) + aliases


def close_matches(name: str) -> list[str]:
    """Valid names that look like `name` (difflib), best first."""
    names = _all_spellings()
    matches = difflib.get_close_matches(name, names, n=5, cutoff=0.6)
    # A bare task name ("walker_walk") matches its full name poorly; compare the task part too.
    tasks = {n.split("/", 1)[1]: n for n in names}
    matches += [tasks[t] for t in difflib.get_close_matches(name.split("/")[-1], list(tasks), n=5, cutoff=0.6)]
    return list(dict.fromkeys(matches))[:5]


def _unknown(name: str) -> UnknownTaskError:
    matches = close_matches(name)
    hint = f" Did you mean: {', '.join(matches)}?" if matches else ""
    return UnknownTaskError(f"unknown task {name!r}.{hint} "
                            "List every valid name with `python -m srl.envs list [suite]`.")


def canonical(name: str) -> str:
    """The listed spelling of a task name (resolves aliases such as dmc/ball_in_cup_catch); meta-RL task envs
    (yaml `meta_tasks`) are valid too."""
    suite, _, task = name.partition("/")
    if suite not in SUITES or not task:
        raise _unknown(name)
    cfg = suite_config(suite)
    task = cfg.get("aliases", {}).get(task, task)
    if task in cfg["tasks"] or task in meta_tasks(suite) or (suite == "gym" and task in _gym_ids()):
        return f"{suite}/{task}"
    raise _unknown(name)


def _task_overrides(name: str) -> tuple[str, dict]:
    """(canonical name, the task's own entry of its suite yaml)."""
    name = canonical(name)
    suite, task = name.split("/", 1)
    cfg = suite_config(suite)
    return name, dict((cfg["tasks"][task] if task in cfg["tasks"] else meta_tasks(suite).get(task)) or {})


def agent_preset(name: str) -> dict:
    """Agent defaults the task sets (its yaml entry's `agent`, e.g. DrQ-v2's walker batch and n-step), or {}."""
    return dict(_task_overrides(name)[1].get("agent", {}))


def task_preset(name: str) -> dict:
    """TaskConfig fields for `name`: suite defaults <- difficulty schedule <- task overrides."""
    name, overrides = _task_overrides(name)
    overrides.pop("agent", None)
    suite, task = name.split("/", 1)
    cfg = suite_config(suite)
    if suite == "gym" and task not in cfg["tasks"]:
        import gymnasium as gym

        limit = gym.spec(task).max_episode_steps
        if limit:
            overrides["episode_frames"] = limit
    preset = dict(cfg["defaults"])
    difficulty = overrides.get("difficulty", preset.get("difficulty"))
    preset.update(cfg.get("difficulty", {}).get(difficulty, {}))
    preset.update(overrides)
    preset["name"] = name
    return preset

