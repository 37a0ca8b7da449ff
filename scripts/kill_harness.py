"""Crash anywhere: SIGKILL train.py at random moments (some inside a checkpoint or replay write), resume, verify.

    python scripts/kill_harness.py [--kills 20] [--seed 0] [--frames 1200] [--workdir DIR] [--keep]

Each kill is followed by `python train.py resume=<run_dir>`. After every kill the files on disk are checked (the
newest checkpoint loads, every replay episode loads); after the last resume the run is finished and checked end to
end: train.csv episodes 1..N with frames strictly increasing, eval.csv frames unique and exactly at the expected
eval points, update.csv frames strictly increasing, the replay loads every file on disk without a warning, no
temporary files left over, checkpoint.pt loads at the final frame and `python eval.py checkpoint=... episodes=1`
exits 0. tests/test_reliability.py runs a short version through run_harness().
"""
from __future__ import annotations

import argparse
import csv
import ctypes
import os
import random
import re
import select
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

# The cheap gridworld of the issue, plus aux=none, no videos and a small MLP: the machine is shared, and none of
# these touch the crash paths (the same checkpoint, replay and log code runs).
CHEAP = ["task=gridworld/5", "task.image_size=32", "agent.batch_size=16", "agent.num_seed_frames=100",
         "agent.num_expl_steps=50", "checkpoint_every_frames=60", "eval_every_frames=200", "num_eval_episodes=1",
         "replay.capacity=5000", "aux=none", "save_video=false", "agent.hidden_dim=64"]
CHECKPOINT_TMP = "..checkpoint.pt.new.tmp"  # save_checkpoint's temporary file for trainer's .checkpoint.pt.new
CHECKPOINT_NEW = ".checkpoint.pt.new"  # complete, about to be rotated in as checkpoint.pt
# Kinds of kill moment. Event kinds kill as soon as the file appears, i.e. during the write (or the rotation).
KINDS = ("checkpoint-write", "replay-write", "random", "startup", "checkpoint-write", "replay-write",
         "checkpoint-rotate", "random", "checkpoint-write", "replay-write")
EVENT_TIMEOUT_S = 240.0


class InotifyWatcher:
    """File creations and renames in a few directories, through Linux inotify (ctypes; no extra package)."""

    IN_MOVED_TO, IN_CREATE = 0x80, 0x100

    def __init__(self) -> None:
        self._libc = ctypes.CDLL(None, use_errno=True)
        self.fd = self._libc.inotify_init1(os.O_NONBLOCK | os.O_CLOEXEC)
        if self.fd < 0:
            raise OSError(ctypes.get_errno(), "inotify_init1 failed")
        self.watched: dict[int, Path] = {}

    def watch(self, directory: Path) -> None:
        if directory in self.watched.values() or not directory.is_dir():
            return
        wd = self._libc.inotify_add_watch(self.fd, str(directory).encode(), self.IN_CREATE | self.IN_MOVED_TO)
        if wd >= 0:
            self.watched[wd] = directory

    def events(self, timeout: float) -> list[Path]:
        """Paths created or renamed into a watched directory within `timeout` seconds (maybe none)."""
        ready, _, _ = select.select([self.fd], [], [], timeout)
        if not ready:
            return []
        try:
            data = os.read(self.fd, 1 << 16)
        except BlockingIOError:
            return []
        out, offset = [], 0
        while offset + 16 <= len(data):
            wd, _mask, _cookie, length = struct.unpack_from("iIII", data, offset)
            name = data[offset + 16: offset + 16 + length].rstrip(b"\0").decode(errors="replace")
            offset += 16 + length
            if wd in self.watched:
                out.append(self.watched[wd] / name)
        return out

    def close(self) -> None:
        os.close(self.fd)


@dataclass
class Kill:
    """One kill and what was found before and after it."""

    index: int
    kind: str
    resumed_from: str = ""  # what the killed attempt started from
    after_s: float = 0.0  # seconds after its launch
    frame_on_disk: int = 0  # last train.csv frame when killed
    mid_write: str = ""  # the temporary file still there after the kill, if any
    checkpoint_frame: int | None = None  # newest usable checkpoint right after the kill
    snapshot_problems: list[str] = field(default_factory=list)
    recovery: str = ""  # how the next attempt started
    recovered: bool = False

    def line(self) -> str:
        state = "ok  " if self.recovered else "FAIL"
        where = f" mid-write of {self.mid_write}" if self.mid_write else ""
        problems = f" PROBLEMS: {'; '.join(self.snapshot_problems)}" if self.snapshot_problems else ""
        return (f"{state} kill {self.index + 1:>2} [{self.kind:<17}] {self.after_s:5.1f}s after start "
                f"({self.resumed_from}), train.csv at frame {self.frame_on_disk}{where}; checkpoint at frame "
                f"{self.checkpoint_frame}; next start: {self.recovery}{problems}")


def train_command(run_dir: Path, frames: int, resume: bool, extra: list[str]) -> list[str]:
    if resume:
        return [sys.executable, str(ROOT / "train.py"), f"resume={run_dir}"]
    return [sys.executable, str(ROOT / "train.py"), *CHEAP, *extra, f"num_train_frames={frames}",
            f"hydra.run.dir={run_dir}"]


def launch(command: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log, "w") as f:  # the child keeps its own descriptor
        return subprocess.Popen(command, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, env=env)


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def last_frame(run_dir: Path) -> int:
    try:
        rows = read_rows(run_dir / "train.csv")
    except (OSError, csv.Error):  # replaced while reading (truncation on resume)
        return 0
    return int(float(rows[-1]["frame"])) if rows else 0


def replay_for(run_dir: Path):
    """A ReplayBuffer over <run>/replay with the run's shapes (built as the trainer builds it)."""
    from srl.config import config_from_yaml
    from srl.envs import make_env
    from srl.replay import ReplayBuffer

    cfg = config_from_yaml((run_dir / "config.yaml").read_text())
    env = make_env(cfg.task, cfg.render, 0)
    shape, action_dim = env.observation_space.shape, env.action_space.shape[0]
    env.close()
    return ReplayBuffer(cfg.replay.capacity, (3, *shape[1:]), action_dim, cfg.task.frame_stack, cfg.agent.nstep,
                        cfg.task.discount, save_dir=run_dir / "replay")


def check_replay(run_dir: Path) -> list[str]:
    """Every complete episode file on disk loads, with no warning (temporary files are not episodes)."""
    from srl.replay import _EPISODE_FILE

    if not (run_dir / "replay").is_dir():
        return []
    files = [p for p in (run_dir / "replay").iterdir() if _EPISODE_FILE.match(p.name)]
    stored = sum(int(_EPISODE_FILE.match(p.name)[2]) for p in files)
    replay = replay_for(run_dir)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = replay.load()
    problems = [f"replay warning: {w.message}" for w in caught]
    # More files than fit is legitimate only for one eviction a kill interrupted; the harness stays below capacity.
    if loaded != len(files) and stored <= replay.capacity:
        problems.append(f"replay loaded {loaded} of {len(files)} episode files")
    return problems


def newest_checkpoint(run_dir: Path) -> tuple[int | None, list[str]]:
    """(frame of the checkpoint a resume would use, problems): checkpoint.pt, else checkpoint.prev.pt."""
    from srl.checkpoint import CheckpointError, load_checkpoint

    problems = []
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        if (run_dir / name).exists():
            try:
                return int(load_checkpoint(run_dir / name)["frame"]), problems
            except CheckpointError as e:
                problems.append(f"{name} unusable: {e}")
    return None, problems


def wait_for_progress(proc: subprocess.Popen, run_dir: Path, frame: int, timeout: float) -> None:
    deadline = time.time() + timeout
    while proc.poll() is None and last_frame(run_dir) < frame and time.time() < deadline:
        time.sleep(0.25)


def wait_for_file(proc: subprocess.Popen, run_dir: Path, kind: str, min_frame: int, timeout: float) -> str:
    """Block until a write `kind` targets is in progress (its temporary file exists) once train.csv has reached
    `min_frame`; returns its name, or ''.

    The child is stopped (SIGSTOP) as soon as the event is read; if the file is already renamed away (small
    writes finish in a millisecond) or the run is not yet at `min_frame`, it is continued and the next write is
    waited for. So when this returns a name, the child is stopped inside that write and the caller's SIGKILL
    lands there. The frame is checked per event, not polled before watching: a short run can pass its last
    write between two polls.
    """
    watcher = InotifyWatcher()
    try:
        deadline = time.time() + timeout
        while proc.poll() is None and time.time() < deadline:
            watcher.watch(run_dir)
            watcher.watch(run_dir / "replay")  # created by the trainer after launch
            for path in watcher.events(0.2):
                wanted = {"checkpoint-write": path.name == CHECKPOINT_TMP,
                          "checkpoint-rotate": path.name == CHECKPOINT_NEW,
                          "replay-write": path.parent.name == "replay" and path.suffix == ".tmp"}[kind]
                if not wanted:
                    continue
                os.kill(proc.pid, signal.SIGSTOP)
                if (kind == "checkpoint-rotate" or path.exists()) and last_frame(run_dir) >= min_frame:
                    return path.name
                os.kill(proc.pid, signal.SIGCONT)
        return ""
    finally:
        watcher.close()


def leftover_temporaries(run_dir: Path) -> list[str]:
    names = [p.name for p in (run_dir / "replay").glob("*.tmp")] if (run_dir / "replay").is_dir() else []
    return names + [n for n in (CHECKPOINT_TMP, CHECKPOINT_NEW) if (run_dir / n).exists()]


def start_description(log: Path, expected_frame: int | None) -> tuple[str, bool]:
    """How an attempt started, read from its log: (description, whether it resumed where it should have)."""
    text = log.read_text(errors="replace")
    if "Traceback" in text:
        return "traceback: " + text[text.index("Traceback"):][-400:], False
    warned = [line for line in text.splitlines() if line.startswith("warning:")]
    match = re.search(r"resumed from (\S+) at frame (\d+)", text)
    if match:
        frame = int(match[2])
        ok = expected_frame is not None and frame == expected_frame and not warned
        return f"resumed from {Path(match[1]).name} at frame {frame}" + (f" WARNINGS {warned}" if warned else ""), ok
    if expected_frame is None and re.search(r"\| (train|eval) ", text):
        return "fresh start (no checkpoint yet)" + (f" WARNINGS {warned}" if warned else ""), not warned
    return "no sign of starting: " + text[-300:], False


def final_checks(run_dir: Path, frames: int, eval_every: int) -> list[str]:
    """End-to-end invariants of the finished run (gridworld: action_repeat 1, so frame == step)."""
    from srl.checkpoint import CheckpointError, load_checkpoint

    problems = []
    train = read_rows(run_dir / "train.csv")
    episodes = [int(r["episode"]) for r in train]
    if episodes != list(range(1, len(train) + 1)):
        gaps = sorted(set(range(1, max(episodes, default=0) + 1)) - set(episodes))
        repeats = sorted({e for e in episodes if episodes.count(e) > 1})
        problems.append(f"train.csv episodes are not 1..{len(train)} (missing {gaps[:10]}, repeated {repeats[:10]})")
    train_frames = [int(r["frame"]) for r in train]
    if any(b <= a for a, b in zip(train_frames, train_frames[1:])):
        problems.append("train.csv frames are not strictly increasing")
    update_frames = [int(float(r["frame"])) for r in read_rows(run_dir / "update.csv")]
    if any(b <= a for a, b in zip(update_frames, update_frames[1:])):
        problems.append("update.csv has repeated or out-of-order frames")
    # Expected eval points: frame 0, the first episode end at or past each multiple of eval_every, the last frame.
    expected, next_eval = [0], eval_every
    for row in train:
        if int(row["step"]) >= next_eval:
            expected.append(int(row["frame"]))
            next_eval = (int(row["step"]) // eval_every + 1) * eval_every
    if expected[-1] != frames:
        expected.append(frames)
    eval_frames = [int(r["frame"]) for r in read_rows(run_dir / "eval.csv")]
    if eval_frames != expected:
        problems.append(f"eval.csv frames {eval_frames} != expected {expected}")
    if read_rows(run_dir / "faults.csv"):
        problems.append("faults.csv has rows (no environment fault was injected)")
    problems += check_replay(run_dir)
    if leftover := leftover_temporaries(run_dir):
        problems.append(f"temporary files left: {leftover}")
    try:
        payload = load_checkpoint(run_dir / "checkpoint.pt")
        if payload["frame"] != frames or payload["episode"] != len(train):
            problems.append(f"checkpoint.pt at frame {payload['frame']} episode {payload['episode']}, expected "
                            f"{frames} and {len(train)}")
    except CheckpointError as e:
        problems.append(f"checkpoint.pt: {e}")
    result = subprocess.run([sys.executable, str(ROOT / "eval.py"), f"checkpoint={run_dir / 'checkpoint.pt'}",
                             "episodes=1"], cwd=ROOT, capture_output=True, text=True, timeout=300)
    if result.returncode != 0:
        problems.append(f"eval.py exited {result.returncode}: {result.stderr[-500:]}")
    return problems


def kill_schedule(kills: int, seed: int) -> list[str]:
    """Kinds of the kills: every kind in proportion; the first of a long run is early, before any checkpoint."""
    kinds = [KINDS[i % len(KINDS)] for i in range(kills)]
    if kills >= 4:
        kinds.remove("startup")
        random.Random(seed).shuffle(kinds)
        kinds.insert(0, "startup")
    return kinds


def run_harness(kills: int = 20, seed: int = 0, frames: int = 1200, workdir: Path | None = None,
                extra: list[str] = (), log=print) -> tuple[list[Kill], list[str], float]:
    """Kill and resume `kills` times, then finish the run; returns (kills, final problems, wall seconds)."""
    t0 = time.time()
    rng = random.Random(seed)
    workdir = Path(workdir or tempfile.mkdtemp(prefix="kill_harness_"))
    run_dir = workdir / "run"
    if run_dir.exists():
        shutil.rmtree(run_dir)
    eval_every = 200
    for arg in extra:  # keep the expected eval grid in step with an override
        if arg.startswith("eval_every_frames="):
            eval_every = int(arg.split("=", 1)[1])
    records: list[Kill] = []
    kinds = kill_schedule(kills, seed)
    expected_frame: int | None = None
    for i, kind in enumerate(kinds):
        resume = (run_dir / "config.yaml").exists()
        log_path = workdir / f"attempt_{i:02d}.log"
        before = set(leftover_temporaries(run_dir))
        proc = launch(train_command(run_dir, frames, resume, list(extra)), log_path)
        start = time.time()
        record = Kill(i, kind)
        # Progress targets spread the kills over the budget, leaving the last tenth for the final resume.
        target = int(frames * 0.9 * (i + rng.random()) / kills)
        if kind == "startup":
            time.sleep(rng.uniform(1.0, 6.0))
        elif kind == "random":
            wait_for_progress(proc, run_dir, target, EVENT_TIMEOUT_S)
            time.sleep(rng.uniform(0.0, 3.0))
        elif not wait_for_file(proc, run_dir, kind, target, EVENT_TIMEOUT_S):
            record.snapshot_problems.append(f"the {kind} never started; killed at the timeout")
        if proc.poll() is not None:
            record.snapshot_problems.append(f"train.py exited ({proc.returncode}) before the kill: "
                                            + log_path.read_text(errors='replace')[-400:])
        else:
            proc.send_signal(signal.SIGKILL)
        proc.wait()
        record.after_s = time.time() - start
        if i > 0:  # how this attempt started: the previous kill's recovery
            description, ok = start_description(log_path, expected_frame)
            if description.startswith("no sign of starting"):
                # Killed again before it could report how it started: the next attempt's start is checked instead.
                description, ok = "killed again before it reported (its resume is checked by the next start)", True
            prev = records[-1]
            prev.recovery, prev.recovered = description, ok and not prev.snapshot_problems
            log(prev.line())
        record.resumed_from = ("new run" if not resume else f"resumed at frame {expected_frame}"
                               if expected_frame is not None else "restart, no checkpoint yet")
        record.frame_on_disk = last_frame(run_dir)
        record.mid_write = ", ".join(sorted(set(leftover_temporaries(run_dir)) - before))
        if (run_dir / "config.yaml").exists():
            record.checkpoint_frame, problems = newest_checkpoint(run_dir)
            record.snapshot_problems += problems + check_replay(run_dir)
        expected_frame = record.checkpoint_frame
        records.append(record)
    # The final attempt runs to the end; its start is the last kill's recovery.
    log_path = workdir / "final.log"
    resume = (run_dir / "config.yaml").exists()
    proc = launch(train_command(run_dir, frames, resume, list(extra)), log_path)
    try:
        rc = proc.wait(timeout=3600)
    except subprocess.TimeoutExpired:
        proc.kill()
        rc = proc.wait()
    problems = [] if rc == 0 else [f"final train.py exited {rc}: {log_path.read_text(errors='replace')[-800:]}"]
    if records:
        description, ok = start_description(log_path, expected_frame)
        records[-1].recovery, records[-1].recovered = description, ok and not records[-1].snapshot_problems and rc == 0
        log(records[-1].line())
    if rc == 0:
        problems += final_checks(run_dir, frames, eval_every)
    return records, problems, time.time() - t0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--kills", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frames", type=int, default=1200, help="frame budget of the run (enough for the kills)")
    parser.add_argument("--workdir", type=Path, default=None, help="default: a new temporary directory")
    parser.add_argument("--keep", action="store_true", help="keep the work directory (the run and attempt logs)")
    parser.add_argument("overrides", nargs="*", help="extra train.py overrides, e.g. agent.hidden_dim=128")
    args = parser.parse_args()
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="kill_harness_"))
    workdir.mkdir(parents=True, exist_ok=True)
    print(f"kill harness: {args.kills} kills, seed {args.seed}, {args.frames} frames, in {workdir}", flush=True)
    records, problems, wall = run_harness(args.kills, args.seed, args.frames, workdir, args.overrides,
                                          log=lambda line: print(line, flush=True))
    recovered = sum(r.recovered for r in records)
    print(f"\n{recovered}/{len(records)} kills recovered; final run checks: "
          f"{'all passed' if not problems else 'FAILED'} ({wall:.0f} s wall)")
    for problem in problems:
        print(f"  - {problem}")
    if not args.keep and recovered == len(records) and not problems:
        shutil.rmtree(workdir, ignore_errors=True)
    else:
        print(f"run and logs kept in {workdir}")
    return 0 if recovered == len(records) and not problems else 1


if __name__ == "__main__":
    sys.exit(main())
