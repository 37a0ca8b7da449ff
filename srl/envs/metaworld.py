"""Meta-World v3 tasks `metaworld/<task>` (MT1, one task), pixels from the corner2 camera by default; and the
meta-RL envs `metaworld/ml1-<task>` and `metaworld/ml10`, whose task (env and goal variation) set_task picks."""
from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import metaworld  # noqa: F401  (registers the Meta-World/* ids)
import mujoco
import numpy as np

from srl.config import RenderConfig, TaskConfig
from srl.envs.base import PixelEnv
from srl.envs.mujoco_gym import close_env, open_viewer, render_frame
from srl.envs.rendering import camera_id


# corner2 moved closer to the table, as DrM (which the SRL paper follows) and MWM/TD-MPC set it: the stock pose
# (1.3, -0.2, 1.1) shows the whole table, with the arm and objects a third as large in an 84x84 frame.
CORNER2_POS = (0.75, 0.075, 0.7)


def place_camera(model: mujoco.MjModel, camera: str) -> None:
    """Put corner2 where pixel-RL work puts it (CORNER2_POS); other cameras keep their pose. Before a reset: the
    renderer reads the pose that reset's forward pass computes from it."""
    if camera == "corner2":
        model.cam_pos[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, camera)] = CORNER2_POS


def upright(frame: np.ndarray) -> np.ndarray:
    """Meta-World's corner cameras are rolled 180° (image-up is world -z): rotate, don't mirror."""
    return frame[::-1, ::-1]


class MetaWorldEnv(PixelEnv):
    """One Meta-World v3 task; reward dense (v3 shaped) or sparse (1 on a success step)."""

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int) -> None:
        name = task.name.split("/", 1)[1]
        camera = task.camera or "corner2"
        self._env = gym.make("Meta-World/MT1", env_name=f"{name}-v3", seed=seed, camera_name=camera,
                             render_mode="rgb_array", width=task.image_size, height=task.image_size,
                             max_episode_steps=task.episode_frames, disable_env_checker=True)
        camera_id(self._env.unwrapped.model, camera, task.name, ids=False)  # Gymnasium takes names
        place_camera(self._env.unwrapped.model, camera)
        # SawyerXYZEnv raises once curr_path_length passes max_path_length (500): allow longer episodes.
        self._env.unwrapped.max_path_length = max(task.episode_frames, self._env.unwrapped.max_path_length)
        self._sparse = task.reward_mode == "sparse"
        open_viewer(self._env, render.fast)
        super().__init__(self._env.action_space.shape[0], task.image_size, task.action_repeat, task.episode_frames,
                         seed)

    def _reset_sim(self, seed: int | None) -> None:
        if seed is not None:
            # MT1 picks the task variation with the env's generator before reset(seed) reseeds it.
            self._env.unwrapped.seed(seed)
        self._env.reset(seed=seed)

    def _sim_step(self, action: np.ndarray) -> tuple[float, bool, bool, float]:
        _, reward, _, _, info = self._env.step(action)
        success = bool(info["success"])
        return (float(success) if self._sparse else float(reward)), False, success, 1.0

    def _render(self) -> np.ndarray:
        return upright(render_frame(self._env))

    def _free(self) -> None:
        close_env(self._env)


@functools.lru_cache(maxsize=4)
def benchmark(kind: str, seed: int, env_name: str | None = None) -> metaworld.Benchmark:
    """metaworld.ML1(env_name, seed=seed) or metaworld.ML10(seed=seed), built once per process (ML10 takes ~20 s
    on a 2-core CPU, ML1 ~3 s: they step every env through 50 resets to draw the goal variations)."""
    if kind == "ML1":
        return metaworld.ML1(env_name, seed=seed)
    if kind == "ML10":
        return metaworld.ML10(seed=seed)
    raise ValueError(f"unknown Meta-World benchmark {kind!r}: expected ML1 or ML10")


def resolve(params: dict[str, Any]) -> metaworld.Task:
    """The metaworld Task of srl.tasks.MetaWorldTasks params {benchmark, split, env_name, variation, seed}:
    variation i = the i-th of the split's tasks of env_name, in the benchmark's order."""
    missing = {"benchmark", "split", "env_name", "variation", "seed"} - set(params)
    if missing:
        raise ValueError(f"Meta-World task parameters lack {sorted(missing)}; got {params}")
    kind, split, env_name = params["benchmark"], params["split"], params["env_name"]
    if split not in ("train", "test"):
        raise ValueError(f"unknown split {split!r}: expected train or test")
    bench = benchmark(kind, int(params["seed"]), env_name if kind == "ML1" else None)
    tasks = [t for t in (bench.train_tasks if split == "train" else bench.test_tasks) if t.env_name == env_name]
    if not tasks:
        raise ValueError(f"{env_name!r} is not a {split} env of {kind}")
    variation = int(params["variation"])
    if not 0 <= variation < len(tasks):
        raise ValueError(f"variation {variation} out of range: {kind} {split} has {len(tasks)} of {env_name}")
    return tasks[variation]


def default_params(name: str) -> dict[str, Any]:
    """Before any set_task: train task 0 of make_family(name, seed=0) (for ml10, variation 0 of its first train
    env, reach-v3)."""
    from srl.tasks import make_family

    return dict(make_family(name, seed=0).tasks("train")[0].params)


class MetaWorldTaskEnv(MetaWorldEnv):
    """`metaworld/ml1-<task>` / `metaworld/ml10`: one raw Meta-World v3 env set to a benchmark task (goal hidden
    from the state, as in ML1/ML10, and its marker sites from the pixels); set_task takes effect at the next reset()."""

    def __init__(self, task: TaskConfig, render: RenderConfig, seed: int) -> None:
        # Rendered as MetaWorldEnv: the task's camera (corner2), rotated upright, image_size square.
        self._camera, self._task_name = task.camera or "corner2", task.name
        self._image_size, self._fast = task.image_size, render.fast
        self._episode_frames = task.episode_frames
        self._sparse = task.reward_mode == "sparse"
        self._env_seed = seed
        self._pending: dict[str, Any] | None = default_params(task.name)
        # Build the default task's env class now (action space, GL context); its benchmark only at the first reset.
        self._env = self._build(metaworld.ALL_V3_ENVIRONMENTS[self._pending["env_name"]])
        # Stepping, rendering and closing are MetaWorldEnv's; the construction is not (a benchmark's env class).
        PixelEnv.__init__(self, self._env.action_space.shape[0], task.image_size, task.action_repeat,
                          task.episode_frames, seed)

    def _build(self, cls: type) -> gym.Env:
        env = cls(render_mode="rgb_array", camera_name=self._camera, width=self._image_size, height=self._image_size,
                  reward_function_version="v2")
        # SawyerXYZEnv raises once curr_path_length passes max_path_length (500): allow longer episodes.
        env.max_path_length = max(self._episode_frames, env.max_path_length)
        env.seed(self._env_seed)
        camera_id(env.model, self._camera, self._task_name, ids=False)
        place_camera(env.model, self._camera)
        # ML1/ML10 hide the goal from the state: hide its marker sites from the pixels too (objects still show).
        for i in range(env.model.nsite):
            if "goal" in (mujoco.mj_id2name(env.model, mujoco.mjtObj.mjOBJ_SITE, i) or ""):
                env.model.site_rgba[i, 3] = 0.0
        open_viewer(env, self._fast)
        return env

    def set_task(self, params: dict) -> None:
        """A srl.tasks.MetaWorldTasks task: {"benchmark": "ML1"|"ML10", "split", "env_name": "<task>-v3",
        "variation": i, "seed": s}; checked now, in effect from the next reset()."""
        resolve(params)
        self._pending = dict(params)

    def _reset_sim(self, seed: int | None) -> None:
        # The benchmark is built once per process (cached); where the task's env class differs from the current one
        # (ML10) the env is rebuilt and the old one's renderer freed.
        if self._pending is not None:
            task = resolve(self._pending)
            cls = metaworld.ALL_V3_ENVIRONMENTS[task.env_name]
            if type(self._env) is not cls:
                close_env(self._env)
                self._env = self._build(cls)
            self._env.set_task(task)
            self._pending = None
        if seed is not None:
            self._env_seed = seed
            self._env.seed(seed)
        self._env.reset()


def make(task: TaskConfig, render: RenderConfig, seed: int) -> PixelEnv:
    name = task.name.split("/", 1)[1]
    if name == "ml10" or name.startswith("ml1-"):
        return MetaWorldTaskEnv(task, render, seed)
    return MetaWorldEnv(task, render, seed)
