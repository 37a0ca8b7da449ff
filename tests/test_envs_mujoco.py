"""MuJoCo suites (dmc, metaworld, adroit, gym/*) and the GL backends; episodes are shortened to stay fast."""
import os
import re
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from srl.envs.rendering import setup_gl

setup_gl()  # before anything imports mujoco

from srl.config import RenderConfig, TaskConfig  # noqa: E402
from srl.envs import make_env, task_preset  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def task(name, **overrides):
    return TaskConfig(**{**task_preset(name), **overrides})


def run_episode(env, seed, actions):
    """Frames, rewards and infos of one episode under a fixed action sequence."""
    obs, _ = env.reset(seed=seed)
    frames, rewards, infos = [obs], [], []
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        frames.append(obs)
        rewards.append(reward)
        infos.append(info)
        if terminated or truncated:
            return frames, rewards, infos, terminated, truncated
    raise AssertionError("the episode did not end")


def check_episode(env, steps, stack, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    actions = rng.uniform(-1, 1, (steps + 5,) + env.action_space.shape).astype(np.float32)
    frames, rewards, infos, terminated, truncated = run_episode(env, 1, actions)
    space = env.action_space
    assert space.dtype == np.float32 and space.low.min() == -1 and space.high.max() == 1
    assert all(f.shape == (3 * stack, 84, 84) and f.dtype == np.uint8 for f in frames)
    assert len(rewards) == steps and truncated and not terminated
    defines_success = env.unwrapped.defines_success
    assert all(isinstance(i["success"], bool) if defines_success else "success" not in i for i in infos)
    assert frames[-1].std() > 5  # a real picture, not a blank buffer
    return frames, rewards, infos, actions


def test_dmc_episode_determinism_and_alias():
    a = make_env(task("dmc/cup_catch", episode_frames=20), RenderConfig(), seed=2)
    b = make_env(task("dmc/ball_in_cup_catch", episode_frames=20), RenderConfig(), seed=2)
    fa, ra, _, actions = check_episode(a, 10, 3)
    fb, rb = run_episode(b, 1, actions)[:2]
    assert all(np.array_equal(x, y) for x, y in zip(fa, fb)) and ra == rb
    assert not np.array_equal(fa[1], fa[-1])  # the scene moves
    a.close()
    b.close()


def test_dmc_fast_render_differs_but_keeps_shape():
    std = make_env(task("dmc/walker_walk", episode_frames=4), RenderConfig(), seed=0)
    fast = make_env(task("dmc/walker_walk", episode_frames=4), RenderConfig(fast=True), seed=0)
    a, b = std.reset(seed=0)[0], fast.reset(seed=0)[0]
    assert a.shape == b.shape and 0 < np.abs(a.astype(int) - b).mean() < 30
    std.close()
    fast.close()


def test_dmc_standard_frames_equal_dm_controls_own_render():
    # The env renders into a buffer of the image's size; dm_control's physics.render uses the model's 640x480.
    from dm_control import suite

    env = make_env(task("dmc/walker_walk", episode_frames=4, frame_stack=1), RenderConfig(), seed=0)
    env.reset(seed=0)
    obs = env.step(np.full(env.action_space.shape, 0.5, np.float32))[0]
    physics = suite.load("walker", "walk").physics
    assert physics.model.vis.global_.offwidth == 640
    physics.set_state(env.unwrapped._env.physics.get_state())
    physics.forward()
    np.testing.assert_array_equal(obs.transpose(1, 2, 0), physics.render(84, 84, camera_id=0))
    env.close()


def test_env_benchmark_times_the_reference_beside_srls_env():
    from srl.envs.bench import LOOPS, env_fps_vs_reference, paired_ratio

    fps = env_fps_vs_reference("dmc/walker_walk", os.environ["MUJOCO_GL"], frames=8, rounds=3)
    assert tuple(fps) == LOOPS == ("reference", "standard", "fast")
    assert all(len(rounds) == 3 and all(0 < x < float("inf") for x in rounds) for rounds in fps.values())
    # The median of per-round ratios (2, 1.5, 4), not the ratio of medians (3 / 2).
    assert paired_ratio({"reference": [1.0, 2.0, 10.0], "standard": [2.0, 3.0, 40.0]}, "standard") == 2.0
    with pytest.raises(RuntimeError, match="(?s)dmc/walker_nosuch .reference loop. with .*unknown task"):
        env_fps_vs_reference("dmc/walker_nosuch", os.environ["MUJOCO_GL"], frames=8, rounds=1)


def test_quadruped_runs_and_escape_shows_each_episodes_terrain():
    import mujoco

    run = make_env(task("dmc/quadruped_run", episode_frames=4), RenderConfig(), seed=0)
    check_episode(run, 2, 3)  # dm_control's quadruped calls np.in1d (gone in numpy 2.4)
    run.close()
    env = make_env(task("dmc/quadruped_escape", episode_frames=4, frame_stack=1), RenderConfig(), seed=0)
    obs = env.reset(seed=3)[0].transpose(1, 2, 0)  # new terrain
    unwrapped = env.unwrapped
    model, renderer = unwrapped._env.physics.model, unwrapped._renderer
    assert model.hfield_data.max() > 0
    renderer._gl_context.make_current()
    mujoco.mjr_uploadHField(model.ptr, renderer._mjr_context, 0)
    np.testing.assert_array_equal(obs, unwrapped._render())  # the episode's terrain was drawn already
    # dm_control's own render: no rangefinder cones either.
    np.testing.assert_array_equal(obs, unwrapped._env.physics.render(84, 84, camera_id=2))
    env.close()


def test_metaworld_episode_orientation_and_sparse_reward():
    env = make_env(task("metaworld/pick-place", episode_frames=12), RenderConfig(), seed=0)
    frames, rewards, infos, actions = check_episode(env, 6, 3)
    raw = env.unwrapped._env.render()
    assert np.array_equal(frames[-1][-3:], raw[::-1, ::-1].transpose(2, 0, 1))
    assert not np.array_equal(frames[-1][-3:], raw.transpose(2, 0, 1))
    # why a 180° rotation (not a vertical mirror): the camera's image-up axis points down in the world
    base = env.unwrapped._env.unwrapped
    assert base.data.cam("corner2").xmat.reshape(3, 3)[2, 1] < -0.5
    np.testing.assert_allclose(base.data.cam("corner2").xpos, (0.75, 0.075, 0.7))  # DrM's pose, not (1.3, -0.2, 1.1)
    assert all(r > 0 for r in rewards)  # v3 dense reward is shaped and positive
    again = make_env(task("metaworld/pick-place", episode_frames=12), RenderConfig(), seed=0)
    other = run_episode(again, 1, actions)[0]
    assert all(np.array_equal(x, y) for x, y in zip(frames, other))
    sparse = make_env(task("metaworld/pick-place", episode_frames=12, reward_mode="sparse"), RenderConfig(), seed=0)
    _, srewards, sinfos = run_episode(sparse, 1, actions)[:3]
    assert not any(i["success"] for i in sinfos) and srewards == [0.0] * len(srewards)  # no success yet
    for e in (env, again, sparse):
        e.close()


def test_metaworld_sparse_reward_counts_success_steps(monkeypatch):
    env = make_env(task("metaworld/reach", episode_frames=8, reward_mode="sparse"), RenderConfig(), seed=0)
    env.reset(seed=0)
    inner = env.unwrapped._env
    real_step = inner.step
    flags = iter([0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0])

    def fake_step(action):
        obs, reward, term, trunc, info = real_step(action)
        return obs, reward, term, trunc, {**info, "success": next(flags)}

    monkeypatch.setattr(inner, "step", fake_step)
    zero = np.zeros(4, np.float32)
    steps = [env.step(zero) for _ in range(4)]
    assert [s[1] for s in steps] == [1.0, 2.0, 0.0, 0.0]
    assert [s[4]["success"] for s in steps] == [True, True, False, False]
    assert steps[-1][3] and not steps[-2][3]
    env.close()


@pytest.mark.parametrize("name", ["coffee-push", "stick-pull", "box-close", "coffee-pull", "soccer"])
def test_metaworld_paper_tasks_construct(name):
    env = make_env(task(f"metaworld/{name}", episode_frames=4), RenderConfig(fast=True), seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 84, 84) and obs.std() > 5
    env.close()


@pytest.mark.parametrize("name,steps", [("pen", 200), ("hammer", 100)])
def test_adroit_presets_and_sparse(name, steps):
    assert task(f"adroit/{name}").episode_steps == steps
    env = make_env(task(f"adroit/{name}", episode_frames=8), RenderConfig(fast=True), seed=0)
    frames, dense, _, actions = check_episode(env, 4, 1)
    sparse = make_env(task(f"adroit/{name}", episode_frames=8, reward_mode="sparse"), RenderConfig(fast=True), seed=0)
    sframes, srewards = run_episode(sparse, 1, actions)[:2]
    assert all(np.array_equal(x, y) for x, y in zip(frames, sframes))
    assert srewards != dense
    env.close()
    sparse.close()


def test_each_env_draws_in_its_own_gl_context():
    """Gymnasium-MuJoCo envs beside other envs, and after one closes: their frames stay theirs (not another's or
    blank), as a process that evaluates one suite while training another, or rebuilds an env, needs."""
    pen = make_env(task("adroit/pen", episode_frames=8), RenderConfig(), seed=0)
    actions = np.random.default_rng(0).uniform(-1, 1, (10, *pen.action_space.shape)).astype(np.float32)
    alone = run_episode(pen, 1, actions)[0]
    others = [make_env(task(name, episode_frames=8), RenderConfig(), seed=1)
              for name in ("metaworld/reach", "dmc/walker_walk", "adroit/hammer")]
    for env in others:
        env.reset(seed=1)
    others.pop().close()
    beside = run_episode(pen, 1, actions)[0]
    assert all(np.array_equal(a, b) for a, b in zip(alone, beside))
    for env in [pen, *others]:
        env.close()


def test_gym_adapter_mujoco_builtin():
    env = make_env(task("gym/InvertedPendulum-v5", episode_frames=1000), RenderConfig(), seed=0)
    obs, _ = env.reset(seed=0)
    assert obs.shape == (9, 84, 84) and obs.std() > 5
    inner = env.unwrapped._env.action_space
    assert env.unwrapped.action_space.shape == inner.shape
    _, reward, terminated, truncated, info = env.step(np.ones(1, np.float32))
    assert reward > 0 and info["discount"] == (0.0 if terminated else 1.0)
    env.close()


def test_gym_adapter_rescales_and_refuses_discrete():
    from srl.envs.gym import GymEnv

    env = GymEnv(task("gym/Reacher-v5", episode_frames=4, action_repeat=1), RenderConfig(), 0)
    assert env._low.min() == -1 and env._high.max() == 1
    env.close()
    with pytest.raises(ValueError, match="Discrete action space"):
        make_env(TaskConfig(name="gym/CartPole-v1"), RenderConfig(), 0)


def _run(code, **env):
    full = {**os.environ, "PYTHONPATH": ROOT, **env}
    for key in ("MUJOCO_GL", "PYOPENGL_PLATFORM"):
        if key not in env:
            full.pop(key, None)
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=full,
                          cwd=ROOT, timeout=120)


SMOKE = """
    from srl.config import RenderConfig, TaskConfig
    from srl.envs import make_env, task_preset
    import numpy as np
    env = make_env(TaskConfig(**{**task_preset("dmc/cartpole_swingup"), "episode_frames": 4}), RenderConfig(), 0)
    obs, _ = env.reset(seed=0)
    obs = env.step(np.zeros(1, np.float32))[0]
    assert obs.shape == (9, 84, 84) and obs.std() > 5
    import os; print(os.environ["MUJOCO_GL"])
"""


# A Gymnasium-based suite, closed as train.py and eval.py close theirs: its closed contexts must not be freed again
# at exit (mujoco's OSMesa context did, after its module was torn down).
SMOKE_CLOSED = """
    from srl.config import RenderConfig, TaskConfig
    from srl.envs import make_env, task_preset
    env = make_env(TaskConfig(**{**task_preset("metaworld/reach"), "episode_frames": 4, "image_size": 32}),
                   RenderConfig(), 0)
    obs, _ = env.reset(seed=0)
    assert obs.std() > 5
    env.close()
    import os; print(os.environ["MUJOCO_GL"])
"""


@pytest.mark.parametrize("script", [SMOKE, SMOKE_CLOSED], ids=["dmc-unclosed", "metaworld-closed"])
@pytest.mark.parametrize("backend", ["egl", "osmesa"])
def test_backend_smoke_clean_exit(backend, script):
    # The dmc env is not closed on purpose: exit must still free GL contexts without a traceback.
    out = _run(script, MUJOCO_GL=backend)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == backend
    assert "Traceback" not in out.stderr and "Error" not in out.stderr, out.stderr


def test_auto_backend_probe_picks_one():
    out = _run("from srl.envs.rendering import setup_gl; import os; "
               "print(setup_gl(), os.environ['PYOPENGL_PLATFORM'])")
    assert out.returncode == 0 and out.stdout.split() == ["egl", "egl"], out.stderr


def test_missing_backends_give_clear_error():
    out = _run("""
        from srl.envs import rendering
        rendering.LIBRARIES.update(egl="libEGL-missing.so.1", osmesa="libOSMesa-missing.so.8")
        rendering.setup_gl("auto")
    """)
    assert out.returncode != 0
    for text in ("RenderBackendError", "egl", "osmesa", "libEGL-missing.so.1", "cannot open shared object",
                 "apt-get install libegl1 libgl1-mesa-dri", "apt-get install libosmesa6", "MUJOCO_GL=osmesa"):
        assert text in out.stderr, text


@pytest.mark.parametrize("name, camera, cameras", [
    ("dmc/cartpole_balance", "side", "fixed, lookatcart (by name or by id, 0 to 1)"),
    ("dmc/cartpole_balance", "9", "fixed, lookatcart (by name or by id, 0 to 1)"),
    ("metaworld/reach", "nope", "topview, corner, corner2, corner3, corner4, behindGripper, gripperPOV (by name)"),
    ("metaworld/reach", "2", "topview, corner, corner2"),  # Gymnasium would read an id as a name: the free camera
    ("adroit/door", "nope", "fixed, vil_camera (by name)"),
    ("gym/HalfCheetah-v5", "nosuchcam", "track (by name)"),
])
def test_a_camera_the_model_has_not_is_refused_with_its_cameras(name, camera, cameras):
    with pytest.raises(ValueError, match=rf"task.camera={camera} is not a camera of {name}: use one of "
                                         rf"{re.escape(cameras)}"):
        make_env(task(name, image_size=32, camera=camera), RenderConfig(), 0)


def test_a_gym_camera_is_rendered_from_and_suites_without_cameras_refuse_one():
    frames = [make_env(task("gym/HalfCheetah-v5", image_size=32, camera=camera), RenderConfig(fast=True), 0)
              .reset(seed=0)[0] for camera in ("", "track")]
    assert not np.array_equal(frames[0], frames[1])  # the model's camera, not the env's default free camera
    with pytest.raises(ValueError, match=r"task.camera=side: the model of gym/InvertedPendulum-v5 has no camera .*"
                                         r"leave task.camera empty"):
        make_env(task("gym/InvertedPendulum-v5", image_size=32, camera="side"), RenderConfig(), 0)
    with pytest.raises(ValueError, match="task.camera=side: gym/Pendulum-v1 is not a MuJoCo env"):
        make_env(task("gym/Pendulum-v1", image_size=32, camera="side"), RenderConfig(), 0)
    with pytest.raises(ValueError, match="task.camera='top' is invalid: it must be empty on gridworld"):
        task("gridworld/5", camera="top")


def test_a_dmc_camera_is_taken_by_name_or_id():
    frames = [make_env(task("dmc/cartpole_balance", image_size=32, camera=camera), RenderConfig(), 0).reset(seed=0)[0]
              for camera in ("lookatcart", "1", "0")]
    assert np.array_equal(frames[0], frames[1]) and not np.array_equal(frames[0], frames[2])
