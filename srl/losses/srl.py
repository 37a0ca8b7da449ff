"""`aux=srl`: weak bisimulation metric loss of the SRL paper, eqs. 8–11 (SPEC §3).

L = mean_i (‖z_i − z_j‖₂ − T_ij)²,  j = randperm(B)(i),
T_ij = ε̃_ij + Σ_{t=1..T} γ^t · m_i^t m_j^t · W2(P̂(z̄_i^(t), a_i^(t)), P̂(z̄_j^(t), a_j^(t))),
ε̃_ij = μ_c + σ₁ · f_var(z̄_i, z̄_j; θ), σ₁ ~ N(0, 1) per pair (reparameterised, so θ is trained by L).

Decisions where SPEC leaves room:
- C₁ is the paper's sparse-reward bound (Assumption A.1, E[r] ≤ C₁ before success). It enters no formula:
  it only justifies μ_c ≥ |r_i − r_j| (≤ 2C₁), so the config checks C₁ ≤ μ_c/2 and nothing else uses it.
- f_var(z̄_i, z̄_j) = softplus(MLP([|z̄_i − z̄_j|, z̄_i ⊙ z̄_j])) clamped to [1e-4, μ_c]; the features are
  symmetric in (i, j). It scales σ₁ like a standard deviation (the paper's reparameterisation). Its last
  bias starts it at μ_c/2: softplus(0) ≈ 0.69 > μ_c would sit on the clamp, where the gradient is 0.
- m^t = seq_mask[:, t−1]: a term counts only while both trajectories are inside their episodes.
- rollout=data with target=ema encodes the future observations with the EMA copy too.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from srl.config import check_value
from srl.losses.base import AuxConfig, AuxContext, AuxLoss, EmaTarget, scalars
from srl.losses.distances import gaussian_w2

F_VAR_FLOOR = 1e-4


@dataclass
class SRLConfig(AuxConfig):
    name: str = "srl"
    coef: float = 1.0
    horizon: int = 2  # T, model steps in the transition term; 0 = plain DrQ-v2
    mu_c: float = 0.5  # mean of ε
    c1: float = 0.1  # sparse-reward bound C₁; only checked against μ_c (see the module docstring)
    fvar_hidden: int = 256
    target: str = "detach"  # detach: z̄ = sg(z) | ema: z̄ from an EMA copy of encoder+trunk
    ema_tau: float = 0.05
    rollout: str = "model"  # model: z̄^(t+1) = mean of P̂(z̄^(t), a^(t)) | data: encoded real obs_{t+k}

    def __post_init__(self) -> None:
        super().__post_init__()
        check_value(self.horizon >= 0, "aux.horizon", self.horizon, "zero or positive")
        check_value(self.mu_c > 0, "aux.mu_c", self.mu_c, "positive")
        check_value(0 < self.c1 <= self.mu_c / 2, "aux.c1", self.c1, f"in (0, mu_c/2] = (0, {self.mu_c / 2}]")
        check_value(self.fvar_hidden > 0, "aux.fvar_hidden", self.fvar_hidden, "a positive integer")
        check_value(self.target in ("detach", "ema"), "aux.target", self.target, "detach or ema")
        check_value(0 < self.ema_tau <= 1, "aux.ema_tau", self.ema_tau, "in (0, 1]")
        check_value(self.rollout in ("model", "data"), "aux.rollout", self.rollout, "model or data")


class SRLLoss(AuxLoss):
    """Weak bisimulation: latent distances regress onto ε̃ plus the discounted T-step model W2."""

    def __init__(self, cfg: SRLConfig, latent_dim: int, action_dim: int, online: nn.Module) -> None:
        super().__init__(cfg, latent_dim, action_dim, online)
        self.horizon = cfg.horizon
        self.seq_len = cfg.horizon  # a^(t) = seq_action[:, t-1], masked by seq_mask[:, t-1]
        self.seq_obs = max(cfg.horizon - 1, 0) if cfg.rollout == "data" else 0
        self.uses_dynamics = cfg.horizon > 0
        self.f_var = nn.Sequential(nn.Linear(2 * latent_dim, cfg.fvar_hidden), nn.ReLU(), nn.Linear(cfg.fvar_hidden, 1))
        nn.init.constant_(self.f_var[-1].bias, math.log(math.expm1(cfg.mu_c / 2)))  # softplus⁻¹(μ_c/2)
        self.ema = EmaTarget(online, cfg.ema_tau) if cfg.target == "ema" and cfg.horizon > 0 else None

    def forward(self, ctx: AuxContext) -> tuple[Tensor, dict[str, float]]:
        if self.horizon == 0:
            return ctx.z.new_zeros((), dtype=torch.float32), {}
        z = ctx.z.float()  # (B, D)
        batch = z.shape[0]
        perm = torch.randperm(batch, device=z.device)  # partner j of each i
        z_bar = (ctx.z_bar if self.ema is None else self.ema(ctx.obs)).float()
        transition = self._transition(ctx, z_bar, perm)  # (B,), no grad
        f_var = self._f_var(z_bar, z_bar[perm])  # (B,)
        epsilon = self.cfg.mu_c + torch.randn(batch, device=z.device) * f_var
        # vector_norm's backward is 0 (not NaN) where i = perm[i] makes the difference exactly 0.
        dist = torch.linalg.vector_norm(z - z[perm], dim=-1)  # (B,)
        loss = (dist - (epsilon + transition)).pow(2).mean()
        return loss, scalars(loss=loss, epsilon=epsilon.mean(), f_var=f_var.mean(),
                             f_var_at_floor=(f_var <= F_VAR_FLOOR).float().mean(),
                             transition=transition.mean(), latent_dist=dist.mean())

    def after_update(self) -> None:
        if self.ema is not None:
            self.ema.update()

    def _f_var(self, z_i: Tensor, z_j: Tensor) -> Tensor:
        features = torch.cat([(z_i - z_j).abs(), z_i * z_j], dim=-1)  # (B, 2D), symmetric in i, j
        return F.softplus(self.f_var(features).squeeze(-1).float()).clamp(F_VAR_FLOOR, self.cfg.mu_c)

    @torch.no_grad()
    def _transition(self, ctx: AuxContext, z_bar: Tensor, perm: Tensor) -> Tensor:
        """Σ_t γ^t · mask · W2 between the model's predictions for i and perm[i]; (B,)."""
        batch = z_bar.shape[0]
        if self.seq_obs > 0:  # rollout=data: z̄^(t) = encode(obs_{t+t-1}) for t ≥ 2
            future = ctx.seq_next_obs[:, : self.seq_obs].flatten(0, 1)  # (B·(T-1), 3k, H, W)
            encode = ctx.encode if self.ema is None else self.ema
            real = encode(future).float().view(batch, self.seq_obs, -1)  # (B, T-1, D)
        total, latent = z_bar.new_zeros(batch), z_bar
        # Every sample's own trajectory is rolled out once (one model call per step); pairs then index rows.
        for t in range(1, self.horizon + 1):
            if t >= 2 and self.seq_obs > 0:
                latent = real[:, t - 2]
            mu, sigma = ctx.dynamics(latent, ctx.seq_action[:, t - 1])
            mu, sigma = mu.float(), sigma.float()  # (B, D)
            mask = ctx.seq_mask[:, t - 1].float()  # (B,)
            total += ctx.gamma**t * mask * mask[perm] * gaussian_w2(mu, sigma, mu[perm], sigma[perm])
            latent = mu
        return total
