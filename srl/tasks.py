"""Meta-RL task families with disjoint train/test splits (SPEC §6): the parameters that make an env one task.

Decisions:
- gridworld ring = Chebyshev distance max(|r − r₀|, |c − c₀|) from the start cell (0, 0), so an N×N grid has
  rings 0..N−1 and ring k holds 2k + 1 cells. Default train rings {2, N−1}, test rings {3..N−2}: on 7×7 that is
  18 train and 27 test goals, the counts of LDM's gridworld. Rings 0 and 1 are in neither split.
- Continuous families (cheetah velocity, reacher angle) draw a fixed pool of `pool_size` tasks per split, so every
  task has an integer id (replay's task id, LDM's "different tasks") and a seed fixes the whole family.
- cheetah_vel reward = −|v − v*|, v the torso's forward speed (MAML/VariBAD's form without a control cost).
- reacher_goal keeps DMC's target radius range out: the radius is fixed, only the hidden angle varies.
- Meta-World ML1/ML10 tasks are names and variation indices; the env builds them with metaworld.ML1/ML10(seed).
- The pseudo-split `oracle` is train ∪ test, for the papers' oracle reference (meta.oracle). Its test tasks get
  ids after the train ones, so replay task ids stay distinct.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import numpy as np

SPLITS = ("train", "test")
Interval = tuple[float, float]  # [low, high)

# Meta-World's ML10 benchmark (metaworld 3.1.1 env_dict.ML10_V3).
ML10_TRAIN = ("reach", "push", "pick-place", "door-open", "drawer-close", "button-press-topdown",
              "peg-insert-side", "window-open", "sweep", "basketball")
ML10_TEST = ("drawer-open", "door-close", "shelf-place", "sweep-into", "lever-pull")
METAWORLD_VARIATIONS = 50  # goal/object variations per env and split (metaworld's _N_GOALS)
# DMC tasks that pay srl's reward, not dm_control's (at most 1 per simulator step): cheetah_vel's −|v − v*|.
OWN_DMC_REWARDS = frozenset({"dmc/cheetah_vel"})


@dataclass(frozen=True)
class Task:
    """One MDP of a family; `id` indexes the split's pool, `params` is what the env needs to become it."""

    family: str
    split: str
    id: int
    params: dict[str, Any]


class TaskFamily:
    """A finite pool of tasks per split; subclasses fill `_pools` in their constructor."""

    name: str
    _pools: dict[str, list[Task]]

    def tasks(self, split: str) -> list[Task]:
        """The pool of `split`: train, test, or oracle (train, then test with ids following train's)."""
        if split == "oracle":
            train = self._pools["train"]
            return [*train, *(replace(task, id=len(train) + task.id) for task in self._pools["test"])]
        if split not in SPLITS:
            raise ValueError(f"unknown split {split!r}: expected train, test or oracle")
        return self._pools[split]

    def sample(self, split: str, rng: np.random.Generator) -> Task:
        """A uniform draw from the split's pool (one per meta-episode)."""
        pool = self.tasks(split)
        return pool[int(rng.integers(len(pool)))]

    def _pool(self, split: str, params: Sequence[dict[str, Any]]) -> list[Task]:
        return [Task(self.name, split, i, p) for i, p in enumerate(params)]


def chebyshev_ring(cell: tuple[int, int], start: tuple[int, int] = (0, 0)) -> int:
    return max(abs(cell[0] - start[0]), abs(cell[1] - start[1]))


class GridGoals(TaskFamily):
    """`gridworld/<N>` hidden goals: train and test are disjoint sets of rings around the start cell."""

    def __init__(self, size: int, train_rings: Sequence[int] | None = None,
                 test_rings: Sequence[int] | None = None, start: tuple[int, int] = (0, 0)) -> None:
        self.name = f"gridworld/{size}"
        rings = {"train": set(train_rings) if train_rings is not None else {2, size - 1},
                 "test": set(test_rings) if test_rings is not None else set(range(3, size - 1))}
        if rings["train"] & rings["test"]:
            raise ValueError(f"train rings {sorted(rings['train'])} and test rings {sorted(rings['test'])} overlap")
        for split, chosen in rings.items():
            if not chosen or not all(0 < k < size for k in chosen):
                raise ValueError(f"{split} rings {sorted(chosen)} must be a non-empty subset of 1..{size - 1}")
        self.rings = rings
        cells = [(r, c) for r in range(size) for c in range(size)]
        # Row-major order, so ids are stable for a given size and ring choice.
        self._pools = {split: self._pool(split, [{"goal": cell} for cell in cells
                                                 if chebyshev_ring(cell, start) in rings[split]])
                       for split in SPLITS}


def _check_intervals(train: Sequence[Interval], test: Sequence[Interval]) -> None:
    for low, high in (*train, *test):
        if not low < high:
            raise ValueError(f"interval [{low}, {high}) is empty")
    for a in train:
        for b in test:
            if a[0] < b[1] and b[0] < a[1]:
                raise ValueError(f"train interval {a} overlaps test interval {b}")


def uniform_union(intervals: Sequence[Interval], n: int, rng: np.random.Generator) -> np.ndarray:
    """n draws uniform on a union of disjoint [low, high) intervals: pick one by length, then a point in it."""
    lows, highs = np.array(intervals, dtype=np.float64).T
    which = rng.choice(len(lows), size=n, p=(highs - lows) / (highs - lows).sum())
    return lows[which] + rng.random(n) * (highs - lows)[which]


class CheetahVelocity(TaskFamily):
    """`dmc/cheetah_vel`: a target forward velocity v* per task; reward(v) = −|v − v*|."""

    def __init__(self, train: Sequence[Interval] = ((0.0, 0.5), (3.0, 3.5)), test: Sequence[Interval] = ((0.5, 3.0),),
                 pool_size: int = 100, seed: int = 0) -> None:
        _check_intervals(train, test)
        self.name, intervals = "dmc/cheetah_vel", {"train": tuple(train), "test": tuple(test)}
        rng = np.random.default_rng(seed)
        self._pools = {split: self._pool(split, [{"velocity": float(v)} for v in
                                                 uniform_union(intervals[split], pool_size, rng)])
                       for split in SPLITS}

    @staticmethod
    def reward(velocity: Any, target: Any) -> Any:
        """Works on floats, numpy arrays and tensors alike."""
        return -abs(velocity - target)


class ReacherGoal(TaskFamily):
    """`dmc/reacher_goal`: a hidden target at angle θ on a fixed radius; a held-out arc of angles is the test split."""

    def __init__(self, train: Sequence[Interval] = ((0.0, 1.5 * math.pi),),
                 test: Sequence[Interval] = ((1.5 * math.pi, 2 * math.pi),), radius: float = 0.15,
                 pool_size: int = 100, seed: int = 0) -> None:
        _check_intervals(train, test)
        for low, high in (*train, *test):
            if not 0.0 <= low < high <= 2 * math.pi:
                raise ValueError(f"angle interval [{low}, {high}) must lie in [0, 2π)")
        self.name, intervals = "dmc/reacher_goal", {"train": tuple(train), "test": tuple(test)}
        rng = np.random.default_rng(seed)
        self._pools = {split: self._pool(split, [
            {"angle": float(a), "target": (radius * math.cos(a), radius * math.sin(a))}
            for a in uniform_union(intervals[split], pool_size, rng)]) for split in SPLITS}


class MetaWorldTasks(TaskFamily):
    """`metaworld/ml1-<task>` (50 train / 50 test variations of one env) and `metaworld/ml10` (10 / 5 envs)."""

    def __init__(self, benchmark: str, env_name: str | None = None, seed: int = 0) -> None:
        if benchmark == "ml1":
            from srl.envs.registry import suite_config

            if env_name not in suite_config("metaworld")["tasks"]:
                raise ValueError(f"unknown Meta-World task {env_name!r} for ml1")
            names = {"train": (env_name,), "test": (env_name,)}
            self.name = f"metaworld/ml1-{env_name}"
        elif benchmark == "ml10":
            names, self.name = {"train": ML10_TRAIN, "test": ML10_TEST}, "metaworld/ml10"
        else:
            raise ValueError(f"unknown Meta-World benchmark {benchmark!r}: expected ml1 or ml10")
        # ML1 variations are disjoint goal sets (metaworld draws test goals with seed + 1); ML10 splits by env.
        self._pools = {split: self._pool(split, [
            {"benchmark": benchmark.upper(), "split": split, "env_name": f"{n}-v3", "variation": v, "seed": seed}
            for n in names[split] for v in range(METAWORLD_VARIATIONS)]) for split in SPLITS}


def make_family(name: str, seed: int = 0) -> TaskFamily:
    """The family `name`: gridworld/<N>, dmc/cheetah_vel, dmc/reacher_goal, metaworld/ml1-<task>, metaworld/ml10."""
    suite, _, rest = name.partition("/")
    if suite == "gridworld" and rest.isdigit():
        return GridGoals(int(rest))
    if name == "dmc/cheetah_vel":
        return CheetahVelocity(seed=seed)
    if name == "dmc/reacher_goal":
        return ReacherGoal(seed=seed)
    if suite == "metaworld" and rest.startswith("ml1-"):
        return MetaWorldTasks("ml1", rest[4:], seed=seed)
    if name == "metaworld/ml10":
        return MetaWorldTasks("ml10", seed=seed)
    raise ValueError(f"unknown task family {name!r}: expected gridworld/<N>, dmc/cheetah_vel, dmc/reacher_goal, "
                     "metaworld/ml1-<task> or metaworld/ml10")
