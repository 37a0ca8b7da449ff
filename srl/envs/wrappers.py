"""Frame stacking over a PixelEnv: (3k, H, W) uint8, newest frame last (DrQ-v2)."""
from __future__ import annotations

from collections import deque
from typing import Any

import gymnasium as gym
import numpy as np


class FrameStack(gym.Wrapper):
    """Stacks the last k frames along channels; reset fills the stack with the first frame."""

    def __init__(self, env: gym.Env, k: int) -> None:
        super().__init__(env)
        self.k = k
        self.frame_shape = env.unwrapped.frame_shape
        c, h, w = self.frame_shape
        self.observation_space = gym.spaces.Box(0, 255, (c * k, h, w), np.uint8)
        self._frames: deque[np.ndarray] = deque(maxlen=k)

    def _obs(self) -> np.ndarray:
        return np.concatenate(self._frames, axis=0)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict]:
        frame, info = self.env.reset(**kwargs)
        for _ in range(self.k):
            self._frames.append(frame)
        return self._obs(), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        frame, reward, terminated, truncated, info = self.env.step(action)
        self._frames.append(frame)
        return self._obs(), reward, terminated, truncated, info
