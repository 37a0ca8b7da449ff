"""The interface every representation loss implements (config schema, batch context, module)."""
from __future__ import annotations

import copy
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable

import torch
from torch import Tensor, nn

from srl.config import check_value
from srl.dynamics import LatentDynamics


@dataclass
class AuxConfig:
    """Base schema of config group `aux`; `name` is the registry key, coef its weight beside L_Q."""

    name: str = "none"
    coef: float = 1.0

    def __post_init__(self) -> None:
        check_value(self.coef >= 0, "aux.coef", self.coef, "zero or positive")


@dataclass
class AuxContext:
    """What the agent hands a loss at each update (B batch, D latent, A action dims)."""

    z: Tensor  # (B, D) online latent of augmented obs_t, with grad
    z_bar: Tensor  # (B, D) sg(z); losses with an EMA target compute their own from obs
    obs: Tensor  # (B, 3k, H, W) uint8 augmented obs_t, the input of z
    action: Tensor  # (B, A) a_t
    # The sequences are None unless the loss asks for them (seq_len, seq_obs); so is reward, as the batch's own
    # reward is the critic's n-step sum.
    reward: Tensor | None  # (B, 1) one-step r_t = seq_reward[:, :1]
    seq_action: Tensor | None  # (B, T, A) a_t .. a_{t+T-1}
    seq_reward: Tensor | None  # (B, T)
    seq_mask: Tensor | None  # (B, T) 1 where step t+i is inside the episode
    seq_next_obs: Tensor | None  # (B, T', 3k, H, W) uint8 augmented obs_{t+1} .. obs_{t+T'}
    encode: Callable[[Tensor], Tensor]  # uint8 (N, 3k, H, W) -> (N, D) online latent, without grad
    # Set when uses_dynamics; a loss's gradient through it reaches z only: the model learns from its own NLL.
    dynamics: LatentDynamics | None
    gamma: float


class AuxLoss(nn.Module, ABC):
    """A representation loss; its parameters() are its own only, stepped by the agent's aux Adam (the agent's lr)."""

    seq_len: int = 0  # T: length of the action/reward/mask sequence the batch must carry
    seq_obs: int = 0  # T': future observations the batch must carry (seq_next_obs)
    uses_dynamics: bool = False  # the agent must build and train a LatentDynamics

    def __init__(self, cfg: AuxConfig, latent_dim: int, action_dim: int, online: nn.Module) -> None:
        super().__init__()
        self.cfg = cfg

    @abstractmethod
    def forward(self, ctx: AuxContext) -> tuple[Tensor, dict[str, float]]:
        """Scalar fp32 loss (weighted by cfg.coef in the agent) and metrics to log."""

    def after_update(self) -> None:
        """Called once after the optimiser steps, e.g. to move an EMA target."""


class EmaTarget(nn.Module):
    """A frozen copy of the online encoder+trunk, moved toward it by Polyak averaging."""

    def __init__(self, online: nn.Module, tau: float) -> None:
        super().__init__()
        self.net = copy.deepcopy(online).requires_grad_(False)
        self.tau = tau
        # A plain attribute, not a submodule: the agent owns, moves, saves and steps the online net.
        object.__setattr__(self, "online", online)

    @torch.no_grad()
    def forward(self, obs: Tensor) -> Tensor:
        return self.net(obs)

    @torch.no_grad()
    def update(self) -> None:
        # The encoder and trunk hold no buffers (no batch norm), so the parameters are the whole state.
        torch._foreach_lerp_(list(self.net.parameters()), list(self.online.parameters()), self.tau)


def check_loss(loss: AuxLoss, obs_shape: tuple[int, ...], action_dim: int, online: nn.Module,
               encode: Callable[[Tensor], Tensor], dynamics: LatentDynamics | None, seq_len: int,
               gamma: float) -> None:
    """Run a loss on a toy batch of what the agent gives it (seq_len, the loss's seq_obs and dynamics) when the agent is
    built, so that a loss reading what it does not declare is named before any frame is collected."""
    B, T, seq_obs = 4, seq_len, loss.seq_obs
    device = next(online.parameters()).device
    obs = torch.zeros((B, *obs_shape), dtype=torch.uint8, device=device)
    seq_reward = torch.zeros(B, T, device=device) if T else None
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):  # the run's draws stay as they were
        z = online(obs).float()
        ctx = AuxContext(
            z=z, z_bar=z.detach(), obs=obs, action=torch.zeros(B, action_dim, device=device),
            reward=seq_reward[:, :1] if T else None, seq_reward=seq_reward,
            seq_action=torch.zeros(B, T, action_dim, device=device) if T else None,
            seq_mask=torch.ones(B, T, device=device) if T else None,
            seq_next_obs=obs.unsqueeze(1).expand(B, seq_obs, *obs_shape) if seq_obs else None,
            encode=encode, dynamics=dynamics, gamma=gamma)
        try:
            value, _ = loss(ctx)
        except Exception as e:
            raise ValueError(
                f"aux loss {type(loss).__name__} fails on a toy batch of what it declares (seq_len {loss.seq_len}, "
                f"seq_obs {seq_obs}, uses_dynamics {loss.uses_dynamics}): {type(e).__name__}: {e}. A loss gets only "
                f"what it declares (AuxContext in srl/losses/base.py).") from e
    if not (isinstance(value, Tensor) and value.ndim == 0):
        raise ValueError(f"aux loss {type(loss).__name__}: forward() must return (a scalar loss tensor, metrics).")


def scalars(**values: Tensor) -> dict[str, float]:
    """Detached 0-d tensors to floats with one device sync instead of one per metric."""
    return dict(zip(values, torch.stack([v.detach().float() for v in values.values()]).tolist()))
