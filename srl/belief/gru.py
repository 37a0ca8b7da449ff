"""`belief=gru` (VariBAD): embed (a_t, z_{t+1}, r_t) → GRU → (μ, logvar); KL(q_t ‖ q_{t−1}) regulariser.

z_t is not an input: z_{t+1} of the previous step already carries it. Without a decoder this is RL².
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from srl.belief.base import (Belief, BeliefConfig, BeliefHead, Transitions, at_prefix, gaussian_kl, hold_last,
                             rsample)
from srl.config import check_value


@dataclass
class GRUConfig(BeliefConfig):
    """Schema of the recurrent heads (gru, and gmm's base)."""

    name: str = "gru"
    embed_dim: int = 16  # per-input embedding width

    def __post_init__(self) -> None:
        super().__post_init__()
        check_value(self.embed_dim > 0, "belief.embed_dim", self.embed_dim, "a positive integer")


class TransitionGRU(nn.Module):
    """The recurrent summary h_t of a meta-episode prefix (shared by gru and gmm)."""

    def __init__(self, latent_dim: int, action_dim: int, embed_dim: int, hidden_dim: int) -> None:
        super().__init__()
        self.embed_action = nn.Sequential(nn.Linear(action_dim, embed_dim), nn.ReLU())
        self.embed_latent = nn.Sequential(nn.Linear(latent_dim, embed_dim), nn.ReLU())
        self.embed_reward = nn.Sequential(nn.Linear(1, embed_dim), nn.ReLU())
        self.gru = nn.GRU(3 * embed_dim, hidden_dim, batch_first=True)
        self.hidden_dim = hidden_dim

    def _embed(self, action: Tensor, reward: Tensor, z_next: Tensor) -> Tensor:
        return torch.cat([self.embed_action(action), self.embed_latent(z_next), self.embed_reward(reward)], -1)

    def init(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        # h_0 = 0, so the prior belief is the heads' (learned) output at zero.
        return torch.zeros(batch, self.hidden_dim, device=device, dtype=self.gru.weight_hh_l0.dtype)

    def step(self, h: Tensor, action: Tensor, reward: Tensor, z_next: Tensor, mask: Tensor | None) -> Tensor:
        """h (B, H) -> h' (B, H); rows with mask 0 keep h."""
        _, new = self.gru(self._embed(action, reward, z_next).unsqueeze(1), h.unsqueeze(0))
        new = new.squeeze(0)
        return new if mask is None else torch.where(mask.view(-1, 1) > 0, new, h)

    def forward(self, seq: Transitions, mask: Tensor) -> Tensor:
        """h for every prefix (B, L+1, H); padded steps hold the last real state (right padding)."""
        out, _ = self.gru(self._embed(seq.action, seq.reward, seq.z_next))  # (B, L, H), h_0 = 0
        h0 = self.init(out.shape[0], out.device).unsqueeze(1)
        return hold_last(torch.cat([h0, out], 1), mask)


class RecurrentBelief(BeliefHead):
    """A belief read from the GRU summary h_t by `belief(h)` (gru reads a Gaussian, gmm a mixture)."""

    def __init__(self, cfg: GRUConfig, latent_dim: int, action_dim: int, p_drop: float) -> None:
        super().__init__(cfg, latent_dim, action_dim, p_drop)
        self.rnn = TransitionGRU(latent_dim, action_dim, cfg.embed_dim, cfg.hidden_dim)

    def init(self, batch: int, device: torch.device | str = "cpu") -> Tensor:
        return self.rnn.init(batch, device)

    def step(self, state: Tensor, z: Tensor, action: Tensor, reward: Tensor, z_next: Tensor,
             mask: Tensor | None = None) -> tuple[Tensor, Belief]:
        state = self.rnn.step(state, action, reward, z_next, mask)
        return state, self.belief(state)

    def states(self, seq: Transitions, mask: Tensor) -> Tensor:
        return self.rnn(seq, mask)


class GRUBelief(RecurrentBelief):
    """VariBAD's recurrent encoder: a Gaussian belief read from the GRU state."""

    def __init__(self, cfg: GRUConfig, latent_dim: int, action_dim: int, p_drop: float) -> None:
        super().__init__(cfg, latent_dim, action_dim, p_drop)
        self.head = nn.Linear(cfg.hidden_dim, 2 * cfg.dim)

    def belief(self, state: Tensor) -> Belief:
        mu, logvar = self.head(state).chunk(2, -1)
        return mu, logvar

    def elbo_terms(self, states: Tensor, prefix: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        mu, logvar = self.belief(states)  # (B, L+1, d)
        # q_{-1} = N(0, I): the prior belief itself is pulled toward the standard normal.
        prev_mu = torch.cat([torch.zeros_like(mu[:, :1]), mu[:, :-1]], 1)
        prev_logvar = torch.cat([torch.zeros_like(logvar[:, :1]), logvar[:, :-1]], 1)
        mu_t, logvar_t = at_prefix(mu, prefix), at_prefix(logvar, prefix)  # (B, P, d)
        kl = gaussian_kl(mu_t, logvar_t, at_prefix(prev_mu, prefix), at_prefix(prev_logvar, prefix))  # (B, P)
        # The KL is the ELBO's: without a decoder (RL²) the critic alone trains the head.
        weight = self.cfg.kl_weight if self.decoder is not None else 0.0
        return rsample(mu_t, logvar_t), weight * kl, {"belief_kl": kl.mean()}
