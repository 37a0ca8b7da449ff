"""Registry, names, frame stacking and the gridworld (no OpenGL needed)."""
import os
import subprocess
import sys

import numpy as np
import pytest

from srl.envs.rendering import setup_gl

setup_gl()  # dm_control and metaworld import mujoco, which reads MUJOCO_GL once

from srl.config import RenderConfig, TaskConfig  # noqa: E402
from srl.envs import UnknownTaskError, close_matches, make_env, task_names, task_preset
from srl.envs.gridworld import GridWorld, action_to_move  # noqa: E402


def grid(size=5, **kwargs):
    return GridWorld(size, episode_steps=kwargs.pop("episode_steps", 20), **kwargs)


def test_dmc_names_match_dm_control():
    from dm_control import suite

    # lqr's action bounds are ±1e10: a [-1, 1] action rescaled to them is not a control (cfgs/suites/dmc.yaml).
    want = {f"dmc/{d}_{t}".replace("dmc/ball_in_cup_", "dmc/cup_") for d, t in suite.ALL_TASKS if d != "lqr"}
    assert set(task_names("dmc")) == want


def test_metaworld_names_match_metaworld():
    import metaworld

    assert set(task_names("metaworld")) == {f"metaworld/{n[:-3]}" for n in metaworld.ALL_V3_ENVIRONMENTS}
    assert len(task_names("metaworld")) == 50


def test_gym_listed_ids_are_registered():
    import gymnasium as gym

    for name in task_names("gym"):
        assert name.split("/", 1)[1] in gym.registry


def test_walker_tasks_set_drqv2s_agent_defaults_and_the_command_line_still_wins():
    from pathlib import Path

    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from srl import cli

    cli.prepare_hydra(["train.py"])
    with initialize_config_dir(config_dir=str(Path(__file__).resolve().parents[1] / "cfgs"), version_base="1.3"):
        cfgs = {key: OmegaConf.to_object(compose("train", overrides=overrides)) for key, overrides in {
            "walker": ["task=dmc/walker_walk"], "drm": ["task=dmc/walker_run", "agent=drm"],
            "mine": ["task=dmc/walker_walk", "agent.batch_size=128", "agent.nstep=2"],
            "reacher": ["task=dmc/reacher_hard"]}.items()}
    got = {key: (c.agent.name, c.agent.batch_size, c.agent.nstep) for key, c in cfgs.items()}
    assert got == {"walker": ("drqv2", 512, 1), "drm": ("drm", 512, 1), "mine": ("drqv2", 128, 2),
                   "reacher": ("drqv2", 256, 3)}
    assert cfgs["walker"].task == TaskConfig(**task_preset("dmc/walker_walk"))
    assert "agent" not in task_preset("dmc/walker_walk")


def test_mujoco_gl_values_mujoco_does_not_know_or_that_contradict_render_backend_are_refused(monkeypatch):
    from srl.envs.rendering import RenderBackendError

    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)  # restored afterwards: setup_gl("egl") sets it
    monkeypatch.setenv("MUJOCO_GL", "foo")
    with pytest.raises(RenderBackendError, match="MUJOCO_GL=foo is not a backend mujoco knows"):
        setup_gl()
    monkeypatch.setenv("MUJOCO_GL", "egl")
    with pytest.raises(RenderBackendError, match="render.backend=osmesa asks for osmesa, but MUJOCO_GL=egl"):
        setup_gl("osmesa")
    assert setup_gl("egl") == setup_gl("auto") == "egl"
    monkeypatch.setenv("MUJOCO_GL", "glfw")
    for display in ("DISPLAY", "WAYLAND_DISPLAY"):
        monkeypatch.delenv(display, raising=False)
    with pytest.raises(RenderBackendError, match="needs a display, but neither DISPLAY nor WAYLAND_DISPLAY is set"):
        setup_gl()
    monkeypatch.setenv("DISPLAY", ":0")
    assert setup_gl() == "glfw"
    monkeypatch.setenv("MUJOCO_GL", "glx")  # mujoco's other windowed backend
    assert setup_gl() == "glx"


def test_mujoco_gl_is_read_as_mujoco_reads_it_and_a_broken_one_is_named(monkeypatch):
    from srl.envs import rendering

    monkeypatch.setenv("MUJOCO_GL", "EGL")  # mujoco lower-cases it
    monkeypatch.setenv("PYOPENGL_PLATFORM", "osmesa")  # stale: mujoco's EGL import would refuse it
    assert setup_gl() == "egl" and os.environ["PYOPENGL_PLATFORM"] == "egl"
    monkeypatch.setenv("MUJOCO_GL", "osmesa")
    monkeypatch.setitem(rendering.LIBRARIES, "osmesa", "libOSMesa-missing.so.8")
    monkeypatch.setattr(rendering, "_WORKS", set())
    with pytest.raises(rendering.RenderBackendError, match=r"MUJOCO_GL=osmesa is set, but osmesa cannot create a "
                                                           r"context here \(libOSMesa-missing.so.8: .*apt-get install "
                                                           r"libosmesa6\), or unset MUJOCO_GL"):
        setup_gl()


def test_presets():
    cup = task_preset("dmc/ball_in_cup_catch")
    assert cup["name"] == "dmc/cup_catch" and cup["difficulty"] == "easy"
    assert cup["num_train_frames"] == 1_100_000 and cup["stddev_duration"] == 100_000
    quad = TaskConfig(**task_preset("dmc/quadruped_run"))
    assert quad.camera == "2" and quad.num_train_frames == 3_100_000 and quad.stddev_duration == 500_000
    hum = TaskConfig(**task_preset("dmc/humanoid_run"))
    assert hum.num_train_frames == 30_100_000 and hum.stddev_duration == 2_000_000 and hum.stddev_final == 0.1
    mw = TaskConfig(**task_preset("metaworld/pick-place"))
    assert (mw.episode_steps, mw.discount, mw.camera, mw.reward_mode) == (250, 0.97, "corner2", "dense")
    assert TaskConfig(**task_preset("adroit/pen")).episode_steps == 200
    hammer = TaskConfig(**task_preset("adroit/hammer"))
    assert hammer.episode_steps == 100 and hammer.frame_stack == 1
    assert task_preset("gym/Ant-v5")["episode_frames"] == 1000  # unlisted id: gymnasium's time limit
    assert task_preset("gridworld/7")["episode_frames"] == 28
    # DrQ-v2's groups (its paper's appendix and cfgs/task): 9 easy, 11 medium in dm_control (+ reach_duplo), 3 hard.
    easy = {"cartpole_balance", "cartpole_balance_sparse", "cartpole_swingup", "cup_catch", "finger_spin",
            "hopper_stand", "pendulum_swingup", "walker_stand", "walker_walk"}
    medium = {"acrobot_swingup", "cartpole_swingup_sparse", "cheetah_run", "finger_turn_easy", "finger_turn_hard",
              "hopper_hop", "quadruped_run", "quadruped_walk", "reacher_easy", "reacher_hard", "walker_run"}
    hard = {"humanoid_stand", "humanoid_walk", "humanoid_run"}
    for names, difficulty in ((easy, "easy"), (medium, "medium"), (hard, "hard")):
        assert {n: task_preset(f"dmc/{n}")["difficulty"] for n in names} == dict.fromkeys(names, difficulty)


def test_a_named_difficulty_is_the_schedule_the_preset_holds():
    # DrQ-v2's groups (SPEC §1); a suite with a schedule of its own names none (config.yaml would record a wrong one).
    schedules = {"easy": (1_100_000, 100_000), "medium": (3_100_000, 500_000), "hard": (30_100_000, 2_000_000)}
    names = task_names(meta=True)
    assert {n.split("/")[0] for n in names} == {"dmc", "gym", "metaworld", "adroit", "gridworld"}
    for name in names:
        task = TaskConfig(**task_preset(name))
        schedule = (task.num_train_frames, task.stddev_duration)
        if task.suite in ("dmc", "gym"):
            assert schedule == schedules[task.difficulty], name
        else:
            assert task.difficulty == "" and schedule not in schedules.values(), name


def test_unknown_name_lists_close_matches():
    with pytest.raises(UnknownTaskError, match=r"dmc/walker_walk.*python -m srl.envs list"):
        task_preset("dmc/walker_wlak")
    with pytest.raises(UnknownTaskError, match="metaworld/pick-place"):
        TaskConfig(**task_preset("metaworld/pick_place"))
    with pytest.raises(UnknownTaskError):
        make_env(TaskConfig(name="gym/NoSuchEnv-v0"), RenderConfig(), 0)
    assert "dmc/cartpole_swingup" in close_matches("cartpole_swingup")


def test_list_command():
    out = subprocess.run([sys.executable, "-m", "srl.envs", "list", "adroit"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.split() == ["adroit/pen", "adroit/hammer", "adroit/door",
                                                          "adroit/relocate"]
    out = subprocess.run([sys.executable, "-m", "srl.envs", "list", "dmc"], capture_output=True, text=True)
    assert out.stdout.splitlines()[-1] == \
        "# meta-RL task families (meta.rollouts=N; README, Meta-RL): dmc/cheetah_vel, dmc/reacher_goal"


@pytest.mark.parametrize("action,move", [((0.0, 0.0), "stay"), ((0.29, -0.29), "stay"), ((0.5, 0.2), "right"),
                                         ((-0.5, 0.4), "left"), ((0.1, 0.9), "up"), ((0.3, -0.8), "down"),
                                         ((0.31, 0.0), "right")])
def test_gridworld_action_mapping(action, move):
    assert action_to_move(np.array(action)) == move


def test_gridworld_reward_goal_and_termination():
    env = grid(3, goals=[(0, 2)], start=(0, 0))
    env.reset(seed=0)
    right = np.array([1.0, 0.0], np.float32)
    _, r, term, trunc, info = env.step(right)
    assert (r, term, info["success"], env.pos) == (0.0, False, False, (0, 1))
    _, r, term, trunc, info = env.step(right)
    assert (r, term, trunc, info["success"], info["discount"]) == (1.0, True, False, True, 0.0)
    penalised = grid(3, goals=[(0, 2)], step_penalty=0.1, terminate_on_goal=False)
    penalised.reset(seed=0)
    assert penalised.step(right)[1] == pytest.approx(-0.1)
    assert penalised.step(right)[1:3] == (1.0, False)  # goal reached, no termination


def test_gridworld_frames_show_agent_not_goal():
    env = grid(5, goals=[(4, 4)])
    a, _ = env.reset(seed=0)
    assert a.shape == (3, 84, 84) and a.dtype == np.uint8
    env.set_task({"goal": (2, 2)})
    b, _ = env.reset(seed=0)
    assert np.array_equal(a, b)  # the goal is invisible
    c = env.step(np.array([0.0, -1.0], np.float32))[0]  # down
    assert not np.array_equal(b, c)
    env.step(np.array([0.0, 1.0], np.float32))  # back up: the frame returns to the start picture
    assert np.array_equal(env.step(np.zeros(2, np.float32))[0], a)


def test_gridworld_episode_length_and_seeded_goals():
    env = make_env(TaskConfig(**task_preset("gridworld/7")), RenderConfig(), seed=3)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (3, 84, 84)
    steps, trunc = 0, False
    while not trunc:
        _, _, term, trunc, _ = env.step(np.zeros(2, np.float32))
        steps += 1
        assert not term
    assert steps == 28
    env.close()
    goals = [grid(7, seed=5) for _ in range(2)]
    for g in goals:
        g.reset()  # unseeded first reset uses the constructor seed
    assert goals[0].goal == goals[1].goal
    drawn = set()
    for s in range(30):
        g = grid(7)
        g.reset(seed=s)
        drawn.add(g.goal)
    assert len(drawn) > 5 and (0, 0) not in drawn  # sampled from all cells but the start


def test_gridworld_repeats_each_move_action_repeat_times():
    env = make_env(TaskConfig(**{**task_preset("gridworld/7"), "action_repeat": 2}), RenderConfig(), seed=3)
    env.reset(seed=3)
    env.step(np.array([1.0, 0.0], np.float32))  # right, twice
    assert env.unwrapped.pos == (0, 2)
    steps, trunc = 1, False
    while not trunc:
        trunc = env.step(np.zeros(2, np.float32))[3]
        steps += 1
    assert steps == 14  # the 28 frames of gridworld/7 (frames = agent steps × action_repeat)
    env.close()


def test_gridworld_varibad_reward_mode():
    env = make_env(TaskConfig(**{**task_preset("gridworld/5"), "reward_mode": "varibad"}), RenderConfig(), seed=0)
    env.unwrapped.set_task({"goal": (0, 1)})
    env.reset(seed=0)
    rewards = [env.step(np.array([0.0, 0.0], np.float32))[1]]  # stay on the start cell
    for _ in range(3):  # onto the goal, then stay: it pays every step and the episode goes on
        _, r, term, _, info = env.step(np.array([1.0 if not rewards[1:] else 0.0, 0.0], np.float32))
        rewards.append(r)
        assert not term and info["success"]
    assert rewards == [pytest.approx(-0.1), 1.0, 1.0, 1.0]



@pytest.mark.parametrize("name, mode", [("dmc/walker_walk", "varibad"), ("dmc/walker_walk", "sparse"),
                                        ("gym/InvertedPendulum-v5", "sparse"), ("gridworld/5", "dense"),
                                        ("metaworld/reach", "varibad")])
def test_a_reward_mode_the_suites_envs_do_not_read_is_refused(name, mode):
    suite = name.split("/")[0]
    with pytest.raises(ValueError, match=f"task.reward_mode='{mode}' is invalid: it must be .* on {suite}"):
        TaskConfig(**{**task_preset(name), "reward_mode": mode})


def test_frame_stack_newest_last_and_first_repeated():
    env = make_env(TaskConfig(name="gridworld/5", reward_mode="sparse", frame_stack=3, episode_frames=10,
                              action_repeat=1), RenderConfig(), seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 84, 84) and env.frame_shape == (3, 84, 84)
    assert np.array_equal(obs[:3], obs[6:]) and np.array_equal(obs[3:6], obs[6:])
    nxt = env.step(np.array([1.0, 0.0], np.float32))[0]
    assert np.array_equal(nxt[3:6], obs[6:]) and not np.array_equal(nxt[6:], obs[6:])
    shown = env.unwrapped.render()
    assert np.array_equal(nxt[6:], shown.transpose(2, 0, 1))
    moved = env.step(np.array([1.0, 0.0], np.float32))[0]
    assert not np.array_equal(moved[6:], nxt[6:])
    assert np.array_equal(nxt[6:], shown.transpose(2, 0, 1))  # a frame kept (a video's) is not redrawn in place


def test_gridworld_bad_goal():
    with pytest.raises(ValueError, match="outside"):
        grid(3).set_task({"goal": (3, 0)})
