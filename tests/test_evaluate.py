"""Evaluation (srl/evaluate.py) with scripted agents on a 3x3 gridworld: episodes, success at any step, the
meta-RL headline (the last test rollout) and one belief per meta-episode."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

import srl.evaluate as evaluate_module
from srl.envs.gridworld import GridWorld


class Counting:
    """Stays for the first `wait` of every `period` acts, moves right after; records `sample`."""

    belief, device = None, "cpu"

    def __init__(self, wait: int, period: int) -> None:
        self.wait, self.period, self.n, self.flags = wait, period, 0, []

    def act(self, obs, step, eval_mode, context=None, sample=False):
        self.flags.append(sample)
        moving = self.n % self.period >= self.wait
        self.n += 1
        return np.array([1.0 if moving else 0.0, 0.0], np.float32)


def env3() -> GridWorld:  # 4 steps, goal (0, 1): stepping right passes over it to (0, 2) and stays at the wall
    return GridWorld(3, episode_steps=4, image_size=16, step_penalty=0.1, terminate_on_goal=False)


def test_success_counts_at_any_step_and_the_headline_is_the_last_test_rollout():
    task = SimpleNamespace(id=0, params={"goal": (0, 1)})
    family = SimpleNamespace(tasks=lambda split: [task])
    summary = evaluate_module.run_meta_splits(env3(), Counting(wait=4, period=8), family, rollouts=2,
                                              tasks_per_split=0, step=0)
    test = summary["test"]
    np.testing.assert_allclose(test["return"], [-0.4, 0.7])  # rollout 2: on the goal at its first step only
    assert test["success"] == [0.0, 1.0] and test["never_solved"] == 0  # solved in one rollout is solved
    assert summary["episode_reward"] == pytest.approx(0.7) and summary["success_rate"] == 1.0


def test_plain_evaluation_runs_num_episodes_and_counts_success_at_any_step():
    agent = Counting(wait=0, period=1)
    summary = evaluate_module.run_episodes(env3(), agent, 3, step=0, sample=True)
    assert len(agent.flags) == 3 * 4 and all(agent.flags)
    env = env3()
    env.set_task({"goal": (0, 1)})
    assert evaluate_module.run_episodes(env, Counting(0, 1), 3, step=0)["success_rate"] == 1.0
    assert summary["episodes"] == 3


def test_meta_evaluation_makes_one_belief_per_meta_episode(monkeypatch):
    made = []

    class Belief(evaluate_module.RunningBelief):
        def __init__(self, agent):
            super().__init__(agent)
            made.append(self)

    monkeypatch.setattr(evaluate_module, "RunningBelief", Belief)
    tasks = [SimpleNamespace(id=i, params={"goal": g}) for i, g in enumerate([(0, 1), (1, 1)])]
    evaluate_module.run_meta_episodes(env3(), Counting(0, 1), tasks, rollouts=3, step=0, repeats=2)
    assert len(made) == 2 * 2  # tasks × repeats, not × rollouts
