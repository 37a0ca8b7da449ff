"""`aux=dbc`: deep bisimulation for control (Zhang et al. 2021) on the DrQ-v2 latent (SPEC §3).

L = mean (d_z(z_i, z_j) − (d_r(r_i, r_j) + γ · W2(P̂(z_i, a_i), P̂(z_j, a_j))))² + reward_coef · L_r.

Decisions where SPEC leaves room:
- distance=per_dim (DBC's public code): the bisimulation equation is imposed on every latent coordinate d
  separately: smoothL1(z_id − z_jd) against smoothL1(r_i − r_j) (the same for every d) + γ · the 1-d W2 of
  coordinate d, sqrt((μ_id − μ_jd)² + (σ_id − σ_jd)²); the mean runs over pairs and coordinates.
  distance=norm: ‖z_i − z_j‖₂ against |r_i − r_j| + γ · W2 over the whole vector; the mean runs over pairs.
- The reward decoder predicts r_t from ẑ ~ P̂(z_t, a_t) drawn as μ + σ·ξ (reparameterised) with the online
  z: its MSE reaches the encoder and trunk through μ(z), σ(z), but the model's weights enter detached, so
  the dynamics model is trained by its own NLL only (SPEC §2) and does not become a reward predictor.
- L_r is added to the bisimulation loss inside L_aux, so both are weighted by coef (0.5); reward_coef 2
  gives it weight coef · reward_coef = 1 beside the critic loss, as the public code adds it (bisim_coef · L +
  L_r).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.func import functional_call

from srl.config import check_value
from srl.losses.base import AuxConfig, AuxContext, AuxLoss, scalars
from srl.losses.distances import gaussian_w2


@dataclass
class DBCConfig(AuxConfig):
    name: str = "dbc"
    coef: float = 0.5  # DBC's bisim_coef
    distance: str = "per_dim"  # per_dim: smooth-L1 and W2 per coordinate | norm: ‖·‖₂ and W2 of the vector
    reward_coef: float = 2.0  # the reward MSE's weight relative to the bisimulation term (coef · 2 = 1 overall)
    decoder_hidden: int = 512

    def __post_init__(self) -> None:
        super().__post_init__()
        check_value(self.distance in ("per_dim", "norm"), "aux.distance", self.distance, "per_dim or norm")
        check_value(self.reward_coef >= 0, "aux.reward_coef", self.reward_coef, "zero or positive")
        check_value(self.decoder_hidden > 0, "aux.decoder_hidden", self.decoder_hidden, "a positive integer")


class DBCLoss(AuxLoss):
    """Bisimulation distances on one-step rewards and model W2, plus a reward decoder on model samples."""

    seq_len = 1  # the one-step r_t: the batch reward is an n-step sum
    uses_dynamics = True

    def __init__(self, cfg: DBCConfig, latent_dim: int, action_dim: int, online: nn.Module) -> None:
        super().__init__(cfg, latent_dim, action_dim, online)
        hidden = cfg.decoder_hidden
        self.reward_decoder = nn.Sequential(nn.Linear(latent_dim, hidden), nn.LayerNorm(hidden), nn.ReLU(),
                                            nn.Linear(hidden, 1))

    def forward(self, ctx: AuxContext) -> tuple[Tensor, dict[str, float]]:
        z, reward = ctx.z.float(), ctx.reward.float()  # (B, D), (B, 1)
        perm = torch.randperm(z.shape[0], device=z.device)
        with torch.no_grad():
            mu, sigma = ctx.dynamics(ctx.z_bar, ctx.action)
            mu, sigma = mu.float(), sigma.float()  # (B, D)
        if self.cfg.distance == "per_dim":
            z_dist = F.smooth_l1_loss(z, z[perm], reduction="none")  # (B, D)
            r_dist = F.smooth_l1_loss(reward, reward[perm], reduction="none")  # (B, 1), broadcast over D
            w2 = gaussian_w2(mu, sigma, mu[perm], sigma[perm], per_dim=True)  # (B, D)
        else:
            z_dist = torch.linalg.vector_norm(z - z[perm], dim=-1)  # (B,); backward is 0 where i = perm[i]
            r_dist = (reward - reward[perm]).abs().squeeze(-1)  # (B,)
            w2 = gaussian_w2(mu, sigma, mu[perm], sigma[perm])  # (B,)
        target = r_dist + ctx.gamma * w2
        bisim = (z_dist - target).pow(2).mean()
        reward_loss = F.mse_loss(self.reward_decoder(self._model_sample(ctx)).float(), reward)
        loss = bisim + self.cfg.reward_coef * reward_loss
        return loss, scalars(loss=loss, bisim_loss=bisim, reward_loss=reward_loss, z_dist=z_dist.mean(),
                             bisim_target=target.mean())

    @staticmethod
    def _model_sample(ctx: AuxContext) -> Tensor:
        """ẑ = μ + σ·ξ from P̂(z, a), differentiable in z and constant in the model's weights; (B, D)."""
        frozen = {name: p.detach() for name, p in ctx.dynamics.named_parameters()}
        mu, sigma = functional_call(ctx.dynamics, frozen, (ctx.z, ctx.action))
        return mu + sigma * torch.randn_like(sigma)
