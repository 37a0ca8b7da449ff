"""Meta-RL task envs: PixelEnv.set_task(params) turns an env into one srl.tasks task (from the next reset)."""
import functools
import gc
import pickle

import numpy as np
import pytest

from srl.envs.rendering import setup_gl

setup_gl()  # dm_control and metaworld import mujoco, which reads MUJOCO_GL once

from dm_control.utils import rewards  # noqa: E402

from srl.config import RenderConfig, TaskConfig  # noqa: E402
from srl.envs import UnknownTaskError, make_env, task_preset  # noqa: E402
from srl.envs.registry import canonical, meta_task_names, task_names  # noqa: E402
from srl.tasks import CheetahVelocity, make_family  # noqa: E402

MOVE = {"right": (1.0, 0.0), "left": (-1.0, 0.0), "up": (0.0, 1.0), "down": (0.0, -1.0), "stay": (0.0, 0.0)}


def small(name, **overrides):
    cfg = {**task_preset(name), "image_size": 32, **overrides}
    return make_env(TaskConfig(**cfg), RenderConfig(), seed=0)


def act(env, move):
    return env.step(np.array(MOVE[move], np.float32))


# ---------------------------------------------------------------------------------------------- gridworld


def snake(size):
    """Moves that visit every cell of a size×size grid from (0, 0), row by row."""
    moves = []
    for r in range(size):
        moves += ["right" if r % 2 == 0 else "left"] * (size - 1)
        if r < size - 1:
            moves.append("down")
    return moves


def test_gridworld_set_task_reward_exactly_at_goal():
    env = small("gridworld/5", episode_frames=100)
    family = make_family("gridworld/5")
    for task in family.tasks("train")[:3] + family.tasks("test")[:2]:
        goal = task.params["goal"]
        env.unwrapped.set_task(task.params)
        env.unwrapped.terminate_on_goal = False
        env.reset(seed=1)
        assert env.unwrapped.goal == goal
        visits = 0
        for move in snake(5):
            _, r, term, _, info = act(env, move)
            at_goal = env.unwrapped.pos == goal
            visits += at_goal
            assert r == (1.0 if at_goal else 0.0) and info["success"] == at_goal and not term
        assert visits == 1
        _, r, term, _, _ = act(env, "stay")  # without termination, staying on the goal pays again
        assert (r == 1.0) == (env.unwrapped.pos == goal)


def test_low_dim_states_are_the_grid_position_and_the_physics_state():
    env = small("gridworld/5")
    env.reset(seed=0)
    for move in ("right", "right", "down", "stay"):
        act(env, move)
    np.testing.assert_array_equal(env.unwrapped.state(), np.array([1, 2], np.float32) / 4)  # (row, col) / (N − 1)
    assert env.unwrapped.state().dtype == np.float32
    env.close()
    env = small("dmc/cheetah_vel", frame_stack=1)
    env.reset(seed=0)
    env.step(np.full(6, 0.5, np.float32))
    physics = env.unwrapped._env.physics
    want = np.concatenate([physics.data.qpos, physics.data.qvel, physics.data.act]).astype(np.float32)
    np.testing.assert_array_equal(env.unwrapped.state(), want)
    env.close()


def test_gridworld_set_task_next_reset_and_kept_across_resets():
    env = small("gridworld/5")
    env.unwrapped.set_task({"goal": (1, 2)})
    for seed in range(3):  # the goal stays (1, 2) for every later episode, whatever the reset seed
        env.reset(seed=seed)
        assert env.unwrapped.goal == (1, 2)
        assert act(env, "right")[1:3] == (0.0, False)
        assert act(env, "right")[1:3] == (0.0, False)  # (0, 2)
        if seed == 0:  # a new task mid-episode does not change this episode
            env.unwrapped.set_task({"goal": (0, 3)})
            assert act(env, "down")[1:3] == (1.0, True)  # (1, 2): default behaviour, the episode ends
            env.unwrapped.set_task({"goal": (1, 2)})
        else:
            assert act(env, "down")[1:3] == (1.0, True)
    with pytest.raises(ValueError, match="outside"):
        env.unwrapped.set_task({"goal": (5, 0)})
    with pytest.raises(ValueError, match="goal"):
        env.unwrapped.set_task({"velocity": 1.0})


def test_gridworld_default_still_terminates_and_samples_goals():
    env = small("gridworld/5")
    goals = set()
    for seed in range(10):
        env.reset(seed=seed)
        goals.add(env.unwrapped.goal)
    assert len(goals) > 3 and env.unwrapped.terminate_on_goal


# ---------------------------------------------------------------------------------------------- cheetah_vel


def test_cheetah_vel_reward_is_minus_speed_error():
    from dm_control import suite

    env = small("dmc/cheetah_vel", frame_stack=1)
    run = small("dmc/cheetah_run", frame_stack=1)
    assert env.observation_space.shape == run.observation_space.shape == (3, 32, 32)
    assert env.action_space.shape == run.action_space.shape
    run.close()
    pixel = env.unwrapped
    default = make_family("dmc/cheetah_vel", seed=0).tasks("train")[0].params["velocity"]
    assert pixel.velocity == pytest.approx(default)
    physics = pixel._env.physics
    twin = suite.load("cheetah", "run", task_kwargs={"random": 0})  # steps the same physics independently
    twin.reset()
    rng = np.random.default_rng(0)
    for target in (0.2, 3.2):
        before = pixel.velocity
        env.unwrapped.set_task({"velocity": target})
        assert pixel.velocity == before  # not before the next reset
        env.reset(seed=2)
        assert pixel.velocity == target
        for _ in range(10):
            action = rng.uniform(-1, 1, 6).astype(np.float32)
            with twin.physics.reset_context():
                twin.physics.set_state(physics.get_state())
            _, reward, _, _, _ = env.step(action)
            want, speeds = 0.0, []
            for _ in range(pixel.action_repeat):
                twin.step(action)
                speeds.append(twin.physics.named.data.sensordata["torso_subtreelinvel"][0])
                want += -abs(speeds[-1] - target)
            assert reward == pytest.approx(want, abs=1e-6)
            assert reward == pytest.approx(sum(CheetahVelocity.reward(v, target) for v in speeds))
        assert physics.speed() == pytest.approx(speeds[-1])
    # the same start (seeded reset) and actions give different rewards for different targets
    returns = []
    for target in (0.0, 2.0):
        env.unwrapped.set_task({"velocity": target})
        env.reset(seed=3)
        returns.append(sum(env.step(np.full(6, 0.5, np.float32))[1] for _ in range(5)))
    assert abs(returns[0] - returns[1]) > 1.0
    with pytest.raises(ValueError, match="velocity"):
        env.unwrapped.set_task({"goal": (0, 0)})
    env.close()


# ---------------------------------------------------------------------------------------------- reacher_goal


def test_reacher_goal_target_reward_and_hidden():
    env = small("dmc/reacher_goal", frame_stack=1)
    pixel = env.unwrapped
    physics = pixel._env.physics
    family = make_family("dmc/reacher_goal", seed=0)
    a_task, b_task = family.tasks("train")[0], family.tasks("test")[0]
    frames = []
    for task in (a_task, b_task):
        env.unwrapped.set_task(task.params)
        frame, _ = env.reset(seed=5)  # same seed: same random arm pose
        frames.append(frame)
        assert physics.named.model.geom_pos["target", :2] == pytest.approx(task.params["target"])
        assert physics.named.data.geom_xpos["target", :2] == pytest.approx(task.params["target"])
        np.testing.assert_allclose(np.hypot(*physics.named.data.geom_xpos["target", :2]), 0.15)
    assert not np.allclose(a_task.params["target"], b_task.params["target"], atol=0.05)
    assert np.array_equal(frames[0], frames[1])  # the target is not in the pixels
    physics.named.model.geom_rgba["target", 3] = 1.0  # sanity: at this size, a visible target would show
    assert not np.array_equal(pixel._frame(), frames[1])
    physics.named.model.geom_rgba["target", 3] = 0.0

    def pose(qpos):
        with physics.reset_context():
            physics.data.qpos[:] = qpos
            physics.data.qvel[:] = 0.0
        return physics.named.data.geom_xpos["finger", :2].copy()

    radii = physics.named.model.geom_size["target", 0] + physics.named.model.geom_size["finger", 0]
    assert radii == pytest.approx(0.05 + 0.01)  # reacher_easy's target size
    env.reset(seed=0)
    finger = pose([0.7, -1.1])
    env.unwrapped.set_task({"angle": 0.0, "target": tuple(finger)})  # the finger's spot at this pose
    env.reset(seed=0)
    assert physics.named.model.geom_pos["target", :2] == pytest.approx(finger)
    pose([0.7, -1.1])
    _, reward, _, _, info = env.step(np.zeros(2, np.float32))
    assert reward == pytest.approx(2.0) and info["success"]  # 1 per sim step, action repeat 2; on the target
    for qpos in ([0.7, -0.9], [0.7, -0.5], [2.5, 1.0]):  # near, on the edge, far
        pose(qpos)
        _, reward, _, _, _ = env.step(np.zeros(2, np.float32))
        dist = np.linalg.norm(physics.named.data.geom_xpos["finger", :2] - np.asarray(finger))
        assert reward == pytest.approx(2 * rewards.tolerance(dist, (0, radii)), abs=1e-6)
    pose([2.5, 1.0])
    _, reward, _, _, info = env.step(np.zeros(2, np.float32))
    assert reward == 0.0 and info["success"] is False
    with pytest.raises(ValueError, match="target"):
        env.unwrapped.set_task({"angle": 1.0})
    env.close()


# ---------------------------------------------------------------------------------------------- Meta-World


def test_metaworld_ml1_variations_and_ml10_switch():
    from srl.envs import metaworld as mw

    mw.benchmark.cache_clear()  # its misses are counted below, whatever earlier tests built
    env = small("metaworld/ml1-reach", frame_stack=2)
    pixel = env.unwrapped
    family = make_family("metaworld/ml1-reach", seed=0)
    targets, frames = [], []
    for task in (family.tasks("train")[0], family.tasks("train")[1], family.tasks("test")[0]):
        env.unwrapped.set_task(task.params)
        obs, _ = env.reset(seed=0)
        assert obs.shape == (6, 32, 32)
        rand_vec = pickle.loads(mw.resolve(task.params).data)["rand_vec"]
        np.testing.assert_allclose(pixel._env._target_pos, rand_vec[-3:])
        targets.append(pixel._env._target_pos.copy())
        frames.append(env.step(np.zeros(4, np.float32))[0])
    assert np.linalg.norm(targets[0] - targets[1]) > 1e-3 and np.linalg.norm(targets[0] - targets[2]) > 1e-3
    assert all(f.shape == (6, 32, 32) and f.dtype == np.uint8 for f in frames)
    with pytest.raises(ValueError, match="variation"):
        env.unwrapped.set_task({**family.tasks("train")[0].params, "variation": 50})
    env.close()

    # ML10: a different env class per task; the env is rebuilt at reset and the old one's renderer closed
    env = small("metaworld/ml10", frame_stack=1)
    pixel = env.unwrapped
    env.reset(seed=0)
    assert type(pixel._env).__name__ == "SawyerReachEnvV3"  # the default: ML10's first train env, variation 0
    old, closed = pixel._env, []
    old.close = functools.partial(lambda close: (closed.append(True), close()), old.close)  # a cycle: gc frees it
    ml10 = make_family("metaworld/ml10", seed=0)
    push = next(t for t in ml10.tasks("train") if t.params["env_name"] == "push-v3" and t.params["variation"] == 3)
    env.unwrapped.set_task(push.params)
    assert pixel._env is old  # not before the next reset
    env.reset(seed=0)
    assert closed and pixel._env is not old and type(pixel._env).__name__ == "SawyerPushEnvV3"
    np.testing.assert_allclose(pixel._env.data.cam("corner2").xpos, mw.CORNER2_POS)  # the rebuilt env's camera too
    del old
    gc.collect()  # the old env's render context, once collected, must not free the new env's framebuffers
    frame, _ = env.reset(seed=0)
    assert frame.mean() > 50  # not black
    rand_vec = pickle.loads(mw.resolve(push.params).data)["rand_vec"]
    np.testing.assert_allclose(pixel._env._target_pos[:2], rand_vec[-3:-1])  # push sets the goal's height itself
    assert frame.shape == (3, 32, 32) and env.step(np.zeros(4, np.float32))[0].shape == (3, 32, 32)
    test_task = ml10.tasks("test")[0]
    env.unwrapped.set_task(test_task.params)
    env.reset()
    assert type(pixel._env).__name__ == "SawyerDrawerOpenEnvV3"
    gc.collect()
    assert env.step(np.zeros(4, np.float32))[0].mean() > 50
    assert mw.benchmark.cache_info().misses <= 2  # ML1(reach) and ML10 built once each
    env.close()


# ---------------------------------------------------------------------------------------------- names


def test_registry_accepts_meta_names():
    names = meta_task_names()
    assert {"dmc/cheetah_vel", "dmc/reacher_goal", "metaworld/ml10"} <= set(names)
    assert {f"metaworld/ml1-{t.split('/')[1]}" for t in task_names("metaworld")} <= set(names)
    assert set(task_names(meta=True)) == set(task_names()) | set(names)
    assert "dmc/cheetah_vel" not in task_names("dmc")  # suite lists stay dm_control's / Meta-World's own
    for name in names + ["gridworld/7"]:
        assert canonical(name) == name
        TaskConfig(**task_preset(name))
        family = make_family(name)  # every env name is a family of srl.tasks
        assert family.tasks("train") and family.tasks("test")
    assert task_preset("dmc/reacher_goal")["num_train_frames"] == 1_100_000


def test_unknown_names_and_tasks_without_parameters():
    with pytest.raises(ValueError, match="unknown task family 'dmc/cheetah_speed'.*dmc/cheetah_vel"):
        make_family("dmc/cheetah_speed")
    with pytest.raises(UnknownTaskError, match=r"metaworld/ml1-pick-place.*python -m srl.envs list"):
        canonical("metaworld/ml1-pick_place")
    with pytest.raises(UnknownTaskError, match="dmc/cheetah_vel"):
        canonical("dmc/cheetah_vell")
    with pytest.raises(UnknownTaskError, match="metaworld/ml10"):
        canonical("metaworld/ml100")
    with pytest.raises(UnknownTaskError):
        canonical("metaworld/ml1-no-such-task")
    env = small("dmc/cartpole_balance")
    with pytest.raises(ValueError, match=r"task dmc/cartpole_balance has no task parameters.*metaworld/ml10"):
        env.unwrapped.set_task({"velocity": 1.0})
    env.close()


def test_metaworld_task_envs_hide_the_goal_marker():
    env = small("metaworld/ml1-pick-place")
    obs = env.reset(seed=0)[0][-3:]
    raw = env.unwrapped._env
    goal = raw.model.site("goal").id
    assert raw.model.site_rgba[goal, 3] == 0
    raw.model.site_rgba[goal, 3] = 1.0
    assert not np.array_equal(obs, env.unwrapped._render().transpose(2, 0, 1))  # where the marker would show
    env.close()
