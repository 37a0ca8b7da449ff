"""`imagine=sdvt` (SDVT virtual training): an imaginary subtask composition ỹ ~ Dirichlet(ȳ) per meta-episode.

ȳ is the gmm head's running mean of q(y|h); the rewards come from GMMBelief.imaginary_rewards, or step by step
from GMMBelief.imaginary_step in a collection meta-episode (imagine.collect).
"""
from __future__ import annotations

import torch
from torch import Tensor

from srl.belief.base import BeliefHead, Transitions
from srl.belief.gmm import GMMBelief
from srl.belief.imagine import ImaginaryTask, ImagineConfig, Imaginer

MIN_CONCENTRATION = 1e-3  # a subtask the running mean has emptied stays drawable (Dirichlet needs > 0)


def sdvt_compositions(y_mean: Tensor, batch: int) -> Tensor:
    """ỹ (batch, K) ~ Dirichlet(ȳ)."""
    return torch.distributions.Dirichlet(y_mean.clamp(min=MIN_CONCENTRATION)).sample((batch,))


class CompositionTask(ImaginaryTask):
    """An imaginary task collected online: a fixed ỹ, the head's summary h̃ of the imaginary prefix so far."""

    def __init__(self, head: GMMBelief, y: Tensor) -> None:
        self.head, self.y, self.h = head, y, head.rnn.init(1, y.device)  # y (1, K)

    @torch.no_grad()
    def reward(self, z: Tensor, action: Tensor, z_next: Tensor) -> float:
        self.h, reward = self.head.imaginary_step(self.h, self.y, z, action, z_next, z.new_ones(1))
        return float(reward)


class SDVTImaginer(Imaginer):
    """Imaginary rewards from the gmm head conditioned on a drawn composition."""

    def __init__(self, cfg: ImagineConfig, head: BeliefHead) -> None:
        if not isinstance(head, GMMBelief):
            raise ValueError("imagine=sdvt needs belief=gmm")
        super().__init__(cfg, head)

    @torch.no_grad()
    def __call__(self, seq: Transitions, mask: Tensor, sources: Transitions | None = None,
                 sources_mask: Tensor | None = None) -> Tensor:
        y = sdvt_compositions(self.head.y_mean, mask.shape[0])
        return self.head.imaginary_rewards(seq, mask, y)

    def task(self, sources: Transitions | None = None, sources_mask: Tensor | None = None) -> CompositionTask:
        return CompositionTask(self.head, sdvt_compositions(self.head.y_mean, 1))
