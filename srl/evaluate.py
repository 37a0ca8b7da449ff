"""Evaluation episodes with the policy mean (or draws from the policy), optional video of the first episode."""
from __future__ import annotations

import itertools
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from srl.atomic import atomic_path
from srl.belief.learner import RunningBelief

if TYPE_CHECKING:  # annotations only: episodes need none of these modules at run time
    import gymnasium as gym

    from srl.agent import DrQV2Agent
    from srl.tasks import Task, TaskFamily


def write_video(path: Path, frames: list[np.ndarray], fps: int = 20, scale: int = 3) -> None:
    """mp4 via imageio-ffmpeg; frames (3, H, W) uint8, upscaled `scale`× with nearest neighbour for viewing."""
    import imageio.v2 as imageio

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, keep_suffix=True) as tmp:
        writer = imageio.get_writer(tmp, fps=fps, codec="libx264", macro_block_size=1, quality=7)
        try:
            for frame in frames:
                writer.append_data(np.ascontiguousarray(frame.transpose(1, 2, 0).repeat(scale, 0).repeat(scale, 1)))
        finally:
            writer.close()  # imageio's __exit__ skips this after an error: ffmpeg would write the file at exit


def play_episode(env: gym.Env, agent: DrQV2Agent, step: int, sample: bool = False,
                 belief: RunningBelief | None = None, frames: list[np.ndarray] | None = None
                 ) -> tuple[float, int, bool | None]:
    """One episode from env.reset() with the policy mean (draws at the step's σ with `sample`), acting on `belief`'s
    context if given; its frames are appended to `frames` if given. Returns (return, length, success or None)."""
    obs, _ = env.reset()
    if belief is not None:
        belief.start_rollout(obs, env)
    if frames is not None:
        frames.append(obs[-3:])
    total, length, success, done = 0.0, 0, None, False
    while not done:
        action = agent.act(obs, step, eval_mode=True, context=belief.context if belief is not None else None,
                           sample=sample)
        obs, reward, terminated, truncated, info = env.step(action)
        if belief is not None:
            belief.observe(action, reward, obs, env)
        total += float(reward)
        length += 1
        done = terminated or truncated
        if "success" in info:  # None where the env reports no success (e.g. DMC)
            success = bool(success) or bool(info["success"])
        if frames is not None:
            frames.append(obs[-3:])
    return total, length, success


def run_episodes(env: gym.Env, agent: DrQV2Agent, num_episodes: int, step: int, video_path: Path | None = None,
                 sample: bool = False) -> dict:
    """Run `num_episodes` with the policy mean (draws at the step's σ with `sample`); returns mean/std/min/max
    return, mean length, success rate."""
    frames = [] if video_path is not None else None
    returns, lengths, successes = zip(*(play_episode(env, agent, step, sample, frames=frames if episode == 0 else None)
                                        for episode in range(num_episodes)))
    if frames:
        write_video(video_path, frames)
    summary = {"episodes": num_episodes, "episode_reward": float(np.mean(returns)),
               "episode_reward_std": float(np.std(returns)), "episode_reward_min": float(np.min(returns)),
               "episode_reward_max": float(np.max(returns)), "episode_length": float(np.mean(lengths))}
    if any(success is not None for success in successes):
        summary["success_rate"] = float(np.mean([bool(success) for success in successes]))
    return summary


def run_meta_episodes(env: gym.Env, agent: DrQV2Agent, tasks: list[Task], rollouts: int, step: int,
                      video_path: Path | None = None, sample: bool = False, repeats: int = 1) -> dict:
    """`repeats` meta-episodes of `rollouts` rollouts per task with the policy mean (draws at the step's σ with
    `sample`), the belief reset per meta-episode; per-rollout summary; video of the first task's first meta-episode."""
    returns = np.zeros((len(tasks), repeats, rollouts))
    successes = np.zeros((len(tasks), repeats, rollouts), bool)
    lengths = np.zeros((len(tasks), repeats, rollouts))
    has_success = False
    frames = [] if video_path is not None else None
    for (i, task), j in itertools.product(enumerate(tasks), range(repeats)):
        env.unwrapped.set_task(task.params)
        belief = RunningBelief(agent)
        for k in range(rollouts):
            returns[i, j, k], lengths[i, j, k], success = play_episode(env, agent, step, sample, belief,
                                                                       frames if i == j == 0 else None)
            if success is not None:
                has_success = True
                successes[i, j, k] = success
    if frames:
        write_video(video_path, frames)
    # Per rollout index k (lists of length N): the mean "return" and "length" (agent steps) over tasks and repeats;
    # "tasks" the count. Where the task defines success (not cheetah_vel, whose reward is a dense −|v − v*|):
    # "success" per k as "return", and "never_solved", the tasks no rollout of any repeat succeeded on. "per_task":
    # the same per task (id, params: e.g. ML10's env_name), the mean over its repeats.
    summary = {"tasks": len(tasks), "return": returns.mean((0, 1)).tolist(), "length": lengths.mean((0, 1)).tolist()}
    if has_success:
        summary["success"] = successes.mean((0, 1)).tolist()
        summary["never_solved"] = int((~successes.any((1, 2))).sum())
    summary["per_task"] = [{"id": task.id, "params": task.params, "return": returns[i].mean(0).tolist(),
                            **({"success": successes[i].mean(0).tolist()} if has_success else {})}
                           for i, task in enumerate(tasks)]
    return summary


def eval_tasks(family: TaskFamily, split: str, count: int) -> list[Task]:
    """`count` tasks of a split evenly spaced over its pool (all of them for 0): the same ones at every eval."""
    pool = family.tasks(split)
    if count == 0 or count >= len(pool):
        return pool
    return [pool[i] for i in np.linspace(0, len(pool) - 1, count).round().astype(int)]


def run_meta_splits(env: gym.Env, agent: DrQV2Agent, family: TaskFamily, rollouts: int, tasks_per_split: int,
                    step: int, video_path: Path | None = None, sample: bool = False, repeats: int = 1) -> dict:
    """run_meta_episodes on the "train" and "test" splits (video: the test split's), and the headline of both."""
    summary = {split: run_meta_episodes(env, agent, eval_tasks(family, split, tasks_per_split), rollouts, step,
                                        video_path if split == "test" else None, sample, repeats)
               for split in ("train", "test")}
    # The last rollout on the test tasks is the headline (LDM, SDVT): what the agent does once it has explored.
    test = summary["test"]
    summary.update(episode_reward=test["return"][-1], episode_length=test["length"][-1])
    if "success" in test:
        summary["success_rate"] = test["success"][-1]
    return summary
