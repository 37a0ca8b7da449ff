"""Meta-RL integration (SPEC §6): meta-episode replay, beliefs recomputed at sample time, imaginary relabelling,
the trainer's meta-episode loop, and per-rollout evaluation."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from srl.belief import IMAGINERS, BeliefHead, ImagineConfig, make_learner
from srl.belief import REGISTRY as BELIEF_HEADS
from srl.belief.imagine import ImaginaryTask, Imaginer
from srl.belief.learner import BeliefLearner
from srl.replay import ReplayBuffer

ROOT = Path(__file__).resolve().parents[1]
FRAME = (3, 4, 4)


def frame(value: int) -> np.ndarray:
    return np.full(FRAME, value % 256, np.uint8)


def state(value: int) -> np.ndarray:
    return np.array([value, -value], np.float32)


def fill(replay: ReplayBuffer, metas: list[tuple[int, int, list[int]]], first_meta: int = 0,
         terminated: tuple[tuple[int, int], ...] = ()) -> dict:
    """Store meta-episodes (task id, meta id, rollout lengths); every frame/reward/action value is unique, and a
    replay with state_dim 2 gets state (v, −v) with frame v. Steps (meta id, meta step) in `terminated` (each
    the last of its rollout) are stored with discount 0.

    Returns {(meta id, meta step): (reward, frame value of obs_t)} for checking samples against.
    """
    truth, value = {}, 1
    for task, meta_id, lengths in metas:
        step = 0
        for rollout, length in enumerate(lengths):
            replay.add_first(frame(value), state(value) if replay.state_dim else None)
            for _ in range(length):
                obs_value = value
                value += 1
                reward = float(meta_id * 1000 + step)
                truth[(meta_id, step)] = (reward, obs_value)
                discount = 0.0 if (meta_id, step) in terminated else 1.0
                replay.add(np.full(2, step / 100, np.float32), reward, discount, frame(value),
                           state(value) if replay.state_dim else None, task_id=task, meta_id=meta_id,
                           rollout=rollout, meta_step=step)
                step += 1
            value += 1
            replay.end_episode()
    return truth


def meta_replay(nstep: int = 3, capacity: int = 1000, **kwargs) -> ReplayBuffer:
    return ReplayBuffer(capacity, FRAME, 2, frame_stack=1, nstep=nstep, discount=0.5, meta=True, **kwargs)


def test_sample_meta_prefixes_task_ids_and_frames():
    replay = meta_replay()
    truth = fill(replay, [(7, 0, [4, 3, 5]), (2, 1, [2, 6]), (7, 2, [5, 5, 1])])
    batch = replay.sample_meta(3, 64, np.random.default_rng(0))
    row, prefix = batch["meta_row"], batch["prefix"]
    # The belief index of a transition is the number of transitions before it in its meta-episode.
    np.testing.assert_array_equal(prefix, batch["meta_step"])
    np.testing.assert_array_equal(batch["meta_task"][row], batch["task_id"])
    meta_id = batch["meta_id"]
    for i in range(64):
        reward, obs_value = truth[(int(meta_id[i]), int(prefix[i]))]
        assert batch["meta_reward"][row[i], prefix[i]] == reward
        z_frame = batch["meta_z"][row[i], prefix[i]]
        assert batch["meta_obs"][row[i], z_frame, 0, 0, 0] == obs_value
        # z_{t+1} is the next frame of the same rollout (its terminal frame at a rollout's end).
        assert batch["meta_obs"][row[i], z_frame + 1, 0, 0, 0] == obs_value + 1
        np.testing.assert_array_equal(batch["meta_obs"][row[i], z_frame], batch["obs"][i])
    lengths = batch["meta_mask"].sum(1)
    assert sorted(lengths.tolist()) == [8.0, 11.0, 12.0]
    assert (batch["next_prefix"] <= lengths[row]).all()


def test_bamdp_nstep_runs_across_rollouts_but_never_past_a_meta_episode():
    replay = meta_replay(nstep=3)
    # Meta-episode 0: rollouts of 2 and 2 steps, the first ended by a termination; meta-episode 1: one rollout
    # of 3 steps, the last terminated. Frames: meta 0 is 1 2 3 | 4 5 6, meta 1 is 7 8 9 10 (obs_t of step s
    # is the frame before it, a rollout's last frame is never an obs_t).
    truth = fill(replay, [(0, 0, [2, 2]), (1, 1, [3])], terminated=((0, 1), (1, 2)))
    batch = replay.sample_meta(2, 200, np.random.default_rng(1))
    meta_len = {0: 4, 1: 3}
    final_frame = {0: 6, 1: 10}
    for i in range(200):
        meta_id, step = int(batch["meta_id"][i]), int(batch["meta_step"][i])
        used = range(step, min(step + 3, meta_len[meta_id]))  # the rollout's end at step 1 is a reset, not an end
        expected = sum(0.5 ** k * (meta_id * 1000 + s) for k, s in enumerate(used))
        assert batch["reward"][i, 0] == pytest.approx(expected)
        ends_terminated = meta_id == 1 and step + 3 > 2  # the meta-episode's own end was a termination
        assert batch["discount"][i, 0] == pytest.approx(0.0 if ends_terminated else 0.5 ** len(used))
        nxt = step + len(used)
        want = truth[(meta_id, nxt)][1] if nxt < meta_len[meta_id] else final_frame[meta_id]
        assert batch["next_obs"][i, 0, 0, 0] == want  # across the reset: the next rollout's first frame
        assert batch["next_prefix"][i] == nxt
        relabel = (batch["nstep_weight"][i] * batch["meta_reward"][batch["meta_row"][i], batch["nstep_index"][i]]).sum()
        assert relabel == pytest.approx(expected)
    assert {(int(m), int(s)) for m, s in zip(batch["meta_id"], batch["meta_step"])} == set(truth)


def test_a_meta_episode_is_drawn_only_once_all_its_rollouts_are_stored():
    # Two rollouts per meta-episode. Meta-episode 1 is being collected: its first rollout (3 steps) ended in a
    # termination, which is a reset inside the meta-episode, not its end; drawn now, its target would stop there.
    partial = meta_replay(nstep=3, rollouts=2)
    fill(partial, [(1, 1, [3])], terminated=((1, 2),))
    assert not partial.can_sample
    with pytest.raises(ValueError, match="before any meta-episode was stored whole"):
        partial.sample_meta(1, 8, np.random.default_rng(0))
    replay = meta_replay(nstep=3, rollouts=2)
    fill(replay, [(0, 0, [2, 2]), (1, 1, [3])], terminated=((1, 2),))
    assert replay.can_sample
    assert set(replay.sample_meta(2, 64, np.random.default_rng(0))["meta_id"].tolist()) == {0}
    # Its second rollout (frames 20, 21, 22; rewards of steps 3 and 4) makes it whole: the target runs on into it.
    replay.add_first(frame(20))
    for step, value in ((3, 21), (4, 22)):
        replay.add(np.zeros(2, np.float32), float(1000 + step), 1.0, frame(value), task_id=1, meta_id=1, rollout=1,
                   meta_step=step)
    replay.end_episode()
    batch = replay.sample_meta(2, 200, np.random.default_rng(1))
    first = (batch["meta_id"] == 1) & (batch["meta_step"] == 0)
    assert first.any()
    np.testing.assert_allclose(batch["reward"][first, 0], 1000 + 0.5 * 1001 + 0.25 * 1002)
    np.testing.assert_allclose(batch["discount"][first, 0], 0.125)  # not 0: the termination was a reset
    assert (batch["next_obs"][first, 0, 0, 0] == 20).all()  # the second rollout's first frame


def test_runs_from_before_bamdp_keep_training_rollouts_as_episodes():
    from srl.config import typed_config

    old = "agent: {name: drqv2}\naux: {name: none}\ntask: {name: gridworld/5}\nmeta: {rollouts: 3}\n"
    assert typed_config(old).meta.bamdp is False
    assert typed_config(old.replace("rollouts: 3", "rollouts: 3, bamdp: true")).meta.bamdp is True
    assert typed_config(old.replace("meta: {rollouts: 3}\n", "")).meta.bamdp is True  # new runs: the default


@pytest.mark.parametrize("head", ["none", "set"])
def test_runs_from_before_embed_dim_was_the_recurrent_heads_own_still_load(head):
    from srl.config import typed_config

    old = (f"agent: {{name: drqv2}}\naux: {{name: none}}\ntask: {{name: gridworld/5}}\n"
           f"belief: {{name: {head}, embed_dim: 16}}\n")
    assert "embed_dim" not in typed_config(old).belief
    assert typed_config(old.replace(f"{head}, embed", "gru, embed")).belief.embed_dim == 16


def test_nstep_without_bamdp_never_crosses_a_meta_episode_or_rollout():
    replay = meta_replay(nstep=3)
    fill(replay, [(0, 0, [2, 2]), (1, 1, [3])])
    batch = replay.sample_meta(2, 200, np.random.default_rng(1), bamdp=False)
    for i in range(200):
        # Independent sum: rewards r_{t+i} of the same rollout only, γ = 0.5, no terminations.
        meta_id, step, rollout = int(batch["meta_id"][i]), int(batch["meta_step"][i]), int(batch["rollout"][i])
        rollout_end = {(0, 0): 2, (0, 1): 4, (1, 0): 3}[(meta_id, rollout)]
        expected = sum(0.5 ** k * (meta_id * 1000 + s) for k, s in enumerate(range(step, min(step + 3, rollout_end))))
        assert batch["reward"][i, 0] == pytest.approx(expected)
        relabel = (batch["nstep_weight"][i] * batch["meta_reward"][batch["meta_row"][i], batch["nstep_index"][i]]).sum()
        assert relabel == pytest.approx(expected)
        assert batch["next_prefix"][i] == min(step + 3, rollout_end)


def test_eviction_and_load_never_leave_a_meta_episode_without_its_first_rollouts(tmp_path):
    replay = meta_replay(capacity=20, save_dir=tmp_path)
    fill(replay, [(0, 0, [6, 6]), (1, 1, [6, 6]), (2, 2, [5, 3])])  # the third evicts the first whole
    assert replay.max_meta_id() == 2
    assert [replay._fields["rollout"][start] for _, start, _ in replay._episodes] == [0, 1, 0, 1]
    assert len(replay) == 20
    batch = replay.sample_meta(4, 32, np.random.default_rng(0))
    assert set(batch["meta_task"].tolist()) <= {1, 2}
    # Reloading into a smaller buffer: the oldest meta-episode does not fit whole and is dropped, not cut.
    small = meta_replay(capacity=14, save_dir=tmp_path)
    assert small.load() == 2
    assert [small._fields["meta_id"][start] for _, start, _ in small._episodes] == [2, 2]


def test_state_replay_gives_each_frames_env_state_to_the_belief_and_persists_it(tmp_path):
    from srl.belief.learner import sequences

    replay = meta_replay(state_dim=2, save_dir=tmp_path)
    fill(replay, [(7, 0, [4, 3]), (2, 1, [2, 6])])
    reloaded = meta_replay(state_dim=2, save_dir=tmp_path)
    assert reloaded.load() == 4
    for buffer in (replay, reloaded):
        batch = buffer.sample_meta(2, 32, np.random.default_rng(0))
        assert "meta_obs" not in batch  # the belief reads states: no frame stacks to gather
        row, prefix = batch["meta_row"], batch["prefix"]
        for i in range(32):
            z_frame = batch["meta_z"][row[i], prefix[i]]
            want = state(int(batch["obs"][i, 0, 0, 0]))  # the frame value of obs_t
            np.testing.assert_array_equal(batch["meta_state"][row[i], z_frame], want)
        never = lambda obs: pytest.fail("states are read as they are, not encoded")  # noqa: E731
        seq, mask = sequences({k: torch.from_numpy(v) for k, v in batch.items()}, never)
        value = torch.from_numpy(batch["obs"][:, 0, 0, 0]).float()
        torch.testing.assert_close(seq.z[torch.from_numpy(row), torch.from_numpy(prefix)],
                                   torch.stack([value, -value], 1))
        torch.testing.assert_close(seq.z_next[torch.from_numpy(row), torch.from_numpy(prefix)],
                                   torch.stack([value + 1, -value - 1], 1))
    with pytest.raises(ValueError, match=r"stores the env's state with each frame: expected shape \(2,\), got None"):
        replay.add_first(frame(0))


def test_window_cuts_long_meta_episodes_and_keeps_indices_consistent():
    replay = meta_replay(nstep=2)
    fill(replay, [(0, 0, [10, 10]), (1, 1, [10, 10])])
    batch = replay.sample_meta(2, 128, np.random.default_rng(3), window=6, burn_in=2)
    with pytest.raises(ValueError, match="needs window >= burn_in \\+ nstep = 4"):
        replay.sample_meta(2, 8, np.random.default_rng(3), window=3, burn_in=2)
    assert batch["meta_mask"].shape[1] == 6 and (batch["meta_mask"].sum(1) == 6).all()
    row, prefix = batch["meta_row"], batch["prefix"]
    assert (prefix < 6).all() and (batch["next_prefix"] <= 6).all()
    for i in range(128):
        z_frame = batch["meta_z"][row[i], prefix[i]]
        np.testing.assert_array_equal(batch["meta_obs"][row[i], z_frame], batch["obs"][i])
        # A window that starts past step 0 only trains transitions after its burn-in.
        window_start = batch["meta_step"][i] - prefix[i]
        assert window_start == 0 or prefix[i] >= 2
    # A window at step 0 has no burn-in: the steps after the prior are trained too.
    steps = {int(s) for seed in range(10)
             for s in replay.sample_meta(2, 128, np.random.default_rng(seed), window=6, burn_in=2)["meta_step"]}
    assert {0, 1} <= steps


def test_cut_windows_train_only_transitions_with_a_whole_nstep_target():
    replay = meta_replay(nstep=2)
    fill(replay, [(0, 0, [4, 4]), (1, 1, [3, 4]), (2, 2, [10, 10])])  # no terminations
    batch = replay.sample_meta(3, 256, np.random.default_rng(3), window=6, burn_in=2)
    total = np.array([{0: 8, 1: 7, 2: 20}[m] for m in batch["meta_id"].tolist()])
    inner = batch["meta_step"] - batch["prefix"] + 6 < total  # windows that stop before their meta-episode does
    assert 0 < inner.sum() < 256
    # The window's last nstep - 1 transitions would bootstrap on the cut, not on their n-th next step: never drawn.
    assert (batch["prefix"][inner] < 6 - 2 + 1).all()
    np.testing.assert_array_equal(batch["next_prefix"][inner] - batch["prefix"][inner], 2)
    np.testing.assert_allclose(batch["discount"][inner, 0], 0.5 ** 2)
    # A window that ends the meta-episode trains up to its last transition (a shorter target, as at any end).
    assert batch["prefix"][~inner].max() == 5


@pytest.mark.parametrize("nstep", [1, 2])
@pytest.mark.parametrize("terminated", [False, True])
def test_a_cut_window_gives_each_transition_the_target_of_its_whole_meta_episode(nstep, terminated):
    # Rollouts of 4 and 5 steps; a window of 4 from step 0 ends exactly at rollout 0's end, which the BA-MDP target
    # crosses: d = 1 and the next rollout's first frame, as without a window, even where the rollout terminated.
    replay = meta_replay(nstep=nstep)
    truth = fill(replay, [(0, 0, [4, 5])], terminated=((0, 3),) if terminated else ())

    def targets(window: int, seed: int) -> dict[int, tuple]:
        batch = replay.sample_meta(1, 256, np.random.default_rng(seed), window=window)
        step = batch["meta_step"] - batch["prefix"]  # the window's first meta step
        return {(int(s), int(j)): (float(batch["reward"][i, 0]), float(batch["discount"][i, 0]),
                                   int(batch["next_obs"][i, 0, 0, 0]), int(batch["next_prefix"][i] + s))
                for i, (s, j) in enumerate(zip(step, batch["meta_step"]))}

    whole = {j: target for (_, j), target in targets(0, 0).items()}
    assert len(whole) == 9
    cut = {}
    for seed in range(20):
        cut.update(targets(4, seed))
    assert (0, 3 - (nstep - 1)) in cut  # the window [0, 4) and its last whole target, which ends rollout 0
    assert whole[3 - (nstep - 1)][2] == truth[(0, 4)][1]  # ... and continues into rollout 1's first frame
    for (_, j), target in cut.items():
        assert target == pytest.approx(whole[j]), j


def tiny_learner(name: str = "gru", decoder: bool = True, imagine: str = "none",
                 policy_encoder: bool = False) -> BeliefLearner:
    torch.manual_seed(0)
    cfg = {"name": name, "dim": 3, "hidden_dim": 16, "decoder": decoder, "decoder_hidden": 16,
           "policy_encoder": policy_encoder}
    return make_learner(cfg, {"name": imagine}, latent_dim=4, action_dim=2, suite="gridworld")


def encode_stub(obs: torch.Tensor) -> torch.Tensor:
    """A fixed 'encoder': the frame value in 4 features."""
    v = obs.float().flatten(1)[:, :1] / 255.0
    return torch.cat([v, v ** 2, torch.sin(7 * v), torch.cos(3 * v)], 1)


def torch_batch(replay: ReplayBuffer, seed: int = 0, num_meta: int = 3, batch: int = 32) -> dict:
    return {k: torch.from_numpy(v) for k, v in replay.sample_meta(num_meta, batch, np.random.default_rng(seed)).items()}


def online_beliefs(learner: BeliefLearner, truth: dict, metas: list[tuple[int, int, list[int]]],
                   reward: float | None = None, head: BeliefHead | None = None) -> dict:
    """{(meta id, step): raw belief (1, 2d) before that transition}, stepped as while acting, for every step of
    the meta-episodes fill() stored (and the one after the last); `reward` replaces the stored rewards; `head`
    (default the learner's ELBO head) is the head stepped."""
    online, head = {}, head or learner.head
    for _, meta_id, lengths in metas:
        state = head.init(1)
        for step in range(sum(lengths)):
            online[(meta_id, step)] = torch.cat(head.belief(state), -1)
            stored, value = truth[(meta_id, step)]
            z = encode_stub(torch.tensor(frame(value))[None])
            z_next = encode_stub(torch.tensor(frame(value + 1))[None])
            r = torch.tensor([[stored if reward is None else reward]])
            state, _ = head.step(state, z, torch.full((1, 2), step / 100), r, z_next)
        online[(meta_id, sum(lengths))] = torch.cat(head.belief(state), -1)
    return online


@pytest.mark.parametrize("name", [name for name, (_, head) in BELIEF_HEADS.items() if head is not None])
def test_beliefs_recomputed_at_sample_time_equal_the_running_belief(name):
    """What the agent acted on (step by step while collecting) is what the update sees (from the stored prefix)."""
    learner = tiny_learner(name)
    replay = meta_replay()
    metas = [(0, 0, [3, 4]), (1, 1, [5, 2]), (2, 2, [4, 4])]
    online = online_beliefs(learner, fill(replay, metas), metas)
    batch = torch_batch(replay)
    ctx = learner.policy_context(batch, encode_stub)
    for i in range(32):
        meta_id, step = int(batch["meta_id"][i]), int(batch["meta_step"][i])
        torch.testing.assert_close(ctx.context[i], learner.norm(online[(meta_id, step)])[0], rtol=1e-5, atol=1e-5)
        # The critic bootstraps on the belief at next_obs: the n-step target's steps later (window=0: prefix = step).
        after = step + int(batch["next_prefix"][i] - batch["prefix"][i])
        assert after > step
        torch.testing.assert_close(ctx.next_context[i], learner.norm(online[(meta_id, after)])[0], rtol=1e-5,
                                   atol=1e-5)


def test_the_normaliser_learns_from_the_valid_prefixes_only():
    learner = tiny_learner("gru")
    replay = meta_replay()
    metas = [(0, 0, [3, 4]), (1, 1, [2]), (2, 2, [4, 4])]  # 7, 2 and 8 steps: the shorter two are padded
    online = online_beliefs(learner, fill(replay, metas), metas)
    batch = torch_batch(replay)
    assert sorted(batch["meta_task"].tolist()) == [0, 1, 2]  # each meta-episode once, whole (window=0)
    learner.policy_context(batch, encode_stub)
    # One update from an empty normaliser: the plain mean and (biased) variance of every meta-episode's beliefs at
    # prefixes 0..L, never the padding's repeats of the last one.
    valid = torch.cat(list(online.values()))  # (8 + 3 + 9, 2d)
    assert learner.norm.count == len(valid) == 20
    torch.testing.assert_close(learner.norm.mean, valid.mean(0), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(learner.norm.var, valid.var(0, unbiased=False), rtol=1e-4, atol=1e-6)


def test_context_gradient_reaches_the_head_only_without_a_decoder():
    replay = meta_replay()
    fill(replay, [(0, 0, [3, 4]), (1, 1, [5, 2])])
    batch = torch_batch(replay, num_meta=2)
    with_decoder = tiny_learner("gru", decoder=True).policy_context(batch, encode_stub)
    assert not with_decoder.context.requires_grad  # the ELBO trains the head
    rl2 = tiny_learner("gru", decoder=False)
    ctx = rl2.policy_context(batch, encode_stub)
    ctx.context.sum().backward()
    assert rl2.head.rnn.gru.weight_hh_l0.grad.abs().sum() > 0  # the critic loss trains the head (RL²)
    assert not ctx.next_context.requires_grad


def grad_norm(module: torch.nn.Module) -> float:
    return sum(float(p.grad.abs().sum()) for p in module.parameters() if p.grad is not None)


@pytest.mark.parametrize("name", ["gru", "gmm"])
def test_a_policy_encoder_is_the_head_the_policy_reads_and_the_critic_trains(name):
    learner = tiny_learner(name, policy_encoder=True)
    assert learner.policy_head.decoder is None and learner.head.decoder is not None
    assert learner.context_dim == learner.policy_head.out_dim
    replay = meta_replay()
    metas = [(0, 0, [3, 4]), (1, 1, [5, 2]), (2, 2, [4, 4])]
    truth = fill(replay, metas)
    online = online_beliefs(learner, truth, metas, head=learner.policy_head)
    elbo_head = online_beliefs(learner, truth, metas)
    batch = torch_batch(replay)
    ctx = learner.policy_context(batch, encode_stub)
    for i in range(32):
        key = (int(batch["meta_id"][i]), int(batch["meta_step"][i]))
        torch.testing.assert_close(ctx.context[i].detach(), learner.norm(online[key])[0], rtol=1e-5, atol=1e-5)
    assert not torch.allclose(online[(0, 3)], elbo_head[(0, 3)])  # two heads, two beliefs
    # The critic's gradient reaches the policy head only, the ELBO's the ELBO head (and decoder) only.
    ctx.context.sum().backward(retain_graph=True)
    assert grad_norm(learner.policy_head) > 0 and grad_norm(learner.head) == 0
    learner.zero_grad()
    ctx.loss.backward()
    assert grad_norm(learner.head) > 0 and grad_norm(learner.head.decoder) > 0
    assert "policy_belief_loss" in ctx.metrics and "belief_loss" in ctx.metrics
    # The policy head's own regulariser joins the loss: gmm's KL to uniform and occupancy term (gru's KL weighs 0
    # without a decoder, as in RL²).
    assert (grad_norm(learner.policy_head) > 0) == (name == "gmm")
    # Acting steps the policy head too: the belief the agent acts on is the one the update recomputes.
    state, context = learner.reset(torch.device("cpu"))
    torch.testing.assert_close(context, learner.norm(torch.cat(learner.policy_head.belief(state), -1)))
    assert not torch.allclose(context, learner.norm(torch.cat(learner.head.belief(state), -1)))
    z, z_next, action = torch.ones(1, 4), torch.full((1, 4), 0.5), torch.tensor([[0.3, -0.2]])
    _, context = learner.observe(state, z, action, 1.0, z_next)
    _, want = learner.policy_head.step(learner.policy_head.init(1), z, action, torch.ones(1, 1), z_next)
    torch.testing.assert_close(context, learner.norm(torch.cat(want, -1)))


def test_imaginary_rows_train_a_policy_encoder_but_not_the_elbo_head():
    learner = tiny_learner("gru", policy_encoder=True)
    learner.imaginer = ConstantImaginer(ImagineConfig(name="const", fraction=0.5), learner.head)
    replay = meta_replay(nstep=3)
    metas = [(0, 0, [3, 4]), (1, 1, [5, 2]), (2, 2, [4, 4]), (3, 3, [6])]
    truth = fill(replay, metas)
    relabelled = online_beliefs(learner, truth, metas, reward=1.0, head=learner.policy_head)
    batch = torch_batch(replay, num_meta=4, batch=64)
    ctx = learner.policy_context(batch, encode_stub)
    imaginary = batch["meta_row"] < 2  # round(0.5 * 4) meta-episodes, the first of the (random) draw
    assert 0 < imaginary.sum() < 64
    for i in imaginary.nonzero().squeeze(1).tolist():
        want = learner.norm(relabelled[(int(batch["meta_id"][i]), int(batch["prefix"][i]))])[0]
        torch.testing.assert_close(ctx.context[i].detach(), want, rtol=1e-5, atol=1e-5)
    ctx.context[imaginary].sum().backward()
    assert grad_norm(learner.policy_head) > 0 and grad_norm(learner.head) == 0


class ConstantTask(ImaginaryTask):
    def reward(self, z, action, z_next):
        return 1.0


class ConstantImaginer(Imaginer):
    """r̃ = 1 on every real transition: makes the relabelled n-step reward checkable by hand."""

    def __call__(self, seq, mask, sources=None, sources_mask=None):
        return mask.unsqueeze(-1).clone()

    def task(self, sources=None, sources_mask=None):
        return ConstantTask()


def test_imaginary_rows_get_relabelled_rewards_and_never_train_the_head():
    learner = tiny_learner("gru")
    learner.imaginer = ConstantImaginer(ImagineConfig(name="const", fraction=0.5), learner.head)
    replay = meta_replay(nstep=3)
    fill(replay, [(0, 0, [3, 4]), (1, 1, [5, 2]), (2, 2, [4, 4]), (3, 3, [6])])
    batch = torch_batch(replay, num_meta=4, batch=64)
    ctx = learner.policy_context(batch, encode_stub)
    imaginary = batch["meta_row"] < 2  # round(0.5 * 4) meta-episodes, the first of the (random) draw
    torch.testing.assert_close(ctx.reward[imaginary, 0], batch["nstep_weight"][imaginary].sum(1))
    torch.testing.assert_close(ctx.reward[~imaginary], batch["reward"][~imaginary])
    assert ctx.metrics["imaginary_rows"] == pytest.approx(imaginary.float().mean().item())
    assert not ctx.reward.requires_grad and not ctx.context.requires_grad


class StepImaginer(ConstantImaginer):
    """r̃ = s + 1 at meta step s: each term of a relabelled n-step sum is told apart."""

    def __call__(self, seq, mask, sources=None, sources_mask=None):
        return (torch.arange(mask.shape[1]) + 1.0).view(1, -1, 1) * mask.unsqueeze(-1)


def test_a_relabelled_nstep_reward_sums_the_imaginary_rewards_of_its_own_steps():
    learner = tiny_learner("gru")
    learner.imaginer = StepImaginer(ImagineConfig(name="step", fraction=1.0), learner.head)
    replay = meta_replay(nstep=3)
    fill(replay, [(0, 0, [3, 4]), (1, 1, [5, 2])])
    batch = torch_batch(replay, num_meta=2, batch=64)
    ctx = learner.policy_context(batch, encode_stub)
    weight, prefix = batch["nstep_weight"], batch["prefix"]  # prefix = the row's meta step (no window)
    torch.testing.assert_close(ctx.reward[:, 0], sum(weight[:, i] * (prefix + i + 1) for i in range(3)))


def test_imaginary_rows_see_the_belief_of_their_imaginary_rewards():
    learner = tiny_learner("gru")
    learner.imaginer = ConstantImaginer(ImagineConfig(name="const", fraction=0.5), learner.head)
    replay = meta_replay(nstep=3)
    metas = [(0, 0, [3, 4]), (1, 1, [5, 2]), (2, 2, [4, 4]), (3, 3, [6])]
    truth = fill(replay, metas)
    real, relabelled = online_beliefs(learner, truth, metas), online_beliefs(learner, truth, metas, reward=1.0)
    batch = torch_batch(replay, num_meta=4, batch=64)
    ctx = learner.policy_context(batch, encode_stub)  # norm() below: the statistics as this update left them
    imaginary = batch["meta_row"] < 2  # round(0.5 * 4) meta-episodes, the first of the (random) draw
    assert 0 < imaginary.sum() < 64
    for i in range(64):
        # r̃ = 1: a relabelled row's belief (now and at next_obs) is the head's on the same steps rewarded 1.
        online = relabelled if imaginary[i] else real
        key = int(batch["meta_id"][i])
        for got, at in ((ctx.context, "prefix"), (ctx.next_context, "next_prefix")):
            want = learner.norm(online[(key, int(batch[at][i]))])[0]
            torch.testing.assert_close(got[i], want, rtol=1e-5, atol=1e-5)


def test_meta_episodes_collected_in_imaginary_tasks_train_the_policy_but_not_the_head():
    from srl.belief.imagine import IMAGINARY_TASK

    learner = tiny_learner("gru")
    learner.imaginer = ConstantImaginer(ImagineConfig(name="const", fraction=1.0), learner.head)
    replay = meta_replay(nstep=3)
    fill(replay, [(0, 0, [3, 4]), (IMAGINARY_TASK, 1, [5, 2]), (2, 2, [4, 4]), (IMAGINARY_TASK, 3, [6])])
    batch = torch_batch(replay, num_meta=4, batch=64)
    imaginary_meta = batch["meta_task"] == IMAGINARY_TASK
    assert 0 < imaginary_meta.sum() < 4
    torch.manual_seed(1)
    ctx = learner.policy_context(batch, encode_stub)
    # Relabelling takes real meta-episodes only: imaginary ones keep their stored (imaginary) rewards.
    collected = imaginary_meta[batch["meta_row"]]
    torch.testing.assert_close(ctx.reward[collected], batch["reward"][collected])
    torch.testing.assert_close(ctx.reward[~collected, 0], batch["nstep_weight"][~collected].sum(1))
    assert ctx.metrics["imaginary_collected"] == pytest.approx(imaginary_meta.float().mean().item())
    # The ELBO never sees them: other rewards in the imaginary meta-episodes leave the head's loss as it was.
    changed = dict(batch, meta_reward=torch.where(imaginary_meta.unsqueeze(1), batch["meta_reward"] + 5.0,
                                                  batch["meta_reward"]))
    torch.manual_seed(1)
    assert learner.policy_context(changed, encode_stub).loss.item() == pytest.approx(ctx.loss.item(), rel=1e-6)
    torch.manual_seed(1)
    real = batch["meta_task"] != IMAGINARY_TASK
    changed_real = dict(batch, meta_reward=torch.where(real.unsqueeze(1), batch["meta_reward"] + 5.0,
                                                       batch["meta_reward"]))
    assert learner.policy_context(changed_real, encode_stub).loss.item() != pytest.approx(ctx.loss.item(), rel=1e-3)
    # imagine.fraction=0: imaginary data only from collection, no relabelling.
    collect_only = tiny_learner("gru")
    collect_only.imaginer = ConstantImaginer(ImagineConfig(name="const", fraction=0.0, collect=0.5),
                                             collect_only.head)
    plain = collect_only.policy_context(batch, encode_stub)
    torch.testing.assert_close(plain.reward, batch["reward"])
    assert plain.metrics["imaginary_rows"] == 0
    # A batch of imaginary meta-episodes only: no gradient for the head, the same metric keys.
    only = dict(batch, meta_task=torch.full_like(batch["meta_task"], IMAGINARY_TASK))
    ctx_only = learner.policy_context(only, encode_stub)
    assert ctx_only.loss.item() == 0.0 and set(ctx_only.metrics) == set(ctx.metrics)
    # Nor does it move SDVT's running composition ȳ, which real meta-episodes do.
    gmm = tiny_learner("gmm")
    start = gmm.head.y_mean.clone()
    gmm.policy_context(only, encode_stub)
    assert torch.equal(gmm.head.y_mean, start) and gmm.head.training
    gmm.policy_context(batch, encode_stub)
    assert not torch.equal(gmm.head.y_mean, start)


def test_imaginary_sources_skip_imaginary_meta_episodes():
    from srl.belief.learner import distinct_tasks

    task = torch.tensor([-1, 4, -1, 5])
    for _ in range(20):
        assert sorted(task[distinct_tasks(task, 2)].tolist()) == [4, 5]
    assert distinct_tasks(torch.tensor([-1, -1, 4]), 2) is None


def test_ldm_sources_are_distinct_training_tasks():
    from srl.belief.learner import distinct_tasks

    task = torch.tensor([3, 3, 1, 3, 2])
    for _ in range(20):
        picked = distinct_tasks(task, 3)
        assert len(set(task[picked].tolist())) == 3
    assert distinct_tasks(torch.tensor([1, 1, 1]), 2) is None


def run(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=600)


TINY = ["task=gridworld/5", "task.image_size=16", "meta.rollouts=2", "aux=none", "agent.batch_size=8",
        "agent.hidden_dim=16", "agent.feature_dim=8", "agent.num_seed_frames=40", "agent.num_expl_steps=20",
        "num_train_frames=120", "eval_every_frames=1000", "checkpoint_every_frames=1000", "meta.batch=3",
        "meta.eval_tasks=2", "save_video=false", "device=cpu", "belief.hidden_dim=16", "belief.decoder_hidden=16"]


class RightMover:
    """An agent without a belief that always moves right and records each act()'s `sample` flag."""

    belief, device = None, "cpu"

    def __init__(self) -> None:
        self.flags: list[bool] = []

    def act(self, obs, step, eval_mode, context=None, sample=False):
        self.flags.append(sample)
        return np.array([1.0, 0.0], np.float32)


def test_meta_evaluation_repeats_meta_episodes_and_forwards_the_policy_mode():
    from types import SimpleNamespace

    from srl.envs.gridworld import GridWorld
    from srl.evaluate import run_meta_episodes

    env = GridWorld(3, episode_steps=4, image_size=16, step_penalty=0.1, terminate_on_goal=False)
    tasks = [SimpleNamespace(id=0, params={"goal": (0, 2)}), SimpleNamespace(id=1, params={"goal": (1, 1)})]
    agent = RightMover()
    summary = run_meta_episodes(env, agent, tasks, rollouts=2, step=0, sample=True, repeats=3)
    assert agent.flags == [True] * (2 * 3 * 2 * 4)  # tasks × repeats × rollouts × steps
    # (0, 2): -0.1, then three steps on the goal (the wall keeps it there); (1, 1) is never reached: 4 × -0.1.
    np.testing.assert_allclose(summary["return"], [(2.9 - 0.4) / 2] * 2)
    assert summary["tasks"] == 2 and summary["never_solved"] == 1 and summary["success"] == [0.5, 0.5]
    per_task = summary["per_task"]  # each task apart: (0, 2) solved in every rollout, (1, 1) never
    assert [row["params"] for row in per_task] == [task.params for task in tasks]
    np.testing.assert_allclose([row["return"] for row in per_task], [[2.9, 2.9], [-0.4, -0.4]])
    assert [row["success"] for row in per_task] == [[1.0, 1.0], [0.0, 0.0]]
    # Without a success flag (cheetah_vel's dense reward) no task counts as solved or not: neither key is reported.
    import gymnasium as gym

    class NoSuccess(gym.Wrapper):
        def step(self, action):
            obs, reward, terminated, truncated, info = self.env.step(action)
            return obs, reward, terminated, truncated, {k: v for k, v in info.items() if k != "success"}

    dense = run_meta_episodes(NoSuccess(env), agent, tasks, rollouts=2, step=0)
    assert dense["return"] == pytest.approx(summary["return"]) and not {"success", "never_solved"} & set(dense)


def test_meta_evaluation_reports_each_rollouts_length():
    from types import SimpleNamespace

    from srl.envs.gridworld import GridWorld
    from srl.evaluate import run_meta_episodes

    class LateMover(RightMover):
        """Stays through the first rollout (4 steps), then moves right: onto the goal at (0, 1), which ends it."""

        def act(self, obs, step, eval_mode, context=None, sample=False):
            return super().act(obs, step, eval_mode) * (len(self.flags) > 4)

    env = GridWorld(3, episode_steps=4, image_size=16, step_penalty=0.1, terminate_on_goal=True)
    summary = run_meta_episodes(env, LateMover(), [SimpleNamespace(id=0, params={"goal": (0, 1)})], rollouts=2, step=0)
    assert summary["length"] == [4.0, 1.0] and summary["success"] == [0.0, 1.0]


# Every registered head trains; these add the imaginers and the heads' other modes.
HEAD_RUNS = {name: [f"belief={name}"] for name, (_, head) in BELIEF_HEADS.items() if head is not None} | {
             "rl2": ["belief=gru", "belief.decoder=false"],
             "gmm": ["belief=gmm", "belief.n_subtasks=4"],
             "gru-ldm": ["belief=gru", "imagine=ldm", "imagine.n_mix=3", "aux=srl"],
             "gmm-sdvt": ["belief=gmm", "belief.n_subtasks=4", "imagine=sdvt"],
             "drm-gru": ["agent=drm", "belief=gru", "agent.dormant_every=2"],
             "gru-ldm-state": ["belief=gru", "imagine=ldm", "imagine.collect=0.5", "belief.input=state"],
             "gru-decode-state": ["belief=gru", "belief.state_coef=1"],
             "gru-ldm-policy": ["belief=gru", "belief.policy_encoder=true", "imagine=ldm", "imagine.collect=0.5"]}


def test_every_registered_imaginer_has_a_training_run():
    named = {arg.partition("=")[2] for run in HEAD_RUNS.values() for arg in run if arg.startswith("imagine=")}
    assert set(IMAGINERS) - {"none"} <= named, "add a run of the new imaginer (with a head it suits) to HEAD_RUNS"


@pytest.mark.parametrize("name", HEAD_RUNS)
def test_each_head_trains_and_evaluates_per_rollout(tmp_path, head_run, name):
    heads, run_dir = HEAD_RUNS[name], head_run(name)
    header = (run_dir / "update.csv").read_text().splitlines()[0]
    assert "belief/belief_loss" in header
    assert ("belief/policy_belief_loss" in header) == ("belief.policy_encoder=true" in heads)
    assert ("belief/state_rec" in header) == ("belief.state_coef=1" in heads)
    if "imagine=ldm" in heads or "imagine=sdvt" in heads:
        assert "belief/imaginary_reward" in header
    assert ("aux/" in header) == ("aux=srl" in heads)  # the composition: aux=srl belief=gru imagine=ldm
    evals = (run_dir / "eval.csv").read_text().splitlines()
    assert {"test_return_r1", "test_return_r2", "train_success_r2", "test_never_solved"} <= set(evals[0].split(","))
    assert len(evals) == 3  # frame 0 and the end
    result = run(str(ROOT / "eval.py"), f"checkpoint={run_dir / 'checkpoint.pt'}", "device=cpu", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((run_dir / "eval.json").read_text())
    assert summary["train"]["tasks"] == 14 and summary["test"]["tasks"] == 7  # every task of 5x5's splits
    assert len(summary["test"]["return"]) == len(summary["test"]["success"]) == 2
    assert 0 <= summary["test"]["never_solved"] <= 7
    assert summary["episode_reward"] == summary["test"]["return"][-1]
    assert summary["episode_length"] == summary["test"]["length"][-1]  # the headline's rollouts, not all of them
    if name == "gru":  # viz=true has no belief to act with: refused before anything is written
        (run_dir / "eval.json").unlink()
        result = run(str(ROOT / "eval.py"), f"checkpoint={run_dir / 'checkpoint.pt'}", "viz=true", cwd=tmp_path)
        assert result.returncode != 0 and "does not take a meta-RL checkpoint" in result.stderr
        assert not (run_dir / "eval.json").exists() and not (run_dir / "viz").exists()


def test_meta_run_logs_rollouts_and_resumes_with_fresh_meta_episode_ids(tmp_path):
    run_dir = tmp_path / "run"
    tiny = [a for a in TINY if not a.startswith(("meta.rollouts=", "checkpoint_every_frames="))]
    args = [str(ROOT / "train.py"), *tiny, "meta.rollouts=3", "belief=set", "checkpoint_every_frames=40",
            f"hydra.run.dir={run_dir}"]
    assert run(*args, cwd=tmp_path).returncode == 0
    rows = (run_dir / "train.csv").read_text().splitlines()
    header = rows[0].split(",")
    meta, rollout = header.index("meta_episode"), header.index("rollout")
    cells = [r.split(",") for r in rows[1:]]
    assert [c[rollout] for c in cells[:4]] == ["0", "1", "2", "0"]
    assert [c[meta] for c in cells[:4]] == ["0", "0", "0", "1"]
    # A crash after the last checkpoint: resume from the previous one. Rollouts stored after it stay in the replay
    # with their ids, so the resumed run numbers its meta-episodes after them and no two groups merge.
    (run_dir / "checkpoint.pt").unlink()
    result = run(*args, cwd=tmp_path)
    assert result.returncode == 0 and "resumed from" in result.stdout + result.stderr, result.stderr[-2000:]
    replay = ReplayBuffer(100_000, (3, 16, 16), 2, 1, 3, 0.95, save_dir=run_dir / "replay", meta=True)
    replay.load()
    ids = [int(replay._fields["meta_id"][s]) for _, s, _ in replay._episodes]
    rollouts = [int(replay._fields["rollout"][s]) for _, s, _ in replay._episodes]
    assert ids == sorted(ids)
    assert all(r == (0 if i == 0 or ids[i - 1] != ids[i] else rollouts[i - 1] + 1) for i, r in enumerate(rollouts))
    assert max(rollouts) <= 2
    starts = [i for i, r in enumerate(rollouts) if r == 0]
    assert len({ids[i] for i in starts}) == len(starts)  # no id given to two meta-episodes


def test_oracle_runs_collect_on_test_tasks_too(tmp_path):
    tiny = [a for a in TINY if not a.startswith("num_train_frames=")]
    run_dir = tmp_path / "run"
    result = run(str(ROOT / "train.py"), *tiny, "belief=none", "num_train_frames=400", "meta.oracle=true",
                 f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    header, *rows = (run_dir / "train.csv").read_text().splitlines()
    ids = {int(row.split(",")[header.split(",").index("task_id")]) for row in rows}
    # gridworld/5 has 14 train goals (ids 0..13) and 7 test goals, which the oracle draws as ids 14..20.
    assert max(ids) >= 14 and ids <= set(range(21)), ids


def test_collection_in_imaginary_tasks_logs_flags_and_stores_decoder_rewards(tmp_path):
    from srl.belief.imagine import IMAGINARY_TASK

    run_dir = tmp_path / "run"
    tiny = [a for a in TINY if not a.startswith("num_train_frames=")]
    result = run(str(ROOT / "train.py"), *tiny, "num_train_frames=400", "belief=gru", "imagine=ldm",
                 "imagine.collect=0.6", f"hydra.run.dir={run_dir}", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    rows = (run_dir / "train.csv").read_text().splitlines()
    header = rows[0].split(",")
    cells = [dict(zip(header, r.split(","))) for r in rows[1:]]
    flags = [float(c["imaginary"]) for c in cells]
    assert 1.0 in flags and 0.0 in flags
    assert all(f == 0.0 for c, f in zip(cells, flags) if int(c["step"]) <= 40)  # none before updates start
    replay = ReplayBuffer(100_000, (3, 16, 16), 2, 1, 3, 0.95, save_dir=run_dir / "replay", meta=True)
    replay.load()
    task = np.array([int(replay._fields["task_id"][s]) for _, s, _ in replay._episodes])
    rewards = [replay._fields["reward"][s:s + n] for _, s, n in replay._episodes]
    assert (task == IMAGINARY_TASK).sum() == sum(flags)  # one replay episode per rollout row
    imagined = np.concatenate([r for r, t in zip(rewards, task) if t == IMAGINARY_TASK])
    real = np.concatenate([r for r, t in zip(rewards, task) if t != IMAGINARY_TASK])
    assert set(np.unique(real)) <= {0.0, 1.0}  # the env's sparse goal reward
    assert not set(np.unique(imagined)) <= {0.0, 1.0}  # the decoder's


@pytest.mark.parametrize("args, message", [
    (["belief=gru"], "meta.rollouts"),
    (["meta.oracle=true"], "meta.oracle=True is invalid: it must be false unless meta-episodes are on"),
    (["meta.rollouts=2", "task=dmc/walker_walk"], "unknown task family"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=gru", "imagine=sdvt"], "needs belief=gmm"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=set", "imagine=ldm"], "belief.decoder=true"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=gru", "imagine=ldm", "imagine.collect=1"], "imagine.collect"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=gru", "imagine=ldm", "imagine.fraction=0"], "no imaginary data"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=gru", "meta.window=4", "meta.burn_in=2"], "meta.window"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=gru", "belief.input=pixels"], "must be latent or state"),
    (["meta.rollouts=2", "task=gridworld/5", "belief=set", "belief.policy_encoder=true"],
     "belief.decoder=false has no ELBO: its head is critic-trained already"),
    (["meta.rollouts=2", "task=metaworld/ml1-reach", "belief=gru", "belief.input=state"],
     "task metaworld/ml1-reach has no low-dimensional state (suites with one: gridworld, dmc)"),
])
def test_bad_meta_configs_fail_at_start_and_write_nothing(tmp_path, args, message):
    result = run(str(ROOT / "train.py"), *args, f"hydra.run.dir={tmp_path / 'run'}", cwd=tmp_path)
    assert result.returncode == 2 and message in result.stderr
    assert not (tmp_path / "run").exists()


def test_evaluation_policy_options_are_checked():
    from srl.config import AgentConfig, EvalConfig, TaskConfig, TrainConfig

    with pytest.raises(ValueError, match="policy='best' is invalid: it must be mean or sample"):
        EvalConfig(checkpoint="run/checkpoint.pt", policy="best")
    with pytest.raises(ValueError, match="meta_repeats=0 is invalid"):
        EvalConfig(checkpoint="run/checkpoint.pt", meta_repeats=0)
    with pytest.raises(ValueError, match="eval_policy='greedy' is invalid: it must be mean or sample"):
        TrainConfig(agent=AgentConfig(), aux={"name": "none"},
                    task=TaskConfig(name="gridworld/5", reward_mode="sparse"),
                    belief={"name": "none"}, imagine={"name": "none"}, eval_policy="greedy")
