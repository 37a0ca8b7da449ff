"""Replay buffer and loader, checked against brute-force loops over the episodes the tests keep themselves."""
import os
import threading
import types
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from srl.replay import ReplayBuffer, ReplayLoader, bytes_per_transition

FRAME = (3, 2, 2)
A = 3
GAMMA = 0.9


def frame_of(episode: int, step: int) -> np.ndarray:
    """A frame whose pixels say which (episode, step) it is: channel 0 = episode % 256, channel 1 = step."""
    frame = np.empty(FRAME, np.uint8)
    frame[0], frame[1], frame[2] = episode % 256, step, 7
    return frame


def fill(replay: ReplayBuffer, lengths, rng, first=0, p_done=0.0) -> dict[int, dict]:
    """Add episodes of the given lengths; returns {episode id: its data} as the test's own reference copy."""
    episodes = {}
    for e, length in enumerate(lengths, first):
        action = rng.uniform(-1, 1, (length, A)).astype(np.float32)
        action[:, 0], action[:, 1] = e, np.arange(length)  # the action also says where it came from
        ep = dict(frame=[frame_of(e, 0)], action=action,
                  reward=rng.normal(size=length).astype(np.float32),
                  discount=(rng.random(length) >= p_done).astype(np.float32))
        replay.add_first(ep["frame"][0])
        for t in range(length):
            ep["frame"].append(frame_of(e, t + 1))
            replay.add(ep["action"][t], ep["reward"][t], ep["discount"][t], ep["frame"][-1])
        replay.end_episode()
        episodes[e] = ep
    return episodes


def decode(obs: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(episode % 256, step) of every frame in stacked observations (..., k*3, H, W) -> two (..., k) arrays."""
    frames = obs.reshape(*obs.shape[:-3], k, *FRAME)
    return frames[..., 0, 0, 0].astype(int), frames[..., 1, 0, 0].astype(int)


def expected(ep: dict, t: int, k: int, nstep: int, seq_len: int = 0, seq_obs: int = 0) -> dict:
    """One sample computed the slow, obvious way."""
    length = len(ep["reward"])

    def stack(pos):
        return np.concatenate([ep["frame"][max(pos - k + 1 + j, 0)] for j in range(k)])

    m = min(nstep, length - t)
    reward, discount = 0.0, 1.0
    for i in range(m):
        reward += discount * ep["reward"][t + i]
        discount *= GAMMA * ep["discount"][t + i]
    out = dict(obs=stack(t), action=ep["action"][t], reward=reward, discount=discount, next_obs=stack(t + m))
    if seq_len:
        last = [min(t + i, length - 1) for i in range(seq_len)]
        out["seq_action"] = ep["action"][last]
        out["seq_reward"] = ep["reward"][last]
        out["seq_mask"] = np.array([t + i < length for i in range(seq_len)], np.float32)
    if seq_obs:
        out["seq_next_obs"] = np.stack([stack(min(t + 1 + i, length)) for i in range(seq_obs)])
    return out


def check_against_brute_force(episodes, batch, k, nstep, seq_len=0, seq_obs=0):
    ep_ids, steps = decode(batch["obs"], k)
    for b in range(len(batch["obs"])):
        e = int(batch["action"][b, 0])  # the full id; the frame only holds it mod 256
        assert ep_ids[b, -1] == e % 256
        want = expected(episodes[e], steps[b, -1], k, nstep, seq_len, seq_obs)
        for key, value in want.items():
            np.testing.assert_allclose(batch[key][b].ravel(), np.ravel(value), rtol=1e-5, atol=1e-6, err_msg=key)


def test_nstep_reward_discount_and_stacks_match_brute_force_across_ring_wrap():
    rng = np.random.default_rng(0)
    k, nstep = 3, 4
    replay = ReplayBuffer(60, FRAME, A, frame_stack=k, nstep=nstep, discount=GAMMA)
    # Lengths 1..9 (many shorter than nstep) and 30 % terminations, so horizons are cut both ways.
    lengths = rng.integers(1, 10, size=300)
    episodes = fill(replay, lengths, rng, p_done=0.3)
    assert sum(lengths + 1) > replay.num_slots  # the ring has wrapped around
    batch = replay.sample(3000, rng)
    assert batch["obs"].shape == (3000, 3 * k, 2, 2) and batch["obs"].dtype == np.uint8
    assert batch["next_obs"].shape == (3000, 3 * k, 2, 2) and batch["next_obs"].dtype == np.uint8
    assert batch["action"].shape == (3000, A) and batch["action"].dtype == np.float32
    for key in ("reward", "discount"):
        assert batch[key].shape == (3000, 1) and batch[key].dtype == np.float32
    check_against_brute_force(episodes, batch, k, nstep)
    # The cases the brute force must have covered: short horizons at the end, and terminations inside one.
    _, steps = decode(batch["obs"], k)
    assert (batch["discount"] == 0).any() and (batch["discount"] > 0).any()
    assert (batch["discount"] == np.float32(GAMMA)).any()  # a one-step horizon at an episode end
    assert (steps[:, -1] == 0).any()


def test_frame_stacks_never_cross_an_episode_start():
    rng = np.random.default_rng(1)
    k = 4
    replay = ReplayBuffer(1000, FRAME, A, frame_stack=k, nstep=1, discount=GAMMA)
    fill(replay, [2, 5, 1, 3] * 5, rng)
    batch = replay.sample(2000, rng)
    for obs in (batch["obs"], batch["next_obs"]):
        ep_ids, steps = decode(obs, k)
        assert (ep_ids == ep_ids[:, -1:]).all()  # every frame of a stack from the same episode
        # frames t-k+1..t clamped at 0, newest last
        np.testing.assert_array_equal(steps, np.maximum(steps[:, -1:] + np.arange(1 - k, 1), 0))
    _, steps = decode(batch["obs"], k)
    assert (steps[:, -1] == 0).any()
    np.testing.assert_array_equal(decode(batch["next_obs"], k)[1][:, -1], steps[:, -1] + 1)


def test_eviction_of_oldest_episodes_by_transition_capacity():
    rng = np.random.default_rng(2)
    replay = ReplayBuffer(100, FRAME, A, frame_stack=2, nstep=2, discount=GAMMA)
    lengths = [30, 20, 40, 10, 35, 25, 30]
    fill(replay, lengths, rng)
    # Oldest first, whole episodes, until the new one fits: 35 evicts 30 and 20, 25 evicts 40, 30 fits exactly.
    assert len(replay) == 100 and replay.num_episodes == 4
    ids = set(replay.sample(5000, rng)["action"][:, 0].astype(int))
    assert ids == {3, 4, 5, 6}  # evicted episodes never come back, every stored one does


def test_eviction_by_frame_slots_with_one_step_episodes():
    rng = np.random.default_rng(3)
    replay = ReplayBuffer(2000, FRAME, A, frame_stack=1, nstep=1, discount=GAMMA)
    fill(replay, [1] * 1600, rng)
    # Each one-step episode needs two frame slots, so the ring (not the 2000 transitions) is the limit.
    assert replay.num_episodes == replay.num_slots // 2 == len(replay) < 1600
    ids = replay.sample(4000, rng)["action"][:, 0]
    assert ids.min() >= 1600 - replay.num_episodes


def test_sequences_match_brute_force():
    rng = np.random.default_rng(4)
    k, nstep, seq_len, seq_obs = 2, 3, 4, 3
    replay = ReplayBuffer(500, FRAME, A, frame_stack=k, nstep=nstep, discount=GAMMA, seq_len=seq_len,
                          seq_obs=seq_obs)
    episodes = fill(replay, rng.integers(1, 8, size=40), rng, p_done=0.2)
    batch = replay.sample(1000, rng)
    assert batch["seq_action"].shape == (1000, seq_len, A) and batch["seq_action"].dtype == np.float32
    assert batch["seq_reward"].shape == (1000, seq_len) and batch["seq_reward"].dtype == np.float32
    assert batch["seq_mask"].shape == (1000, seq_len) and batch["seq_mask"].dtype == np.float32
    assert batch["seq_next_obs"].shape == (1000, seq_obs, 3 * k, 2, 2) and batch["seq_next_obs"].dtype == np.uint8
    assert 0 < batch["seq_mask"].mean() < 1
    check_against_brute_force(episodes, batch, k, nstep, seq_len, seq_obs)


def test_sampling_is_uniform_over_transitions():
    rng = np.random.default_rng(5)
    replay = ReplayBuffer(1000, FRAME, A, frame_stack=1, nstep=1, discount=GAMMA)
    lengths = [3, 40, 7, 50]  # uniform over episodes would over-sample the short ones ~10x
    fill(replay, lengths, rng)
    n = 200_000
    action = replay.sample(n, rng)["action"]
    counts = np.zeros((len(lengths), max(lengths)))
    np.add.at(counts, (action[:, 0].astype(int), action[:, 1].astype(int)), 1)
    per_transition = np.concatenate([counts[e, :length] for e, length in enumerate(lengths)])
    assert counts.sum() == per_transition.sum()  # nothing outside the episodes
    assert np.abs(per_transition / (n / sum(lengths)) - 1).max() < 0.1  # expected 2000 each, σ ≈ 45


def test_persistence_round_trip_and_eviction_deletes_files(tmp_path):
    rng = np.random.default_rng(6)
    make = lambda: ReplayBuffer(50, FRAME, A, frame_stack=2, nstep=3, discount=GAMMA, seq_len=2, seq_obs=1,
                                save_dir=tmp_path)
    replay = make()
    fill(replay, [20, 15, 25, 10, 30], rng, p_done=0.1)
    assert replay.num_episodes == 2  # 10 + 30
    assert sorted(os.listdir(tmp_path)) == ["00000003_10.npz", "00000004_30.npz"]

    loaded = make()
    assert loaded.load() == 2
    assert len(loaded) == len(replay) and loaded.num_episodes == replay.num_episodes
    a, b = replay.sample(500, np.random.default_rng(7)), loaded.sample(500, np.random.default_rng(7))
    assert a.keys() == b.keys()
    for key in a:
        np.testing.assert_array_equal(a[key], b[key], err_msg=key)

    fill(loaded, [12], rng, first=5)  # the index continues; the oldest episode is evicted
    assert sorted(os.listdir(tmp_path)) == ["00000004_30.npz", "00000005_12.npz"]


def test_load_keeps_only_the_newest_episodes_that_fit(tmp_path):
    rng = np.random.default_rng(8)
    fill(ReplayBuffer(100, FRAME, A, 1, 1, GAMMA, save_dir=tmp_path), [30, 30, 30], rng)
    small = ReplayBuffer(70, FRAME, A, 1, 1, GAMMA, save_dir=tmp_path)
    assert small.load() == 2 and len(small) == 60
    assert set(small.sample(1000, rng)["action"][:, 0].astype(int)) == {1, 2}


def test_load_skips_truncated_corrupt_and_mislabelled_files_with_a_warning(tmp_path):
    rng = np.random.default_rng(9)
    fill(ReplayBuffer(1000, FRAME, A, 1, 1, GAMMA, save_dir=tmp_path), [5, 6, 7, 8, 9], rng)
    truncated, corrupt, mislabelled = tmp_path / "00000001_6.npz", tmp_path / "00000002_7.npz", "00000003_4.npz"
    data = truncated.read_bytes()
    truncated.write_bytes(data[: len(data) // 2])
    data = corrupt.read_bytes()
    first_frame = frame_of(2, 0).tobytes()
    assert data.count(first_frame) == 1
    corrupt.write_bytes(data.replace(first_frame, frame_of(9, 0).tobytes()))  # valid pixels: only the CRC can tell
    os.replace(tmp_path / "00000003_8.npz", tmp_path / mislabelled)

    replay = ReplayBuffer(1000, FRAME, A, 1, 1, GAMMA, save_dir=tmp_path)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert replay.load() == 2
    messages = " ".join(str(w.message) for w in caught)
    for name in (truncated.name, corrupt.name, mislabelled):
        assert name in messages
    assert len(caught) == 3
    assert len(replay) == 5 + 9
    assert set(replay.sample(500, rng)["action"][:, 0].astype(int)) == {0, 4}
    fill(replay, [3], rng, first=5)
    assert (tmp_path / "00000005_3.npz").exists()  # after the highest index on disk, readable or not


def test_bad_input_is_refused():
    replay = ReplayBuffer(10, FRAME, A, 3, 1, GAMMA)
    with pytest.raises(ValueError, match="uint8 frame"):
        replay.add_first(np.zeros((9, 2, 2), np.uint8))  # a stacked observation instead of a frame
    with pytest.raises(ValueError, match="before any episode"):
        replay.sample(4, np.random.default_rng(0))
    replay.add_first(frame_of(0, 0))
    with pytest.raises(RuntimeError, match="at least one add"):
        replay.end_episode()
    replay.add_first(frame_of(0, 0))
    for t in range(11):
        replay.add(np.zeros(A), 0.0, 1.0, frame_of(0, t + 1))
    with pytest.raises(ValueError, match="exceeds the capacity"):
        replay.end_episode()


def test_bytes_per_transition_and_lazy_allocation():
    assert bytes_per_transition() <= 22_000  # DrQ-v2's stacked storage: 63.5 KB
    rss = lambda: int(Path("/proc/self/statm").read_text().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    before = rss()
    big = ReplayBuffer(200_000, (3, 84, 84), 6, 3, 3, 0.99)  # 4.3 GB of address space
    assert rss() - before < 50e6 and big.nbytes == 0


def test_loader_yields_tensors_and_closes():
    rng = np.random.default_rng(10)
    replay = ReplayBuffer(200, FRAME, A, frame_stack=3, nstep=3, discount=GAMMA, seq_len=2, seq_obs=1)
    fill(replay, [10, 20], rng)
    before = set(threading.enumerate())
    loader = ReplayLoader(replay, batch_size=16, seed=0, device="cpu", prefetch=2)
    started = set(threading.enumerate()) - before
    want = {"obs": (torch.uint8, (16, 9, 2, 2)), "next_obs": (torch.uint8, (16, 9, 2, 2)),
            "action": (torch.float32, (16, A)), "reward": (torch.float32, (16, 1)),
            "discount": (torch.float32, (16, 1)), "seq_action": (torch.float32, (16, 2, A)),
            "seq_reward": (torch.float32, (16, 2)), "seq_mask": (torch.float32, (16, 2)),
            "seq_next_obs": (torch.uint8, (16, 1, 9, 2, 2))}
    for _, batch in zip(range(5), loader):
        assert {key: (value.dtype, tuple(value.shape)) for key, value in batch.items()} == want
        assert all(value.device.type == "cpu" for value in batch.values())
    loader.close()
    assert started and not any(thread.is_alive() for thread in started)
    with pytest.raises(StopIteration):
        next(loader)


def test_loader_reraises_sampling_errors():
    def sample(batch_size, rng):
        raise RuntimeError("boom in the sampler")

    loader = ReplayLoader(types.SimpleNamespace(sample=sample), batch_size=4, seed=0, device="cpu")
    for _ in range(2):  # and again on a later call, instead of hanging
        with pytest.raises(RuntimeError, match="boom in the sampler"):
            next(loader)
    loader.close()


def test_background_sampling_while_adding_never_sees_torn_episodes():
    rng = np.random.default_rng(11)
    k = 3
    replay = ReplayBuffer(120, FRAME, A, frame_stack=k, nstep=3, discount=GAMMA, seq_obs=2, seq_len=2)
    fill(replay, [10], rng)
    loader = ReplayLoader(replay, batch_size=64, seed=1, device="cpu", prefetch=1)
    batches = []
    for e in range(1, 400):  # evicts constantly and wraps the ring
        fill(replay, [int(rng.integers(1, 12))], rng, first=e)
        batches.append(next(loader))
    loader.close()
    for batch in batches:
        action, obs_ids, obs_steps = batch["action"].numpy(), *decode(batch["obs"].numpy(), k)
        next_ids, _ = decode(batch["next_obs"].numpy(), k)
        seq_ids, _ = decode(batch["seq_next_obs"].numpy(), k)
        assert (obs_ids == action[:, :1] % 256).all() and (next_ids == action[:, :1] % 256).all()
        assert (seq_ids == action[:, None, :1] % 256).all()
        assert (obs_steps[:, -1] == action[:, 1]).all()


def test_the_next_episode_after_delete_episodes_from_takes_the_cut_index(tmp_path):
    def fill(replay, n):
        for _ in range(n):
            replay.add_first(np.zeros((3, 2, 2), np.uint8))
            replay.add(np.zeros(2), 0.0, 1.0, np.zeros((3, 2, 2), np.uint8))
            replay.end_episode()

    fill(ReplayBuffer(100, (3, 2, 2), 2, 1, 1, 0.9, save_dir=tmp_path), 5)
    replay = ReplayBuffer(100, (3, 2, 2), 2, 1, 1, 0.9, save_dir=tmp_path)
    replay.delete_episodes_from(3)
    replay.load()
    assert replay.next_index == 3
    fill(replay, 1)
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"0000000{i}_1.npz" for i in range(4)]
