"""Imaginary tasks (config group `imagine`): decoder rewards r̂ that relabel real transitions (LDM, SDVT) or,
for a share of the collection meta-episodes, pay the agent while it acts (LDM's mixture workers).

The caller guarantees imaginary data trains the policy only (a policy encoder included), never the ELBO head or
the decoder: everything here runs without grad, and the decoder's input dropout stays on while generating (LDM).
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import torch
from torch import Tensor

from srl.belief.base import BeliefHead, Transitions
from srl.belief.decoder import RewardDecoder
from srl.config import check_value


IMAGINARY_TASK = -1  # the task id of meta-episodes collected in an imaginary task (replay, batches)


@dataclass
class ImagineConfig:
    """Base schema of config group `imagine`; `name` is the registry key."""

    name: str = "none"
    fraction: float = 0.5  # share of each batch's real meta-episodes relabelled with imaginary rewards (at least one)
    collect: float = 0.0  # share of collection meta-episodes acting in an imaginary task (their rewards r̂)

    def __post_init__(self) -> None:
        check_value(0.0 <= self.fraction <= 1.0, "imagine.fraction", self.fraction, "in [0, 1]")
        check_value(0.0 <= self.collect < 1.0, "imagine.collect", self.collect, "in [0, 1)")
        if self.name != "none" and self.fraction == 0 and self.collect == 0:
            raise ValueError(f"imagine={self.name} with imagine.fraction=0 and imagine.collect=0 makes no imaginary "
                             "data: set one of them above 0, or use imagine=none.")


@torch.no_grad()
def imaginary_rewards(decoder: RewardDecoder, beliefs: Tensor, seq: Transitions, mask: Tensor) -> Tensor:
    """r̃_t = r̂(b̃_t, z_t, a_t, z_{t+1}): beliefs (B, L+1, d), the one before each transition -> (B, L, 1)."""
    reward = decoder(beliefs[:, :-1], seq.z, seq.action, seq.z_next, dropout=True)
    return reward * mask.unsqueeze(-1)


class ImaginaryTask(ABC):
    """The imaginary task of one collection meta-episode: a reward for each real transition, in their order."""

    @abstractmethod
    def reward(self, z: Tensor, action: Tensor, z_next: Tensor) -> float:
        """r̃ of the next transition of the meta-episode (z (1, D), action (1, A), z_next (1, D))."""


class Imaginer(ABC):
    """Draws imaginary tasks and returns their rewards on real transitions of training tasks."""

    n_sources: int = 0  # meta-episodes of distinct training tasks the trainer must pass per relabeled row

    def __init__(self, cfg: ImagineConfig, head: BeliefHead) -> None:
        if head.decoder is None:
            raise ValueError(f"imagine={cfg.name} needs a reward decoder: set belief.decoder=true")
        self.cfg = cfg
        self.head = head

    @abstractmethod
    def __call__(self, seq: Transitions, mask: Tensor, sources: Transitions | None = None,
                 sources_mask: Tensor | None = None) -> Tensor:
        """Real transitions (B, L, ·), mask (B, L) [, sources (B, n, L, ·), mask (B, n, L)] -> r̃ (B, L, 1)."""

    @abstractmethod
    def task(self, sources: Transitions | None = None, sources_mask: Tensor | None = None) -> ImaginaryTask:
        """A new imaginary task [from source meta-episodes (1, n, L, ·), mask (1, n, L)] for a collection run."""
