"""`imagine=ldm` (Latent Dynamics Mixture): mix the beliefs of n training tasks, decode imaginary rewards.

α = β · Dirichlet(1_n) − (β − 1)/n, so Σα = 1 and α_i ∈ [−(β−1)/n, β − (β−1)/n]; β = 1 interpolates
(convex weights), β > 1 extrapolates. One α per imaginary meta-episode; b̃_t = Σ_i α_i b_t^(i) with b_t^(i) a
sample of source i's belief after t transitions (the sources' beliefs evolve over time, as LDM's workers' do).
The same b̃_t relabels stored transitions or, in a collection meta-episode (imagine.collect), pays the agent online.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from srl.belief.base import BeliefHead, Transitions, rsample
from srl.belief.decoder import RewardDecoder
from srl.belief.imagine import ImaginaryTask, ImagineConfig, Imaginer, imaginary_rewards
from srl.config import check_value


@dataclass
class LDMConfig(ImagineConfig):
    name: str = "ldm"
    n_mix: int = 2  # n, training tasks per mixture
    beta: float = 1.0  # β ≥ 1, extrapolation level

    def __post_init__(self) -> None:
        super().__post_init__()
        check_value(self.n_mix > 1, "imagine.n_mix", self.n_mix, "an integer > 1")
        check_value(self.beta >= 1.0, "imagine.beta", self.beta, "at least 1")


def ldm_weights(batch: int, n: int, beta: float, device: torch.device | str = "cpu") -> Tensor:
    """Mixture weights α (batch, n), each row summing to 1."""
    dirichlet = torch.distributions.Dirichlet(torch.ones(n, device=device))
    return beta * dirichlet.sample((batch,)) - (beta - 1.0) / n


class MixedBeliefTask(ImaginaryTask):
    """An imaginary task collected online: r̃_t = r̂(b̃_t, z_t, a_t, z_{t+1}), t the meta-episode's step."""

    def __init__(self, decoder: RewardDecoder, beliefs: Tensor) -> None:
        self.decoder, self.beliefs, self.t = decoder, beliefs, 0  # beliefs (L+1, d)

    @torch.no_grad()
    def reward(self, z: Tensor, action: Tensor, z_next: Tensor) -> float:
        # Past the sources' length the mixture stays at their last beliefs (their heads hold the state too).
        belief = self.beliefs[min(self.t, len(self.beliefs) - 1)].unsqueeze(0)
        self.t += 1
        return float(self.decoder(belief, z, action, z_next, dropout=True))


class LDMImaginer(Imaginer):
    """Imaginary rewards from mixtures of n real tasks' beliefs."""

    def __init__(self, cfg: LDMConfig, head: BeliefHead) -> None:
        super().__init__(cfg, head)
        self.n_sources = cfg.n_mix

    @torch.no_grad()
    def __call__(self, seq: Transitions, mask: Tensor, sources: Transitions | None = None,
                 sources_mask: Tensor | None = None) -> Tensor:
        mixed = self.mixed_beliefs(sources, sources_mask)  # (B, L+1, d)
        if mixed.shape[1] != mask.shape[1] + 1:
            raise ValueError(f"sources have length {mixed.shape[1] - 1}, expected the relabelled L = {mask.shape[1]}")
        return imaginary_rewards(self.head.decoder, mixed, seq, mask)

    def task(self, sources: Transitions | None = None, sources_mask: Tensor | None = None) -> MixedBeliefTask:
        return MixedBeliefTask(self.head.decoder, self.mixed_beliefs(sources, sources_mask)[0])

    @torch.no_grad()
    def mixed_beliefs(self, sources: Transitions | None, sources_mask: Tensor | None) -> Tensor:
        """b̃ (B, L+1, d): one α per row over samples of its n sources' beliefs after each prefix."""
        if sources is None or sources_mask is None:
            raise ValueError("imagine=ldm needs source meta-episodes of n_mix distinct training tasks")
        B, n, L = sources_mask.shape
        if n != self.n_sources:
            raise ValueError(f"sources have shape (B, n, L) = {(B, n, L)}, expected n = {self.n_sources}")
        flat = sources.map(lambda x: x.flatten(0, 1))
        beliefs = rsample(*self.head(flat, sources_mask.flatten(0, 1))).unflatten(0, (B, n))  # (B, n, L+1, d)
        alpha = ldm_weights(B, n, self.cfg.beta, sources_mask.device)  # (B, n)
        return torch.einsum("bn,bntd->btd", alpha, beliefs)
