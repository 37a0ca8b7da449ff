"""Environment throughput in frames/s (simulator steps, one render per agent step), per GL backend, and for DMC
side by side with the reference loop (DrQ-v2's: dm_control's own physics.render once per agent step)."""
from __future__ import annotations

import contextlib
import json
import os
import statistics
import subprocess
import sys
import tempfile

TASKS = ("dmc/walker_walk", "metaworld/pick-place", "adroit/pen", "gridworld/7")

# Runs in a fresh interpreter: MUJOCO_GL has to be chosen before mujoco is imported.
_CHILD = """
import json, sys, time
import numpy as np
from srl.config import RenderConfig, TaskConfig
from srl.envs import make_env, task_preset
name, backend, fast, frames = sys.argv[1], sys.argv[2], sys.argv[3] == "1", int(sys.argv[4])
env = make_env(TaskConfig(**task_preset(name)), RenderConfig(backend=backend, fast=fast), seed=0)
rng = np.random.default_rng(0)
actions = rng.uniform(-1, 1, (64,) + env.action_space.shape).astype(np.float32)
env.reset(seed=0)
env.step(actions[0])  # warm-up: first-render costs (shader compile) are not throughput
done, start, step = 0, time.perf_counter(), 0
while done < frames:
    _, _, terminated, truncated, _ = env.step(actions[step % 64])
    done += env.unwrapped.action_repeat
    step += 1
    if terminated or truncated:
        env.reset()
print(json.dumps(done / (time.perf_counter() - start)))
env.close()
"""


# One loop per process (dm_control tracks which GL context it made current, so a context made current behind its
# back, as another env's renderer does, makes physics.render draw into the wrong one). The parent runs the loops
# in turn, so each round's ratios pair moments seconds apart (the machine's speed drifts). The reference steps
# dm_control action_repeat times, renders with physics.render (a new scene per call, the model's 640x480 buffer)
# and stacks transposed frames by concatenation, as DrQ-v2's wrappers do.
_LOOP = """
import collections, sys, time
import numpy as np
from dm_control import suite
from srl.config import RenderConfig, TaskConfig
from srl.envs import make_env, task_preset
from srl.envs.dmc import split_name
name, backend, loop = sys.argv[1], sys.argv[2], sys.argv[3]
task = TaskConfig(**task_preset(name))
camera, size, repeat = int(task.camera or 0), task.image_size, task.action_repeat
if loop == "reference":
    env = suite.load(*split_name(name.split("/", 1)[1]), task_kwargs={"random": 0})
    spec = env.action_spec()
    low, high, shape = spec.minimum, spec.maximum, spec.shape
    stack = collections.deque(maxlen=task.frame_stack)

    def reset():
        env.reset()
        frame = env.physics.render(size, size, camera_id=camera).transpose(2, 0, 1).copy()
        stack.extend([frame] * task.frame_stack)

    def step(action):
        for _ in range(repeat):
            time_step = env.step(low + (action + 1.0) * 0.5 * (high - low))
        stack.append(env.physics.render(size, size, camera_id=camera).transpose(2, 0, 1).copy())
        np.concatenate(stack, axis=0)
        return time_step.last()
else:
    env = make_env(task, RenderConfig(backend=backend, fast=loop == "fast"), seed=0)
    shape = env.action_space.shape

    def reset():
        env.reset()

    def step(action):
        terminated, truncated = env.step(action)[2:4]
        return terminated or truncated
actions = np.random.default_rng(0).uniform(-1, 1, (64, *shape)).astype(np.float32)
reset()
step(actions[0])  # warm-up: first-render costs (shader compile) are not throughput
print("ready", flush=True)
i = 0
for line in sys.stdin:  # one line per round: the frames to run; the answer is frames/s
    frames, start = int(line), time.perf_counter()
    for _ in range(frames // repeat):
        if step(actions[i % 64]):
            reset()
        i += 1
    print(frames // repeat * repeat / (time.perf_counter() - start), flush=True)
"""
LOOPS = ("reference", "standard", "fast")


def _child_env(backend: str) -> dict[str, str]:
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [root, env.get("PYTHONPATH")]))
    return env


def env_fps(task_name: str, backend: str, fast: bool, steps: int) -> float:
    """Frames/s of `task_name` over about `steps` simulator steps, in a subprocess using `backend`."""
    out = subprocess.run([sys.executable, "-c", _CHILD, task_name, backend, str(int(fast)), str(steps)],
                         capture_output=True, text=True, env=_child_env(backend), check=False)
    if out.returncode != 0:
        raise RuntimeError(f"benchmark of {task_name} with {backend} failed:\n{out.stderr[-2000:]}")
    return float(json.loads(out.stdout.strip().splitlines()[-1]))


def env_fps_vs_reference(task_name: str, backend: str, frames: int, rounds: int = 6) -> dict[str, list[float]]:
    """Frames/s per round of the reference loop and of srl's env (standard, render.fast) on a DMC task: `rounds`
    rounds of `frames` simulator steps each, the three loops in turn, each in its own subprocess using `backend`."""
    with tempfile.TemporaryDirectory() as tmp:
        errors = {loop: open(os.path.join(tmp, loop), "w+") for loop in LOOPS}
        procs = {loop: subprocess.Popen([sys.executable, "-c", _LOOP, task_name, backend, loop], text=True,
                                        stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=errors[loop],
                                        env=_child_env(backend)) for loop in LOOPS}

        def answer(loop: str) -> str:
            line = procs[loop].stdout.readline()
            if not line:
                procs[loop].wait()
                errors[loop].seek(0)
                raise RuntimeError(f"benchmark of {task_name} ({loop} loop) with {backend} failed:\n"
                                   f"{errors[loop].read()[-2000:]}")
            return line

        try:
            for loop in LOOPS:
                answer(loop)  # "ready": all three built and warmed up before any round
            fps: dict[str, list[float]] = {loop: [] for loop in LOOPS}
            for r in range(rounds):
                for loop in LOOPS[r % 3:] + LOOPS[:r % 3]:  # each loop runs first in a third of the rounds
                    procs[loop].stdin.write(f"{frames}\n")
                    procs[loop].stdin.flush()
                    fps[loop].append(float(answer(loop)))
        finally:
            for loop in LOOPS:
                with contextlib.suppress(BrokenPipeError):  # a child that died already
                    procs[loop].stdin.close()
                try:
                    procs[loop].wait(timeout=30)
                except subprocess.TimeoutExpired:
                    procs[loop].kill()
                errors[loop].close()
    return fps


def paired_ratio(fps: dict[str, list[float]], name: str) -> float:
    """The median over rounds of `name`'s frames/s over the reference's in the same round."""
    return statistics.median(a / b for a, b in zip(fps[name], fps["reference"]))


def main() -> None:
    """`python -m srl.envs.bench`: frames/s of one task per suite under each GL backend, standard and fast."""
    import argparse

    argparse.ArgumentParser(prog="python -m srl.envs.bench", description=f"{main.__doc__.split(': ', 1)[1]} "
                            f"Tasks: {', '.join(TASKS)}. No options; a few minutes on a 2-core CPU.").parse_args()
    columns = [(b, f) for b in ("egl", "osmesa") for f in (False, True)]
    print(f"{'task':24s}" + "".join(f"{b + (' fast' if f else ''):>14s}" for b, f in columns) + "   (frames/s)")
    for task in TASKS:
        steps = 20_000 if task.startswith("gridworld") else 400
        row = [env_fps(task, b, f, steps) for b, f in columns]
        print(f"{task:24s}" + "".join(f"{fps:14.0f}" for fps in row), flush=True)


if __name__ == "__main__":
    main()
