"""Probabilistic latent transition model P̂(z' | z, a) = N(μ, diag σ²), optionally an ensemble (SPEC §2)."""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from srl.config import DynamicsConfig


class LatentDynamics(nn.Module):
    """Linear(z+A → H) → LayerNorm → ReLU → (μ, σ) heads; E members stored as stacked weights."""

    def __init__(self, latent_dim: int, action_dim: int, cfg: DynamicsConfig) -> None:
        super().__init__()
        members, hidden, fan_in = cfg.ensemble, cfg.hidden_dim, latent_dim + action_dim
        self.ensemble, self.latent_dim = members, latent_dim
        self.sigma_min, self.sigma_max = cfg.sigma_min, cfg.sigma_max
        # A leading member axis lets one batched matmul run any subset of members.
        self.w_in = nn.Parameter(torch.empty(members, fan_in, hidden))
        self.b_in = nn.Parameter(torch.empty(members, 1, hidden))
        self.ln_weight = nn.Parameter(torch.ones(members, 1, hidden))
        self.ln_bias = nn.Parameter(torch.zeros(members, 1, hidden))
        self.w_out = nn.Parameter(torch.empty(members, hidden, 2 * latent_dim))  # μ and σ heads side by side
        self.b_out = nn.Parameter(torch.empty(members, 1, 2 * latent_dim))
        # nn.Linear's default init, member by member (each member sees the same fan-in).
        for weight, bias, fan in ((self.w_in, self.b_in, fan_in), (self.w_out, self.b_out, hidden)):
            bound = 1.0 / math.sqrt(fan)
            nn.init.uniform_(weight, -bound, bound)
            nn.init.uniform_(bias, -bound, bound)

    def _run(self, z: Tensor, a: Tensor, members: slice) -> tuple[Tensor, Tensor]:
        x = torch.cat([z, a], dim=-1)  # (N, D+A)
        h = torch.matmul(x, self.w_in[members]) + self.b_in[members]  # (E', N, H)
        h = F.layer_norm(h, h.shape[-1:]) * self.ln_weight[members] + self.ln_bias[members]
        out = torch.matmul(F.relu(h), self.w_out[members]) + self.b_out[members]  # (E', N, 2D)
        # The sigmoid and log σ in fp32 even under bf16 autocast (the matmuls stay in bf16): σ near σ_min needs it.
        mu, pre_sigma = out.float().split(self.latent_dim, dim=-1)
        sigma = self.sigma_min + (self.sigma_max - self.sigma_min) * torch.sigmoid(pre_sigma)
        return mu, sigma

    def forward(self, z: Tensor, a: Tensor, member: int | None = None) -> tuple[Tensor, Tensor]:
        """(μ, σ), each (N, D), from one member: `member`, or one drawn uniformly per call."""
        if member is None:
            # Drawn on the CPU generator: no device sync, reproducible under torch.manual_seed.
            member = int(torch.randint(self.ensemble, ())) if self.ensemble > 1 else 0
        mu, sigma = self._run(z, a, slice(member, member + 1))
        return mu[0], sigma[0]

    def loss(self, z: Tensor, a: Tensor, z_next: Tensor) -> Tensor:
        """Gaussian NLL mean(0.5·((μ − z')/σ)² + log σ) of every member, on stop-gradient inputs."""
        mu, sigma = self._run(z.detach(), a.detach(), slice(None))  # (E, N, D): all members, same batch
        return (0.5 * ((mu - z_next.detach()) / sigma).pow(2) + sigma.log()).mean()
