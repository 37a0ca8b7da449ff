"""The training loop: act, store, update, evaluate, log, checkpoint. The only module that knows all the others."""
from __future__ import annotations

import random
import sys
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch
from omegaconf import OmegaConf
from tqdm import tqdm

from srl.agent import DrQV2Agent, NonFiniteError, keep_freed_memory, resolve_device
from srl.belief.imagine import IMAGINARY_TASK, ImaginaryTask
from srl.belief.learner import RunningBelief, env_state
from srl.checkpoint import (EARLIER, CheckpointError, check_compatible, check_payload, config_changes, load_agent_state,
                            load_checkpoint, rng_state, save_checkpoint, set_rng_state)
from srl.config import BOOKKEEPING, RESUME_OVERRIDES, TrainConfig
from srl.drm import DrMAgent
from srl.envs import make_env
from srl.evaluate import run_episodes, run_meta_splits
from srl.logger import CSVLog, Logger
from srl.replay import ReplayBuffer, ReplayLoader
from srl.signals import StopSignals
from srl.tasks import Task, make_family

if TYPE_CHECKING:
    import gymnasium as gym

MAX_ENV_FAULTS_IN_A_ROW = 3
CHECKPOINT = "checkpoint.pt"
PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"


AGENTS: dict[str, type[DrQV2Agent]] = {"drqv2": DrQV2Agent, "drm": DrMAgent}


def belief_state_dim(cfg: TrainConfig, env: gym.Env) -> int:
    """The size of the env state the belief reads (belief.input=state), else 0."""
    reads_state = cfg.is_meta and cfg.belief.name != "none" and cfg.belief.input == "state"
    return len(env.unwrapped.state()) if reads_state else 0


def make_agent(cfg: TrainConfig, obs_shape: tuple[int, ...], action_dim: int, state_dim: int = 0) -> DrQV2Agent:
    """The agent of cfg; state_dim: belief_state_dim's."""
    belief = cfg.belief if cfg.is_meta and cfg.belief.name != "none" else None
    agent = AGENTS[cfg.agent.name](obs_shape, action_dim, cfg.agent, cfg.aux, cfg.task, cfg.dynamics,
                                   resolve_device(cfg.device), cfg.precision, belief, cfg.imagine, state_dim)
    if cfg.compile:
        agent.compile()
    return agent


def meta_eval_columns(summary: dict, rollouts: int) -> dict[str, float]:
    """eval.csv's per-split columns of a meta-RL eval (run_meta_splits): each rollout's return/success, never solved."""
    row = {}
    for split in ("train", "test"):
        for k in range(rollouts):
            row[f"{split}_return_r{k + 1}"] = summary[split]["return"][k]
            if "success" in summary[split]:
                row[f"{split}_success_r{k + 1}"] = summary[split]["success"][k]
        if "never_solved" in summary[split]:
            row[f"{split}_never_solved"] = summary[split]["never_solved"]
    return row


def agent_from_checkpoint(payload: dict, cfg: TrainConfig, env: gym.Env, path: Path) -> DrQV2Agent:
    """The checkpoint's agent for env (eval.py, scripts); one of another shape or architecture is refused."""
    obs_shape, action_dim = env.observation_space.shape, env.action_space.shape[0]
    check_compatible(payload, obs_shape, action_dim, path)
    agent = make_agent(cfg, obs_shape, action_dim, belief_state_dim(cfg, env))
    load_agent_state(agent, payload, payload["config"], path)
    return agent


class EnvironmentFault(RuntimeError):
    """The environment kept failing after being rebuilt."""


@dataclass
class Episode:
    """What the train.csv row of the episode being collected sums up."""

    reward: float = 0.0
    length: int = 0
    success: bool = False
    start: float = field(default_factory=time.time)

    def add(self, reward: float, info: dict) -> None:
        self.reward += float(reward)
        self.length += 1
        self.success = self.success or bool(info.get("success", False))


class Trainer:
    """Runs one training job in `run_dir`, resuming from its checkpoint when one is there."""

    def __init__(self, cfg: TrainConfig, run_dir: Path, config_yaml: str, tag: str = "") -> None:
        """`tag` starts each console line: a sweep job's run folder, so that parallel jobs' lines can be told apart."""
        self.cfg, self.run_dir, self.config_yaml, self.tag = cfg, run_dir, config_yaml, tag
        keep_freed_memory()  # ~25-35% of an update's time on CPU is page faults otherwise (srl.agent)
        random.seed(cfg.seed)
        np.random.seed(cfg.seed)
        torch.manual_seed(cfg.seed)
        self.env = make_env(cfg.task, cfg.render, cfg.seed)
        self.eval_env = make_env(cfg.task, cfg.render, cfg.seed + 100_000)
        self.obs_shape = self.env.observation_space.shape
        self.action_dim = self.env.action_space.shape[0]
        checkpoint = self._latest_checkpoint()
        if checkpoint is None:
            self._refuse_lost_checkpoints()
        state_dim = belief_state_dim(cfg, self.env)
        self.agent = make_agent(cfg, self.obs_shape, self.action_dim, state_dim)
        self.replay = ReplayBuffer(cfg.replay.capacity, (3, *self.obs_shape[1:]),
                                   self.action_dim, cfg.task.frame_stack, cfg.agent.nstep, cfg.task.discount,
                                   seq_len=self.agent.seq_len, seq_obs=self.agent.seq_obs,
                                   save_dir=run_dir / "replay" if cfg.replay.save else None, meta=cfg.is_meta,
                                   state_dim=state_dim, rollouts=cfg.meta.rollouts)
        # Meta-RL (SPEC §6): training tasks of the family, N rollouts each; the belief resets per meta-episode.
        self.family = make_family(cfg.task.name, cfg.seed) if cfg.is_meta else None
        self.meta_episode = 0  # id of the meta-episode being collected
        self.rollout = 0  # index of the current rollout in it
        self.meta_step = 0  # transitions so far in it
        self.meta_task: Task | None = None
        self.imaginary: ImaginaryTask | None = None  # the meta-episode's imaginary task (imagine.collect), if any
        self.belief = RunningBelief(self.agent)  # what the agent believes in the current meta-episode
        self.step = self.episode = 0
        self.elapsed = 0.0  # training seconds before this process (resumed runs)
        self.last_eval_step = -1
        self.env_faults = self.env_faults_in_a_row = 0
        # Writes a crash interrupted leave temporary files behind, which would pile up (replay ones above all).
        # A complete .checkpoint.pt.new not yet rotated in is dropped too: the run resumes from the rotated ones.
        for stale in run_dir.glob(f".*{CHECKPOINT}.new*"):
            stale.unlink(missing_ok=True)
        if self.replay.save_dir is not None:
            self.replay.remove_temporary_files()
        if checkpoint is not None:
            self._resume(checkpoint)
        elif self.replay.save_dir is not None:
            # A run killed before its first checkpoint restarts from step 0, so the episodes it saved are dropped
            # (as its log rows are below) instead of lingering outside the buffer.
            self.replay.delete_saved_episodes()
        # resume_frame -1 on a fresh start drops rows a run killed before its first checkpoint had logged; kept,
        # they would duplicate the restarted run's eval frame 0 and episodes 1, 2, ...
        resume_frame = self.frame if checkpoint is not None else -1
        self.logger = Logger(run_dir, OmegaConf.to_container(OmegaConf.create(config_yaml)), cfg.wandb, resume_frame)
        for video in (run_dir / "videos").glob("eval_*.mp4"):  # as their eval.csv rows: those evaluations run again
            frame = video.stem.removeprefix("eval_")
            if frame.isdigit() and int(frame) > resume_frame:
                video.unlink()
        self.loader: ReplayLoader | None = None
        self.updates = self.skips_in_a_row = 0  # in this process (log_every_updates counts from its start)

    @property
    def frame(self) -> int:
        return self.step * self.cfg.task.action_repeat

    def _latest_checkpoint(self) -> dict | None:
        """The newest readable checkpoint of the run directory (falling back to the previous one), if any."""
        problems = []
        self._latest_is_torn = False
        for name in (CHECKPOINT, PREVIOUS_CHECKPOINT):
            path = self.run_dir / name
            if not path.exists():
                continue
            try:
                payload = load_checkpoint(path)
            except CheckpointError as e:
                problems.append(str(e).replace(f" {EARLIER}", ""))  # this loop tries the earlier one itself
                self._latest_is_torn = self._latest_is_torn or name == CHECKPOINT
                if name == CHECKPOINT:
                    print(f"warning: {problems[-1]} Trying the previous checkpoint.", file=sys.stderr)
                continue
            check_payload(payload, path)
            check_compatible(payload, self.obs_shape, self.action_dim, path, resuming=True)
            # Another seed is another run; the rest of BOOKKEEPING (e.g. save_video) a hand edit may change.
            changed = config_changes(payload["config"], self.config_yaml,
                                     ignore=(*RESUME_OVERRIDES, *(k for k in BOOKKEEPING if k != "seed")))
            if changed:  # a checkpoint copied in from another run, or a hand-edited config.yaml
                # Resuming would delete this run's rows and episodes after the checkpoint's frame.
                raise CheckpointError(
                    f"{path} was saved under another config than {self.run_dir / 'config.yaml'} "
                    f"({'; '.join(changed[:6])}): it is another run's checkpoint, or config.yaml was edited. Restore "
                    f"this run's own checkpoint (or config.yaml), or start a new run directory; nothing was changed.")
            payload["path"] = str(path)
            return payload
        if problems:
            raise CheckpointError(f"no usable checkpoint in {self.run_dir}: {' '.join(problems)} Nothing was "
                                  f"overwritten; start a new run directory or restore a checkpoint.")
        return None

    def _refuse_lost_checkpoints(self) -> None:
        """A run with no checkpoint restarts from frame 0, dropping its logs and replay: refuse that when train.csv
        shows a checkpoint was saved (they were moved or deleted), as restarting would lose the run."""
        log = self.run_dir / "train.csv"
        if not log.is_file():
            return
        frames = [int(frame) for frame, _ in CSVLog(log).rows()]
        repeat = self.cfg.task.action_repeat
        first_save = min(self.cfg.checkpoint_every_steps * repeat, self.cfg.frames)
        # The first save follows the (meta-)episode that ends at or after first_save, before the next one starts.
        if sum(frame >= first_save for frame in frames) > max(self.cfg.meta.rollouts, 1):
            raise CheckpointError(
                f"{self.run_dir} holds no {CHECKPOINT} or {PREVIOUS_CHECKPOINT}, but its train.csv runs to frame "
                f"{max(frames)}, past the checkpoint saved at frame {first_save} or soon after: they were moved or "
                f"deleted. Restore them to resume, or start a new run directory; nothing was deleted.")

    def _resume(self, payload: dict) -> None:
        load_agent_state(self.agent, payload, self.config_yaml, Path(payload["path"]))
        self.step, self.episode = payload["step"], payload["episode"]
        self.env_faults = int(payload.get("env_faults", 0))  # faults.csv numbering continues across resumes
        self.elapsed = payload["elapsed"]
        set_rng_state(payload["rng"], self.agent.device)
        self.meta_episode = int(payload.get("meta_episode", 0))
        # A checkpoint from before it was saved resumes as it did: no evaluation pending (past step 0).
        self.last_eval_step = int(payload.get("last_eval_step", self.step if self.step else -1))
        if self.replay.save_dir is not None:
            # Episodes stored after the checkpoint go, as its log rows do: the frames they hold are collected again,
            # and learning from both would give the run more experience than its frame count says.
            if "replay_next_index" in payload:
                self.replay.delete_episodes_from(payload["replay_next_index"])
            self.replay.load()
            if payload.get("replay_next_index", 0) > 0 and self.replay.num_episodes == 0:
                print(f"warning: {self.replay.save_dir} holds none of the episodes the checkpoint's replay had, so "
                      f"updates go on from an empty buffer, which changes the experiment. Restore replay/ to "
                      f"continue as the run was.", file=sys.stderr)
            # Episodes evicted just before a crash could delete them no longer fit; without this they would stay on
            # disk forever, outside the buffer.
            self.replay.delete_files_older_than_loaded()
            # Rollouts stored after the checkpoint keep their meta-episode ids: new ids start after them.
            self.meta_episode = max(self.meta_episode, self.replay.max_meta_id() + 1)
        elif payload.get("replay_next_index", 0) > 0:
            print("warning: this run has replay.save=false, so its replay was not stored and updates go on from an "
                  "empty buffer, which changes the experiment (replay.save=true keeps it for a resume).",
                  file=sys.stderr)
        self._say(f"resumed from {payload['path']} at frame {self.frame} (episode {self.episode}, "
                  f"{len(self.replay)} transitions in the replay)")

    def save(self) -> None:
        payload = {"agent": self.agent.state_dict(), "step": self.step, "episode": self.episode,
                   "frame": self.frame, "elapsed": self._total_time(),
                   "rng": rng_state(self.agent.device), "config": self.config_yaml, "task": self.cfg.task.name,
                   "obs_shape": list(self.obs_shape), "action_dim": self.action_dim, "env_faults": self.env_faults,
                   "meta_episode": self.meta_episode, "replay_next_index": self.replay.next_index,
                   "last_eval_step": self.last_eval_step}
        latest = self.run_dir / CHECKPOINT
        tmp = self.run_dir / f".{CHECKPOINT}.new"
        save_checkpoint(tmp, payload)
        if latest.exists() and not self._latest_is_torn:
            latest.replace(self.run_dir / PREVIOUS_CHECKPOINT)
        # A torn checkpoint.pt we resumed past is replaced, never rotated over the good
        # checkpoint.prev.pt (which would leave no usable fallback until the next save).
        tmp.replace(latest)
        self._latest_is_torn = False

    def evaluate(self) -> None:
        video = (self.run_dir / "videos" / f"eval_{self.frame}.mp4") if self.cfg.save_video else None
        self.last_eval_step = self.step
        sample = self.cfg.eval_policy == "sample"
        if self.family is not None:
            # Meta-RL: one meta-episode per evaluation task of each split; num_eval_episodes caps nothing here.
            meta = self.cfg.meta
            summary = run_meta_splits(self.eval_env, self.agent, self.family, meta.rollouts, meta.eval_tasks,
                                      self.step, video, sample)
        else:
            summary = run_episodes(self.eval_env, self.agent, self.cfg.num_eval_episodes, self.step, video, sample)
        row = {"frame": self.frame, "step": self.step, "episode": self.episode,
               "episode_reward": summary["episode_reward"], "episode_length": summary["episode_length"],
               "total_time": self._total_time()}
        if "success_rate" in summary:
            row["success_rate"] = summary["success_rate"]
        if self.family is not None:
            row.update(meta_eval_columns(summary, self.cfg.meta.rollouts))
        self.logger.log("eval", row)
        self._say(f"| eval  | F: {self.frame:>8} | S: {self.step:>7} | E: {self.episode:>5} "
                  f"| R: {summary['episode_reward']:8.2f}" +
                  (f" | SR: {summary['success_rate']:.2f}" if "success_rate" in summary else ""))

    def _say(self, line: str) -> None:
        # One write per line: parallel sweep jobs share the console, and a separate newline could land after another
        # job's text.
        tqdm.write(f"{self.tag}{line}\n", end="")

    def _total_time(self) -> float:
        return self.elapsed + time.time() - self.start_time

    def train(self) -> None:
        cfg = self.cfg
        total_frames = cfg.frames
        repeat = cfg.task.action_repeat
        seed_steps = cfg.agent.num_seed_frames // repeat
        # At least one step: an interval shorter than action_repeat frames would be 0 steps (ZeroDivisionError).
        eval_every = max(cfg.eval_every_frames // repeat, 1)
        ckpt_every = cfg.checkpoint_every_steps
        self.start_time = time.time()
        if self.frame >= total_frames:
            self._say(f"run {self.run_dir} is already complete ({self.frame} frames); nothing to do.")
            self.close()
            return
        self._say(f"run {self.run_dir}: frame {self.frame} of {total_frames}")
        if total_frames <= cfg.agent.num_seed_frames:
            self._say(f"warning: num_train_frames={total_frames} is within agent.num_seed_frames="
                      f"{cfg.agent.num_seed_frames}, so no update will run; lower agent.num_seed_frames to train.")
        if self.step == 0 and self.last_eval_step < 0 and cfg.num_eval_episodes > 0:
            self.evaluate()
        # Evaluations and checkpoints happen at episode ends, so a resumed run starts a fresh episode. The next eval
        # point is the first after the last evaluation: a stop mid-episode past a point leaves that one still due.
        next_eval = (max(self.last_eval_step, 0) // eval_every + 1) * eval_every
        next_ckpt = (self.step // ckpt_every + 1) * ckpt_every
        pending: dict[str, list[float]] = defaultdict(list)  # update metrics since the last episode's end
        # disable=None: the bar only on a terminal; a redirected stderr (Slurm logs) would fill with its redraws. Off
        # in a sweep job (tagged), whose bar would redraw over its neighbours' on the shared terminal.
        bar = tqdm(total=total_frames, initial=self.frame, unit="frame", dynamic_ncols=True, smoothing=0.05,
                   disable=True if self.tag else None)
        obs = self._begin_episode(seed=cfg.seed + self.episode)
        episode = Episode()
        stop = StopSignals()
        try:
            stop.catch()
            while self.frame < total_frames:
                if stop.received is not None:  # the unfinished episode is not stored; a resumed run starts anew
                    self.save()
                    stop.stop()
                action = self.agent.act(obs, self.step, eval_mode=False, context=self.belief.context)
                if self.step >= seed_steps and self.step % cfg.agent.update_every_steps == 0 \
                        and self.replay.can_sample:
                    for k, v in self._update().items():
                        pending[k].append(v)
                try:
                    obs, reward, terminated, truncated, info = self.env.step(action)
                except Exception as error:  # a simulator fault (e.g. MuJoCo instability) must not end the run
                    obs, episode = self._recover_env(error), Episode()
                    continue
                self.env_faults_in_a_row = 0
                reward = self._store_transition(action, reward, 0.0 if terminated else 1.0, obs)
                self.step += 1
                bar.update(repeat)
                episode.add(reward, info)
                if not (terminated or truncated):
                    continue
                self._end_episode(episode, "success" in info, pending)
                # Meta-RL: evaluations and checkpoints wait for the meta-episode to end.
                boundary = self.rollout == 0
                if boundary and self.step >= next_eval and cfg.num_eval_episodes > 0:
                    self.evaluate()
                    next_eval = (self.step // eval_every + 1) * eval_every
                if boundary and self.step >= next_ckpt:
                    self.save()
                    next_ckpt = (self.step // ckpt_every + 1) * ckpt_every
                try:
                    obs = self._begin_episode()
                except Exception as error:  # a reset can fail like a step: same recovery
                    obs = self._recover_env(error)
                episode = Episode()
            if cfg.num_eval_episodes > 0 and self.step != self.last_eval_step:
                self.evaluate()
            self.save()
            self._say(f"done: {self.frame} frames in {self.run_dir}; evaluate it with python eval.py "
                      f"checkpoint={self.run_dir / CHECKPOINT}")
        finally:
            stop.release()
            bar.close()
            self.close()

    def _update(self) -> dict[str, float]:
        """One agent update on the next replay batch (metrics on every log_every_updates-th); stop on NaN streaks."""
        cfg = self.cfg
        if self.loader is None:
            self.loader = ReplayLoader(self.replay, cfg.agent.batch_size, cfg.seed + self.step, self.agent.device,
                                       cfg.replay.prefetch, self._sampler())
        skipped = self.agent.skipped_updates
        metrics = self.agent.update(next(self.loader), self.step, log=self.updates % cfg.log_every_updates == 0)
        self.updates += 1
        self.skips_in_a_row = self.skips_in_a_row + 1 if self.agent.skipped_updates > skipped else 0
        if self.skips_in_a_row >= 10:
            raise NonFiniteError(f"{self.skips_in_a_row} consecutive updates had a non-finite loss or gradient; "
                                 f"stopped. The last good checkpoint is {self.run_dir / CHECKPOINT}.")
        return metrics

    def _end_episode(self, episode: Episode, has_success: bool, pending: dict[str, list[float]]) -> None:
        """Store the finished episode, advance the meta-episode, log its train.csv row and the update means."""
        self.replay.end_episode()
        self.episode += 1
        fps = episode.length * self.cfg.task.action_repeat / max(time.time() - episode.start, 1e-9)
        row = {"frame": self.frame, "step": self.step, "episode": self.episode, "episode_reward": episode.reward,
               "episode_length": episode.length, "buffer_size": len(self.replay), "fps": fps,
               "total_time": self._total_time()}
        if has_success:
            row["success"] = float(episode.success)
        if self.family is not None:
            row.update(meta_episode=self.meta_episode, rollout=self.rollout, task_id=self.meta_task.id,
                       imaginary=float(self.imaginary is not None))
            self.rollout = (self.rollout + 1) % self.cfg.meta.rollouts
            self.meta_episode += int(self.rollout == 0)
        self.logger.log("train", row)
        if pending:
            self.logger.log("update", {"frame": self.frame, "step": self.step,
                                       **{k: float(np.mean(v)) for k, v in pending.items()}})
            pending.clear()
        self._say(f"| train | F: {self.frame:>8} | S: {self.step:>7} | E: {self.episode:>5} "
                  f"| R: {episode.reward:8.2f} | FPS: {fps:6.1f} | buffer: {len(self.replay)}")

    def _recover_env(self, error: Exception) -> np.ndarray:
        """Discard the partial episode, rebuild the env and start a new episode; stop at the MAX_ENV_FAULTS_IN_A_ROW-th
        failure in a row (not one later). A failed rebuild or reset counts as one more fault."""
        self.replay.discard_episode()
        while True:
            self.env_faults += 1
            self.env_faults_in_a_row += 1
            self.logger.log("faults", {"frame": self.frame, "step": self.step, "episode": self.episode,
                                       "faults": self.env_faults, "error": repr(error)})
            if self.env_faults_in_a_row >= MAX_ENV_FAULTS_IN_A_ROW:
                raise EnvironmentFault(f"the environment {self.cfg.task.name} failed {self.env_faults_in_a_row} "
                                       f"times in a row (last error: {error!r}); stopped. The last checkpoint is "
                                       f"in {self.run_dir}.") from error
            print(f"warning: environment step failed at frame {self.frame} ({error!r}); the partial episode is "
                  f"discarded and the environment rebuilt (fault {self.env_faults}).", file=sys.stderr)
            try:
                self.env.close()
            except Exception:  # a broken simulator may fail to close as well; it is replaced anyway
                pass
            if self.family is not None:  # the meta-episode is abandoned; its stored rollouts stay a valid prefix
                self.meta_episode += int(self.rollout > 0)
                self.rollout = 0
            try:
                self.env = make_env(self.cfg.task, self.cfg.render, self.cfg.seed + 1000 * self.env_faults)
                return self._begin_episode()
            except Exception as rebuild_error:  # one more fault (the next iteration) rather than a traceback
                error = rebuild_error

    def _begin_episode(self, seed: int | None = None) -> np.ndarray:
        """Reset the env and start an episode in the replay; first, at a meta-episode start, draw its task."""
        if self.family is not None and self.rollout == 0:
            self.meta_step = 0
            rng = np.random.default_rng([self.cfg.seed, self.meta_episode])
            self.meta_task = self.family.sample("oracle" if self.cfg.meta.oracle else "train", rng)
            self.env.unwrapped.set_task(self.meta_task.params)
            self.belief = RunningBelief(self.agent)
            self.imaginary = self._imaginary_task()
        obs, _ = self.env.reset(seed=seed)
        state = env_state(self.agent, self.env)
        self.replay.add_first(obs[-3:], state)
        self.belief.start_rollout(obs, self.env)
        return obs

    def _imaginary_task(self) -> ImaginaryTask | None:
        """With probability imagine.collect, once updates run, an imaginary task for the new meta-episode (LDM's
        mixture workers): the env keeps the drawn training task's dynamics, the decoder pays the rewards."""
        learner, cfg = self.agent.belief, self.cfg
        if learner is None or learner.imaginer is None or cfg.imagine.collect == 0 or not self.replay.can_sample \
                or self.step < cfg.agent.num_seed_frames // cfg.task.action_repeat:
            return None
        rng = np.random.default_rng([cfg.seed, self.meta_episode, 1])
        if rng.random() >= cfg.imagine.collect:
            return None
        n = learner.imaginer.n_sources
        sources = self.replay.sample_meta(2 * n, 1, rng) if n else {}  # whole meta-episodes; n distinct tasks of them
        return self.agent.imaginary_task({k: torch.as_tensor(v, device=self.agent.device) for k, v in sources.items()})

    def _store_transition(self, action: np.ndarray, reward: float, discount: float, obs: np.ndarray) -> float:
        """Into the replay (with the meta-episode fields) and, for a belief agent, into the running belief; returns the
        reward stored: in an imaginary meta-episode, the imaginary task's instead of the env's."""
        if self.family is None:
            self.replay.add(action, reward, discount, obs[-3:])
            return reward
        state = env_state(self.agent, self.env)
        reward = self.belief.observe(action, reward, obs, self.env, self.imaginary)
        task_id = IMAGINARY_TASK if self.imaginary is not None else self.meta_task.id
        self.replay.add(action, reward, discount, obs[-3:], state, task_id=task_id, meta_id=self.meta_episode,
                        rollout=self.rollout, meta_step=self.meta_step)
        self.meta_step += 1
        return reward

    def _sampler(self):
        """What the loader thread draws: plain transitions, or meta-episodes and transitions in them (beliefs)."""
        cfg, batch = self.cfg, self.cfg.agent.batch_size
        if self.agent.belief is None:
            return None
        return lambda rng: self.replay.sample_meta(cfg.meta.batch, batch, rng, cfg.meta.window, cfg.meta.burn_in,
                                                   cfg.meta.bamdp)

    def close(self) -> None:
        if self.loader is not None:
            self.loader.close()
        self.logger.close()
        self.env.close()
        self.eval_env.close()
