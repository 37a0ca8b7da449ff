"""Hydra multiruns end to end: joblib and submitit_local sweeps, srl.compare, resume after a kill, wandb offline."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd

from srl.checkpoint import load_checkpoint
from srl.compare import load_runs

ROOT = Path(__file__).resolve().parents[1]
# One intra-op thread per process: jobs run side by side on few cores, and torch's default pool oversubscribes.
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "1"}
TINY = ["num_train_frames=80", "agent.num_seed_frames=40", "agent.num_expl_steps=40", "agent.batch_size=16",
        "agent.hidden_dim=64", "task.image_size=36", "num_eval_episodes=1", "eval_every_frames=40",
        "save_video=false", "replay.save=false"]


def train(*args: str, timeout: int = 120) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "train.py", *args], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=timeout)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def run_dirs(sweep: Path) -> list[str]:
    return sorted(p.name for p in sweep.iterdir() if p.is_dir() and not p.name.startswith("."))


def run_names(sweep: Path) -> list[str]:
    """Run folders without the digest of their job's overrides that ends each name."""
    names = run_dirs(sweep)
    assert all(len(n.rsplit("_", 1)[1]) == 6 for n in names), names
    return [n.rsplit("_", 1)[0] for n in names]


def test_joblib_sweep_runs_in_parallel_and_compares(tmp_path):
    sweep = tmp_path / "sweep"
    proc = train("-m", "aux=none,srl", "seed=1", "task=gridworld/5", "hydra/launcher=joblib",
                 "hydra.launcher.n_jobs=2", *TINY, f"hydra.sweep.dir={sweep}")
    # One directory per job under the sweep: task, agent, aux and seed, then a digest of the job's overrides.
    assert run_names(sweep) == ["gridworld-5_drqv2_none_s1", "gridworld-5_drqv2_srl_s1"]
    # The two jobs share the console: every line whole and starting with its job's run folder.
    lines = proc.stdout.splitlines()
    assert {line.split("]")[0][1:] for line in lines} == set(run_dirs(sweep)), proc.stdout
    assert sum("] | eval  | F:        0 | S:       0 | E:     0 | R: " in line for line in lines) == 2, proc.stdout
    for name in run_dirs(sweep):
        assert {"config.yaml", "checkpoint.pt", "eval.csv", "train.csv"} <= {p.name for p in (sweep / name).iterdir()}

    # A few untrained evals all score 0, which leaves data-derived min-max bounds empty: give the task's own.
    proc = subprocess.run([sys.executable, "-m", "srl.compare", str(sweep), "--reps", "200",
                           "--bounds", "gridworld/5=0:1"], cwd=ROOT, env=ENV, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    out = sweep / "compare"
    assert {"summary.md", "summary.csv", "curves.png", "profiles.png"} <= {p.name for p in out.iterdir()}
    summary = (out / "summary.md").read_text()
    assert all(name in summary for name in run_dirs(sweep))


def test_submitit_local_sweep_over_a_task_list(tmp_path):
    sweep = tmp_path / "sweep"
    train("-m", "task=gridworld/3,gridworld/5", "aux=none", "hydra/launcher=submitit_local", *TINY,
          f"hydra.sweep.dir={sweep}")
    assert run_names(sweep) == ["gridworld-3_drqv2_none_s1", "gridworld-5_drqv2_none_s1"]
    assert list((sweep / ".submitit").glob("*/*_log.out")), "submitit keeps each job's logs under .submitit/"
    # srl.compare finds the two runs and skips the submitit folder.
    assert sorted(r.task for r in load_runs([sweep])) == ["gridworld/3", "gridworld/5"]


def test_a_grid_extended_later_resumes_its_runs_instead_of_starting_them_again(tmp_path):
    sweep = tmp_path / "sweep"
    train("-m", "aux=srl", "seed=1", "task=gridworld/5", *TINY, f"hydra.sweep.dir={sweep}")
    (first,) = run_dirs(sweep)
    extended = train("-m", "aux=none,srl", "seed=1", "task=gridworld/5", *TINY, f"hydra.sweep.dir={sweep}")
    # srl was job 0 and is job 1 now: its folder is named by its overrides, so it is found again, complete.
    assert run_names(sweep) == ["gridworld-5_drqv2_none_s1", "gridworld-5_drqv2_srl_s1"] and first in run_dirs(sweep)
    assert f"resumed from {sweep / first / 'checkpoint.pt'} at frame 80" in extended.stdout + extended.stderr
    assert len(load_runs([sweep])) == 2


def test_rerun_of_a_killed_sweep_job_resumes(tmp_path):
    """A requeued job reruns the same config into the same directory: it must continue, not restart."""
    sweep = tmp_path / "sweep"
    args = [sys.executable, "train.py", "-m", "aux=none", "task=gridworld/5",
            *[a for a in TINY if not a.startswith(("num_train_frames", "replay.save"))],
            "num_train_frames=300", "checkpoint_every_frames=20", f"hydra.sweep.dir={sweep}"]
    first = subprocess.Popen(args, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
    deadline = time.time() + 120
    while not list(sweep.glob("*/checkpoint.pt")) and first.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    (run,) = [sweep / name for name in run_dirs(sweep)]
    os.killpg(first.pid, signal.SIGKILL)  # what a preempted job gets once its grace period is over
    first.wait()
    killed_at = load_checkpoint(run / "checkpoint.pt")["frame"]
    assert 0 < killed_at < 300, "the first run must be killed part-way for this test to mean anything"

    proc = subprocess.run(args, cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert f"at frame {killed_at}" in proc.stderr + proc.stdout
    assert run_dirs(sweep) == [run.name]
    assert load_checkpoint(run / "checkpoint.pt")["frame"] >= 300
    train_log, evals = pd.read_csv(run / "train.csv"), pd.read_csv(run / "eval.csv")
    # Rows logged after the checkpoint by the killed process were dropped, so each episode appears once.
    assert train_log["episode"].tolist() == list(range(1, len(train_log) + 1))
    assert train_log["frame"].is_monotonic_increasing and evals["frame"].is_unique


def test_wandb_offline_without_network(tmp_path):
    run = tmp_path / "run"
    train("task=gridworld/5", "aux=none", *TINY, "wandb.mode=offline", f"hydra.run.dir={run}")
    (offline,) = (run / "wandb").glob("offline-run-*")
    # wandb 0.31 has no public reader for its binary run file; the group and tags are stored in it as text.
    record = next(offline.glob("run-*.wandb")).read_bytes()
    assert b"gridworld/5/none" in record and b"seed1" in record
