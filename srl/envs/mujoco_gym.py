"""Render helpers for Gymnasium MuJoCo environments (Meta-World, Adroit, gym/*-v5)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np

from srl.envs.rendering import fast_scene, make_fast


def open_viewer(env: gym.Env, fast: bool) -> None:
    """Create the offscreen viewer (and its GL context) now, so close order at exit is ours."""
    base = env.unwrapped
    if fast:
        make_fast(base.model)
    # Gymnasium makes its viewer lazily at the first render; we need its scene to set flags.
    viewer = base.mujoco_renderer._get_viewer(render_mode="rgb_array")
    if fast:
        fast_scene(viewer.scn)


def render_frame(env: gym.Env) -> np.ndarray:
    """env.render() into env's own GL context. Gymnasium makes it current only while it holds several viewers, so
    otherwise the frame is drawn in whichever context is current: another env's, or a closed one (all black)."""
    env.unwrapped.mujoco_renderer.viewer.make_context_current()
    return env.render()


def close_env(env: gym.Env) -> None:
    """Close env, freeing its MuJoCo render context first, in its own GL context. Gymnasium's close frees only the GL
    context; the MjrContext would be freed when garbage-collected, in whichever context is current then: a later
    env's, whose framebuffers it deletes (ML10's rebuilt envs rendered all black)."""
    renderer = getattr(env.unwrapped, "mujoco_renderer", None)
    if renderer is not None and renderer.viewer is not None:
        renderer.viewer.make_context_current()
        renderer.viewer.con.free()
    env.close()
    if renderer is not None:
        # Drop the closed viewers now: collected at exit instead, mujoco's OSMesa context frees itself again after
        # its module is torn down, a traceback per env on stderr.
        renderer._viewers.clear()
        renderer.viewer = None
