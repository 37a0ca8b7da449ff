"""DrM (Xu et al. 2024) on the DrQ-v2 backbone (SPEC §4): dormant ratio, perturbation, awaken exploration, V(s)."""
from __future__ import annotations

import copy
import math
from typing import Any

import torch
from torch import Tensor, nn

from srl.agent import DrQV2Agent, linear_schedule, make_adam
from srl.config import DrMConfig, DynamicsConfig, TaskConfig
from srl.nets import MLP, orthogonal_init, trunk, with_context


def sigmoid(x: float) -> float:
    return 0.5 * (1.0 + math.tanh(0.5 * x))  # the tanh form cannot overflow, unlike 1 / (1 + exp(-x))


def unit_outputs(net: nn.Module) -> list[nn.Module]:
    """The module whose output holds each Linear's units: the ReLU right after it in a Sequential, else itself."""
    relu_after = {}
    for seq in net.modules():
        if isinstance(seq, nn.Sequential):
            relu_after.update({layer: nxt for layer, nxt in zip(seq, list(seq)[1:])
                               if isinstance(layer, nn.Linear) and isinstance(nxt, nn.ReLU)})
    return [relu_after.get(m, m) for m in net.modules() if isinstance(m, nn.Linear)]


@torch.no_grad()
def dormant_ratio(net: nn.Module, *inputs: object, threshold: float) -> float:
    """Share of the units of `net`'s Linear layers whose mean |activation| on `inputs` is <= threshold × the
    layer mean. A unit's activation is after its ReLU: a unit that never fires is dormant (as in DrM's code)."""
    scores: list[Tensor] = []

    def record(_module: nn.Module, _args: tuple, out: Tensor) -> None:
        scores.append(out.detach().float().abs().flatten(0, -2).mean(0))

    hooks = [m.register_forward_hook(record) for m in unit_outputs(net)]
    try:
        net(*inputs)
    finally:
        for hook in hooks:
            hook.remove()
    # <= rather than <, so that a layer whose units are all exactly zero counts as fully dormant.
    dormant = sum(int((s <= threshold * s.mean()).sum()) for s in scores)
    return dormant / sum(s.numel() for s in scores)


@torch.no_grad()
def fresh_linear_init(net: nn.Module) -> dict[str, Tensor]:
    """New parameters for every Linear of `net`, drawn by the construction-time init (nets.orthogonal_init)."""
    fresh = {}
    for name, module in net.named_modules():
        if isinstance(module, nn.Linear):
            new = copy.deepcopy(module)
            orthogonal_init(new)
            fresh.update({f"{name}.{k}" if name else k: p for k, p in new.named_parameters()})
    return fresh


@torch.no_grad()
def perturb_(net: nn.Module, fresh: dict[str, Tensor], alpha: float) -> None:
    """θ ← αθ + (1 − α)θ_fresh for the parameters named in `fresh`; the others (LayerNorm) are kept."""
    params = dict(net.named_parameters())
    for name, value in fresh.items():
        params[name].lerp_(value, 1.0 - alpha)


def expectile_loss(pred: Tensor, target: Tensor, expectile: float) -> Tensor:
    """mean(|τ − 1(target < pred)| · (target − pred)²): under-estimates weigh τ, over-estimates 1 − τ."""
    diff = target - pred
    weight = torch.where(diff > 0, expectile, 1.0 - expectile)
    return (weight * diff.pow(2)).mean()


class ValueNetwork(nn.Module):
    """V(s) on sg(encoder features): its own trunk (the critic's shape) and a hidden_dim-wide two-layer MLP head."""

    def __init__(self, repr_dim: int, feature_dim: int, hidden_dim: int, context_dim: int = 0) -> None:
        super().__init__()
        self.trunk = trunk(repr_dim, feature_dim)
        self.head = MLP(feature_dim + context_dim, hidden_dim, 1)
        self.apply(orthogonal_init)

    def forward(self, h: Tensor, context: Tensor | None = None) -> Tensor:
        return self.head(with_context(self.trunk(h), context))


class DrMAgent(DrQV2Agent):
    """DrQ-v2 + DrM: σ and the V/Q target mix follow the actor's dormant ratio β; periodic shrink-and-perturb."""

    cfg: DrMConfig

    def __init__(self, obs_shape: tuple[int, ...], action_dim: int, cfg: DrMConfig, aux_cfg: Any, task: TaskConfig,
                 dynamics_cfg: DynamicsConfig, device: torch.device, precision: str = "fp32",
                 belief_cfg: Any = None, imagine_cfg: Any = None, state_dim: int = 0) -> None:
        super().__init__(obs_shape, action_dim, cfg, aux_cfg, task, dynamics_cfg, device, precision, belief_cfg,
                         imagine_cfg, state_dim)
        self.value = ValueNetwork(self.encoder.repr_dim, cfg.feature_dim, cfg.hidden_dim,
                                  self.context_dim).to(device)
        self.value_opt = make_adam(self.value.parameters(), cfg.lr)
        self.dormant = 1.0  # β before the first measurement: fully dormant, so maximal σ and λ ≈ 0 (as DrM)
        self.awaken_step: int | None = None  # first step after num_expl_steps with β < target_dormant_ratio
        self.updates = 0  # sets the dormant-ratio cadence
        self.perturbs = 0  # perturbations so far: the next is due at (perturbs + 1) · perturb_every

    def dormant_stddev(self) -> float:
        cfg = self.cfg
        return cfg.dormant_stddev_max * sigmoid(cfg.dormant_temp * (self.dormant - cfg.target_dormant_ratio))

    def stddev(self, step: int) -> float:
        """σ(β) until awakened, then max(σ(β), a linear decay over awaken_stddev_duration from the awaken step)."""
        if self.awaken_step is None:
            return self.dormant_stddev()
        task = self.task
        decay = linear_schedule(task.stddev_init, task.stddev_final, self.cfg.awaken_stddev_duration,
                                step - self.awaken_step)
        return max(self.dormant_stddev(), decay)

    def target_mix(self) -> float:
        """λ: the weight of V(s') in the bootstrap value."""
        cfg = self.cfg
        if cfg.lambda_mode == "constant":
            return cfg.target_lambda
        return cfg.target_lambda * sigmoid(-cfg.lambda_temp * (self.dormant - cfg.target_dormant_ratio))

    def perturb_factor(self) -> float:
        cfg = self.cfg
        return min(max(1.0 - cfg.perturb_rate * self.dormant, cfg.min_perturb_factor), cfg.max_perturb_factor)

    def next_value(self, h_next: Tensor, std: float, context: Tensor | None = None) -> Tensor:
        """λ·V(s') + (1 − λ)·min Q'(s', π(s'))."""
        lam = self.target_mix()
        return (lam * self.value(h_next, context).float()
                + (1.0 - lam) * super().next_value(h_next, std, context))

    def set_dormant_ratio(self, beta: float, step: int) -> None:
        """Record a measured β; the first β below target after the uniform-exploration phase awakens the schedule."""
        self.dormant = beta
        if self.awaken_step is None and step > self.cfg.num_expl_steps and beta < self.cfg.target_dormant_ratio:
            self.awaken_step = step

    def perturb(self, alpha: float) -> None:
        """Shrink the Linear layers of actor, critic (+ target) and V toward a fresh init; reset their Adam state
        and the encoder's (its convolutions are kept, as in DrM's code)."""
        # The aux loss and the dynamics model, which DrM lacks, keep weights and Adam state: their updates follow z.
        perturb_(self.actor, fresh_linear_init(self.actor), alpha)
        # One fresh draw for critic and target: the target stays a lagged copy (its gap to the critic scales by α).
        fresh = fresh_linear_init(self.critic)
        perturb_(self.critic, fresh, alpha)
        perturb_(self.critic_target, fresh, alpha)
        perturb_(self.value, fresh_linear_init(self.value), alpha)
        for opt in (self.encoder_opt, self.actor_opt, self.critic_opt, self.value_opt):
            opt.state.clear()

    def after_update(self, h: Tensor, action: Tensor, step: int, metrics: dict[str, float] | None,
                     context: Tensor | None = None) -> None:
        """Fit V, measure β every dormant_every updates (and before a perturbation), perturb when due."""
        cfg = self.cfg
        with torch.no_grad(), self.autocast():  # the online critic, as DrM's code (SPEC: min Q(s, a_buffer))
            target = torch.min(*self.critic(h, action, context))
        with self.autocast():
            value = self.value(h, context)
        value_loss = expectile_loss(value, target, cfg.expectile)
        self._step(value_loss, [self.value_opt], list(self.value.parameters()))

        perturb_due = step // cfg.perturb_every > self.perturbs
        if perturb_due or self.updates % cfg.dormant_every == 0:
            with self.autocast():  # σ = 1.0 is a placeholder: the Linear outputs do not depend on it
                self.set_dormant_ratio(dormant_ratio(self.actor, h, 1.0, context,
                                                     threshold=cfg.dormant_threshold), step)
        self.updates += 1
        alpha = self.perturb_factor()
        if perturb_due:
            self.perturb(alpha)
            self.perturbs = step // cfg.perturb_every

        if metrics is not None:
            metrics.update({"drm/dormant_ratio": self.dormant, "drm/perturb_factor": alpha,
                            "drm/lambda": self.target_mix(),
                            "drm/awaken_step": float(-1 if self.awaken_step is None else self.awaken_step),
                            "drm/perturbs": float(self.perturbs), "drm/value_loss": value_loss.item(),
                            "drm/value": value.mean().item()})

    def modules(self) -> dict[str, nn.Module]:
        return {**super().modules(), "value": self.value}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {**super().optimizers(), "value_opt": self.value_opt}

    def state_dict(self) -> dict:
        return {**super().state_dict(), "drm": {"dormant_ratio": self.dormant, "awaken_step": self.awaken_step,
                                                "updates": self.updates, "perturbs": self.perturbs}}

    def load_state_dict(self, state: dict) -> None:
        super().load_state_dict(state)
        drm = state["drm"]
        self.dormant, self.awaken_step = float(drm["dormant_ratio"]), drm["awaken_step"]
        self.updates, self.perturbs = int(drm["updates"]), int(drm["perturbs"])
