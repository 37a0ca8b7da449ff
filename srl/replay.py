"""Replay: a ring of frames stored once, n-step and sequence sampling, episode persistence, a prefetching loader.

Layout. One ring of `num_slots` slots. Slot s holds one frame and the per-transition fields (action, reward,
discount) of the transition that leaves that frame. An episode of L transitions occupies L + 1 consecutive
slots (modulo num_slots): frames 0..L, transitions in its first L slots (the last slot's fields are zero).
Episodes are written at the head and evicted whole from the tail, so the occupied slots are always one
contiguous arc and `(first_slot + position) % num_slots` addresses frames and fields alike: sampling is plain
numpy fancy indexing, and no observation is ever stored stacked.

Sizing. `capacity` counts transitions. The ring has capacity + max(capacity // 50, 1000) slots, because each
episode needs one frame more than it has transitions: the transition capacity is the binding limit while
episodes average at least 50 steps (or the buffer holds at most 1000 episodes); with shorter episodes the ring
fills first and fewer transitions are kept. The arrays come from np.empty, so pages are touched only when an
episode is written to them.
"""
from __future__ import annotations

import os
import queue
import re
import threading
import warnings
import zipfile
from collections import deque
from pathlib import Path
from typing import Callable, Iterator

import numpy as np
import torch

from srl.atomic import atomic_write

_EPISODE_FILE = re.compile(r"^(\d{8})_(\d+)\.npz$")
# Fields that sample() turns into n-step quantities; every other per-transition field is returned as is at t.
_NSTEP_FIELDS = ("reward", "discount")
# Per-transition fields of meta-RL replays: the task, the meta-episode, the rollout in it, the step in it.
META_FIELDS = {"task_id": np.int32, "meta_id": np.int64, "rollout": np.int32, "meta_step": np.int32}


def _file_name(index: int, length: int) -> str:
    return f"{index:08d}_{length}.npz"


class ReplayBuffer:
    """Completed episodes in a ring of frames, sampled uniformly over transitions (see the module docstring)."""

    def __init__(self, capacity: int, frame_shape: tuple[int, ...], action_dim: int, frame_stack: int,
                 nstep: int, discount: float, seq_len: int = 0, seq_obs: int = 0,
                 save_dir: str | os.PathLike | None = None, meta: bool = False, state_dim: int = 0,
                 rollouts: int = 0) -> None:
        """meta: a meta-RL replay; `rollouts` > 0: a meta-episode is whole with that many rollouts, and sample_meta
        draws only whole ones (0: every stored one)."""
        if capacity <= 0 or action_dim <= 0 or frame_stack <= 0 or nstep <= 0:
            raise ValueError("capacity, action_dim, frame_stack and nstep must be positive")
        if not 0 <= seq_obs <= seq_len:
            raise ValueError(f"need 0 <= seq_obs <= seq_len, got seq_obs={seq_obs}, seq_len={seq_len}")
        self.capacity = capacity
        self.frame_shape = tuple(frame_shape)  # (C, H, W)
        self.action_dim = action_dim
        self.frame_stack = frame_stack
        self.nstep = nstep
        self.discount = discount  # γ
        self.seq_len = seq_len
        self.seq_obs = seq_obs
        self.num_slots = capacity + max(capacity // 50, 1000)

        self._frames = np.empty((self.num_slots, *self.frame_shape), np.uint8)
        # The env's low-dim state of each frame (state_dim > 0: a belief with belief.input=state reads it).
        self.state_dim = state_dim
        self._states = np.empty((self.num_slots, state_dim), np.float32) if state_dim else None
        # One row per slot. A new per-transition field (task id, meta-episode id, rollout index) is one more entry
        # here and an argument of add(): storing, eviction, persistence and sample() all iterate over this dict.
        self._fields = {
            "action": np.empty((self.num_slots, action_dim), np.float32),
            "reward": np.empty(self.num_slots, np.float32),
            "discount": np.empty(self.num_slots, np.float32),
        }
        # Meta-RL (SPEC §6): each rollout is one episode of the ring; these tie rollouts into meta-episodes.
        self.meta, self.rollouts = meta, rollouts
        if meta:
            self._fields.update({name: np.empty(self.num_slots, dtype) for name, dtype in META_FIELDS.items()})
        self._episodes: deque[tuple[int, int, int]] = deque()  # (episode index, first slot, length), oldest first
        self._num_transitions = 0
        self._head = 0  # slot where the next episode starts
        self._rebuild_tables()
        self._pending: dict[str, list] | None = None  # the episode being collected
        # Held by sample() for its whole gather and by every change to the ring, so a sampler thread never sees
        # a half-written episode or one that is being evicted.
        self._lock = threading.Lock()

        self.save_dir = Path(save_dir) if save_dir is not None else None
        self._next_index = 0
        if self.save_dir is not None:
            self.save_dir.mkdir(parents=True, exist_ok=True)
            # Number new episodes after any files already there, so none is ever overwritten.
            self._next_index = max((index + 1 for index, _, _ in self._episode_files()), default=0)

    # ---------------------------------------------------------------- adding
    def add_first(self, frame: np.ndarray, state: np.ndarray | None = None) -> None:
        """Start an episode with its reset frame, uint8 (C, H, W) [and the env's state (S,), with state_dim]."""
        if self._pending is not None and self._pending["reward"]:
            raise RuntimeError("add_first() inside an unfinished episode: call end_episode() first")
        self._pending = {"frame": [self._checked_frame(frame)], **{name: [] for name in self._fields}}
        if self.state_dim:
            self._pending["state"] = [self._checked_state(state)]

    def add(self, action: np.ndarray, reward: float, discount: float, frame: np.ndarray,
            state: np.ndarray | None = None, **meta: int) -> None:
        """Append one transition: action, reward, discount (0 on termination), the new frame [and the env's state after
        it, with state_dim]; a meta replay also takes task_id, meta_id, rollout, meta_step (transitions before it)."""
        if self._pending is None:
            raise RuntimeError("add() before add_first()")
        if self.meta and set(meta) != set(META_FIELDS) or not self.meta and meta:
            raise ValueError(f"add() takes {sorted(META_FIELDS) if self.meta else 'no'} meta fields, "
                             f"got {sorted(meta)}")
        self._pending["action"].append(np.asarray(action, np.float32).reshape(self.action_dim))
        self._pending["reward"].append(reward)
        self._pending["discount"].append(discount)
        for name, value in meta.items():
            self._pending[name].append(value)
        self._pending["frame"].append(self._checked_frame(frame))
        if self.state_dim:
            self._pending["state"].append(self._checked_state(state))

    def discard_episode(self) -> None:
        """Drop the episode being collected (e.g. after a simulator fault); nothing of it is stored."""
        self._pending = None

    def end_episode(self) -> None:
        """Store the finished episode (it becomes sampleable) and write it to save_dir when one is set."""
        pending, self._pending = self._pending, None
        if pending is None or not pending["reward"]:
            raise RuntimeError("end_episode() needs add_first() and at least one add()")
        episode = {key: np.stack(pending.pop(key)) for key in self._per_frame}
        episode.update({name: np.asarray(values, self._fields[name].dtype) for name, values in pending.items()})
        index = self._next_index
        evicted = self._store(episode, index)
        self._next_index += 1
        if self.save_dir is not None:
            # Save before deleting: a crash in between leaves one episode too many on disk, never one too few.
            self._save(episode, index)
            for old_index, old_length in evicted:
                (self.save_dir / _file_name(old_index, old_length)).unlink(missing_ok=True)

    def _checked_frame(self, frame: np.ndarray) -> np.ndarray:
        frame = np.asarray(frame)
        if frame.shape != self.frame_shape or frame.dtype != np.uint8:
            raise ValueError(f"expected one uint8 frame of shape {self.frame_shape}, "
                             f"got {frame.dtype} {frame.shape} (pass the newest frame, not the stacked observation)")
        return frame.copy()  # the env may reuse its buffer

    def _checked_state(self, state: np.ndarray | None) -> np.ndarray:
        if state is None or np.shape(state) != (self.state_dim,):
            raise ValueError(f"this replay stores the env's state with each frame: expected shape "
                             f"({self.state_dim},), got {None if state is None else np.shape(state)}")
        return np.asarray(state, np.float32).copy()

    @property
    def _per_frame(self) -> tuple[str, ...]:
        """The episode keys with one entry per frame (L + 1); the fields have one per transition."""
        return ("frame", "state") if self.state_dim else ("frame",)

    def _store(self, episode: dict[str, np.ndarray], index: int) -> list[tuple[int, int]]:
        """Evict the oldest episodes until `episode` fits, write it at the head; returns (index, length) evicted."""
        length = len(episode["reward"])
        if length > self.capacity:
            raise ValueError(f"episode of {length} transitions exceeds the capacity {self.capacity}")
        evicted = []
        with self._lock:
            while self._episodes and (self._num_transitions + length > self.capacity
                                      or self._num_slots_used + length + 1 > self.num_slots):
                evicted.append(self._evict_oldest())
            # A meta-episode whose first rollouts are gone has no true prefix for its belief: it goes whole.
            while self.meta and self._episodes and self._fields["rollout"][self._episodes[0][1]] != 0:
                evicted.append(self._evict_oldest())
            self._write(episode, (self._head + np.arange(length + 1)) % self.num_slots)
            self._episodes.append((index, self._head, length))
            self._num_transitions += length
            self._head = (self._head + length + 1) % self.num_slots
            self._rebuild_tables()
        return evicted

    def _evict_oldest(self) -> tuple[int, int]:
        old_index, _, old_length = self._episodes.popleft()
        self._num_transitions -= old_length
        return old_index, old_length

    def _write(self, episode: dict[str, np.ndarray], slots: np.ndarray) -> None:
        self._frames[slots] = episode["frame"]
        if self.state_dim:
            self._states[slots] = episode["state"]
        for name, array in self._fields.items():
            array[slots[:-1]] = episode[name]
            array[slots[-1]] = 0  # the last frame starts no transition

    def _rebuild_tables(self) -> None:
        # Per-episode arrays for vectorised sampling; rebuilt once per stored episode (a few thousand at most).
        self._starts = np.array([start for _, start, _ in self._episodes], np.int64)
        self._lengths = np.array([length for _, _, length in self._episodes], np.int64)
        self._ends = np.cumsum(self._lengths)  # transition count up to and including each episode
        if self.meta:
            # A meta-episode is a run of consecutive episodes with one meta_id and rollouts 0, 1, 2, ...
            rollout, meta_id = self._fields["rollout"][self._starts], self._fields["meta_id"][self._starts]
            new = np.ones(len(rollout), bool)
            new[1:] = (rollout[1:] == 0) | (meta_id[1:] != meta_id[:-1]) | (rollout[1:] != rollout[:-1] + 1)
            self._meta_first = np.flatnonzero(new)  # (num meta-episodes,) position of each one's first episode
            self._meta_count = np.diff(np.append(self._meta_first, len(rollout)))  # its number of rollouts
            # The newest meta-episode is stored rollout by rollout; until its last one is, its last stored rollout's
            # end would read as the meta-episode's end (a termination there stopping a BA-MDP target that should
            # run on into the next rollout). So only whole ones are drawn; one left short by a fault or a stop never is.
            whole = self._meta_count == self.rollouts if self.rollouts else np.ones(len(self._meta_first), bool)
            self._meta_whole = np.flatnonzero(whole)  # (whole meta-episodes,) their index into _meta_first

    # ---------------------------------------------------------------- size
    def __len__(self) -> int:
        return self._num_transitions

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def can_sample(self) -> bool:
        """Whether a batch can be drawn: an episode is stored and, in a meta replay, a whole meta-episode."""
        return bool(self._episodes) and (not self.meta or len(self._meta_whole) > 0)

    @property
    def _num_slots_used(self) -> int:
        return self._num_transitions + len(self._episodes)

    @property
    def ring_nbytes(self) -> int:
        """Bytes of every ring slot: resident once the head has gone round (np.empty pages are touched as written)."""
        arrays = (self._frames, *([self._states] if self.state_dim else []), *self._fields.values())
        return sum(array.nbytes for array in arrays)

    @property
    def nbytes(self) -> int:
        """Bytes of the ring slots that hold stored episodes (frames and per-transition fields)."""
        return self._num_slots_used * (self.ring_nbytes // self.num_slots)

    @property
    def next_index(self) -> int:
        """The index the next stored episode gets: one more than that of every episode stored so far."""
        return self._next_index

    def max_meta_id(self) -> int:
        """The largest meta-episode id stored (-1 when none)."""
        if not self.meta or not self._episodes:
            return -1
        return int(self._fields["meta_id"][self._starts].max())

    # ---------------------------------------------------------------- sampling
    def sample(self, batch_size: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """A batch of transitions drawn uniformly over all stored ones, with n-step targets (keys and shapes:
        docs/INTERFACES.md)."""
        with self._lock:
            if self._num_transitions == 0:
                raise ValueError("sample() before any episode was completed")
            u = rng.integers(0, self._num_transitions, size=batch_size)
            episode = np.searchsorted(self._ends, u, side="right")
            t = u - (self._ends[episode] - self._lengths[episode])  # (B,) position of the transition in its episode
            return self._transitions(episode, t)[0]

    def _transitions(self, episode: np.ndarray, t: np.ndarray, nstep: bool = True
                     ) -> tuple[dict[str, np.ndarray], np.ndarray | None, np.ndarray | None]:
        """Transitions t of episodes (ring episode-list positions), both (B,), with the n-step target's steps m (B,) and
        weight (B, n) of r_{t+i}; without `nstep`: no reward, discount, next_obs (the caller's target sets them)."""
        start, length = self._starts[episode], self._lengths[episode]  # (B,)
        batch = {"obs": self._stack(start, t)}
        for name, array in self._fields.items():
            if name not in _NSTEP_FIELDS:
                batch[name] = array[(start + t) % self.num_slots]

        steps = weight = None
        # Transition t of an episode of L steps uses m = min(nstep, L - t) steps: reward = Σ_{i<m} γ^i Π_{j<i} d_{t+j}
        # r_{t+i}, discount = γ^m Π_{j<m} d_{t+j}, next_obs = the stack at t + m. So the last nstep-1 transitions train
        # with a shorter horizon (DrQ-v2 never samples them), and a termination (d = 0) inside the horizon stops both
        # the reward sum and the bootstrap.
        if nstep:
            inside, slot = self._window(start, length, t, self.nstep)  # (B, n)
            steps, weight = self._nstep_target(batch, slot, inside, self._fields["discount"][slot])
            batch["next_obs"] = self._stack(start, t + steps)

        # Sequence entries past the episode end repeat its last transition (seq_mask 0) and its last frame.
        if self.seq_len:
            inside, slot = self._window(start, length, t, self.seq_len)  # (B, T)
            batch["seq_action"] = self._fields["action"][slot]
            batch["seq_reward"] = self._fields["reward"][slot]
            batch["seq_mask"] = inside.astype(np.float32)
        if self.seq_obs:
            pos = np.minimum(t[:, None] + 1 + np.arange(self.seq_obs), length[:, None])  # (B, T')
            batch["seq_next_obs"] = self._stack(start, pos)
        return batch, steps, weight

    def _nstep_target(self, batch: dict[str, np.ndarray], slot: np.ndarray, inside: np.ndarray,
                      d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """batch's n-step reward and discount from transitions `slot` (B, n), `inside` the target's horizon, with
        discounts d; returns (steps m used (B,), weight (B, n) of r_{t+i} in the reward)."""
        # γ d_{t+i} inside and 1 beyond, so the running product stops where the target ends.
        step = np.where(inside, self.discount * d, 1.0)
        after = np.cumprod(step, axis=1)  # (B, n): γ^{i+1} Π_{j<=i} d_{t+j}
        weight = inside * np.concatenate([np.ones((len(slot), 1)), after[:, :-1]], axis=1)
        batch["reward"] = (weight * self._fields["reward"][slot]).sum(1, keepdims=True).astype(np.float32)
        batch["discount"] = after[:, -1:].astype(np.float32)
        return inside.sum(1), weight.astype(np.float32)

    def sample_meta(self, num_meta: int, batch_size: int, rng: np.random.Generator, window: int = 0,
                    burn_in: int = 0, bamdp: bool = True) -> dict[str, np.ndarray]:
        """M meta-episodes (their whole prefixes, for beliefs and the ELBO) and B transitions drawn from them; how they
        are drawn (window, burn_in, bamdp) and the keys: docs/INTERFACES.md."""
        if not self.meta:
            raise ValueError("sample_meta() needs a replay built with meta=True")
        if window and window < burn_in + self.nstep:
            raise ValueError(f"sample_meta(window={window}) needs window >= burn_in + nstep = {burn_in + self.nstep}")
        with self._lock:
            num = len(self._meta_whole)
            if num == 0:
                raise ValueError("sample_meta() before any meta-episode was stored whole (all its rollouts)")
            chosen = self._meta_whole[rng.choice(num, size=num_meta, replace=num < num_meta)]
            rows = []  # per meta-episode: frame (episode, pos) arrays, transition (episode, t, frame) arrays, range
            for m in chosen:
                episodes = np.arange(self._meta_first[m], self._meta_first[m] + self._meta_count[m])
                lengths = self._lengths[episodes]
                frame_episode = np.repeat(episodes, lengths + 1)
                frame_pos = np.arange(len(frame_episode)) - np.repeat(np.cumsum(lengths + 1) - lengths - 1,
                                                                      lengths + 1)
                is_transition = frame_pos < np.repeat(lengths, lengths + 1)  # not an episode's last frame
                trans_frame = np.flatnonzero(is_transition)  # (L,) frame of z_t of each transition
                total = len(trans_frame)
                # A longer meta-episode is cut to a random window (its belief starts from the prior); transitions are
                # drawn after burn_in (unless it starts at step 0) and nstep before its end (unless it ends there).
                j0 = int(rng.integers(0, total - window + 1)) if 0 < window < total else 0
                j1 = min(total, j0 + window) if window else total
                lo = j0 + (burn_in if j0 > 0 else 0)
                hi = j1 if j1 == total else max(j1 - self.nstep + 1, lo + 1)
                # Frames the window's transitions touch, and the one after them: the meta-episode's next z_t when the
                # window is cut (the next rollout's first frame where it ends a rollout), else the last frame.
                first, last = trans_frame[j0], trans_frame[j1] if j1 < total else trans_frame[j1 - 1] + 1
                rows.append((frame_episode[first:last + 1], frame_pos[first:last + 1],
                             frame_episode[trans_frame[j0:j1]], frame_pos[trans_frame[j0:j1]],
                             trans_frame[j0:j1] - first, lo - j0, hi - j0, last - first, j1 < total))
            num_frames = max(len(r[0]) for r in rows)
            width = max(len(r[2]) for r in rows)
            pad = lambda x, n: np.concatenate([x, np.repeat(x[-1:], n - len(x))])  # noqa: E731
            frame_episode = np.stack([pad(r[0], num_frames) for r in rows])  # (M, F)
            frame_pos = np.stack([pad(r[1], num_frames) for r in rows])
            trans_episode = np.stack([pad(r[2], width) for r in rows])  # (M, W)
            trans_pos = np.stack([pad(r[3], width) for r in rows])
            meta_z = np.stack([pad(r[4], width) for r in rows])
            sizes = np.array([len(r[2]) for r in rows])
            mask = np.arange(width) < sizes[:, None]
            trans_slot = (self._starts[trans_episode] + trans_pos) % self.num_slots
            frame_start = self._starts[frame_episode]
            batch_meta = {
                **({"meta_state": self._states[(frame_start + frame_pos) % self.num_slots]} if self.state_dim
                   else {"meta_obs": self._stack(frame_start, frame_pos)}),
                "meta_z": meta_z, "meta_action": self._fields["action"][trans_slot],
                "meta_reward": self._fields["reward"][trans_slot] * mask, "meta_mask": mask.astype(np.float32),
                "meta_task": self._fields["task_id"][trans_slot[:, 0]],
            }

            row = rng.integers(0, num_meta, size=batch_size)  # (B,)
            lo = np.array([r[5] for r in rows])[row]
            hi = np.array([r[6] for r in rows])[row]
            prefix = lo + (rng.random(batch_size) * (hi - lo)).astype(np.int64)
            # Sequences (seq_*) never cross a rollout; with bamdp the n-step target does (VariBAD's BA-MDP).
            batch, steps, weight = self._transitions(trans_episode[row, prefix], trans_pos[row, prefix], not bamdp)
            if bamdp:
                end_frame = np.array([r[7] for r in rows])  # (M,)
                cut = np.array([r[8] for r in rows])
                steps, weight = self._bamdp_nstep(batch, row, prefix, sizes, cut, end_frame, trans_episode, trans_pos,
                                                  trans_slot, meta_z, frame_start, frame_pos)
            batch.update(batch_meta)
            batch.update(meta_row=row, prefix=prefix, next_prefix=prefix + steps,
                         nstep_index=np.minimum(prefix[:, None] + np.arange(self.nstep), sizes[row, None] - 1),
                         nstep_weight=weight)
        return batch

    def _bamdp_nstep(self, batch: dict[str, np.ndarray], row: np.ndarray, prefix: np.ndarray, sizes: np.ndarray,
                     cut: np.ndarray, end_frame: np.ndarray, trans_episode: np.ndarray, trans_pos: np.ndarray,
                     trans_slot: np.ndarray, meta_z: np.ndarray, frame_start: np.ndarray,
                     frame_pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """reward, discount and next_obs of `batch` over transitions prefix..prefix+n-1 of the meta-episode windows
        (rows of the (M, W) tables; `cut` (M,) windows that stop before their meta-episode, `end_frame` (M,) the frame
        after a window's transitions); returns (steps used, weight (B, n)) as _transitions does."""
        size = sizes[row, None]  # (B, 1)
        j = prefix[:, None] + np.arange(self.nstep)  # (B, n) transitions of the window
        inside = j < size
        j = np.minimum(j, size - 1)
        r = row[:, None]
        slot = trans_slot[r, j]
        rollout_end = trans_pos[r, j] == self._lengths[trans_episode[r, j]] - 1
        # A rollout's end that is not the meta-episode's is a reset, not an end: d = 1 there.
        d = np.where(rollout_end & ((j + 1 < size) | cut[r]), 1.0, self._fields["discount"][slot])
        steps, weight = self._nstep_target(batch, slot, inside, d)
        following = prefix + steps  # (B,) the transition whose z_t frame is next_obs, if the window holds it
        last = sizes[row] - 1
        frame = np.where(following <= last, meta_z[row, np.minimum(following, last)], end_frame[row])
        batch["next_obs"] = self._stack(frame_start[row, frame], frame_pos[row, frame])
        return steps, weight

    def _window(self, start: np.ndarray, length: np.ndarray, t: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        """Transitions t..t+n-1: (inside the episode (B, n), slot (B, n)); outside ones repeat the last transition."""
        pos = t[:, None] + np.arange(n)
        inside = pos < length[:, None]
        slot = (start[:, None] + np.minimum(pos, length[:, None] - 1)) % self.num_slots
        return inside, slot

    def _stack(self, start: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """Frame stacks ending at episode positions pos (B, ...) -> uint8 (B, ..., k*C, H, W), newest last."""
        # Stacks reaching before the episode's start repeat its first frame.
        frame_pos = np.maximum(pos[..., None] + np.arange(1 - self.frame_stack, 1), 0)  # (B, ..., k)
        start = start.reshape(start.shape + (1,) * (frame_pos.ndim - start.ndim))
        frames = self._frames[(start + frame_pos) % self.num_slots]  # (B, ..., k, C, H, W)
        return frames.reshape(*pos.shape, -1, *self.frame_shape[1:])

    # ---------------------------------------------------------------- persistence
    def _save(self, episode: dict[str, np.ndarray], index: int) -> None:
        atomic_write(self.save_dir / _file_name(index, len(episode["reward"])), lambda f: np.savez(f, **episode))

    def _episode_files(self) -> list[tuple[int, int, Path]]:
        """(index, length, path) of every episode file in save_dir, by index."""
        files = []
        for path in self.save_dir.iterdir():
            match = _EPISODE_FILE.match(path.name)
            if match:
                files.append((int(match[1]), int(match[2]), path))
        return sorted(files)

    def _read(self, path: Path, length: int) -> dict[str, np.ndarray] | None:
        """The episode in `path`, or None (with a warning naming the file) if it is unreadable or inconsistent."""
        try:
            # Our own file object: np.load(path) leaks its handle when the zip is unreadable.
            with open(path, "rb") as f, np.load(f, allow_pickle=False) as data:
                episode = {name: data[name] for name in (*self._per_frame, *self._fields)}  # reads, CRC-checks all
        except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile) as exc:
            warnings.warn(f"skipping unreadable replay episode {path}: {exc!r}", stacklevel=3)
            return None
        expected = {"frame": ((length + 1, *self.frame_shape), self._frames.dtype)}
        if self.state_dim:
            expected["state"] = ((length + 1, self.state_dim), self._states.dtype)
        expected.update({name: ((length, *array.shape[1:]), array.dtype) for name, array in self._fields.items()})
        for name, (shape, dtype) in expected.items():
            if episode[name].shape != shape or episode[name].dtype != dtype:
                warnings.warn(f"skipping replay episode {path}: {name} is {episode[name].dtype} "
                              f"{episode[name].shape}, expected {dtype} {shape} from the file name", stacklevel=3)
                return None
        return episode

    # Housekeeping for the trainer, the one owner of a run's replay directory (never call it on a directory another
    # process is writing). A crash leaves these files behind, outside the buffer, and nothing else removes them.
    def remove_temporary_files(self) -> None:
        """Delete the temporary files of episode writes a crash interrupted (never complete episodes)."""
        for path in self.save_dir.glob("*.tmp"):
            path.unlink(missing_ok=True)

    def delete_saved_episodes(self) -> None:
        """Delete every episode file (a run restarting from step 0 without a checkpoint)."""
        for _, _, path in self._episode_files():
            path.unlink(missing_ok=True)

    def delete_episodes_from(self, index: int) -> None:
        """Before load(): delete the episode files from `index` on (stored after the checkpoint a run resumes from);
        the next episode stored gets `index`."""
        for i, _, path in self._episode_files():
            if i >= index:
                path.unlink(missing_ok=True)
        self._next_index = index

    def delete_files_older_than_loaded(self) -> None:
        """After load(): delete episode files older than the oldest loaded one (evicted before a crash deleted them,
        or unreadable: load() warned about those)."""
        if not self._episodes:
            return
        oldest = self._episodes[0][0]
        for index, _, path in self._episode_files():
            if index < oldest:
                path.unlink(missing_ok=True)

    def load(self) -> int:
        """Fill an empty buffer with the newest episodes in save_dir that fit; returns how many were loaded."""
        if self.save_dir is None:
            raise ValueError("load() needs a save_dir")
        if self._episodes or self._pending is not None:
            raise RuntimeError("load() fills an empty buffer: call it before adding episodes")
        # Newest first, laid down backwards from the end of the ring: no second copy of the data is held, and the
        # next episode starts at slot 0, right after the newest.
        loaded = []  # (index, first slot, length), newest first
        first = self.num_slots
        transitions = 0
        with self._lock:
            for index, length, path in reversed(self._episode_files()):
                if transitions + length > self.capacity or first - (length + 1) < 0:
                    break
                episode = self._read(path, length)
                if episode is None:
                    continue
                first -= length + 1
                self._write(episode, np.arange(first, first + length + 1))
                loaded.append((index, first, length))
                transitions += length
            self._episodes.extend(reversed(loaded))
            self._num_transitions = transitions
            # The oldest loaded meta-episode may be missing its first rollouts (they did not fit): drop it.
            while self.meta and self._episodes and self._fields["rollout"][self._episodes[0][1]] != 0:
                self._evict_oldest()
                loaded.pop()
            self._head = 0
            self._rebuild_tables()
        return len(loaded)


class ReplayLoader:
    """Samples batches ahead in a daemon thread; next() gives a dict of torch tensors on `device`."""

    def __init__(self, replay: ReplayBuffer, batch_size: int, seed: int, device: str | torch.device, prefetch: int = 2,
                 sample: Callable[[np.random.Generator], dict[str, np.ndarray]] | None = None) -> None:
        self.device = torch.device(device)
        self._cuda = self.device.type == "cuda"
        self._queue: queue.Queue = queue.Queue(maxsize=prefetch)
        self._stop = threading.Event()
        self._error: Exception | None = None
        sample = sample or (lambda rng: replay.sample(batch_size, rng))  # or e.g. replay.sample_meta
        self._thread = threading.Thread(target=self._work, args=(sample, np.random.default_rng(seed)),
                                        name="replay-loader", daemon=True)
        self._thread.start()

    def _work(self, sample: Callable[[np.random.Generator], dict[str, np.ndarray]], rng: np.random.Generator) -> None:
        try:
            while not self._stop.is_set():
                batch = {key: torch.from_numpy(value) for key, value in sample(rng).items()}
                if self._cuda:
                    batch = {key: value.pin_memory() for key, value in batch.items()}
                self._put(batch)
        except Exception as exc:  # handed to the consumer, which re-raises it
            self._put(exc)

    def _put(self, item: dict[str, torch.Tensor] | Exception) -> None:
        # Poll so that close() is noticed even while the queue is full.
        while not self._stop.is_set():
            try:
                self._queue.put(item, timeout=0.05)
                return
            except queue.Full:
                pass

    def __iter__(self) -> Iterator[dict[str, torch.Tensor]]:
        return self

    def __next__(self) -> dict[str, torch.Tensor]:
        while self._error is None and not self._stop.is_set():
            try:
                item = self._queue.get(timeout=0.05)
            except queue.Empty:
                if not self._thread.is_alive():
                    raise RuntimeError("the replay loader thread ended without a batch or an error") from None
                continue
            if isinstance(item, Exception):
                self._error = item  # raised again on every later call: the thread has ended
            else:
                # The copy is queued on this (consumer) thread's stream, so later GPU work is ordered after it.
                return {key: value.to(self.device, non_blocking=self._cuda) for key, value in item.items()}
        if self._error is not None:
            raise self._error
        raise StopIteration

    def close(self) -> None:
        """Stop the sampling thread and wait for it."""
        self._stop.set()
        self._thread.join()


def bytes_per_transition(frame_shape: tuple[int, ...] = (3, 84, 84), episode_len: int = 500,
                         action_dim: int = 6) -> float:
    """Fill a buffer past its capacity with episode_len-step episodes; its nbytes per stored transition."""
    replay = ReplayBuffer(4 * episode_len, frame_shape, action_dim, frame_stack=3, nstep=3, discount=0.99)
    rng = np.random.default_rng(0)
    for _ in range(5):
        replay.add_first(rng.integers(0, 256, frame_shape, np.uint8))
        for _ in range(episode_len):
            replay.add(rng.uniform(-1, 1, action_dim), 1.0, 1.0, rng.integers(0, 256, frame_shape, np.uint8))
        replay.end_episode()
    return replay.nbytes / len(replay)
