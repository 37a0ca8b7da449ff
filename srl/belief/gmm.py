"""`belief=gmm` (SDVT): subtask composition y ~ q(y|h) over K subtasks, z ~ q(z|h, y), learned prior p(z|y).

Regulariser per prefix: kl_weight · KL(q(z|h,y) ‖ p(z|y)) + cat_coef · KL(q(y|h) ‖ U_K) + occ_coef · Σ_k c_k ω_k,
c_k = log K · e^{k−K} (k = 1..K), which pushes mass onto low-index subtasks so unused ones die out.

Decisions: y in the ELBO is a Gumbel-softmax sample; the occupancy term uses ω = q(y|h), its expectation
under the categorical. The policy's belief is q(z | h, ω), a deterministic read-out. ȳ (SDVT's running mean
of y, for imaginary compositions) is an EMA of ω over ELBO batches, kept as a buffer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from srl.belief.base import Belief, Transitions, at_prefix, gaussian_kl, rsample
from srl.belief.gru import GRUConfig, RecurrentBelief
from srl.config import check_value


@dataclass
class GMMConfig(GRUConfig):
    name: str = "gmm"
    n_subtasks: int = 10  # K; SDVT starts from K = number of training tasks
    gumbel_tau: float = 1.0
    cat_coef: float = 1.0  # α_c
    occ_coef: float = 1.0  # α_o; 0 = SDVT-LW (K known)
    y_mean_momentum: float = 0.01  # EMA rate of ȳ per ELBO batch

    def __post_init__(self) -> None:
        super().__post_init__()
        check_value(self.n_subtasks > 1, "belief.n_subtasks", self.n_subtasks, "an integer > 1")
        check_value(self.gumbel_tau > 0, "belief.gumbel_tau", self.gumbel_tau, "positive")
        check_value(self.cat_coef >= 0 and self.occ_coef >= 0, "belief.cat_coef/occ_coef",
               (self.cat_coef, self.occ_coef), "zero or positive")
        check_value(0 < self.y_mean_momentum <= 1, "belief.y_mean_momentum", self.y_mean_momentum, "in (0, 1]")


def occupancy_coefficients(k: int) -> Tensor:
    """c (K,) with c_k = log K · e^{k−K}, k = 1..K."""
    return math.log(k) * torch.exp(torch.arange(1, k + 1, dtype=torch.float64) - k)


def kl_to_uniform(logits: Tensor) -> Tensor:
    """KL(softmax(logits) ‖ U_K) = Σ_k ω_k log ω_k + log K over the last dim."""
    log_p = logits.log_softmax(-1)
    return (log_p.exp() * log_p).sum(-1) + math.log(logits.shape[-1])


class GMMBelief(RecurrentBelief):
    """A Gaussian-mixture VAE encoder on the shared recurrent summary h_t."""

    def __init__(self, cfg: GMMConfig, latent_dim: int, action_dim: int, p_drop: float) -> None:
        super().__init__(cfg, latent_dim, action_dim, p_drop)
        k = cfg.n_subtasks
        self.y_logits = nn.Linear(cfg.hidden_dim, k)
        self.z_head = nn.Sequential(nn.Linear(cfg.hidden_dim + k, cfg.hidden_dim), nn.ReLU(),
                                    nn.Linear(cfg.hidden_dim, 2 * cfg.dim))
        # No bias: a one-hot y selects exactly the k-th prior's (μ_k, logvar_k).
        self.prior = nn.Linear(k, 2 * cfg.dim, bias=False)
        self.register_buffer("occupancy", occupancy_coefficients(k).float())
        self.register_buffer("y_mean", torch.full((k,), 1.0 / k))

    def _z(self, h: Tensor, y: Tensor) -> Belief:
        mu, logvar = self.z_head(torch.cat([h, y], -1)).chunk(2, -1)
        return mu, logvar

    def belief(self, state: Tensor) -> Belief:
        return self._z(state, self.y_logits(state).softmax(-1))

    def elbo_terms(self, states: Tensor, prefix: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        h = at_prefix(states, prefix)  # (B, P, H)
        logits = self.y_logits(h)  # (B, P, K)
        y = F.gumbel_softmax(logits, tau=self.cfg.gumbel_tau)
        mu, logvar = self._z(h, y)
        prior_mu, prior_logvar = self.prior(y).chunk(2, -1)
        kl_z = gaussian_kl(mu, logvar, prior_mu, prior_logvar)  # (B, P)
        kl_y = kl_to_uniform(logits)
        omega = logits.softmax(-1)
        occ = omega @ self.occupancy
        if self.training:
            with torch.no_grad():
                self.y_mean.lerp_(omega.mean((0, 1)), self.cfg.y_mean_momentum)
        reg = self.cfg.kl_weight * kl_z + self.cfg.cat_coef * kl_y + self.cfg.occ_coef * occ
        return rsample(mu, logvar), reg, {"belief_kl": kl_z.mean(), "belief_kl_y": kl_y.mean(),
                                          "belief_occupancy": occ.mean()}

    @torch.no_grad()
    def imaginary_rewards(self, seq: Transitions, mask: Tensor, y: Tensor) -> Tensor:
        """SDVT virtual training: real transitions (B, L, ·), one fixed composition ỹ (B, K) per row -> r̃ (B, L, 1);
        autoregressive: r̃_t = r̂(z̃_t, z_t, a_t, z_{t+1}), z̃_t ~ q(z | h̃_t, ỹ), h̃_t of (a, r̃, z_next)_{<t}."""
        h = self.rnn.init(mask.shape[0], mask.device)  # h̃ of the relabeled prefix; the decoder's dropout stays on
        rewards = []
        for t in range(mask.shape[1]):
            h, reward = self.imaginary_step(h, y, seq.z[:, t], seq.action[:, t], seq.z_next[:, t], mask[:, t])
            rewards.append(reward)
        return torch.stack(rewards, 1)

    def imaginary_step(self, h: Tensor, y: Tensor, z: Tensor, action: Tensor, z_next: Tensor,
                       mask: Tensor) -> tuple[Tensor, Tensor]:
        """One transition of imaginary_rewards (rows (B, ·), mask (B,)): (h̃ after it, r̃ (B, 1))."""
        reward = self.decoder(rsample(*self._z(h, y)), z, action, z_next) * mask.unsqueeze(-1)
        return self.rnn.step(h, action, reward, z_next, mask), reward
