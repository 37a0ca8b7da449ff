"""Representation losses, config group `aux`: adding one = one file + one cfgs/aux yaml + one REGISTRY entry here
(and its import)."""
from __future__ import annotations

from typing import Any

from torch import nn

from srl.config import group_config
from srl.losses.base import AuxConfig, AuxContext, AuxLoss, check_loss
from srl.losses.dbc import DBCConfig, DBCLoss
from srl.losses.diagnostics import latent_diagnostics
from srl.losses.mico import MICoConfig, MICoLoss
from srl.losses.none import NoLoss
from srl.losses.simsr import SimSRConfig, SimSRLoss
from srl.losses.srl import SRLConfig, SRLLoss

REGISTRY: dict[str, tuple[type[AuxConfig], type[AuxLoss]]] = {
    "none": (AuxConfig, NoLoss),
    "srl": (SRLConfig, SRLLoss),
    "dbc": (DBCConfig, DBCLoss),
    "mico": (MICoConfig, MICoLoss),
    "simsr": (SimSRConfig, SimSRLoss),
}


def make_aux(cfg: Any, latent_dim: int, action_dim: int, online: nn.Module) -> AuxLoss:
    """Build the loss named cfg.name from its config (dataclass, DictConfig or dict); ranges are checked here."""
    cfg, loss_cls = group_config(cfg, REGISTRY, "aux loss")
    return loss_cls(cfg, latent_dim, action_dim, online)


__all__ = ["REGISTRY", "AuxConfig", "AuxContext", "AuxLoss", "check_loss", "latent_diagnostics", "make_aux"]
