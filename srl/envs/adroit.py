"""Adroit hand tasks `adroit/<pen|hammer|door|relocate>` from gymnasium-robotics, vil_camera pixels."""
from __future__ import annotations

import gymnasium as gym
import gymnasium_robotics
import numpy as np

from srl.config import RenderConfig, TaskConfig
from srl.envs.base import PixelEnv
from srl.envs.mujoco_gym import close_env, open_viewer, render_frame
from srl.envs.rendering import camera_id

gym.register_envs(gymnasium_robotics)

IDS = {"pen": "AdroitHandPen", "hammer": "AdroitHandHammer", "door": "AdroitHandDoor",
       "relocate": "AdroitHandRelocate"}


class AdroitEnv(PixelEnv):
    """An Adroit task; reward_mode sparse selects the *Sparse-v1 id."""

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int) -> None:
        base = IDS[task.name.split("/", 1)[1]]
        env_id = f"{base}Sparse-v1" if task.reward_mode == "sparse" else f"{base}-v1"
        camera = task.camera or "vil_camera"
        self._env = gym.make(env_id, render_mode="rgb_array", width=task.image_size, height=task.image_size,
                             camera_name=camera, max_episode_steps=task.episode_frames, disable_env_checker=True)
        camera_id(self._env.unwrapped.model, camera, task.name, ids=False)  # Gymnasium takes names
        open_viewer(self._env, render.fast)
        super().__init__(self._env.action_space.shape[0], task.image_size, task.action_repeat, task.episode_frames,
                         seed)

    def _reset_sim(self, seed: int | None) -> None:
        self._env.reset(seed=seed)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        _, reward, terminated, _, info = self._env.step(action)
        return float(reward), bool(terminated), bool(info["success"]), 1.0

    def _render(self) -> np.ndarray:
        return render_frame(self._env)

    def _free(self) -> None:
        close_env(self._env)


def make(task: TaskConfig, render: RenderConfig, seed: int) -> PixelEnv:
    return AdroitEnv(task, render, seed)
