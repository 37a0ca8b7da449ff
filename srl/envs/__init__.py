"""Pixel environments named `suite/task` (SPEC §5): make_env builds one, stacked and ready for replay."""
from __future__ import annotations

import dataclasses
import importlib

import gymnasium as gym

from srl.config import RenderConfig, TaskConfig
from srl.envs.base import STATE_SUITES
from srl.envs.registry import SUITES, UnknownTaskError, canonical, close_matches, task_names, task_preset
from srl.envs.rendering import RenderBackendError, setup_gl
from srl.envs.wrappers import FrameStack

__all__ = ["make_env", "STATE_SUITES", "task_names", "task_preset", "close_matches", "UnknownTaskError",
           "RenderBackendError", "setup_gl", "FrameStack"]


def make_env(task: TaskConfig, render: RenderConfig, seed: int) -> gym.Env:
    """The env for task.name: (3*frame_stack, H, W) uint8 observations, float32 actions in [-1, 1]."""
    name = canonical(task.name)
    module, uses_gl = SUITES[task.suite]
    if uses_gl:
        setup_gl(render.backend)  # before the suite module imports mujoco
    if name != task.name:
        task = dataclasses.replace(task, name=name)
    env = importlib.import_module(module).make(task, render, seed)
    env.unwrapped.task_name = name  # named in PixelEnv.set_task's error for tasks without task parameters
    return FrameStack(env, task.frame_stack)
