"""Memory soak: train for a while and report the child's RSS; growth after the replay is full should be < 5%.

    python scripts/soak.py --minutes 60 [--interval 30] [--capacity 2000] [--workdir DIR] [overrides ...]

The child is train.py on the cheap gridworld (CPU, small batch) with a replay small enough to fill in the first
minutes; its RSS is VmRSS of /proc/<pid>/status (psutil is not needed). The baseline is the RSS once the replay
is full (train.csv's buffer_size at capacity, episodes evicted as they arrive) and its ring has wrapped: the ring
has capacity + max(capacity // 50, 1000) slots from np.empty (srl/replay.py), whose pages are touched only as the
head first passes them, so before the wrap RSS still grows by design (~3 KiB a frame at 32x32). The growth from
the baseline is reported at every sample and at the end. Exit status 1 when the final growth is 5% or more.
"""
from __future__ import annotations

import argparse
import csv
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHEAP = ["task=gridworld/5", "task.image_size=32", "agent.batch_size=16", "agent.num_seed_frames=100",
         "agent.num_expl_steps=50", "num_eval_episodes=1", "eval_every_frames=2000",
         "checkpoint_every_frames=1000", "aux=none", "save_video=false", "device=cpu", "num_train_frames=10000000"]
TARGET_GROWTH = 0.05


def rss_mib(pid: int) -> float | None:
    """VmRSS of a live process in MiB, or None once it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024  # kB
    except (FileNotFoundError, ProcessLookupError):
        return None
    return None


def buffer_history(run_dir: Path) -> list[tuple[int, int]]:
    """(frame, buffer_size) of every train.csv row so far."""
    path = run_dir / "train.csv"
    if not path.exists():
        return []
    try:
        with open(path, newline="") as f:
            return [(int(r["frame"]), int(r["buffer_size"])) for r in csv.DictReader(f)]
    except (csv.Error, KeyError, ValueError):  # a row being written
        return []


def replay_full(history: list[tuple[int, int]], capacity: int, episode_steps: int = 20) -> bool:
    """Full and wrapped: within one episode of capacity (or no longer growing), every ring slot written once."""
    sizes = [size for _, size in history]
    num_slots = capacity + max(capacity // 50, 1000)  # as ReplayBuffer sizes its ring
    if not sizes or history[-1][0] < num_slots:  # each frame takes one slot (each episode one more)
        return False
    if sizes[-1] > capacity - episode_steps:
        return True
    # The slot ring can bind before the transition count (short episodes): the size stops growing.
    recent = sizes[-50:]
    return len(sizes) > 100 and max(recent) <= max(sizes[:-50])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--minutes", type=float, default=60.0)
    parser.add_argument("--interval", type=float, default=30.0, help="seconds between RSS samples")
    parser.add_argument("--capacity", type=int, default=2000, help="replay capacity in transitions")
    parser.add_argument("--workdir", type=Path, default=None)
    parser.add_argument("overrides", nargs="*", help="extra train.py overrides")
    args = parser.parse_args()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="soak_"))
    run_dir = workdir / "run"
    shutil.rmtree(run_dir, ignore_errors=True)
    command = [sys.executable, str(ROOT / "train.py"), *CHEAP, f"replay.capacity={args.capacity}",
               *args.overrides, f"hydra.run.dir={run_dir}"]
    workdir.mkdir(parents=True, exist_ok=True)
    log = open(workdir / "train.log", "w")
    proc = subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    print(f"soak: {args.minutes:g} min, replay capacity {args.capacity}, child {proc.pid}, run in {run_dir}",
          flush=True)
    print(f"{'min':>6} {'frame':>8} {'buffer':>7} {'RSS MiB':>8}  growth since full", flush=True)
    start, baseline, samples = time.time(), None, []
    deadline = start + args.minutes * 60
    try:
        while time.time() < deadline and proc.poll() is None:
            time.sleep(min(args.interval, max(deadline - time.time(), 0)))
            rss = rss_mib(proc.pid)
            if rss is None:
                break
            history = buffer_history(run_dir)
            frame, size = history[-1] if history else (0, 0)
            if baseline is None and replay_full(history, args.capacity):
                baseline = rss
            growth = f"{(rss - baseline) / baseline:+.1%}" if baseline is not None else "(replay filling)"
            samples.append((time.time() - start, frame, rss))
            print(f"{(time.time() - start) / 60:6.1f} {frame:>8} {size:>7} {rss:8.1f}  {growth}", flush=True)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        log.close()
    if proc.returncode not in (None, 0, -signal.SIGTERM):
        print(f"train.py exited {proc.returncode}; see {workdir / 'train.log'}")
        return 1
    if baseline is None or not samples:
        print("the replay never filled: run longer or lower --capacity")
        return 1
    final = samples[-1][2]
    growth = (final - baseline) / baseline
    peak = max(rss for _, _, rss in samples)
    print(f"RSS when the replay was full {baseline:.1f} MiB, at the end {final:.1f} MiB (peak {peak:.1f}): "
          f"growth {growth:+.1%} (target < {TARGET_GROWTH:.0%})")
    return 0 if growth < TARGET_GROWTH else 1


if __name__ == "__main__":
    sys.exit(main())
