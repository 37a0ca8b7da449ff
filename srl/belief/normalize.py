"""Running mean/variance normalisation of the belief before the actor and critic (SPEC §6); the belief is detached
when an ELBO trains the head."""
from __future__ import annotations

import torch
from torch import Tensor, nn

EPS = 1e-8
CLIP = 5.0  # an unseen belief (a test task, an imaginary mixture) cannot blow up the trunk input


class RunningNorm(nn.Module):
    """(x − mean) / std with statistics merged batch by batch; the state is buffers, so it checkpoints."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("var", torch.ones(dim))
        self.register_buffer("count", torch.zeros(()))

    @torch.no_grad()
    def update(self, x: Tensor) -> None:
        """Merge the statistics of x (N, dim) (Chan et al.'s parallel variance)."""
        x = x.detach().reshape(-1, self.mean.shape[0]).to(self.mean.dtype)
        n = x.shape[0]
        batch_mean, batch_var = x.mean(0), x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_mean - self.mean
        self.var.copy_((self.var * self.count + batch_var * n + delta.pow(2) * self.count * n / total) / total)
        self.mean.add_(delta * n / total)
        self.count.copy_(total)

    def forward(self, x: Tensor) -> Tensor:
        """Normalise without updating: (..., dim) -> (..., dim)."""
        return ((x - self.mean) / (self.var + EPS).sqrt()).clamp(-CLIP, CLIP)
