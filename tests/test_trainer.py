"""The training loop (srl/trainer.py): frames and steps under action_repeat, update and evaluation points,
meta-episode collection, what is stored. Runs in-process on a tiny gridworld (test_reliability's configs)."""
from __future__ import annotations

import numpy as np
import pytest

import srl.trainer as trainer_module
from srl.replay import ReplayBuffer
from srl.trainer import Trainer
from test_reliability import config, rows


def expected_eval_steps(train_steps: list[int], every: int, last: int) -> list[int]:
    """SPEC: evaluate at frame 0, at the first episode end at or past each multiple of `every` (the next point
    being the first multiple after that evaluation), and at the end."""
    out, due = [0], every
    for s in train_steps:
        if s >= due:
            out.append(s)
            due = (s // every + 1) * every
    return out if out[-1] == last else out + [last]


@pytest.mark.parametrize("repeat,every", [(2, 30), (1, 35)])
def test_frames_steps_updates_and_eval_points_under_action_repeat(tmp_path, monkeypatch, repeat, every):
    updates = []
    real = Trainer._update
    monkeypatch.setattr(Trainer, "_update", lambda self: updates.append(self.step) or real(self))
    cfg, text = config(tmp_path / "r", f"task.action_repeat={repeat}", "agent.num_seed_frames=40",
                       "agent.num_expl_steps=0", "num_train_frames=160", f"eval_every_frames={every}")
    trainer = Trainer(cfg, tmp_path / "r", text)
    trainer.train()
    assert trainer.frame == 160 and trainer.step == 160 // repeat
    assert updates[0] == 40 // repeat  # updates start once num_seed_frames *frames* are collected
    train_rows, eval_rows = rows(tmp_path / "r" / "train.csv"), rows(tmp_path / "r" / "eval.csv")
    for r in train_rows + eval_rows:
        assert int(r["frame"]) == repeat * int(r["step"]), r
    got = [int(r["step"]) for r in eval_rows]
    assert got == expected_eval_steps([int(r["step"]) for r in train_rows], every // repeat, 160 // repeat)


def test_meta_collection_keeps_task_and_belief_per_meta_episode(tmp_path, monkeypatch):
    cfg, text = config(tmp_path / "r", "meta.rollouts=3", "belief=gru", "num_train_frames=300",
                       "eval_every_frames=25", "checkpoint_every_frames=25")
    trainer = Trainer(cfg, tmp_path / "r", text)
    at_save, at_eval, starts = [], [], []  # starts: (meta_episode, rollout, belief object, task id)
    save, evaluate, begin = trainer.save, trainer.evaluate, trainer._begin_episode
    monkeypatch.setattr(trainer, "save", lambda: (at_save.append(trainer.rollout), save())[1])
    monkeypatch.setattr(trainer, "evaluate", lambda: (at_eval.append(trainer.rollout), evaluate())[1])

    def begin_episode(*a, **k):
        obs = begin(*a, **k)
        starts.append((trainer.meta_episode, trainer.rollout, trainer.belief, trainer.meta_task.id))
        return obs

    monkeypatch.setattr(trainer, "_begin_episode", begin_episode)
    trainer.train()
    # Checkpoints and evaluations only between meta-episodes (the last of each, at the frame budget, excepted).
    assert len(at_save) > 2 and set(at_save[:-1]) == {0}
    assert len(at_eval) > 2 and set(at_eval[:-1]) == {0}
    by_meta: dict[int, list] = {}
    for m, k, belief, task in starts:
        by_meta.setdefault(m, []).append((k, belief, task))
    assert len(by_meta) > 3
    beliefs = []
    for m, group in by_meta.items():
        assert [k for k, _, _ in group] == list(range(len(group)))
        assert len({id(b) for _, b, _ in group}) == 1, m  # one belief across the rollouts of a meta-episode
        assert len({t for _, _, t in group}) == 1, m  # and one task
        beliefs.append(group[0][1])
    assert len({id(b) for b in beliefs}) == len(beliefs)  # a fresh belief for each meta-episode
    # The replay's meta_step counts the transitions before each one in its meta-episode, across its rollouts.
    replay = ReplayBuffer(100_000, (3, 32, 32), 2, 1, 3, 0.95, save_dir=tmp_path / "r" / "replay", meta=True)
    replay.load()
    f = replay._fields
    steps: dict[int, list[int]] = {}
    for _, s, n in replay._episodes:
        steps.setdefault(int(f["meta_id"][s]), []).extend(f["meta_step"][s:s + n].tolist())
    assert all(v == list(range(len(v))) for v in steps.values()), steps


def test_an_env_fault_mid_meta_episode_starts_a_new_id(tmp_path, monkeypatch):
    cfg, text = config(tmp_path / "r", "meta.rollouts=3", "belief=gru", "num_train_frames=200")
    trainer = Trainer(cfg, tmp_path / "r", text)
    fired = []
    step = trainer.env.step

    def faulty(action):
        if trainer.rollout == 1 and trainer.meta_episode == 1 and not fired:
            fired.append(trainer.step)
            raise RuntimeError("simulated physics")
        return step(action)

    monkeypatch.setattr(trainer.env, "step", faulty)
    trainer.train()
    assert fired
    pairs = [(int(r["meta_episode"]), int(r["rollout"])) for r in rows(tmp_path / "r" / "train.csv")]
    assert len(pairs) == len(set(pairs)), pairs  # no (meta-episode, rollout) logged twice


def test_imaginary_collection_share_is_imagine_collect(tmp_path, monkeypatch):
    cfg, text = config(tmp_path / "r", "meta.rollouts=2", "belief=gru", "imagine=ldm", "imagine.collect=0.2")
    trainer = Trainer(cfg, tmp_path / "r", text)
    try:
        monkeypatch.setattr(ReplayBuffer, "can_sample", property(lambda self: True))
        monkeypatch.setattr(trainer.replay, "sample_meta", lambda *a, **k: {})
        monkeypatch.setattr(trainer.agent, "imaginary_task", lambda sources: "imaginary")
        trainer.step = 10 ** 6
        picks = []
        for m in range(2000):
            trainer.meta_episode = m
            picks.append(trainer._imaginary_task() is not None)
        assert abs(np.mean(picks) - 0.2) < 0.04, np.mean(picks)
    finally:
        trainer.close()


@pytest.mark.parametrize("policy", ["mean", "sample"])
def test_eval_policy_is_forwarded(tmp_path, monkeypatch, policy):
    seen = []
    real = trainer_module.run_episodes
    monkeypatch.setattr(trainer_module, "run_episodes", lambda *a: (seen.append(a[5]), real(*a))[1])
    cfg, text = config(tmp_path / "r", f"eval_policy={policy}", "num_train_frames=40")
    Trainer(cfg, tmp_path / "r", text).train()
    assert seen and set(seen) == {policy == "sample"}


def test_only_termination_stores_discount_zero(tmp_path, monkeypatch):
    cfg, text = config(tmp_path / "r", "num_train_frames=400")
    trainer = Trainer(cfg, tmp_path / "r", text)
    ends, stored = [], []
    step, store = trainer.env.step, trainer._store_transition
    monkeypatch.setattr(trainer.env, "step", lambda a: (lambda out: (ends.append(out[2:4]), out)[1])(step(a)))
    monkeypatch.setattr(trainer, "_store_transition", lambda a, r, d, o: (stored.append(d), store(a, r, d, o))[1])
    trainer.train()
    assert any(tr and not te for te, tr in ends)  # some episode ran out of time
    assert stored == [0.0 if te else 1.0 for te, _ in ends[:len(stored)]]
