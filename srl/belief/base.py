"""The interface every belief head implements (config schema, transition sequences, the ELBO template) and the
contract check run on a head when it is built.

Shapes: B meta-episodes, L steps (N rollouts × H, right-padded), D latent, A action, d belief dims, P prefixes.
Prefix index t ∈ 0..L is the belief after t transitions; 0 is the prior.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import Tensor, nn

from srl.belief.decoder import RewardDecoder, StateDecoder
from srl.config import check_value

Belief = tuple[Tensor, Tensor]  # (mu, logvar), each (..., d)
HeadState = Tensor | tuple[Tensor, ...]  # a head's running state; each tensor has the meta-episodes first


@dataclass
class BeliefConfig:
    """Base schema of config group `belief`; `name` is the registry key."""

    name: str = "none"
    dim: int = 5  # d, belief latent dims
    hidden_dim: int = 64  # GRU state / factor MLP width
    decoder: bool = True  # false: no decoder, the critic loss trains the head (RL² for gru, PEARL for set)
    decoder_hidden: int = 64
    p_drop: Optional[float] = None  # decoder input dropout; None = 0.7 on gridworld, else 0.5
    kl_weight: float = 0.1
    # Weight of the next-state reconstruction Σ_j ‖ẑ_{j+1}(b_t, z_j, a_j) − z_{j+1}‖² in the ELBO beside the
    # rewards' (VariBAD's decode_state); 0 = rewards only. Needs decoder=true.
    state_coef: float = 0.0
    n_prefixes: int = 16  # prefixes drawn (with replacement) per meta-episode for the ELBO
    lr: float = 1e-3
    # What the head and decoder read of each step: `latent`, the agent's z; `state`, the env's low-dimensional
    # state (srl.envs.STATE_SUITES), as LDM's gridworld gives its decoder the grid position. The policy reads pixels.
    input: str = "latent"
    # LDM's separate policy encoder q_φp: a second head of this kind without a decoder, trained by the critic on real
    # and imaginary meta-episodes; the policy reads its belief instead of the ELBO head's detached one. Needs decoder.
    policy_encoder: bool = False

    def __post_init__(self) -> None:
        for key in ("dim", "hidden_dim", "decoder_hidden", "n_prefixes"):
            check_value(getattr(self, key) > 0, f"belief.{key}", getattr(self, key), "a positive integer")
        check_value(self.p_drop is None or 0.0 <= self.p_drop < 1.0, "belief.p_drop", self.p_drop, "null or in [0, 1)")
        check_value(self.kl_weight >= 0, "belief.kl_weight", self.kl_weight, "zero or positive")
        check_value(self.state_coef >= 0, "belief.state_coef", self.state_coef, "zero or positive")
        if self.state_coef > 0 and not self.decoder:
            raise ValueError(f"belief.state_coef={self.state_coef} weights a term of the ELBO, which belief.decoder="
                             f"false turns off (the critic trains the head): set belief.decoder=true, or "
                             f"belief.state_coef=0")
        if self.policy_encoder and not self.decoder:
            raise ValueError("belief.policy_encoder=true adds a critic-trained head beside the ELBO's, but "
                             "belief.decoder=false has no ELBO: its head is critic-trained already. Set "
                             "belief.decoder=true, or belief.policy_encoder=false")
        check_value(self.lr > 0, "belief.lr", self.lr, "positive")
        check_value(self.input in ("latent", "state"), "belief.input", self.input, "latent or state")


@dataclass
class Transitions:
    """A batch of (meta-episode) transition sequences; every field is (B, L, ·)."""

    z: Tensor  # (B, L, D) sg(latent) of obs_t
    action: Tensor  # (B, L, A)
    reward: Tensor  # (B, L, 1) r_t
    z_next: Tensor  # (B, L, D) sg(latent) of obs_{t+1}

    def map(self, fn: Callable[[Tensor], Tensor]) -> Transitions:
        """fn applied to every field, e.g. `seq.map(lambda x: x[rows])`."""
        return Transitions(fn(self.z), fn(self.action), fn(self.reward), fn(self.z_next))


def gaussian_kl(mu_q: Tensor, logvar_q: Tensor, mu_p: Tensor, logvar_p: Tensor) -> Tensor:
    """KL(N(mu_q, e^logvar_q) ‖ N(mu_p, e^logvar_p)) of diagonal Gaussians, summed over the last dim."""
    return 0.5 * (logvar_p - logvar_q + (logvar_q.exp() + (mu_q - mu_p).pow(2)) / logvar_p.exp() - 1).sum(-1)


def rsample(mu: Tensor, logvar: Tensor) -> Tensor:
    return mu + (0.5 * logvar).exp() * torch.randn_like(mu)


def at_prefix(values: Tensor, prefix: Tensor) -> Tensor:
    """values (B, L+1, k) at prefix indices (B, P) -> (B, P, k)."""
    return values.gather(1, prefix.unsqueeze(-1).expand(-1, -1, values.shape[-1]))


def hold_last(values: Tensor, mask: Tensor) -> Tensor:
    """values (B, L+1, ·) per prefix -> the same with each padded prefix replaced by the last real one; exact for
    right padding (mask 1…1 0…0), the layout the recurrent heads assume."""
    steps = torch.arange(1, mask.shape[1] + 1, device=mask.device) * (mask > 0)  # (B, L)
    last = torch.cat([steps.new_zeros(mask.shape[0], 1), steps], 1).cummax(1).values  # (B, L+1)
    return values.gather(1, last.unsqueeze(-1).expand(-1, -1, values.shape[-1]))


class BeliefHead(nn.Module, ABC):
    """q(task | τ_:t) over all prefixes; loss() is its ELBO, with the reward decoder it owns when cfg.decoder."""

    def __init__(self, cfg: BeliefConfig, latent_dim: int, action_dim: int, p_drop: float) -> None:
        super().__init__()
        self.cfg = cfg
        self.dim = cfg.dim
        self.decoder = RewardDecoder(cfg.dim, latent_dim, action_dim, cfg.decoder_hidden, p_drop) \
            if cfg.decoder else None
        self.state_decoder = StateDecoder(cfg.dim, latent_dim, action_dim, cfg.decoder_hidden) \
            if cfg.state_coef > 0 else None

    @property
    def out_dim(self) -> int:
        """Width of policy_input(): (mu, logvar); a head that overrides one overrides both."""
        return 2 * self.dim

    def policy_input(self, belief: Belief) -> Tensor:
        """(..., 2d) for the actor/critic; detached when the ELBO trains the head, else the critic does."""
        x = torch.cat(belief, -1)
        return x.detach() if self.decoder is not None else x

    @abstractmethod
    def init(self, batch: int, device: torch.device | str = "cpu") -> HeadState:
        """The state of B fresh meta-episodes (reset only at a meta-episode boundary), in the weights' dtype."""

    @abstractmethod
    def belief(self, state: HeadState) -> Belief:
        """The belief a state holds (of init(): the prior); elementwise over leading dims, as of states()."""

    @abstractmethod
    def step(self, state: HeadState, z: Tensor, action: Tensor, reward: Tensor, z_next: Tensor,
             mask: Tensor | None = None) -> tuple[HeadState, Belief]:
        """One transition per row (z (B, D), action (B, A), reward (B, 1)); rows with mask 0 keep their state."""

    @abstractmethod
    def states(self, seq: Transitions, mask: Tensor) -> HeadState:
        """The state after every prefix: mask (B, L) -> states with leading dims (B, L+1), index 0 init()'s."""

    def forward(self, seq: Transitions, mask: Tensor) -> Belief:
        """Beliefs after every prefix: mask (B, L) -> mu, logvar (B, L+1, d), index 0 the prior."""
        return self.belief(self.states(seq, mask))

    @abstractmethod
    def elbo_terms(self, states: HeadState, prefix: Tensor) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
        """states: all of states() (B, L+1, ·); prefix: indices (B, P) into them (`at_prefix` gathers). Returns belief
        samples (B, P, d) for the decoder, the regulariser (B, P) and parts to log."""

    def loss(self, seq: Transitions, mask: Tensor,
             states: HeadState | None = None) -> tuple[Tensor, dict[str, Tensor]]:
        """Scalar −ELBO, mean over n_prefixes uniform prefixes t ∈ 0..len per row: Σ_j (r̂_j − r_j)² + state_coef ·
        Σ_j ‖ẑ_{j+1} − z_{j+1}‖² over the meta-episode, decoded from b_t, + regulariser (only it without decoder)."""
        lengths = mask.sum(1, keepdim=True)  # (B, 1)
        prefix = (torch.rand(mask.shape[0], self.cfg.n_prefixes, device=mask.device) * (lengths + 1)).long()
        prefix = prefix.clamp(max=mask.shape[1])  # (B, P); rand < 1 keeps it ≤ len, the clamp guards rounding
        # `states` is states(seq, mask) when the caller has it already (the policy's beliefs come from it too).
        samples, reg, metrics = self.elbo_terms(self.states(seq, mask) if states is None else states, prefix)
        loss = reg.mean()
        if self.decoder is not None:
            # Every prefix's sample decodes every transition, each decode with its own dropout mask (sharing one
            # mask across the P prefixes learned several times slower on the gridworld Bayes check).
            B, P, L = *prefix.shape, mask.shape[1]
            pred = self.decoder(samples.unsqueeze(2).expand(B, P, L, -1), *(
                x.unsqueeze(1).expand(B, P, L, -1) for x in (seq.z, seq.action, seq.z_next)))  # (B, P, L, 1)
            rec = ((pred - seq.reward.unsqueeze(1)).pow(2).squeeze(-1) * mask.unsqueeze(1)).sum(-1)  # (B, P)
            loss = loss + rec.mean()
            metrics["reward_rec"] = rec.mean()
        if self.state_decoder is not None:
            pred = self.state_decoder(samples.unsqueeze(2), seq.z.unsqueeze(1), seq.action.unsqueeze(1))  # (B, P, L, D)
            rec = ((pred - seq.z_next.unsqueeze(1)).pow(2).sum(-1) * mask.unsqueeze(1)).sum(-1)  # (B, P)
            loss = loss + self.cfg.state_coef * rec.mean()
            metrics["state_rec"] = rec.mean()
        metrics["belief_loss"] = loss
        return loss, metrics


def check_head(head: BeliefHead, latent_dim: int, action_dim: int) -> None:
    """Run a head on a toy batch (2 meta-episodes of 3 steps, one padded) when it is built, so that a head breaking
    the contract above is named before any frame is collected; deterministic inputs leave the RNG untouched."""
    B, L, d = 2, 3, head.dim

    def ramp(k: int) -> Tensor:
        return torch.linspace(-1.0, 1.0, B * L * k).view(B, L, k)

    seq, mask = Transitions(ramp(latent_dim), ramp(action_dim), ramp(1), ramp(latent_dim).flip(1)), torch.ones(B, L)
    mask[1, -1] = 0
    name = type(head).__name__
    with torch.no_grad():
        mu, logvar = head(seq, mask)
        if not mu.shape == logvar.shape == (B, L + 1, d):
            raise ValueError(f"belief head {name}: forward() gives mu {tuple(mu.shape)}, logvar {tuple(logvar.shape)}; "
                             f"expected (B, L+1, d) = {(B, L + 1, d)}: states() holds L+1 prefixes, index 0 the prior")
        state = head.init(B)
        for t in range(L):
            state, stepped = head.step(state, seq.z[:, t], seq.action[:, t], seq.reward[:, t], seq.z_next[:, t],
                                       mask[:, t])
            if not all(torch.allclose(a, b[:, t + 1], rtol=1e-4, atol=1e-4) for a, b in zip(stepped, (mu, logvar))):
                raise ValueError(f"belief head {name}: step() after {t + 1} transitions does not give forward()'s "
                                 f"belief at prefix {t + 1}; the two must agree (padded steps keep the belief)")
        width = head.policy_input((mu, logvar)).shape[-1]
        if width != head.out_dim:
            raise ValueError(f"belief head {name}: policy_input() is {width} wide but out_dim says {head.out_dim}: "
                             f"override the two together")
