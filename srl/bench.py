"""python -m srl.bench [--quick] [--device auto|cpu|cuda] | fidelity | convs: update cost per (aux, precision,
batch), GFLOP/s against the measured matmul peak, env and end-to-end frames/s, replay bytes per transition, peak RSS
(and peak GPU memory on CUDA); or fp32 vs bf16 training returns; or each encoder convolution's forward and backward
rates, the floor they set under an update.

Each (aux, precision, batch) is timed in a fresh interpreter, so its peak RSS is its own and no configuration
inherits another's heap. Timings on a shared machine drift: compare rows of one run, not across runs. The cost of
each loss relative to aux=none ("vs none") comes from one more interpreter per precision that alternates updates
of every aux agent, so each ratio pairs updates run seconds apart, not minutes.
"""
from __future__ import annotations

import argparse
import csv
import functools
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable

import torch
from torch.utils.flop_counter import FlopCounterMode, conv_flop_count

from srl.agent import DrQV2Agent, emulated_bf16_warning, keep_freed_memory, resolve_device
from srl.config import AgentConfig, DynamicsConfig, ReplayConfig, TaskConfig
from srl.losses import REGISTRY
from srl.nets import Encoder, conv_relu

OBS_SHAPE, ACTION_DIM = (9, 84, 84), 6
ROOT = Path(__file__).resolve().parents[1]


def synthetic_batch(agent: DrQV2Agent, batch_size: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    b, t, t_obs = batch_size, agent.seq_len, agent.seq_obs
    batch = {"obs": torch.randint(0, 256, (b, *OBS_SHAPE), generator=g, dtype=torch.uint8),
             "next_obs": torch.randint(0, 256, (b, *OBS_SHAPE), generator=g, dtype=torch.uint8),
             "action": torch.rand(b, ACTION_DIM, generator=g) * 2 - 1,
             "reward": torch.rand(b, 1, generator=g), "discount": torch.full((b, 1), 0.97)}
    if t:
        batch.update(seq_action=torch.rand(b, t, ACTION_DIM, generator=g) * 2 - 1,
                     seq_reward=torch.rand(b, t, generator=g), seq_mask=torch.ones(b, t))
    if t_obs:
        batch["seq_next_obs"] = torch.randint(0, 256, (b, t_obs, *OBS_SHAPE), generator=g, dtype=torch.uint8)
    return batch


def synchronize(device: torch.device) -> None:
    """Wait for the device's queued work, so a wall-clock interval covers it (CUDA runs asynchronously)."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak(dtype: torch.dtype, device: str = "cpu", n: int = 2048, reps: int = 8, budget_s: float = 0.5) -> float:
    """Best GFLOP/s of a square matmul in `dtype`: the ceiling the update is compared against. Sizes double from 256
    up to n while the next one's matmul is predicted to take under budget_s: on an AVX2-only CPU one emulated 2048²
    bf16 matmul takes a minute."""
    dev = torch.device(device)
    best_rate, size = 0.0, 256
    while True:
        a, b = torch.randn(size, size, dtype=dtype, device=dev), torch.randn(size, size, dtype=dtype, device=dev)
        a @ b
        best = float("inf")
        for _ in range(reps):
            synchronize(dev)
            start = time.perf_counter()
            a @ b
            synchronize(dev)
            best = min(best, time.perf_counter() - start)
        best_rate = max(best_rate, 2 * size**3 / best / 1e9)
        if size >= n or 8 * best > budget_s:
            return best_rate
        size *= 2


def _fused_conv_flops(x_shape, w_shape, _bias, _padding, _stride, _dilation, _groups, *args, out_shape=None,
                      **kwargs) -> int:
    return conv_flop_count(x_shape, w_shape, out_shape, transposed=False)


# FlopCounterMode knows the aten convolutions; the encoder's fused conv+ReLU (srl.nets.conv_relu) is a mkldnn op.
_FLOP_FORMULAS = ({torch.ops.mkldnn._convolution_pointwise: _fused_conv_flops}
                  if hasattr(torch.ops.mkldnn, "_convolution_pointwise") else {})


def bench_agent(aux: str, precision: str, batch_size: int, device: str) -> tuple[DrQV2Agent, dict[str, torch.Tensor]]:
    """A fresh agent on `device` and its synthetic batch, already there (the bench times updates, not copies)."""
    torch.manual_seed(0)
    agent = DrQV2Agent(OBS_SHAPE, ACTION_DIM, AgentConfig(batch_size=batch_size), REGISTRY[aux][0](),
                       TaskConfig(name="dmc/bench"), DynamicsConfig(), torch.device(device), precision)
    return agent, {key: value.to(device) for key, value in synthetic_batch(agent, batch_size).items()}


def call_seconds(fn: Callable[[], object], reps: int, device: torch.device) -> list[float]:
    """Wall-clock seconds of each of `reps` calls of fn(), the device's queued work included."""
    times = []
    for _ in range(reps):
        synchronize(device)
        start = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return times


def time_updates(aux: str, precision: str, batch_size: int, updates: int, warmup: int,
                 compiled: bool = False, device: str = "cpu") -> dict:
    """Seconds per update (median and interquartile range), FLOPs per update, peak RSS and device memory."""
    agent, batch = bench_agent(aux, precision, batch_size, device)
    if compiled:
        agent.compile()
    dev = agent.device
    start = time.perf_counter()
    for _ in range(warmup):
        agent.update(batch, step=10**6)
    synchronize(dev)
    warmup_s = time.perf_counter() - start
    with FlopCounterMode(display=False, custom_mapping=_FLOP_FORMULAS) as counter:
        agent.update(batch, step=10**6)
    times = call_seconds(lambda: agent.update(batch, step=10**6), updates, dev)
    q = statistics.quantiles(times, n=4) if len(times) > 1 else [times[0]] * 3
    median = statistics.median(times)
    return {"aux": aux, "precision": precision, "batch": batch_size, "compiled": compiled, "warmup_s": warmup_s,
            "median_s": median, "iqr_s": q[2] - q[0],
            "min_s": min(times), "gflop": counter.get_total_flops() / 1e9,
            "gflops": counter.get_total_flops() / median / 1e9,
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "peak_device_mib": torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None}


def _conv_calls(x: torch.Tensor, conv: torch.nn.Conv2d) -> tuple[Callable[[], torch.Tensor], Callable[[], None]]:
    """forward() and backward() of one encoder conv + ReLU on x; backward reaches x only if x requires grad."""
    args = (conv.weight, conv.bias, conv.stride[0])  # fp32 parameters, cast to x's dtype as in the encoder
    y = conv_relu(x, *args)
    grad_y = torch.randn_like(y)
    inputs = [conv.weight, conv.bias, *([x] if x.requires_grad else [])]

    def forward() -> torch.Tensor:
        with torch.no_grad():
            return conv_relu(x, *args)

    def backward() -> None:
        for t in inputs:
            t.grad = None  # assigned, not accumulated: only the backward itself is timed
        y.backward(grad_y, inputs=inputs, retain_graph=True)

    return forward, backward


def conv_layers(precision: str, batch_size: int, rounds: int = 7, device: str = "cpu") -> tuple[list[dict], float]:
    """Each encoder conv + ReLU at the update's batch: best seconds over `rounds` and FLOPs of its forward and of
    its backward; and the share of an aux=none update that the convolutions take (median over rounds)."""
    dev = torch.device(device)
    agent, batch = bench_agent("none", precision, batch_size, device)
    x = batch["obs"].contiguous(memory_format=torch.channels_last)
    x = x.to(torch.bfloat16 if precision == "bf16" else torch.float32)
    rows, calls = [], []
    # The layers' own copy: the update steps the agent's weights in place, which the retained graphs saved.
    for i, conv in enumerate(Encoder(OBS_SHAPE[0]).to(dev).convs):
        x.requires_grad_(i > 0)
        forward, backward = _conv_calls(x, conv)
        calls.append((forward, backward))
        y = forward()
        flop = 2 * y.numel() * conv.weight[0].numel()  # a multiply-add per output element and input tap
        # The backward: weight and bias gradients, and the input's except for the first conv (its input is the image).
        rows.append({"layer": i, "in": list(x.shape[1:]), "out": list(y.shape[1:]), "forward_flop": flop,
                     "backward_flop": (2 if i else 1) * flop, "forward_s": float("inf"), "backward_s": float("inf")})
        x = y
    update = functools.partial(agent.update, batch, step=10**6)
    for fn in [update, *(f for pair in calls for f in pair)]:
        fn(), fn()  # warm-up: oneDNN builds its primitives on first use
    # Each round times every layer and then one update, back to back, and the share is the median over rounds: the
    # machine's speed drifts within minutes.
    shares = []
    for _ in range(rounds):
        convs = 0.0
        for row, (forward, backward) in zip(rows, calls, strict=True):
            (fwd,), (bwd,) = call_seconds(forward, 1, dev), call_seconds(backward, 1, dev)
            row["forward_s"], row["backward_s"] = min(row["forward_s"], fwd), min(row["backward_s"], bwd)
            convs += 2 * fwd + bwd  # an update encodes obs (forward and backward) and next_obs (forward only)
        shares.append(convs / call_seconds(update, 1, dev)[0])
    return rows, statistics.median(shares)


def print_conv_layers(precisions: list[str], batch_size: int, device: str) -> None:
    """The conv_layers table per precision; the floor its best times set under one update, and the share."""
    print("| layer | in → out (C, H, W) | precision | forward ms (best) | GFLOP/s | % of peak | backward ms (best) "
          "| GFLOP/s | % of peak |")
    print("|---|---|---|---|---|---|---|---|---|")
    summary = {}
    for precision in precisions:
        peak = matmul_peak(torch.bfloat16 if precision == "bf16" else torch.float32, device)
        rows, share = conv_layers(precision, batch_size, device=device)
        for r in rows:
            fwd, bwd = r["forward_flop"] / r["forward_s"] / 1e9, r["backward_flop"] / r["backward_s"] / 1e9
            print(f"| {r['layer']} | {r['in']} → {r['out']} | {precision} | {1e3 * r['forward_s']:.1f} | {fwd:.0f} | "
                  f"{100 * fwd / peak:.0f}% | {1e3 * r['backward_s']:.1f} | {bwd:.0f} | {100 * bwd / peak:.0f}% |")
        summary[precision] = sum(2 * r["forward_s"] + r["backward_s"] for r in rows), share, peak
    for precision, (floor, share, peak) in summary.items():
        print(f"{precision}, batch {batch_size}: one update's convolutions take {floor:.3f} s at their best and "
              f"{100 * share:.0f}% of an aux=none update (median over rounds); matmul peak {peak:.0f} GFLOP/s")


def time_interleaved(auxes: list[str], precision: str, batch_size: int, updates: int, warmup: int,
                     device: str = "cpu") -> dict:
    """Per aux: the median over rounds of its update time / aux=none's in the same round (one agent each)."""
    agents = {}
    for aux in auxes:
        agents[aux] = agent, batch = bench_agent(aux, precision, batch_size, device)
        for _ in range(warmup):
            agent.update(batch, step=10**6)
    dev = torch.device(device)
    ratios: dict[str, list[float]] = {aux: [] for aux in auxes}
    for _ in range(updates):
        seconds = {}
        for aux, (agent, batch) in agents.items():
            synchronize(dev)
            start = time.perf_counter()
            agent.update(batch, step=10**6)
            synchronize(dev)
            seconds[aux] = time.perf_counter() - start
        for aux in auxes:
            ratios[aux].append(seconds[aux] / seconds["none"])
    return {aux: statistics.median(r) for aux, r in ratios.items()}


_CHILD = """
import json, sys
from srl import bench
from srl.agent import keep_freed_memory
keep_freed_memory()
print(json.dumps(getattr(bench, sys.argv[1])(**json.loads(sys.argv[2]))))
"""


def isolated(function: str, **kwargs: Any) -> dict:
    """srl.bench.<function>(**kwargs) in a fresh interpreter (as training runs: glibc keeping freed memory)."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    out = subprocess.run([sys.executable, "-c", _CHILD, function, json.dumps(kwargs)], capture_output=True, text=True,
                         env=env)
    if out.returncode:
        sys.exit(f"srl.bench: {function}({json.dumps(kwargs)}) failed in its own interpreter:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _train(tmp: str, overrides: list[str]) -> tuple[list[dict], float]:
    """train.py's train.csv rows for `overrides` (no evaluation, video or saved replay), and its peak RSS in MiB."""
    cmd = [sys.executable, str(ROOT / "train.py"), "num_eval_episodes=0", "save_video=false", "replay.save=false",
           f"hydra.run.dir={tmp}/run", *overrides]
    with open(f"{tmp}/train.log", "w+") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        # wait4: this child's own peak RSS (RUSAGE_CHILDREN is the largest of every child waited for so far).
        _, status, usage = os.wait4(proc.pid, 0)
        if (code := os.waitstatus_to_exitcode(status)) != 0:
            log.seek(0)
            raise RuntimeError(f"{' '.join(cmd)} failed (exit {code}):\n{log.read()[-2000:]}")
    with open(f"{tmp}/run/train.csv", newline="") as f:
        return list(csv.DictReader(f)), usage.ru_maxrss / 1024


def end_to_end_fps(task: str, frames: int, batch_size: int, precision: str, episode_frames: int | None = None,
                   seed_frames: int = 1000, render_fast: bool = False, device: str = "cpu") -> tuple[float, float]:
    """(training frames/s after the seed phase, peak RSS MiB of the training process): env + replay + updates
    at one update per 2 agent steps, from the first episode end at or past the seed phase to the last one
    (episode_frames shortens episodes: train.csv has a row per episode)."""
    with tempfile.TemporaryDirectory() as tmp:
        overrides = [f"task={task}", "aux=none", f"num_train_frames={seed_frames + frames}",
                     f"agent.num_seed_frames={seed_frames}", f"agent.num_expl_steps={seed_frames // 2}",
                     f"agent.batch_size={batch_size}", f"precision={precision}",
                     f"render.fast={str(render_fast).lower()}", f"device={device}"]
        if episode_frames:
            overrides.append(f"task.episode_frames={episode_frames}")
        rows, rss = _train(tmp, overrides)
    ends = [(int(r["frame"]), float(r["total_time"])) for r in rows]
    start = next((end for end in ends if end[0] >= seed_frames), None)
    if start is None or ends[-1][0] == start[0]:
        raise RuntimeError(f"end-to-end run of {task}: fewer than two episode ends after the {seed_frames} seed "
                           f"frames ({len(ends)} episodes in {seed_frames + frames} frames); raise --e2e-frames.")
    # Wall time between two episode ends: updates, acting, env steps, resets and storing episodes, all of it.
    return (ends[-1][0] - start[0]) / (ends[-1][1] - start[1]), rss


def fidelity(task: str, frames: int, seeds: list[int], aux: str, overrides: list[str], last: int) -> None:
    """Train fp32 and bf16 side by side (same seeds, same frames); print each run's mean return over its last
    episodes. Same seed, same data only until the first update: the precisions then diverge like two seeds."""
    print(f"fidelity: {task}, aux={aux}, {frames} frames, seeds {seeds}, {' '.join(overrides)}")
    print(f"| precision | seed | mean return, last {last} episodes | wall s |")
    print("|---|---|---|---|")
    means: dict[str, list[float]] = {}
    for seed in seeds:
        for precision in ("fp32", "bf16"):
            with tempfile.TemporaryDirectory() as tmp:
                start = time.perf_counter()
                rows, _ = _train(tmp, [f"task={task}", f"aux={aux}", f"seed={seed}", f"num_train_frames={frames}",
                                       f"precision={precision}", *overrides])
                wall = time.perf_counter() - start
            value = statistics.mean(float(r["episode_reward"]) for r in rows[-last:])
            means.setdefault(precision, []).append(value)
            print(f"| {precision} | {seed} | {value:.3f} | {wall:.0f} |", flush=True)
    for precision, values in means.items():
        print(f"{precision}: mean over seeds {statistics.mean(values):.3f}")


def _checked(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    """Refuse unknown losses, precisions and tasks and non-positive sizes before any measurement (exit 2)."""
    from srl.envs.registry import UnknownTaskError, canonical

    for aux in getattr(args, "aux", "none").split(","):
        if aux not in REGISTRY:
            parser.error(f"--aux {aux}: not a loss; the losses are {', '.join(REGISTRY)}")
    for precision in getattr(args, "precision", "fp32").split(","):
        if precision not in ("fp32", "bf16"):
            parser.error(f"--precision {precision}: not fp32 or bf16")
    for key in ("batch", "updates", "frames", "last"):
        if getattr(args, key, 1) < 1:
            parser.error(f"--{key} {getattr(args, key)}: must be a positive integer")
    for key in ("warmup", "env_steps", "e2e_frames"):
        if getattr(args, key, 0) < 0:
            parser.error(f"--{key.replace('_', '-')} {getattr(args, key)}: must be zero or positive")
    for key in ("task", "env_task"):
        try:
            canonical(getattr(args, key, "gridworld/5"))
        except UnknownTaskError as e:
            parser.error(f"--{key.replace('_', '-')}: {e}")
    if not all(seed.isdigit() for seed in getattr(args, "seeds", "1").split(",")):
        parser.error(f"--seeds {args.seeds}: must be comma-separated integers, e.g. 1,2")
    return args


def _device(parser: argparse.ArgumentParser, name: str) -> str:
    if name == "cuda" and not torch.cuda.is_available():
        parser.error("--device cuda: this torch build sees no CUDA device (install a CUDA build of torch, or use "
                     "--device cpu)")
    return str(resolve_device(name))


def main() -> None:
    if sys.argv[1:2] == ["fidelity"]:
        parser = argparse.ArgumentParser(prog="python -m srl.bench fidelity", description=fidelity.__doc__)
        parser.add_argument("--task", default="gridworld/5")
        parser.add_argument("--frames", type=int, default=10_000)
        parser.add_argument("--seeds", default="1,2")
        parser.add_argument("--aux", default="none")
        parser.add_argument("--last", type=int, default=50, help="episodes averaged at the end of each run")
        parser.add_argument("overrides", nargs="*", default=["task.image_size=32", "agent.batch_size=64",
                                                              "agent.num_seed_frames=1000",
                                                              "agent.num_expl_steps=1000"],
                            help="train.py overrides (default: 32-pixel images, batch 64, 1000 seed frames)")
        args = _checked(parser, parser.parse_args(sys.argv[2:]))
        fidelity(args.task, args.frames, [int(s) for s in args.seeds.split(",")], args.aux, args.overrides,
                 args.last)
        return

    if sys.argv[1:2] == ["convs"]:
        parser = argparse.ArgumentParser(prog="python -m srl.bench convs", description=conv_layers.__doc__)
        parser.add_argument("--precision", default="fp32,bf16")
        parser.add_argument("--batch", type=int, default=256)
        parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto")
        args = _checked(parser, parser.parse_args(sys.argv[2:]))
        keep_freed_memory()
        print_conv_layers(args.precision.split(","), args.batch, _device(parser, args.device))
        return

    parser = argparse.ArgumentParser(prog="python -m srl.bench", description=__doc__)
    parser.add_argument("--quick", action="store_true",
                        help="fewer updates, env steps, short e2e (about 3 min on an idle 2-core CPU)")
    parser.add_argument("--aux", default="none,srl,dbc")
    parser.add_argument("--precision", default="fp32,bf16")
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--updates", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--compile", choices=("off", "on", "both"), default="off",
                        help="time the updates with torch.compile'd actor and critic MLPs too (both: eager, then "
                             "compiled, each in its own interpreter)")
    parser.add_argument("--env-task", default="dmc/walker_walk")
    parser.add_argument("--env-steps", type=int, default=300,
                        help="simulator frames per loop and round (a dm_control task: 6 rounds of the reference, "
                             "standard and render.fast loops); 0 skips the env benchmark (a machine without MuJoCo; "
                             "--env-task gridworld/7 for e2e)")
    parser.add_argument("--e2e-frames", type=int, default=2000, help="0 skips the end-to-end run")
    parser.add_argument("--e2e-render-fast", action=argparse.BooleanOptionalAction, default=True,
                        help="render.fast for the end-to-end run")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default="auto",
                        help="where the updates, the matmul peak and the end-to-end runs go (auto: cuda if any)")
    args = _checked(parser, parser.parse_args())
    device = _device(parser, args.device)
    episode_frames, seed_frames, e2e_precisions = None, 1000, args.precision.split(",")
    if args.quick:  # shorter everything, except what the command line set
        def default(name: str) -> bool:
            return getattr(args, name) == parser.get_default(name)

        args.updates = 4 if default("updates") else args.updates
        args.warmup = 1 if default("warmup") else args.warmup
        args.env_steps = min(args.env_steps, 100)
        # Short episodes: frames/s is logged once per episode. One precision, unless --precision names them.
        args.e2e_frames = 500 if default("e2e_frames") else args.e2e_frames
        episode_frames, seed_frames = 250, 500
        e2e_precisions = None if default("precision") else e2e_precisions

    from srl.envs.bench import env_fps, env_fps_vs_reference, paired_ratio
    from srl.envs.registry import canonical, task_names
    from srl.envs.rendering import setup_gl
    from srl.replay import ReplayBuffer, bytes_per_transition

    keep_freed_memory()
    where = torch.cuda.get_device_name() if device == "cuda" else f"{torch.get_num_threads()} CPU threads"
    print(f"torch {torch.__version__}, {where}")
    peaks = {"fp32": matmul_peak(torch.float32, device), "bf16": matmul_peak(torch.bfloat16, device)}
    print(f"matmul peak (up to 2048², this run): fp32 {peaks['fp32']:.0f} GFLOP/s, bf16 {peaks['bf16']:.0f} GFLOP/s")
    if slow := emulated_bf16_warning("bf16", torch.device(device)):
        print(f"note: {slow}")
    e2e_precisions = e2e_precisions or [max(peaks, key=peaks.get)]  # --quick: the faster matmul of this run
    compiles = {"off": [False], "on": [True], "both": [False, True]}[args.compile]
    precisions, auxes = args.precision.split(","), args.aux.split(",")
    rows = [isolated("time_updates", aux=aux, precision=precision, batch_size=args.batch, updates=args.updates,
                     warmup=args.warmup, compiled=compiled, device=device)
            for precision in precisions for aux in auxes for compiled in compiles]
    # "vs none": eager, interleaved with aux=none at the same precision; "vs eager": the same row uncompiled.
    overhead = {precision: isolated("time_interleaved", auxes=["none", *(a for a in auxes if a != "none")],
                                    precision=precision, batch_size=args.batch, updates=args.updates,
                                    warmup=args.warmup, device=device) for precision in precisions}
    eager = {(r["aux"], r["precision"]): r["median_s"] for r in rows if not r["compiled"]}
    print("\n| aux | precision | batch | compile | update s (median) | IQR s | vs none | vs eager | warm-up s "
          "| GFLOP/update | GFLOP/s | % of matmul peak | peak RSS MiB | peak device MiB |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        ratio = "–" if r["compiled"] else f"{overhead[r['precision']][r['aux']]:.2f}x"  # compiled: see vs eager
        eager_s = eager.get((r["aux"], r["precision"]))  # none with --compile on
        vs_eager = "–" if eager_s is None else f"{r['median_s'] / eager_s:.2f}x"
        device_mib = "–" if r["peak_device_mib"] is None else f"{r['peak_device_mib']:.0f}"
        print(f"| {r['aux']} | {r['precision']} | {r['batch']} | {'on' if r['compiled'] else 'off'} | "
              f"{r['median_s']:.3f} | {r['iqr_s']:.3f} | {ratio} | {vs_eager} | {r['warmup_s']:.1f} | "
              f"{r['gflop']:.1f} | {r['gflops']:.0f} | {100 * r['gflops'] / peaks[r['precision']]:.0f}% | "
              f"{r['peak_rss_mib']:.0f} | {device_mib} |")
    ring = ReplayBuffer(ReplayConfig().capacity, (3, 84, 84), 6, frame_stack=3, nstep=3, discount=0.99)
    print(f"\nreplay bytes per transition (84x84 RGB, 500-step episodes): {bytes_per_transition():,.0f} stored; "
          f"{ring.ring_nbytes / ring.capacity:,.0f} resident in a full ring of {ring.capacity:,} (its spare slots "
          f"for episode ends included)")
    if args.env_steps:
        backend = setup_gl("auto")  # env_fps needs a concrete backend (MUJOCO_GL has no "auto")
        if canonical(args.env_task) in task_names("dmc"):  # a dm_control task (not a meta-RL family): a reference
            fps = env_fps_vs_reference(args.env_task, backend, args.env_steps)
            print(f"env frames/s {args.env_task} {backend}, median of {len(fps['reference'])} rounds, side by side: "
                  f"reference (dm_control physics.render, DrQ-v2's loop) {statistics.median(fps['reference']):.0f}, "
                  f"render.fast=false {statistics.median(fps['standard']):.0f} "
                  f"({paired_ratio(fps, 'standard'):.2f}x), render.fast=true {statistics.median(fps['fast']):.0f} "
                  f"({paired_ratio(fps, 'fast'):.2f}x)")
        else:
            for fast in (False, True):
                fps = env_fps(args.env_task, backend, fast, args.env_steps)
                print(f"env frames/s {args.env_task} {backend} render.fast={str(fast).lower()}: {fps:.0f}")
    if args.e2e_frames:
        for precision in e2e_precisions:
            fps, rss = end_to_end_fps(args.env_task, args.e2e_frames, args.batch, precision, episode_frames,
                                      seed_frames, args.e2e_render_fast, device)
            print(f"end-to-end training frames/s {args.env_task} batch {args.batch} {precision} "
                  f"render.fast={str(args.e2e_render_fast).lower()}: {fps:.1f} "
                  f"(peak RSS of the training process {rss:.0f} MiB)")
    print(f"peak RSS of this process: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main()
