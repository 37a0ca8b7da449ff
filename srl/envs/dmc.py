"""DeepMind Control Suite tasks `dmc/<domain>_<task>` rendered with one reused MuJoCo context."""
from __future__ import annotations

import mujoco
import numpy as np
from dm_control import suite

from srl.config import RenderConfig, TaskConfig
from srl.envs.base import PixelEnv
from srl.envs.rendering import camera_id, fast_scene, make_fast
from srl.tasks import CheetahVelocity, make_family

ALIASES = {"cup": "ball_in_cup"}  # DrQ-v2 names ball_in_cup_* as cup_*


def split_name(task: str) -> tuple[str, str]:
    """'cup_catch' -> ('ball_in_cup', 'catch'); the domain is the longest known prefix."""
    for domain in sorted({d for d, _ in suite.ALL_TASKS} | set(ALIASES), key=len, reverse=True):
        if task.startswith(domain + "_"):
            return ALIASES.get(domain, domain), task[len(domain) + 1:]
    raise ValueError(f"dmc task {task!r} does not start with a dm_control domain name")


class DMCEnv(PixelEnv):
    """A dm_control task; the dm_control episode limit is lifted so task.episode_frames decides."""

    defines_success = False

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int, load: tuple[str, str] | None = None) -> None:
        """`load` = the dm_control (domain, task) to build when task.name is not one (the meta-RL tasks)."""
        domain, name = load or split_name(task.name.split("/", 1)[1])
        self._env = suite.load(domain, name, task_kwargs={"random": seed, "time_limit": float("inf")})
        spec = self._env.action_spec()
        self._low, self._high = spec.minimum.astype(np.float32), spec.maximum.astype(np.float32)
        physics = self._env.physics
        self._camera = camera_id(physics.model.ptr, task.camera or "0", task.name)
        if render.fast:
            make_fast(physics.model.ptr)
        # The off-screen buffer sized to the image, not the model's 640x480 (4x multisampled): the same pixels,
        # 1.06x the frames/s on software GL (1.11-1.16x when the CPU is shared). Set before the context is made.
        physics.model.vis.global_.offwidth = physics.model.vis.global_.offheight = task.image_size
        # mujoco.Renderer keeps one scene and context; physics.render() would rebuild a scene per call.
        self._renderer = mujoco.Renderer(physics.model.ptr, task.image_size, task.image_size)
        if render.fast:
            fast_scene(self._renderer.scene)
        self._scene_option = mujoco.MjvOption()
        self._scene_option.flags[mujoco.mjtVisFlag.mjVIS_RANGEFINDER] = False  # as dm_control renders (quadruped)
        self._buffer = np.empty((task.image_size, task.image_size, 3), np.uint8)
        super().__init__(spec.shape[0], task.image_size, task.action_repeat, task.episode_frames, seed)

    def _reset_sim(self, seed: int | None) -> None:
        if seed is not None:
            self._env.task._random = np.random.RandomState(seed)
        self._env.reset()
        model = self._env.physics.model
        if model.nhfield:  # quadruped_escape draws new terrain per episode; dm_control uploads it to its own context
            self._renderer._gl_context.make_current()
            for i in range(model.nhfield):
                mujoco.mjr_uploadHField(model.ptr, self._renderer._mjr_context, i)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        scaled = self._low + (action + 1.0) * 0.5 * (self._high - self._low)
        step = self._env.step(scaled)
        discount = float(step.discount) if step.discount is not None else 1.0
        return float(step.reward or 0.0), step.last() and discount == 0.0, False, discount

    def state(self) -> np.ndarray:
        """MuJoCo's (qpos, qvel, act): the physics state, which holds no task parameter of the meta-RL families."""
        return self._env.physics.get_state().astype(np.float32)

    def _render(self) -> np.ndarray:
        self._renderer.update_scene(self._env.physics.data.ptr, camera=self._camera, scene_option=self._scene_option)
        return self._renderer.render(out=self._buffer)

    def _free(self) -> None:
        self._renderer.close()
        self._env.close()


def _first_train_task(family: str) -> dict:
    """The default task of a meta-RL env before any set_task: train task 0 of make_family(family, seed=0) (a train-split
    task, so an env that is never given a task does not train on a test task)."""
    return dict(make_family(family, seed=0).tasks("train")[0].params)


class CheetahVelEnv(DMCEnv):
    """`dmc/cheetah_vel`: dm_control's cheetah (the `run` task's physics and initial state) with reward
    srl.tasks.CheetahVelocity.reward(v, v*) = −|v − v*| per simulator step, v* from set_task({"velocity": v*})."""

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int) -> None:
        super().__init__(task, render, seed, load=("cheetah", "run"))
        self.velocity = self._next_velocity = float(_first_train_task("dmc/cheetah_vel")["velocity"])

    def set_task(self, params: dict) -> None:
        """{"velocity": v*} (a srl.tasks.CheetahVelocity task), in effect from the next reset()."""
        if "velocity" not in params:
            raise ValueError(f"dmc/cheetah_vel task parameters are {{'velocity': v*}}, got keys {sorted(params)}")
        self._next_velocity = float(params["velocity"])

    def _reset_sim(self, seed: int | None) -> None:
        self.velocity = self._next_velocity
        super()._reset_sim(seed)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        _, terminated, success, discount = super()._sim_step(action)  # dm_control's run reward is dropped
        # v = physics.speed() after the step: the torso's forward speed (the subtree linear velocity sensor).
        return float(CheetahVelocity.reward(self._env.physics.speed(), self.velocity)), terminated, success, discount


class ReacherGoalEnv(DMCEnv):
    """`dmc/reacher_goal`: dm_control's reacher_easy with its target, hidden from the pixels, put at the task's (x, y)
    at every reset instead of dm_control's random position (the arm's initial joint angles stay random). Success:
    a step with the finger on the target (reward 1), which the meta-RL evaluation counts for never-solved tasks."""

    defines_success = True

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int) -> None:
        # reacher_easy: target sphere size 0.05, so the sparse reward tolerance(finger-to-target distance,
        # (0, 0.05 + 0.01)) of dm_control's reacher is unchanged.
        super().__init__(task, render, seed, load=("reacher", "easy"))
        params = _first_train_task("dmc/reacher_goal")
        self.target = self._next_target = self._target_of(params)
        # Hidden so that the goal must be inferred from rewards (a true meta-RL task): MuJoCo does not draw geoms with
        # alpha 0, nor their shadows or reflections.
        self._env.physics.named.model.geom_rgba["target", 3] = 0.0
        dm_init = self._env.task.initialize_episode

        def initialize_episode(physics) -> None:  # runs inside physics.reset_context(): forward() follows
            dm_init(physics)  # random arm pose and a random target, which the task's target replaces
            physics.named.model.geom_pos["target", ["x", "y"]] = self.target

        self._env.task.initialize_episode = initialize_episode

    @staticmethod
    def _target_of(params: dict) -> tuple[float, float]:
        if "target" not in params:
            raise ValueError(f"dmc/reacher_goal task parameters are {{'angle': θ, 'target': (x, y)}}, "
                             f"got keys {sorted(params)}")
        x, y = params["target"]
        return float(x), float(y)

    def set_task(self, params: dict) -> None:
        """{"angle": θ, "target": (x, y)} (a srl.tasks.ReacherGoal task; the target decides), from the next reset()."""
        self._next_target = self._target_of(params)

    def _reset_sim(self, seed: int | None) -> None:
        self.target = self._next_target
        super()._reset_sim(seed)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        reward, terminated, _, discount = super()._sim_step(action)
        return reward, terminated, reward > 0.0, discount


META_TASKS = {"cheetah_vel": CheetahVelEnv, "reacher_goal": ReacherGoalEnv}


def make(task: TaskConfig, render: RenderConfig, seed: int) -> PixelEnv:
    return META_TASKS.get(task.name.split("/", 1)[1], DMCEnv)(task, render, seed)
