"""The action-repeat loop every suite shares: N simulator steps, summed reward, one render at the end.

A suite's PixelEnv subclass implements _reset_sim(seed), _sim_step(action) -> (reward, terminated, success, discount),
_render() -> (H, W, 3) uint8 and _free(). Envs of meta-RL task families (srl/tasks.py) also override set_task(params);
callers hold the FrameStack make_env returns and use `env.unwrapped.set_task(task.params)`, then reset().
"""
from __future__ import annotations

import atexit
import weakref

import gymnasium as gym
import numpy as np


def _close_at_exit(ref: weakref.ref) -> None:
    env = ref()
    if env is not None:
        env.close()


# Suites whose envs implement PixelEnv.state() (checked at start, before an env is built).
STATE_SUITES = ("gridworld", "dmc")


class PixelEnv(gym.Env):
    """Pixel observations (3, H, W) uint8, actions float32 in [-1, 1], a time limit in simulator steps; subclasses
    implement the simulator hooks the module docstring lists."""

    metadata = {"render_modes": ["rgb_array"]}
    defines_success = True  # info carries "success" only for suites that define it (not DMC)

    def __init__(self, action_dim: int, image_size: int, action_repeat: int, episode_frames: int,
                 seed: int | None = None) -> None:
        self.frame_shape = (3, image_size, image_size)
        self.observation_space = gym.spaces.Box(0, 255, self.frame_shape, np.uint8)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (action_dim,), np.float32)
        self.action_repeat = action_repeat
        self.episode_frames = episode_frames
        self._frames = 0
        self._seed = seed  # used by the first reset when it is given none, so runs are reproducible
        self._closed = False
        # GL contexts must be freed before their display is torn down at exit, so close then.
        atexit.register(_close_at_exit, weakref.ref(self))

    def _frame(self) -> np.ndarray:
        return np.ascontiguousarray(self._render().transpose(2, 0, 1))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict]:
        seed, self._seed = (self._seed if seed is None else seed), None
        super().reset(seed=seed)
        self._frames = 0
        self._reset_sim(seed)
        return self._frame(), ({"success": False} if self.defines_success else {})

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict]:
        action = np.clip(np.asarray(action, np.float32), -1.0, 1.0)
        total, success, terminated, discount = 0.0, False, False, 1.0
        for _ in range(self.action_repeat):
            reward, terminated, hit, discount = self._sim_step(action)
            self._frames += 1
            total += reward
            success = success or hit
            if terminated or self._frames >= self.episode_frames:
                break
        truncated = not terminated and self._frames >= self.episode_frames
        info = {"discount": 0.0 if terminated else discount}
        if self.defines_success:
            info["success"] = success
        return self._frame(), total, terminated, truncated, info

    def set_task(self, params: dict) -> None:
        """Become the task with these parameters (a srl.tasks.Task's `params`) from the NEXT reset() on, not in the
        episode in progress. Only the envs of meta-RL families override this; every other task raises ValueError."""
        name = getattr(self, "task_name", None) or type(self).__name__
        raise ValueError(f"task {name} has no task parameters; meta-RL families are gridworld/<N>, dmc/cheetah_vel, "
                         "dmc/reacher_goal, metaworld/ml1-<task>, metaworld/ml10")

    def state(self) -> np.ndarray:
        """The simulator's low-dimensional state, float32 (S,): what a belief with belief.input=state reads. Only the
        suites in STATE_SUITES override this; every other task raises ValueError."""
        name = getattr(self, "task_name", None) or type(self).__name__
        raise ValueError(f"task {name} has no low-dimensional state for belief.input=state; suites with one: "
                         f"{', '.join(STATE_SUITES)}. Use belief.input=latent (the default).")

    def render(self) -> np.ndarray:
        """The current frame, uint8 (H, W, 3): a copy (_render may reuse one buffer, which the next step overwrites)."""
        return self._render().copy()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._free()
