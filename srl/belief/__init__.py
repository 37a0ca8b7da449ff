"""Meta-RL belief heads (config group `belief`) and imaginary tasks (group `imagine`), SPEC §6.

Adding a head or an imaginer = one file + one cfgs yaml + one entry (and its import) in its registry here.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Any

from srl.belief.base import Belief, BeliefConfig, BeliefHead, Transitions, check_head
from srl.belief.decoder import RewardDecoder
from srl.belief.gmm import GMMBelief, GMMConfig
from srl.belief.gru import GRUBelief, GRUConfig
from srl.belief.imagine import ImagineConfig, Imaginer, imaginary_rewards
from srl.belief.ldm import LDMConfig, LDMImaginer
from srl.belief.learner import BeliefLearner, PolicyContext
from srl.belief.normalize import RunningNorm
from srl.belief.sdvt import SDVTImaginer
from srl.belief.set import SetBelief, SetConfig
from srl.config import group_config

# None: the group's `none` entry builds nothing, so the agent runs without a belief / imaginary tasks.
REGISTRY: dict[str, tuple[type[BeliefConfig], type[BeliefHead] | None]] = {
    "none": (BeliefConfig, None),
    "gru": (GRUConfig, GRUBelief),
    "set": (SetConfig, SetBelief),
    "gmm": (GMMConfig, GMMBelief),
}
IMAGINERS: dict[str, tuple[type[ImagineConfig], type[Imaginer] | None]] = {
    "none": (ImagineConfig, None),
    "ldm": (LDMConfig, LDMImaginer),
    "sdvt": (ImagineConfig, SDVTImaginer),
}
P_DROP = {"gridworld": 0.7}  # decoder input dropout by suite when belief.p_drop is null; others 0.5 (LDM)


def make_belief(cfg: Any, latent_dim: int, action_dim: int, suite: str) -> BeliefHead | None:
    """The head named cfg.name (None for `none`); suite picks the decoder dropout when cfg.p_drop is null."""
    cfg, head_cls = group_config(cfg, REGISTRY, "belief")
    if head_cls is None:
        return None
    p_drop = cfg.p_drop if cfg.p_drop is not None else P_DROP.get(suite, 0.5)
    head = head_cls(cfg, latent_dim, action_dim, p_drop)
    check_head(head, latent_dim, action_dim)
    return head


def make_imaginer(cfg: Any, head: BeliefHead | None) -> Imaginer | None:
    """The imaginer named cfg.name (None for `none`); it needs a head with a decoder."""
    cfg, imaginer_cls = group_config(cfg, IMAGINERS, "imagine")
    if imaginer_cls is None:
        return None
    if head is None:
        heads = "|".join(name for name, (_, cls) in REGISTRY.items() if cls is not None)
        raise ValueError(f"imagine={cfg.name} needs a belief head with a reward decoder: set belief={heads} "
                         f"(with belief.decoder=true)")
    return imaginer_cls(cfg, head)


def make_learner(belief_cfg: Any, imagine_cfg: Any, latent_dim: int, action_dim: int,
                 suite: str) -> BeliefLearner | None:
    """The agent's belief (None for belief=none): the head, its normaliser, the imaginer and, with
    belief.policy_encoder, the critic-trained head the policy reads."""
    head = make_belief(belief_cfg, latent_dim, action_dim, suite)
    if head is None:
        return None
    imaginer = make_imaginer(imagine_cfg, head)
    policy_head = None
    if head.cfg.policy_encoder:
        policy_cfg = replace(head.cfg, decoder=False, state_coef=0.0, policy_encoder=False)
        policy_head = make_belief(policy_cfg, latent_dim, action_dim, suite)
    return BeliefLearner(head, imaginer, policy_head)


__all__ = ["IMAGINERS", "REGISTRY", "Belief", "BeliefConfig", "BeliefHead", "BeliefLearner", "GMMConfig", "GRUConfig",
           "ImagineConfig", "Imaginer", "LDMConfig", "PolicyContext", "RewardDecoder", "RunningNorm", "SetConfig",
           "Transitions", "imaginary_rewards", "make_belief", "make_imaginer", "make_learner"]
