"""Any registered Gymnasium environment with a Box action space, as `gym/<id>`, rendered to pixels."""
from __future__ import annotations

import cv2
import gymnasium as gym
import numpy as np

from srl.config import RenderConfig, TaskConfig
from srl.envs.base import PixelEnv
from srl.envs.mujoco_gym import close_env, open_viewer, render_frame
from srl.envs.rendering import camera_id


class GymEnv(PixelEnv):
    """Actions in [-1, 1] rescaled to the env's Box bounds; frames resized with INTER_AREA when needed."""

    defines_success = False  # Gymnasium has no common success flag

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int) -> None:
        env_id = task.name.split("/", 1)[1]
        size = task.image_size
        kwargs = {"render_mode": "rgb_array", "max_episode_steps": task.episode_frames, "disable_env_checker": True}
        try:  # MuJoCo envs render straight into the wanted size
            self._env = gym.make(env_id, width=size, height=size, **kwargs)
        except TypeError:
            self._env = gym.make(env_id, **kwargs)
        space = self._env.action_space
        if not isinstance(space, gym.spaces.Box):
            self._env.close()
            raise ValueError(f"gym/{env_id} has a {type(space).__name__} action space; only continuous Box action "
                             "spaces are supported (the agent outputs actions in [-1, 1]).")
        self._low, self._high = space.low.astype(np.float32), space.high.astype(np.float32)
        if not (np.isfinite(self._low).all() and np.isfinite(self._high).all()):
            self._env.close()
            raise ValueError(f"gym/{env_id} has unbounded actions; [-1, 1] cannot be rescaled to them.")
        self._size = size
        self._mujoco = hasattr(self._env.unwrapped, "mujoco_renderer")
        if task.camera:  # an unknown name would render silently from MuJoCo's free camera
            if not self._mujoco:
                self._env.close()
                raise ValueError(f"task.camera={task.camera}: gym/{env_id} is not a MuJoCo env, so it has no "
                                 "cameras to choose from; leave task.camera empty.")
            renderer = self._env.unwrapped.mujoco_renderer
            renderer.camera_id = camera_id(self._env.unwrapped.model, task.camera, task.name, ids=False)
        if self._mujoco:
            open_viewer(self._env, render.fast)
        super().__init__(space.shape[0], size, task.action_repeat, task.episode_frames, seed)

    def _reset_sim(self, seed: int | None) -> None:
        self._env.reset(seed=seed)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        _, reward, terminated, _, _ = self._env.step(scaled.astype(self._env.action_space.dtype))
        return float(reward), bool(terminated), False, 1.0

    def _render(self) -> np.ndarray:
        frame = render_frame(self._env) if self._mujoco else self._env.render()
        if frame.shape[:2] != (self._size, self._size):
            frame = cv2.resize(frame, (self._size, self._size), interpolation=cv2.INTER_AREA)
        return frame

    def _free(self) -> None:
        close_env(self._env)


def make(task: TaskConfig, render: RenderConfig, seed: int) -> PixelEnv:
    return GymEnv(task, render, seed)
