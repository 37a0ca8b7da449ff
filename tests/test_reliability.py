"""Issue 8: crashes, torn files, full disks, NaNs, environment faults, bad input, foreign checkpoints.

Most tests drive an in-process Trainer on a tiny gridworld; only the kill harness and two bad-input cases
start subprocesses. What test_cli.py, test_checkpoint.py and test_replay.py already cover is not repeated.
"""
from __future__ import annotations

import csv
import importlib.util
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from hydra import compose, initialize_config_dir

from srl import cli
from srl.agent import NonFiniteError
from srl.checkpoint import CheckpointError, load_checkpoint
from srl.config import config_from_yaml
import srl.trainer as trainer_module
from srl.logger import CSVLog
from srl.replay import ReplayBuffer
from srl.signals import StopSignals, Stopped
from srl.trainer import Trainer

ROOT = Path(__file__).resolve().parents[1]
# No updates unless a test lowers num_seed_frames: checkpoint, replay and log paths only, in about a second.
TINY = ["task=gridworld/5", "task.image_size=32", "aux=none", "agent.batch_size=8", "agent.hidden_dim=32",
        "agent.feature_dim=16", "agent.num_seed_frames=10000", "agent.num_expl_steps=10000", "num_train_frames=150",
        "checkpoint_every_frames=40", "eval_every_frames=100", "num_eval_episodes=1", "replay.capacity=2000",
        "save_video=false"]


def composed(*overrides: str):
    """The composed DictConfig cli.train receives from Hydra."""
    cli.prepare_hydra(["train.py"])
    with initialize_config_dir(config_dir=str(ROOT / "cfgs"), version_base="1.3"):
        return compose("train", overrides=[*TINY, *overrides])


def config(run_dir: Path, *overrides: str):
    """(TrainConfig, YAML) as train.py would build them, composed in-process; config.yaml is written."""
    run_dir.mkdir(parents=True, exist_ok=True)
    train_cfg, text = cli.resolve_run(composed(*overrides), run_dir)
    (run_dir / "config.yaml").write_text(text)
    return train_cfg, text


def train(run_dir: Path, *overrides: str) -> Trainer:
    cfg, text = config(run_dir, *overrides)
    trainer = Trainer(cfg, run_dir, text)
    trainer.train()
    return trainer


def rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def frames(path: Path) -> list[int]:
    return [int(float(r["frame"])) for r in rows(path)]


def weights(payload: dict) -> dict[str, torch.Tensor]:
    return {f"{m}.{k}": v for m, sd in payload["agent"]["modules"].items() for k, v in sd.items()}


# ------------------------------------------------------------------------------------------------ crashes
def load_harness():
    spec = importlib.util.spec_from_file_location("kill_harness", ROOT / "scripts" / "kill_harness.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["kill_harness"] = module  # its dataclass resolves annotations through sys.modules
    spec.loader.exec_module(module)
    return module


def test_kill_harness_short(tmp_path):
    """Two SIGKILLs, inside a checkpoint write and inside a replay episode write, then resume and verify."""
    harness = load_harness()
    records, problems, _ = harness.run_harness(kills=2, seed=1, frames=160, workdir=tmp_path, log=print)
    assert [r.kind for r in records] == ["checkpoint-write", "replay-write"]
    assert all(r.recovered for r in records), "\n".join(r.line() for r in records)
    assert not problems, problems
    assert records[0].mid_write == harness.CHECKPOINT_TMP  # the kill did land inside the write
    assert records[1].mid_write.endswith(".tmp")


def test_restart_before_first_checkpoint_drops_stale_rows_and_episodes(tmp_path, monkeypatch):
    """A run that dies before its first checkpoint restarts from 0 without duplicating rows or keeping episodes."""
    run_dir = tmp_path / "r"

    def die(self):
        raise KeyboardInterrupt  # stands in for SIGKILL: nothing after this point runs

    monkeypatch.setattr(Trainer, "save", die)
    with pytest.raises(KeyboardInterrupt):
        train(run_dir)
    assert frames(run_dir / "eval.csv") == [0] and rows(run_dir / "train.csv")
    monkeypatch.undo()
    trainer = train(run_dir)
    train_rows = rows(run_dir / "train.csv")
    assert [int(r["episode"]) for r in train_rows] == list(range(1, len(train_rows) + 1))
    evals = frames(run_dir / "eval.csv")
    assert len(evals) == 3 and evals[0] == 0 and 100 <= evals[1] < 150 and evals[2] == 150
    assert len(list((run_dir / "replay").glob("*.npz"))) == len(train_rows) == trainer.episode


@pytest.mark.parametrize("torn", [False, True])
def test_a_run_whose_checkpoints_were_deleted_is_refused_not_restarted(tmp_path, torn):
    """Restarting from 0 would drop the logs and replay of a run that did checkpoint (e.g. rsync without *.pt)."""
    run_dir = tmp_path / "r"
    train(run_dir)
    for name in ("checkpoint.pt", "checkpoint.prev.pt"):
        (run_dir / name).unlink()
    if torn:  # a crash also tore train.csv's last row
        with open(run_dir / "train.csv", "ab") as f:
            f.write(b"\0" * 30)
    before = {p.name: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}
    with pytest.raises(CheckpointError, match="were moved or deleted. Restore them to resume"):
        train(run_dir)
    assert {p.name: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()} == before


def test_resuming_without_the_replay_warns_that_the_experiment_changes(tmp_path, capsys):
    run_dir = tmp_path / "r"
    train(run_dir)
    shutil.rmtree(run_dir / "replay")
    capsys.readouterr()
    train(run_dir)  # complete already: nothing runs, but the resume is reported
    assert "holds none of the episodes the checkpoint's replay had" in capsys.readouterr().err


def test_resuming_a_run_that_stores_no_replay_warns_that_the_experiment_changes(tmp_path, capsys):
    run_dir = tmp_path / "r"
    train(run_dir, "replay.save=false")
    assert not (run_dir / "replay").exists()
    capsys.readouterr()
    train(run_dir, "replay.save=false")
    assert "this run has replay.save=false, so its replay was not stored" in capsys.readouterr().err


def test_resume_drops_the_videos_of_evaluations_after_the_checkpoint(tmp_path):
    run_dir = tmp_path / "r"
    train(run_dir)
    last = frames(run_dir / "eval.csv")[-1]
    (run_dir / "videos").mkdir(exist_ok=True)
    for frame in (last, last + 50):  # the second from an evaluation the checkpoint did not see
        (run_dir / "videos" / f"eval_{frame}.mp4").write_bytes(b"mp4")
    train(run_dir)  # complete already: it resumes at the final checkpoint and stops
    assert (run_dir / "videos" / f"eval_{last}.mp4").exists()
    assert not (run_dir / "videos" / f"eval_{last + 50}.mp4").exists()


def test_resume_drops_episodes_stored_after_the_checkpoint(tmp_path, monkeypatch):
    """A run killed after a checkpoint resumes with the replay it had then, as with its logs: no experience that its
    frame count does not count."""
    run_dir = tmp_path / "r"
    save, saves = Trainer.save, []

    def save_twice_then_die(self):
        if len(saves) == 2:
            raise KeyboardInterrupt  # stands in for SIGKILL: nothing after this point runs
        saves.append(self.step)
        save(self)

    monkeypatch.setattr(Trainer, "save", save_twice_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(run_dir)
    payload = load_checkpoint(run_dir / "checkpoint.pt")
    assert len(list((run_dir / "replay").glob("*.npz"))) > payload["episode"]  # episodes stored after it
    monkeypatch.undo()
    cfg, text = config(run_dir)
    resumed = Trainer(cfg, run_dir, text)
    assert resumed.replay.num_episodes == len(list((run_dir / "replay").glob("*.npz"))) == payload["episode"]
    assert len(resumed.replay) == payload["step"]  # checkpoints come at episode ends: every step is stored
    resumed.train()
    train_rows = rows(run_dir / "train.csv")
    assert len(list((run_dir / "replay").glob("*.npz"))) == len(train_rows) == resumed.episode
    assert len(resumed.replay) == sum(int(r["episode_length"]) for r in train_rows)


def test_a_checkpoint_of_another_shape_in_a_run_directory_is_refused_with_the_fix(tmp_path):
    train(tmp_path / "a")
    cfg, text = config(tmp_path / "b", "task.image_size=16")
    shutil.copy(tmp_path / "a" / "checkpoint.pt", tmp_path / "b" / "checkpoint.pt")
    before = (tmp_path / "b" / "checkpoint.pt").read_bytes()
    with pytest.raises(CheckpointError, match="not made by this run .*start a new run directory"):
        Trainer(cfg, tmp_path / "b", text)
    assert (tmp_path / "b" / "checkpoint.pt").read_bytes() == before


def test_episodes_evicted_before_a_crash_are_deleted_on_resume(tmp_path):
    """Eviction deletes files after the new one is saved; a crash in between must not leave them forever."""
    frame = np.zeros((3, 4, 4), np.uint8)
    replay = ReplayBuffer(50, frame.shape, 2, 1, 1, 0.9, save_dir=tmp_path)
    for _ in range(3):
        replay.add_first(frame)
        for _ in range(20):
            replay.add(np.zeros(2), 0.0, 1.0, frame)
        replay.end_episode()
    orphan = tmp_path / "00000000_20.npz"  # evicted by the third episode: re-create it as a crash would leave it
    np.savez(orphan, frame=np.zeros((21, 3, 4, 4), np.uint8), action=np.zeros((20, 2), np.float32),
             reward=np.zeros(20, np.float32), discount=np.ones(20, np.float32))
    (tmp_path / "tmpabc.tmp").write_bytes(b"half an episode")
    resumed = ReplayBuffer(50, frame.shape, 2, 1, 1, 0.9, save_dir=tmp_path)
    resumed.remove_temporary_files()
    assert resumed.load() == 2
    resumed.delete_files_older_than_loaded()
    assert sorted(os.listdir(tmp_path)) == ["00000001_20.npz", "00000002_20.npz"]


# ------------------------------------------------------------------------------------------------ atomicity
def test_torn_latest_checkpoint_resumes_from_previous_and_keeps_it(tmp_path, capsys):
    run_dir = tmp_path / "r"
    train(run_dir)
    prev = load_checkpoint(run_dir / "checkpoint.prev.pt")
    data = (run_dir / "checkpoint.pt").read_bytes()
    (run_dir / "checkpoint.pt").write_bytes(data[: len(data) // 3])
    capsys.readouterr()
    cfg, text = config(run_dir)
    trainer = Trainer(cfg, run_dir, text)
    err = capsys.readouterr().err
    assert "warning" in err and str(run_dir / "checkpoint.pt") in err
    assert "corrupt, truncated or not a checkpoint" in err
    assert trainer.step == prev["step"] and trainer.episode == prev["episode"]
    trainer.start_time = 0
    trainer.save()  # the torn file is replaced; the good previous one is not overwritten by it
    assert load_checkpoint(run_dir / "checkpoint.prev.pt")["step"] == prev["step"]
    assert load_checkpoint(run_dir / "checkpoint.pt")["step"] == prev["step"]
    trainer.close()


# ------------------------------------------------------------------------------------------------ disk full
@pytest.mark.parametrize("writer", ["checkpoint", "replay"])
def test_write_error_stops_clearly_and_keeps_the_first_checkpoint(tmp_path, monkeypatch, capsys, writer):
    run_dir = tmp_path / "r"
    run_dir.mkdir()  # Hydra creates it before cli.train runs
    cfg = composed()
    saved = {}
    real_save = torch.save

    def save_once(obj, f, *args, **kwargs):
        if saved:
            if writer == "checkpoint":
                raise OSError(28, "No space left on device")
        else:
            saved.update(step=obj["step"], weights={k: v.clone() for k, v in weights(obj).items()})
        return real_save(obj, f, *args, **kwargs)

    real_episode_save = ReplayBuffer._save

    def episode_save(self, episode, index):
        if saved and writer == "replay":  # every episode write after the first checkpoint fails
            raise OSError(28, "No space left on device")
        return real_episode_save(self, episode, index)

    monkeypatch.setattr(torch, "save", save_once)
    monkeypatch.setattr(ReplayBuffer, "_save", episode_save)
    with pytest.raises(SystemExit) as exit_info:
        cli.train(cfg, run_dir)
    monkeypatch.undo()
    err = capsys.readouterr().err
    assert exit_info.value.code == 1
    assert "No space left on device" in err and "intact" in err and f"resume={run_dir}" in err
    assert "Traceback" not in err
    payload = load_checkpoint(run_dir / "checkpoint.pt")
    assert payload["step"] == saved["step"]
    assert all(torch.equal(v, saved["weights"][k]) for k, v in weights(payload).items())
    assert not (run_dir / "checkpoint.prev.pt").exists()
    assert not [p.name for p in run_dir.rglob("*.tmp")] + [p.name for p in run_dir.glob(".*.new")]


# ------------------------------------------------------------------------------------------------ non-finite
def poison(trainer: Trainer, bad_updates, where: str = "loss") -> None:
    """Make the critic loss (or, with a finite loss, an encoder gradient) NaN in the updates bad_updates(n) picks."""
    agent, count = trainer.agent, {"n": 0}
    real_update, real_heads = agent.update, agent.critic.heads

    def update(*args, **kwargs):
        count["n"] += 1
        return real_update(*args, **kwargs)

    def heads(z, action, context=None):
        q1, q2 = real_heads(z, action, context)
        return (q1 * float("nan"), q2) if where == "loss" and bad_updates(count["n"]) else (q1, q2)

    def gradient_hook(grad):
        return grad * float("nan") if where == "gradient" and bad_updates(count["n"]) else grad

    agent.update, agent.critic.heads = update, heads
    next(agent.encoder.parameters()).register_hook(gradient_hook)


@pytest.mark.parametrize("where", ["loss", "gradient"])
def test_persistent_nan_stops_after_ten_skips_and_keeps_last_good_checkpoint(tmp_path, where):
    run_dir = tmp_path / "r"
    cfg, text = config(run_dir, "agent.num_seed_frames=20", "agent.num_expl_steps=10", "num_train_frames=400",
                       "num_eval_episodes=0", "agent.update_every_steps=1")
    trainer = Trainer(cfg, run_dir, text)
    poison(trainer, lambda n: n > 60, where)
    with pytest.raises(NonFiniteError, match="10 consecutive updates") as error:
        trainer.train()
    assert str(run_dir / "checkpoint.pt") in str(error.value)
    assert trainer.agent.skipped_updates == 10
    payload = load_checkpoint(run_dir / "checkpoint.pt")
    assert payload["step"] >= 40 and payload["agent"]["skipped_updates"] < 10
    assert all(torch.isfinite(v).all() for v in weights(payload).values())
    # Skipped steps never reached the weights: no NaN got into the agent either.
    assert all(torch.isfinite(p).all() for m in trainer.agent.modules().values() for p in m.parameters())


def test_isolated_nan_updates_are_skipped_and_training_continues(tmp_path):
    run_dir = tmp_path / "r"
    cfg, text = config(run_dir, "agent.num_seed_frames=20", "agent.num_expl_steps=10", "num_train_frames=120",
                       "num_eval_episodes=0", "log_every_updates=1")
    trainer = Trainer(cfg, run_dir, text)
    poison(trainer, lambda n: n in (5, 6, 20))
    trainer.train()
    assert trainer.frame == 120 and trainer.agent.skipped_updates == 3
    assert max(float(r["skipped_updates"]) for r in rows(run_dir / "update.csv")) == 3
    assert load_checkpoint(run_dir / "checkpoint.pt")["agent"]["skipped_updates"] == 3


# ------------------------------------------------------------------------------------------------ env faults
class FaultyEnv:
    """Wraps an env; step() raises at the global step-call numbers in `fail_at`."""

    calls = 0

    def __init__(self, env, fail_at):
        self.env, self.fail_at = env, fail_at

    def step(self, action):
        FaultyEnv.calls += 1
        if self.fail_at(FaultyEnv.calls):
            raise RuntimeError(f"simulated physics blow-up at call {FaultyEnv.calls}")
        return self.env.step(action)

    def __getattr__(self, name):
        return getattr(self.env, name)


def faulty_make_env(monkeypatch, fail_at) -> None:
    real = trainer_module.make_env
    FaultyEnv.calls = 0
    monkeypatch.setattr(trainer_module, "make_env",
                        lambda task, render, seed: FaultyEnv(real(task, render, seed), fail_at))


def test_env_faults_discard_the_episode_rebuild_and_continue(tmp_path, monkeypatch):
    run_dir = tmp_path / "r"
    faulty_make_env(monkeypatch, lambda n: n in (30, 75, 76))
    trainer = train(run_dir, "num_eval_episodes=0")
    faults = rows(run_dir / "faults.csv")
    assert [int(r["faults"]) for r in faults] == [1, 2, 3] and "simulated physics" in faults[0]["error"]
    assert trainer.frame == 150
    train_rows = rows(run_dir / "train.csv")
    assert [int(r["episode"]) for r in train_rows] == list(range(1, len(train_rows) + 1))
    # Only completed episodes are stored: every transition in the replay belongs to a logged episode.
    assert len(trainer.replay) == sum(int(r["episode_length"]) for r in train_rows)
    assert 150 - len(trainer.replay) >= 3  # the partial episodes' steps are gone (and the one cut at the end)


def test_three_env_faults_in_a_row_stop_the_run(tmp_path, monkeypatch, capsys):
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    faulty_make_env(monkeypatch, lambda n: n >= 100)  # after the first checkpoint
    cfg = composed("num_eval_episodes=0")
    with pytest.raises(SystemExit) as exit_info:
        cli.train(cfg, run_dir)
    err = capsys.readouterr().err
    assert exit_info.value.code == 1 and "Traceback" not in err
    assert "failed 3 times in a row" in err and "simulated physics" in err
    assert len(rows(run_dir / "faults.csv")) == 3
    load_checkpoint(run_dir / "checkpoint.pt")


def test_intervals_shorter_than_action_repeat(tmp_path):
    """eval/checkpoint every 1 frame with action_repeat 2 must not divide by zero (0-step intervals)."""
    trainer = train(tmp_path / "r", "task.action_repeat=2", "eval_every_frames=1", "checkpoint_every_frames=1",
                    "num_train_frames=30")
    assert trainer.frame == 30 and (tmp_path / "r" / "checkpoint.pt").exists()


# ------------------------------------------------------------------------------------------------ bad input
def test_the_gridworld_needs_no_opengl(tmp_path, monkeypatch):
    import srl.envs as envs
    import srl.envs.rendering as rendering

    def no_gl(backend="auto"):
        raise rendering.RenderBackendError("no OpenGL on this machine")

    # make_env calls the name srl.envs imported; the module's own for anything that reaches it there.
    monkeypatch.setattr(rendering, "setup_gl", no_gl)
    monkeypatch.setattr(envs, "setup_gl", no_gl)
    (tmp_path / "r").mkdir()  # Hydra makes the run directory
    cli.train(composed(), tmp_path / "r")
    assert (tmp_path / "r" / "checkpoint.pt").exists()


def test_ctrl_c_names_the_checkpoint_to_resume_from(tmp_path, monkeypatch, capsys):
    def interrupted(self):
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "train", interrupted)
    (tmp_path / "r").mkdir()
    with pytest.raises(SystemExit) as exit_info:
        cli.train(composed(), tmp_path / "r")
    err = capsys.readouterr().err
    assert exit_info.value.code == 130 and "before the first checkpoint: rerun the command" in err, err

    def interrupted_after_a_checkpoint(self):
        self.start_time = time.time()  # set by train(), which save() expects to have run
        self.save()
        raise KeyboardInterrupt

    monkeypatch.setattr(Trainer, "train", interrupted_after_a_checkpoint)
    with pytest.raises(SystemExit) as exit_info:
        cli.train(composed(), tmp_path / "r")
    err = capsys.readouterr().err
    assert exit_info.value.code == 130 and f"intact: continue with resume={tmp_path / 'r'}" in err, err
    assert err.startswith("interrupted at frame"), err  # a stop asked for, not an error


def test_a_signal_saves_the_current_step_then_reaches_the_earlier_handler(tmp_path, monkeypatch):
    """SIGUSR1 mid-episode: checkpoint at that step, partial episode dropped, then e.g. submitit's requeue runs."""
    cfg, text = config(tmp_path / "r", "agent.num_seed_frames=40", "checkpoint_every_frames=100000",
                       "num_train_frames=400")
    trainer = Trainer(cfg, tmp_path / "r", text)
    store = trainer._store_transition
    monkeypatch.setattr(trainer, "_store_transition", lambda *a: (
        os.kill(os.getpid(), signal.SIGUSR1) if trainer.step == 77 else None, store(*a))[1])
    calls = []

    def earlier(signum, frame):
        payload = load_checkpoint(tmp_path / "r" / "checkpoint.pt")  # already written when the handler runs
        calls.append((signum, payload["step"], payload["episode"]))

    previous = signal.signal(signal.SIGUSR1, earlier)
    try:
        with pytest.raises(Stopped):
            trainer.train()
        assert signal.getsignal(signal.SIGUSR1) is earlier  # handed back once training stops
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert calls == [(signal.SIGUSR1, 78, trainer.episode)] and trainer.episode > 0
    assert len(list((tmp_path / "r" / "replay").glob("*.npz"))) == trainer.episode  # the partial one is dropped
    resumed = Trainer(cfg, tmp_path / "r", text)
    assert (resumed.step, resumed.episode, resumed.replay.num_episodes) == (78, trainer.episode, trainer.episode)
    resumed.train()
    assert resumed.frame == 400


def test_a_stop_mid_episode_past_an_eval_point_leaves_that_evaluation_due(tmp_path, monkeypatch):
    """Evaluations wait for an episode's end: one that a signal pre-empts is made after the resume, not skipped."""
    cfg, text = config(tmp_path / "r", "checkpoint_every_frames=100000", "num_train_frames=300")
    trainer = Trainer(cfg, tmp_path / "r", text)
    store = trainer._store_transition
    monkeypatch.setattr(trainer, "_store_transition", lambda *a: (
        os.kill(os.getpid(), signal.SIGUSR1) if trainer.step > 100 and trainer.last_eval_step < 100 else None,
        store(*a))[1])
    previous = signal.signal(signal.SIGUSR1, lambda signum, frame: None)
    try:
        with pytest.raises(Stopped):
            trainer.train()
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert trainer.step > 100 and max(frames(tmp_path / "r" / "eval.csv")) < 100  # stopped with point 100 due
    Trainer(cfg, tmp_path / "r", text).train()
    evals = frames(tmp_path / "r" / "eval.csv")
    assert sorted({f // 100 for f in evals}) == [0, 1, 2, 3] and len(evals) == 4, evals  # each point once


def test_one_update_every_update_every_steps_from_the_end_of_the_seed_frames(tmp_path, monkeypatch):
    steps = []
    real = Trainer._update
    monkeypatch.setattr(Trainer, "_update", lambda self: steps.append(self.step) or real(self))
    train(tmp_path / "r", "agent.num_seed_frames=40", "agent.num_expl_steps=0", "num_train_frames=120")
    assert steps == list(range(40, 120, 2))  # the gridworld repeats no action: a frame is a step


def test_a_resume_continues_every_generator_from_the_checkpoint(tmp_path):
    cfg, text = config(tmp_path / "r")
    Trainer(cfg, tmp_path / "r", text).train()
    saved = load_checkpoint(tmp_path / "r" / "checkpoint.pt")["rng"]
    random.seed(1), np.random.seed(1), torch.manual_seed(1)
    Trainer(cfg, tmp_path / "r", text)  # seeds the generators with cfg.seed, then resumes
    assert list(random.getstate()[1]) == saved["python"][1]
    assert torch.equal(torch.from_numpy(np.random.get_state()[1].astype(np.int64)), saved["numpy"]["keys"])
    assert torch.equal(torch.get_rng_state(), saved["torch"])


def test_csv_header_widens_for_metrics_that_appear_later(tmp_path):
    log = CSVLog(tmp_path / "update.csv")
    log.write({"frame": 2, "skipped_updates": 1.0})  # the first update was not finite: no loss yet
    log.write({"frame": 4, "skipped_updates": 1.0, "critic_loss": 0.5})
    resumed = CSVLog(tmp_path / "update.csv")
    resumed.truncate_after(4)
    resumed.write({"frame": 6, "critic_loss": 0.25, "aux/loss": 0.1})
    assert rows(tmp_path / "update.csv") == [
        {"frame": "2", "skipped_updates": "1.0", "critic_loss": "", "aux/loss": ""},
        {"frame": "4", "skipped_updates": "1.0", "critic_loss": "0.5", "aux/loss": ""},
        {"frame": "6", "skipped_updates": "", "critic_loss": "0.25", "aux/loss": "0.1"}]


@pytest.mark.parametrize("tail", ["6,3", "\0" * 40])  # a row cut mid-write; the zeros a power cut can leave
def test_a_log_whose_last_row_was_torn_resumes_without_it(tmp_path, capsys, tail):
    path = tmp_path / "train.csv"
    path.write_text("frame,episode,episode_reward\n2,1,0.5\n4,2,1.5\n" + tail)
    CSVLog(path).truncate_after(10)
    assert path.read_text() == "frame,episode,episode_reward\n2,1,0.5\n4,2,1.5\n"
    assert f"{path} ends in a row cut short (line 4); dropped." in capsys.readouterr().err


@pytest.mark.parametrize("text,message", [("frame,episode_reward\n2,0.5\nx,1\n4,1.5\n", "line 3 is not a whole row"),
                                          ("\0\0\0\n2,0.5\n", "has no frame column: restore it, or move it")])
def test_a_log_broken_elsewhere_is_refused_naming_the_file_and_kept(tmp_path, text, message):
    path = tmp_path / "train.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=f"{re.escape(str(path))} {message}"):
        CSVLog(path).truncate_after(10)
    assert path.read_text() == text


def test_a_fresh_start_over_a_log_torn_at_its_first_write_starts_it_afresh(tmp_path):
    run_dir = tmp_path / "r"
    run_dir.mkdir()
    (run_dir / "eval.csv").write_bytes(b"\0" * 12)  # the frame-0 evaluation's write, before any checkpoint
    train(run_dir)
    assert frames(run_dir / "eval.csv")[0] == 0 and "episode_reward" in rows(run_dir / "eval.csv")[0]


def test_a_resume_takes_bookkeeping_edited_into_config_yaml(tmp_path):
    run_dir = tmp_path / "r"
    train(run_dir)
    edited = (run_dir / "config.yaml").read_text().replace("save_video: false", "save_video: true")
    assert edited != (run_dir / "config.yaml").read_text()
    (run_dir / "config.yaml").write_text(edited)
    trainer = Trainer(config_from_yaml(edited), run_dir, edited)  # resumed, not refused as another run's
    assert trainer.frame > 0 and trainer.cfg.save_video


@pytest.mark.parametrize("resume_frame,kept", [(100, [0, 100]), (-1, [])])
def test_a_resume_keeps_the_logs_up_to_its_checkpoint_frame_in_csv_and_tensorboard_alike(tmp_path, resume_frame, kept):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from srl.config import WandbConfig
    from srl.logger import Logger

    first = Logger(tmp_path, {}, WandbConfig(), resume_frame=-1)
    for frame in (0, 100, 200):  # the checkpoint came at 100, after its eval; the eval at 200 is lost with the crash
        first.log("eval", {"frame": frame, "episode_reward": float(frame)})
    first.close()
    resumed = Logger(tmp_path, {}, WandbConfig(), resume_frame=resume_frame)
    resumed.log("eval", {"frame": 300, "episode_reward": 300.0})
    resumed.close()
    assert [int(r["frame"]) for r in rows(tmp_path / "eval.csv")] == [*kept, 300]
    events = EventAccumulator(str(tmp_path / "tb"))
    events.Reload()
    assert [e.step for e in events.Scalars("eval/episode_reward")] == [*kept, 300]


def test_second_ctrl_c_stops_at_once():
    before = signal.getsignal(signal.SIGINT)  # default_int_handler, or SIG_IGN in a shell's background job
    stop = StopSignals()
    stop.catch()
    try:
        os.kill(os.getpid(), signal.SIGINT)
        assert stop.received == signal.SIGINT
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGINT)
    finally:
        stop.release()
    assert signal.getsignal(signal.SIGINT) is before


def test_checkpoint_of_another_run_is_refused_and_the_runs_files_are_kept(tmp_path):
    train(tmp_path / "a")
    b = tmp_path / "b"
    cfg, text = config(b, "seed=7")
    Trainer(cfg, b, text).train()
    shutil.copy(tmp_path / "a" / "checkpoint.prev.pt", b / "checkpoint.pt")  # frame 40 of another seed
    before = {p: p.read_bytes() for p in b.rglob("*") if p.is_file()}
    with pytest.raises(CheckpointError, match=r"saved under another config than .*\(seed: 1 \(checkpoint\) vs 7 "
                                              r"\(run\)\): it is another run's checkpoint.*nothing was changed"):
        Trainer(cfg, b, text)
    assert {p: p.read_bytes() for p in b.rglob("*") if p.is_file()} == before


def test_no_update_run_is_announced(tmp_path, capsys):
    train(tmp_path / "r")  # TINY: 150 frames, 10,000 seed frames
    assert "no update will run; lower agent.num_seed_frames" in capsys.readouterr().out


@pytest.mark.parametrize("override, message", [
    ("num_train_frames=-5", "num_train_frames=-5 is invalid"),
    ("agent.nstep=0", "agent.nstep=0 is invalid"),
    ("aux=srl aux.mu_c=-1", "mu_c"),
    ("task.frame_stack=0", "task.frame_stack=0 is invalid"),
    ("eval_every_frames=0", "eval_every_frames=0 is invalid"),
    ("checkpoint_every_frames=-1", "checkpoint_every_frames=-1 is invalid"),
    ("dynamics.batch_fraction=2", "dynamics.batch_fraction=2"),
    ("task.discount=1.5", "task.discount=1.5 is invalid"),
    ("replay.prefetch=0", "replay.prefetch=0 is invalid"),
    ("num_eval_episodes=-1", "num_eval_episodes=-1 is invalid"),
    ("task.stddev_init=-1", "task.stddev_init=-1.0 is invalid: it must be zero or positive"),
    ("replay.capacity=17", "at least one episode (the task's 20 steps): the ring stores whole episodes"),
    ("task.action_repeat=3 agent.batch_size=4 replay.capacity=6", "the task's 7 steps"),  # 20 frames: 6 × 3 + 2
    ("meta.rollouts=4 replay.capacity=100",
     "at least two meta-episodes (2 × meta.rollouts × the task's 20 steps = 160)"),
])
def test_bad_values_are_refused_before_anything_is_written(tmp_path, capsys, override, message):
    run_dir = tmp_path / "existing"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit) as exit_info:
        cli.train(composed(*override.split()), run_dir)
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err, err
    assert err.startswith("error: ") and err.count("\n") == 1  # one paragraph
    assert [p.name for p in run_dir.iterdir()] == ["notes.txt"]


# Errors Hydra raises while composing never reach srl's code: only a real run shows that they too come without a
# traceback (a wrong type: test_cli's agent.batch_size=abc).
@pytest.mark.parametrize("override, message", [("+foo=1", "foo is not a key of the training config. Drop or correct "
                                                          "it where it is set (a +key on the command line")])
def test_bad_input_subprocess(tmp_path, override, message):
    run_dir = tmp_path / "existing"
    run_dir.mkdir()
    (run_dir / "notes.txt").write_text("keep me")
    result = subprocess.run([sys.executable, str(ROOT / "train.py"), *TINY, override, f"hydra.run.dir={run_dir}"],
                            capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert result.returncode != 0
    assert message in result.stderr and "Traceback" not in result.stderr, result.stderr[-2000:]
    assert [p.name for p in run_dir.iterdir()] == ["notes.txt"]


# ------------------------------------------------------------------------------------------------ foreign checkpoints
def test_checkpoint_of_another_architecture_is_refused_naming_it(tmp_path):
    train(tmp_path / "a", "num_train_frames=30")
    run_dir = tmp_path / "b"
    cfg, text = config(run_dir, "agent.hidden_dim=48")
    (run_dir / "checkpoint.pt").write_bytes((tmp_path / "a" / "checkpoint.pt").read_bytes())
    with pytest.raises(CheckpointError, match=r"agent.hidden_dim: 32 \(checkpoint\) vs 48 \(run\)"):
        Trainer(cfg, run_dir, text)  # its config differs, so it is refused before its weights are read
    assert (run_dir / "checkpoint.pt").read_bytes() == (tmp_path / "a" / "checkpoint.pt").read_bytes()
    payload = load_checkpoint(run_dir / "checkpoint.pt")
    agent = trainer_module.make_agent(cfg, (3, 32, 32), 2)
    with pytest.raises(CheckpointError) as error:  # the weights' own refusal names the tensors
        trainer_module.load_agent_state(agent, payload, text, run_dir / "checkpoint.pt")
    message = str(error.value)
    assert "another architecture" in message and "agent.hidden_dim: 32 (checkpoint) vs 48 (run)" in message
    assert re.search(r"actor\.[\w.]+ \(32, 16\) vs \(48, 16\)", message), message  # the tensors, by name


def test_a_meta_run_samples_only_whole_meta_episodes(tmp_path):
    cfg, text = config(tmp_path / "r", "meta.rollouts=3", "belief=gru")
    trainer = Trainer(cfg, tmp_path / "r", text)
    try:
        assert trainer.replay.meta and trainer.replay.rollouts == 3  # not the meta-episode being collected
    finally:
        trainer.close()
