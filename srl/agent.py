"""The DrQ-v2 update (SPEC §1) with a pluggable representation loss and the latent dynamics model (SPEC §2–3)."""
from __future__ import annotations

import contextlib
import ctypes
import math
import platform
from typing import Any, Iterable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from srl.belief import make_learner
from srl.belief.imagine import ImaginaryTask
from srl.config import AgentConfig, DynamicsConfig, TaskConfig
from srl.dynamics import LatentDynamics
from srl.losses import check_loss, make_aux
from srl.losses.base import AuxContext
from srl.losses.diagnostics import latent_diagnostics
from srl.nets import Actor, Critic, Encoder, OnlineLatent, random_shift


class NonFiniteError(RuntimeError):
    """Too many consecutive updates had a non-finite loss or gradient."""


def linear_schedule(init: float, final: float, duration: int, step: int) -> float:
    """Linear interpolation from init to final over `duration` steps, constant afterwards."""
    mix = min(max(step / duration, 0.0), 1.0)
    return (1.0 - mix) * init + mix * final


def soft_update(net: nn.Module, target: nn.Module, tau: float) -> None:
    with torch.no_grad():
        torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), tau)


def keep_freed_memory() -> bool:
    """Make glibc keep freed memory for reuse instead of unmapping it; True where applied (glibc only)."""
    # An update allocates and frees about a gigabyte of 20-65 MB activations. Above glibc's mmap threshold (32 MiB at
    # most) each one is a fresh mmap whose pages fault in one by one: 230k page faults per fp32 update, a quarter of
    # its time (a third under bf16). From the heap they are reused already mapped. The cost: memory freed at the top
    # of the heap stays mapped up to 2 GiB, so RSS keeps its peak.
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    libc = ctypes.CDLL(None)
    m_trim_threshold, m_mmap_max = -1, -4  # from <malloc.h>
    return bool(libc.mallopt(m_mmap_max, 0)) and bool(libc.mallopt(m_trim_threshold, 2**31 - 1))


def emulated_bf16_warning(precision: str, device: torch.device) -> str | None:
    """A warning for precision=bf16 where bf16 is emulated (an x86 CPU with neither AMX nor AVX512-BF16, a GPU before
    Ampere), else None."""
    if precision != "bf16":
        return None
    if device.type == "cuda":
        if torch.cuda.is_bf16_supported(including_emulation=False):
            return None
        return ("precision=bf16, but this GPU has no native bf16 (that needs compute capability 8.0, Ampere, or "
                "later), so torch emulates it, at no gain over fp32 (python -m srl.bench times both). Use "
                "precision=fp32 here.")
    if device.type != "cpu" or platform.machine().lower() not in ("x86_64", "amd64"):
        return None
    # torch.cpu's private probes are what inductor asks too. oneDNN without either unit converts bf16 to fp32 and
    # back around every kernel (an Ice Lake here: bf16 matmul 32 GFLOP/s against fp32's 272, updates 3.1x as long);
    # without AVX512 it has no bf16 kernels at all (an AMD Zen 3 here: matmul 1.4 against 186, batch-32 updates 14x).
    if torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported():
        return None
    slower = "about 3x as long as in fp32" if torch.cpu._is_avx512_supported() else \
        "over 10x as long as in fp32, as it has no AVX512 either"
    return (f"precision=bf16, but this CPU has neither AMX nor AVX512-BF16, so bf16 is emulated: an update takes "
            f"{slower} (python -m srl.bench --quick times both here). Use precision=fp32 here.")


def make_adam(params: Iterable[Tensor], lr: float) -> torch.optim.Adam:
    """Adam with the fused kernel (one pass over parameters, grads and moments; CPU and CUDA)."""
    return torch.optim.Adam(params, lr=lr, fused=True)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


class DrQV2Agent:
    """Encoder + actor + twin critic; the aux loss trains the encoder and critic trunk with the critic loss."""

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, cfg: AgentConfig, aux_cfg: Any, task: TaskConfig,
                 dynamics_cfg: DynamicsConfig, device: torch.device, precision: str = "fp32",
                 belief_cfg: Any = None, imagine_cfg: Any = None, state_dim: int = 0) -> None:
        """state_dim > 0: the belief reads the env's state of that size (belief.input=state), not z."""
        self.cfg, self.task, self.device, self.action_dim = cfg, task, device, action_dim
        self.state_dim = state_dim
        self.precision = precision
        self.encoder = Encoder(obs_shape[0], obs_shape[-1]).to(device)
        repr_dim = self.encoder.repr_dim
        # Meta-RL: the belief of SPEC §6 (None for belief=none); its context widens the actor and critic inputs.
        self.belief = (make_learner(belief_cfg, imagine_cfg or {"name": "none"}, state_dim or cfg.feature_dim,
                                    action_dim, task.suite) if belief_cfg is not None else None)
        if self.belief is not None:
            self.belief.to(device)
        self.context_dim = self.belief.context_dim if self.belief is not None else 0
        self.actor = Actor(repr_dim, action_dim, cfg.feature_dim, cfg.hidden_dim, self.context_dim).to(device)
        self.critic = Critic(repr_dim, action_dim, cfg.feature_dim, cfg.hidden_dim, self.context_dim).to(device)
        self.critic_target = Critic(repr_dim, action_dim, cfg.feature_dim, cfg.hidden_dim,
                                    self.context_dim).to(device)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.critic_target.requires_grad_(False)
        self.online = OnlineLatent(self.encoder, self.critic.trunk)
        self.aux = make_aux(aux_cfg, cfg.feature_dim, action_dim, self.online).to(device)
        self.aux_coef = float(aux_cfg.coef)
        self.dynamics = (LatentDynamics(cfg.feature_dim, action_dim, dynamics_cfg).to(device)
                         if self.aux.uses_dynamics else None)
        self.dynamics_fraction = dynamics_cfg.batch_fraction
        check_loss(self.aux, tuple(obs_shape), action_dim, self.online, self._encode, self.dynamics,
                   self.seq_len, task.discount)

        self.encoder_opt = make_adam(self.encoder.parameters(), cfg.lr)
        self.actor_opt = make_adam(self.actor.parameters(), cfg.lr)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.lr)
        aux_params = [p for p in self.aux.parameters() if p.requires_grad]  # not an EMA target's frozen copy
        self.aux_opt = make_adam(aux_params, cfg.lr) if aux_params else None
        self.dynamics_opt = (make_adam(self.dynamics.parameters(), dynamics_cfg.lr)
                             if self.dynamics is not None else None)
        self.belief_opt = make_adam(self.belief.parameters(), belief_cfg.lr) if self.belief is not None else None
        self.skipped_updates = 0  # updates dropped because a loss or gradient was not finite

    def compile(self) -> None:
        """torch.compile the actor's and critics' trunks and MLPs in place (state_dict keys unchanged)."""
        # Only these plain Sequentials: the encoder's fused oneDNN conv+ReLU is already one kernel per layer, and the
        # update calls trunk and heads separately, so compiling whole modules' forward would miss them.
        for net in (self.actor.trunk, self.actor.policy, self.critic.trunk, self.critic.q1, self.critic.q2,
                    self.critic_target.trunk, self.critic_target.q1, self.critic_target.q2):
            net.compile()

    # What the replay must return for this agent (T-step sequences, future observations).
    @property
    def seq_len(self) -> int:
        return max(self.aux.seq_len, 1 if self.dynamics is not None else 0)

    @property
    def seq_obs(self) -> int:
        return max(self.aux.seq_obs, 1 if self.dynamics is not None else 0)

    def autocast(self) -> contextlib.AbstractContextManager:
        return torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16")

    def stddev(self, step: int) -> float:
        return linear_schedule(self.task.stddev_init, self.task.stddev_final, self.task.stddev_duration, step)

    @torch.no_grad()
    def act(self, obs: np.ndarray, step: int, eval_mode: bool, context: Tensor | None = None,
            sample: bool = False) -> np.ndarray:
        """Policy mean in eval mode (a draw at the step's σ with `sample`); a draw, uniform during the first
        num_expl_steps, otherwise. `context` (1, C): the belief's policy input (BeliefLearner.reset/observe), if any."""
        if not eval_mode and step < self.cfg.num_expl_steps:
            return np.random.uniform(-1.0, 1.0, self.action_dim).astype(np.float32)
        obs_t = torch.as_tensor(obs, device=self.device).unsqueeze(0)
        with self.autocast():
            dist = self.actor(self.encoder(obs_t), self.stddev(step), context)
        action = dist.mean if eval_mode and not sample else dist.sample(clip=None)
        return action[0].float().cpu().numpy()

    @torch.no_grad()
    def belief_input(self, obs: np.ndarray, state: np.ndarray | None) -> Tensor:
        """What the belief reads of one step, (1, ·): the env's `state` with state_dim, else z of obs."""
        if self.state_dim:
            return torch.as_tensor(state, device=self.device).unsqueeze(0)
        return self._encode(torch.as_tensor(obs, device=self.device).unsqueeze(0))

    def update(self, batch: dict[str, Tensor], step: int, log: bool = False) -> dict[str, float]:
        """One DrQ-v2 update (critic + aux, dynamics, actor, target); metrics only when `log`."""
        metrics: dict[str, float] = {}
        obs = random_shift(batch["obs"])
        next_obs = random_shift(batch["next_obs"])
        action, reward, discount = batch["action"], batch["reward"], batch["discount"]
        std = self.stddev(step)

        seq_next_obs = batch.get("seq_next_obs")
        n_dynamics = max(1, math.ceil(obs.shape[0] * self.dynamics_fraction))
        if seq_next_obs is not None and self.aux.seq_obs == 0:
            seq_next_obs = seq_next_obs[:n_dynamics]  # only the dynamics model's share is encoded: augment just it
        if seq_next_obs is not None:
            b, t = seq_next_obs.shape[:2]
            seq_next_obs = random_shift(seq_next_obs.flatten(0, 1)).unflatten(0, (b, t))
        seq_reward = batch.get("seq_reward")
        context = next_context = belief = None
        if self.belief is not None:
            belief = self.belief.policy_context(batch, self._encode)
            context, next_context, reward = belief.context, belief.next_context, belief.reward

        # One autocast region for the critic and aux losses: a weight is cast to bf16 once per region.
        with self.autocast():
            h = self.encoder(obs)
            with torch.no_grad():
                h_next = self.encoder(next_obs)
                target_q = reward + discount * self.next_value(h_next, std, next_context)
            z = self.critic.trunk(h)
            q1, q2 = self.critic.heads(z, action, context)
            critic_loss = F.mse_loss(q1, target_q) + F.mse_loss(q2, target_q)
            z_bar = z.detach()
            ctx = AuxContext(
                z=z.float(), z_bar=z_bar.float(), obs=obs, action=action,
                reward=seq_reward[:, :1] if seq_reward is not None else None,
                seq_action=batch.get("seq_action"), seq_reward=seq_reward, seq_mask=batch.get("seq_mask"),
                seq_next_obs=seq_next_obs if self.aux.seq_obs else None, encode=self._encode, dynamics=self.dynamics,
                gamma=self.task.discount)
            aux_loss, aux_metrics = self.aux(ctx)
        loss = critic_loss + self.aux_coef * aux_loss.float()
        opts = [self.encoder_opt, self.critic_opt] + ([self.aux_opt] if self.aux_opt else [])
        params = [*self.encoder.parameters(), *self.critic.parameters(), *self.aux.parameters()]
        if belief is not None:
            # One step: the ELBO reaches only the head and decoder (its latents are sg); without a decoder the
            # critic loss reaches the head through the context.
            loss = loss + belief.loss
            opts.append(self.belief_opt)
            params += list(self.belief.parameters())
        if self.dynamics is not None:  # before the step: the model maps latents of one encoder, z̄_t → z̄_{t+1}
            z_next = self._encode(seq_next_obs[:n_dynamics, 0])
        if not self._step(loss, opts, params):
            return {"skipped_updates": float(self.skipped_updates)} if log else {}

        if self.dynamics is not None:
            n = n_dynamics
            dyn_loss = self.dynamics.loss(z_bar[:n].float(), action[:n], z_next)
            self._step(dyn_loss, [self.dynamics_opt], list(self.dynamics.parameters()))
            if log:
                metrics["dynamics_loss"] = dyn_loss.item()

        h = h.detach()
        context = context.detach() if context is not None else None
        with self.autocast():
            dist = self.actor(h, std, context)
            policy_action = dist.sample(clip=self.cfg.stddev_clip)
            with torch.no_grad():  # the critic trunk's input is detached: no path from it to the actor
                z_policy = self.critic.trunk(h)
            pq1, pq2 = self.critic.heads(z_policy, policy_action, context)
        actor_loss = -torch.min(pq1, pq2).mean()
        self._step(actor_loss, [self.actor_opt], list(self.actor.parameters()))

        soft_update(self.critic, self.critic_target, self.cfg.critic_target_tau)
        self.aux.after_update()
        self.after_update(h, action, step, metrics if log else None, context)

        if log:
            metrics.update(critic_loss=critic_loss.item(), actor_loss=actor_loss.item(),
                           critic_q=q1.mean().item(), critic_target_q=target_q.mean().item(),
                           batch_reward=reward.mean().item(), stddev=std,
                           aux_loss=aux_loss.item(), skipped_updates=float(self.skipped_updates))
            metrics.update({f"aux/{k}": float(v) for k, v in aux_metrics.items()})
            metrics.update({f"latent/{k}": v for k, v in latent_diagnostics(z_bar.float()).items()})
            if belief is not None:
                metrics.update({f"belief/{k}": float(v.detach()) for k, v in belief.metrics.items()})
        return metrics

    def next_value(self, h_next: Tensor, std: float, context: Tensor | None = None) -> Tensor:
        """Bootstrap value of s_{t+n} (no grad): min of the target critics at a' ~ π(s_{t+n}). DrM mixes in V."""
        next_action = self.actor(h_next, std, context).sample(clip=self.cfg.stddev_clip)
        target_q1, target_q2 = self.critic_target(h_next, next_action, context)
        return torch.min(target_q1, target_q2)

    def after_update(self, h: Tensor, action: Tensor, step: int, metrics: dict[str, float] | None,
                     context: Tensor | None = None) -> None:
        """Hook for agent variants (DrM: value network, dormant ratio, perturbation); adds to `metrics` if given."""

    def imaginary_task(self, batch: dict[str, Tensor]) -> ImaginaryTask | None:
        """A task for an imaginary collection meta-episode, its sources from `batch` (sample_meta, window 0)."""
        return self.belief.imaginary_task(batch, self._encode)

    @torch.no_grad()
    def _encode(self, obs: Tensor) -> Tensor:
        with self.autocast():
            return self.online(obs).float()

    def _step(self, loss: Tensor, opts: list[torch.optim.Optimizer], params: list[Tensor]) -> bool:
        """Gradients of `params` and step, unless the loss or a gradient is not finite (then skipped and counted)."""
        for opt in opts:
            opt.zero_grad(set_to_none=True)
        if not torch.isfinite(loss):
            self.skipped_updates += 1
            return False
        params = [p for p in params if p.requires_grad]  # e.g. an aux loss's frozen EMA copy
        # Only `params` get gradients: the actor loss passes through the critic heads, whose weight gradients a plain
        # backward() would compute and throw away. backward(inputs=...) rather than autograd.grad, because gradient
        # accumulation gives each gradient its parameter's strides, which the fused Adam kernel assumes.
        loss.backward(inputs=params)
        grads = [p.grad for p in params if p.grad is not None]
        # A sum is non-finite when any element is (barring overflow past 3e38), at the cost of one cheap read.
        if grads and not torch.isfinite(torch.stack([g.sum() for g in grads]).sum()):
            self.skipped_updates += 1
            return False
        for opt in opts:
            opt.step()
        return True

    def modules(self) -> dict[str, nn.Module]:
        mods = {"encoder": self.encoder, "actor": self.actor, "critic": self.critic,
                "critic_target": self.critic_target, "aux": self.aux}
        if self.dynamics is not None:
            mods["dynamics"] = self.dynamics
        if self.belief is not None:
            mods["belief"] = self.belief
        return mods

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        opts = {"encoder_opt": self.encoder_opt, "actor_opt": self.actor_opt, "critic_opt": self.critic_opt}
        if self.aux_opt is not None:
            opts["aux_opt"] = self.aux_opt
        if self.dynamics_opt is not None:
            opts["dynamics_opt"] = self.dynamics_opt
        if self.belief_opt is not None:
            opts["belief_opt"] = self.belief_opt
        return opts

    def state_dict(self) -> dict:
        return {"modules": {k: m.state_dict() for k, m in self.modules().items()},
                "optimizers": {k: o.state_dict() for k, o in self.optimizers().items()},
                "skipped_updates": self.skipped_updates}

    def load_state_dict(self, state: dict) -> None:
        mods, opts = self.modules(), self.optimizers()
        if set(state["modules"]) != set(mods) or set(state["optimizers"]) != set(opts):
            raise ValueError(f"checkpoint holds networks {sorted(state['modules'])}, this agent has {sorted(mods)}")
        for k, m in mods.items():
            m.load_state_dict(state["modules"][k])
        for k, o in opts.items():
            o.load_state_dict(state["optimizers"][k])
        self.skipped_updates = int(state.get("skipped_updates", 0))
