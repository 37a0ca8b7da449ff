"""`belief=set` (PEARL): a product of per-transition Gaussian factors and the N(0, I) prior.

σ² = 1 / (1/σ₀² + Σ_i 1/σ_i²),  μ = σ² (μ₀/σ₀² + Σ_i μ_i/σ_i²),  μ₀ = 0, σ₀² = 1.
Kept in natural parameters (precision Λ, precision-weighted mean η), so a step is an addition and the belief is
invariant to the order of the context. Regulariser kl_weight · KL(q ‖ N(0, I)) (PEARL's kl_lambda).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from srl.belief.base import Belief, BeliefConfig, BeliefHead, Transitions, at_prefix, gaussian_kl, rsample

MIN_VAR = 1e-7  # floor of a factor's σ_i², so its precision stays finite

NaturalParams = tuple[Tensor, Tensor]  # (Λ, η), each (..., d)


@dataclass
class SetConfig(BeliefConfig):
    """Schema of `belief=set`: PEARL mode (no decoder; the critic and the KL train the head) unless decoder=true."""

    name: str = "set"
    decoder: bool = False


class SetBelief(BeliefHead):
    """PEARL's permutation-invariant context encoder."""

    def __init__(self, cfg: BeliefConfig, latent_dim: int, action_dim: int, p_drop: float) -> None:
        super().__init__(cfg, latent_dim, action_dim, p_drop)
        self.factor = nn.Sequential(nn.Linear(2 * latent_dim + action_dim + 1, cfg.hidden_dim), nn.ReLU(),
                                    nn.Linear(cfg.hidden_dim, cfg.hidden_dim), nn.ReLU(),
                                    nn.Linear(cfg.hidden_dim, 2 * cfg.dim))

    def factors(self, z: Tensor, action: Tensor, reward: Tensor, z_next: Tensor) -> tuple[Tensor, Tensor]:
        """(μ_i, σ_i²) of each transition, (..., d) each."""
        mu, raw = self.factor(torch.cat([z, action, reward, z_next], -1)).chunk(2, -1)
        return mu, F.softplus(raw).clamp(min=MIN_VAR)

    @staticmethod
    def _belief(state: NaturalParams) -> Belief:
        precision, eta = state
        return eta / precision, -precision.log()

    def init(self, batch: int, device: torch.device | str = "cpu") -> NaturalParams:
        dtype = self.factor[0].weight.dtype
        return (torch.ones(batch, self.dim, device=device, dtype=dtype),
                torch.zeros(batch, self.dim, device=device, dtype=dtype))

    def belief(self, state: NaturalParams) -> Belief:
        return self._belief(state)

    def step(self, state: NaturalParams, z: Tensor, action: Tensor, reward: Tensor, z_next: Tensor,
             mask: Tensor | None = None) -> tuple[NaturalParams, Belief]:
        mu, var = self.factors(z, action, reward, z_next)
        weight = 1.0 / var if mask is None else mask.view(-1, 1) / var
        state = (state[0] + weight, state[1] + weight * mu)
        return state, self._belief(state)

    def states(self, seq: Transitions, mask: Tensor) -> NaturalParams:
        """(Λ, η) for every prefix (B, L+1, d); the prefix sums are cumulative sums of the masked factors."""
        mu, var = self.factors(seq.z, seq.action, seq.reward, seq.z_next)  # (B, L, d)
        weight = mask.unsqueeze(-1) / var
        zero = torch.zeros_like(weight[:, :1])
        return 1.0 + torch.cat([zero, weight.cumsum(1)], 1), torch.cat([zero, (weight * mu).cumsum(1)], 1)

    def elbo_terms(self, states: NaturalParams, prefix: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        precision, eta = states
        mu, logvar = self._belief((at_prefix(precision, prefix), at_prefix(eta, prefix)))  # (B, P, d)
        kl = gaussian_kl(mu, logvar, torch.zeros_like(mu), torch.zeros_like(logvar))  # (B, P)
        return rsample(mu, logvar), self.cfg.kl_weight * kl, {"belief_kl": kl.mean()}
