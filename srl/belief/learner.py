"""The belief inside the agent (SPEC §6): beliefs of sampled meta-episodes for the policy, the head's loss,
imaginary relabelling, and the running belief while acting.

The policy sees the running-normalised (μ_b, logvar_b) next to its trunk features (the context). With a decoder
the context is detached and the ELBO trains the head; without one the critic loss does (RL², PEARL). With
belief.policy_encoder the policy reads a second, critic-trained head instead (LDM's policy encoder q_φp beside
its VAE q_φv); the ELBO head then serves only to make imaginary tasks.
Imaginary rows (a share of the meta-episodes of each batch) get decoder rewards and the belief the policy's head
infers from them; they reach the critic, the actor and a policy head, never the ELBO head or the decoder. So do
meta-episodes collected in an imaginary task (task id IMAGINARY_TASK, imagine.collect): the policy learns from
them, the ELBO skips them.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch
from torch import Tensor, nn

from srl.belief.base import BeliefHead, HeadState, Transitions
from srl.belief.imagine import IMAGINARY_TASK, ImaginaryTask, Imaginer
from srl.belief.normalize import RunningNorm

if TYPE_CHECKING:
    import gymnasium as gym

    from srl.agent import DrQV2Agent


@dataclass
class PolicyContext:
    """What a meta batch gives the update; B policy rows."""

    context: Tensor  # (B, 2d) normalised belief at obs (grad into the head when it has no decoder)
    next_context: Tensor  # (B, 2d) the same at next_obs, no grad
    reward: Tensor  # (B, 1) the n-step reward, imaginary in relabelled rows
    loss: Tensor  # scalar: the head's ELBO (decoder) or regulariser (critic-trained head)
    metrics: dict[str, Tensor]


def _rows(x: Tensor, row: Tensor, index: Tensor) -> Tensor:
    """x (M, P, k) at (row (B,), index (B,) or (B, n)) -> (B, k) or (B, n, k)."""
    return x[row.view(-1, *([1] * (index.dim() - 1))), index]


class BeliefLearner(nn.Module):
    """A belief head, its running normaliser, optionally an imaginer and a critic-trained head for the policy."""

    def __init__(self, head: BeliefHead, imaginer: Imaginer | None, policy_head: BeliefHead | None = None) -> None:
        super().__init__()
        self.head = head
        self.policy_head = policy_head
        self.norm = RunningNorm(self.acting.out_dim)
        self.imaginer = imaginer

    @property
    def acting(self) -> BeliefHead:
        """The head whose belief the policy reads."""
        return self.policy_head if self.policy_head is not None else self.head

    @property
    def context_dim(self) -> int:
        return self.acting.out_dim

    # ---------------------------------------------------------------- acting
    @torch.no_grad()
    def reset(self, device: torch.device) -> tuple[HeadState, Tensor]:
        """A fresh meta-episode: (state, context (1, out_dim) of the prior)."""
        state = self.acting.init(1, device)
        return state, self._context(self.acting.belief(state))

    @torch.no_grad()
    def observe(self, state: HeadState, z: Tensor, action: Tensor, reward: float,
                z_next: Tensor) -> tuple[HeadState, Tensor]:
        """One real transition (z (1, D), action (1, A)) -> (state, context (1, out_dim))."""
        reward_t = torch.full((1, 1), float(reward), device=z.device)
        state, belief = self.acting.step(state, z, action, reward_t, z_next)
        return state, self._context(belief)

    def _context(self, belief: tuple[Tensor, Tensor]) -> Tensor:
        return self.norm(self.acting.policy_input(belief))

    # ---------------------------------------------------------------- training
    def policy_context(self, batch: dict[str, Tensor], encode: Callable[[Tensor], Tensor]) -> PolicyContext:
        """Beliefs of the batch's meta-episodes (latents by `encode`, no grad) at its policy rows."""
        seq, mask = sequences(batch, encode)  # (M, W, ·), (M, W)
        num_meta = mask.shape[0]
        row = batch["meta_row"].long()
        states = self.head.states(seq, mask)  # one pass for the policy's beliefs and the ELBO
        acting = states if self.policy_head is None else self.policy_head.states(seq, mask)
        beliefs = self.acting.policy_input(self.acting.belief(acting))  # (M, W+1, 2d)
        valid = torch.arange(mask.shape[1] + 1, device=mask.device) <= mask.sum(1, keepdim=True)  # (M, W+1)
        self.norm.update(beliefs[valid])
        contexts = self.norm(beliefs)
        prefix, next_prefix = batch["prefix"].long(), batch["next_prefix"].long()
        context, next_context = _rows(contexts, row, prefix), _rows(contexts, row, next_prefix).detach()
        reward = batch["reward"]
        loss, metrics = self._head_loss(seq, mask, states, batch["meta_task"] != IMAGINARY_TASK)
        if self.policy_head is not None:
            # Its regulariser on every meta-episode, imaginary ones too: the policy (q_φp with it) learns from all.
            policy_loss, policy_metrics = self.policy_head.loss(seq, mask, acting)
            loss = loss + policy_loss
            metrics.update({f"policy_{k}": v for k, v in policy_metrics.items()})
        if self.imaginer is not None:
            imagined = self._imagine(seq, mask, batch["meta_task"]) if self.imaginer.cfg.fraction else None
            # Zeros when nothing is relabelled: their per-episode means in update.csv average over every update.
            metrics["imaginary_rows"] = metrics["imaginary_reward"] = torch.zeros(())
            metrics["imaginary_collected"] = (batch["meta_task"] == IMAGINARY_TASK).float().mean()
            if imagined is not None:
                metas, imaginary_reward, imaginary_contexts = imagined  # (R,), (R, W), (R, W+1, 2d)
                slot = torch.full((num_meta,), -1, dtype=torch.long, device=row.device)
                slot[metas] = torch.arange(len(metas), device=row.device)
                rows = slot[row]  # (B,) index into the relabelled meta-episodes, -1 for the others
                kept = rows < 0
                r = rows.clamp(min=0)
                weight = batch["nstep_weight"]  # (B, n)
                n_step = (weight * _rows(imaginary_reward.unsqueeze(-1), r, batch["nstep_index"].long())
                          .squeeze(-1)).sum(1, keepdim=True)
                reward = torch.where(kept.unsqueeze(1), reward, n_step)
                context = torch.where(kept.unsqueeze(1), context, _rows(imaginary_contexts, r, prefix))
                next_context = torch.where(kept.unsqueeze(1), next_context, _rows(imaginary_contexts, r, next_prefix))
                metrics["imaginary_rows"] = (~kept).float().mean()
                metrics["imaginary_reward"] = imaginary_reward.sum() / mask[metas].sum().clamp(min=1)
        return PolicyContext(context, next_context, reward, loss, metrics)

    def _head_loss(self, seq: Transitions, mask: Tensor, states: HeadState,
                   real: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """The head's loss on the real meta-episodes (real (M,)): imaginary ones train the policy only."""
        if bool(real.all()):
            return self.head.loss(seq, mask, states)
        if not bool(real.any()):
            # All imaginary (rare): its metrics still enter the per-episode means, but no gradient or statistic (SDVT's
            # running composition ȳ, which its imaginer draws from) may come of it.
            training = self.head.training
            self.head.eval()
            try:
                with torch.no_grad():
                    loss, metrics = self.head.loss(seq, mask, states)
            finally:
                self.head.train(training)
            return loss * 0.0, metrics
        rows = real.nonzero().squeeze(1)
        sub = seq.map(lambda x: x[rows])
        picked = states[rows] if isinstance(states, Tensor) else tuple(x[rows] for x in states)
        return self.head.loss(sub, mask[rows], picked)

    def _imagine(self, seq: Transitions, mask: Tensor, task: Tensor) -> tuple[Tensor, Tensor, Tensor] | None:
        """Relabel a `fraction` of the real meta-episodes: (indices (R,), rewards (R, W), contexts (R, W+1, 2d)); the
        contexts carry grad into a policy head only."""
        real = (task != IMAGINARY_TASK).nonzero().squeeze(1)  # the batch's meta-episodes are in random order already
        count = max(1, round(self.imaginer.cfg.fraction * len(real)))
        metas = real[:count]
        if not len(metas):
            return None  # every meta-episode of the batch was collected in an imaginary task
        sources = sources_mask = None
        n = self.imaginer.n_sources
        if n:
            picks = [distinct_tasks(task, n) for _ in range(len(metas))]
            keep = [i for i, p in enumerate(picks) if p is not None]
            if not keep:
                return None  # the batch holds fewer than n distinct training tasks
            metas = metas[keep]
            src = torch.stack([picks[i] for i in keep])  # (R, n)
            sources = seq.map(lambda x: x[src])
            sources_mask = mask[src]
        sub = seq.map(lambda x: x[metas])
        with torch.no_grad():  # imaginary rewards never train the decoder
            reward = self.imaginer(sub, mask[metas], sources, sources_mask)  # (R, W, 1)
        relabelled = Transitions(sub.z, sub.action, reward, sub.z_next)
        with torch.no_grad() if self.policy_head is None else contextlib.nullcontext():
            contexts = self.norm(self.acting.policy_input(self.acting(relabelled, mask[metas])))
        return metas, reward.squeeze(-1), contexts

    @torch.no_grad()
    def imaginary_task(self, batch: dict[str, Tensor], encode: Callable[[Tensor], Tensor]) -> ImaginaryTask | None:
        """A task for an imaginary collection meta-episode, its n sources drawn from `batch` (whole meta-episodes,
        as sample_meta(window=0) gives); None when it holds fewer than n distinct training tasks."""
        n = self.imaginer.n_sources
        if not n:
            return self.imaginer.task()
        pick = distinct_tasks(batch["meta_task"], n)
        if pick is None:
            return None
        keys = ("meta_obs", "meta_state", "meta_z", "meta_action", "meta_reward", "meta_mask")
        seq, mask = sequences({k: batch[k][pick] for k in keys if k in batch}, encode)
        return self.imaginer.task(seq.map(lambda x: x.unsqueeze(0)), mask.unsqueeze(0))


def sequences(batch: dict[str, Tensor], encode: Callable[[Tensor], Tensor]) -> tuple[Transitions, Tensor]:
    """The transition sequences (M, W, ·) and mask (M, W) of a meta batch: its frames encoded by `encode`, or
    its env states (meta_state, belief.input=state) as they are."""
    if "meta_state" in batch:
        latent = batch["meta_state"]  # (M, F, S)
    else:
        obs = batch["meta_obs"]  # (M, F, k*C, H, W)
        latent = encode(obs.flatten(0, 1)).unflatten(0, obs.shape[:2])  # (M, F, D)
    num_meta = latent.shape[0]
    index = batch["meta_z"].long()  # (M, W)
    meta = torch.arange(num_meta, device=index.device)
    seq = Transitions(z=_rows(latent, meta, index), action=batch["meta_action"],
                      reward=batch["meta_reward"].unsqueeze(-1), z_next=_rows(latent, meta, index + 1))
    return seq, batch["meta_mask"]


def distinct_tasks(task: Tensor, n: int) -> Tensor | None:
    """Indices of n real meta-episodes with pairwise different task ids, drawn at random; None if there are fewer."""
    order = torch.randperm(len(task), device=task.device)
    ids = task.tolist()  # one device sync, not one per element
    picked, seen = [], set()
    for i in order.tolist():
        t = ids[i]
        if t != IMAGINARY_TASK and t not in seen:
            seen.add(t)
            picked.append(i)
            if len(picked) == n:
                return torch.tensor(picked, device=task.device)
    return None


def env_state(agent: DrQV2Agent, env: gym.Env) -> np.ndarray | None:
    """The env's state when the agent's belief reads it (belief.input=state), else None."""
    return env.unwrapped.state() if agent.state_dim else None


class RunningBelief:
    """The belief an agent carries while it acts through one meta-episode: made at its start, kept across its
    rollouts. For an agent without a belief it holds nothing and changes nothing."""

    def __init__(self, agent: DrQV2Agent) -> None:
        self.agent, self.learner = agent, agent.belief
        self.state, self.context = self.learner.reset(agent.device) if self.learner is not None else (None, None)
        self.z: Tensor | None = None  # (1, D) what the belief read of the last step

    def start_rollout(self, obs: np.ndarray, env: gym.Env) -> None:
        """`env` was reset to `obs`: the next transition starts there (the belief itself carries on)."""
        if self.learner is not None:
            self.z = self._read(obs, env)

    def observe(self, action: np.ndarray, reward: float, obs: np.ndarray, env: gym.Env,
                imaginary: ImaginaryTask | None = None) -> float:
        """One step of `env` that reached `obs`; returns the reward the belief saw: the imaginary task's, if given."""
        if self.learner is None:
            return reward
        z_next = self._read(obs, env)
        action_t = torch.as_tensor(action, device=self.agent.device).unsqueeze(0)
        if imaginary is not None:
            reward = imaginary.reward(self.z, action_t, z_next)
        self.state, self.context = self.learner.observe(self.state, self.z, action_t, reward, z_next)
        self.z = z_next
        return reward

    def _read(self, obs: np.ndarray, env: gym.Env) -> Tensor:
        """(1, ·): z of obs, or the env's state with belief.input=state."""
        return self.agent.belief_input(obs, env_state(self.agent, env))
