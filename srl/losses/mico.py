"""`aux=mico`: the MICo distance (Castro et al. 2021) on the DrQ-v2 latent (SPEC §3).

U(x, y) = ½(‖x‖² + ‖y‖²) + β·angle(x, y); L = Huber(U(z_i, z_j), sg(|r_i − r_j| + γ·U(z'_i, z'_j))),
z' the online latent of obs_{t+1} without grad (DrQ-v2 has no target encoder), j = randperm(B).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

from srl.config import check_value
from srl.losses.base import AuxConfig, AuxContext, AuxLoss, scalars


@dataclass
class MICoConfig(AuxConfig):
    name: str = "mico"
    coef: float = 0.5  # MICo's mico_weight
    beta: float = 0.1  # weight of the angular term

    def __post_init__(self) -> None:
        super().__post_init__()
        check_value(self.beta >= 0, "aux.beta", self.beta, "zero or positive")


def mico_distance(x: Tensor, y: Tensor, beta: float) -> Tensor:
    """U(x, y) = ½(‖x‖² + ‖y‖²) + β·angle(x, y) for rows of x, y (N, D); (N,)."""
    dot = (x * y).sum(-1)
    norms = torch.linalg.vector_norm(x, dim=-1) * torch.linalg.vector_norm(y, dim=-1)
    cos = dot / norms.clamp_min(1e-8)
    # atan2 of (sin, cos) keeps a finite gradient at angle 0 and π, where arccos' derivative is infinite.
    angle = torch.atan2((1 - cos.pow(2)).clamp_min(1e-8).sqrt(), cos)
    return 0.5 * (x.pow(2).sum(-1) + y.pow(2).sum(-1)) + beta * angle


class MICoLoss(AuxLoss):
    """Regresses U(z_i, z_j) onto the one-step MICo target of the pair."""

    seq_len = 1  # the one-step r_t: the batch reward is an n-step sum
    seq_obs = 1  # obs_{t+1} for z'

    def forward(self, ctx: AuxContext) -> tuple[Tensor, dict[str, float]]:
        z, reward = ctx.z.float(), ctx.reward.float().squeeze(-1)  # (B, D), (B,)
        perm = torch.randperm(z.shape[0], device=z.device)
        with torch.no_grad():
            z_next = ctx.encode(ctx.seq_next_obs[:, 0]).float()  # (B, D)
            target = (reward - reward[perm]).abs() + ctx.gamma * mico_distance(z_next, z_next[perm], self.cfg.beta)
        online = mico_distance(z, z[perm], self.cfg.beta)  # (B,)
        loss = F.huber_loss(online, target)
        return loss, scalars(loss=loss, mico_dist=online.mean(), mico_target=target.mean())
