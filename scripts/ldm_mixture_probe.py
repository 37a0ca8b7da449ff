"""Can LDM mixtures of training-goal beliefs put an imaginary goal on the gridworld's test rings? An idealised probe.

    python scripts/ldm_mixture_probe.py [--state coords|onehot|RUN_DIR] [--decoder-state coords|onehot]
                                        [--decoder-input transition|next] [--size 5] [--steps 3000]
                                        [--mixtures 300] [--beta 1] [--kl 0.01] [--p-drop 0.7] [--dim 5] [--seed 0]

It fits an idealised VAE to the training goals' rewards: the belief of goal g is N(μ, σ²) = enc(s_g), an MLP of the
goal cell's state (what exact inference holds once the goal was seen), KL-regularised to N(0, I), and
srl's RewardDecoder reads r̂(b, drop(s_c), 0, drop(s_c)) for staying on cell c (reward 1 on the goal, −0.1 off
it, as task.reward_mode=varibad). Then it scores the reward maps of real and mixed beliefs b̃ = Σ α_i μ_i exactly as
scripts/imaginary_reward_maps.py does, and prints that JSON. So it tells whether a state representation lets
belief mixtures interpolate goals at all, apart from what RL training makes of the belief: `coords` are (row, col)
in [0, 1] (LDM's gridworld state), `onehot` a cell's indicator, RUN_DIR what a trained run's belief reads on each
cell (its latents z, or its env states with belief.input=state; the run's grid size, --size is ignored).
`--decoder-state` gives the decoder another state than enc reads (default: the same), e.g. a head that reads pixel
latents (one-hot-like) beside a decoder that reads the grid position. `--decoder-input next` gives the decoder s' alone,
as LDM's and VariBAD's gridworld configurations do (input_prev_state and input_action false), instead of srl's
(s, a, s').
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # srl, also when it is not installed
sys.path.insert(0, str(ROOT / "scripts"))
import imaginary_reward_maps as maps  # noqa: E402


def cell_states(kind: str, size: int) -> Tensor:
    """(size², k) state of each cell, row-major: `coords` (row, col)/(size − 1) or `onehot`."""
    if kind == "coords":
        return torch.tensor(list(itertools.product(range(size), range(size))), dtype=torch.float32) / (size - 1)
    if kind == "onehot":
        return torch.eye(size * size)
    raise ValueError(f"unknown state {kind!r}: expected coords, onehot or a run directory")


def run_latents(run_dir: Path) -> tuple[Tensor, int]:
    """What a gridworld run's belief reads (size², D) of the agent standing on each cell, and the grid size."""

    def refuse(cfg) -> str | None:
        return None if cfg.task.name.startswith("gridworld/") else f"the probe needs a gridworld run: {cfg.task.name}"

    _, cfg, env, agent = maps.load_run(run_dir, refuse)
    size = int(cfg.task.name.split("/")[1])
    latents = maps.cell_latents(env, agent, size, cfg.task.frame_stack)
    env.close()
    return latents, size


class NextStateOnly(nn.Module):
    """A RewardDecoder that reads r̂(b, s') alone: z_t and a_t are passed as zeros, which its bias-free transition
    layer ignores whether dropped or kept."""

    def __init__(self, decoder: nn.Module) -> None:
        super().__init__()
        self.decoder = decoder

    def forward(self, belief: Tensor, z: Tensor, action: Tensor, z_next: Tensor, dropout: bool = True) -> Tensor:
        return self.decoder(belief, torch.zeros_like(z), torch.zeros_like(action), z_next, dropout=dropout)


def probe(states: Tensor, size: int, steps: int, mixtures: int, beta: float, kl: float, p_drop: float,
          seed: int, dim: int = 5, hidden: int = 64, batch: int = 512, decoder_states: Tensor | None = None,
          decoder_input: str = "transition") -> dict:
    """Fit enc (reading `states`) and the decoder (reading `decoder_states`, default `states`) on the training goals
    of gridworld/<size>, then summarize's figures of their maps."""
    from srl.belief.decoder import RewardDecoder
    from srl.belief.ldm import ldm_weights
    from srl.tasks import chebyshev_ring, make_family

    torch.manual_seed(seed)
    family = make_family(f"gridworld/{size}", seed)
    goal = torch.tensor([t.params["goal"][0] * size + t.params["goal"][1] for t in family.tasks("train")])
    cells = size * size
    enc = nn.Sequential(nn.Linear(states.shape[1], hidden), nn.ReLU(), nn.Linear(hidden, 2 * dim))
    cell = states if decoder_states is None else decoder_states  # (size², k') what the decoder reads of a cell
    decoder = RewardDecoder(dim, cell.shape[1], 2, hidden, p_drop)
    decoder = NextStateOnly(decoder) if decoder_input == "next" else decoder
    opt = torch.optim.Adam([*enc.parameters(), *decoder.parameters()], 1e-3)
    for _ in range(steps):
        mu, logvar = enc(states[goal]).chunk(2, -1)  # (G, d)
        g = torch.randint(len(goal), (batch,))
        # A fifth of the cells on the goal: the agents' data visits the goal far more often than uniform would.
        c = torch.where(torch.rand(batch) < 0.2, goal[g], torch.randint(cells, (batch,)))
        b = mu[g] + (0.5 * logvar[g]).exp() * torch.randn(batch, dim)
        target = torch.where(c == goal[g], 1.0, -0.1).unsqueeze(1)
        pred = decoder(b, cell[c], torch.zeros(batch, 2), cell[c])
        kl_term = 0.5 * (mu.pow(2) + logvar.exp() - 1 - logvar).sum(1).mean()
        loss = (pred - target).pow(2).mean() + kl * kl_term / cells
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        mu = enc(states[goal]).chunk(2, -1)[0]
    rng = np.random.default_rng(seed)
    sources = np.stack([rng.choice(len(goal), 2, replace=False) for _ in range(mixtures)])  # (K, 2)
    mixed = torch.einsum("kn,knd->kd", ldm_weights(mixtures, 2, beta), mu[torch.as_tensor(sources)])
    real_maps, mixed_maps = (maps.reward_maps(decoder, b, cell, 2, draws=64) for b in (mu, mixed))
    ring = np.array([chebyshev_ring(c) for c in itertools.product(range(size), range(size))])
    test = np.isin(ring, sorted(family.rings["test"]))
    return {"size": size, "beta": beta, "p_drop": p_drop, "dim": dim, "decoder_input": decoder_input,
            "final_loss": loss.item(),
            **maps.summarize(real_maps, goal.numpy(), mixed_maps, sources, ring, family.rings["test"]),
            "test_ring_mean_reward_real": float(real_maps[:, test].mean()),
            "test_ring_mean_reward_mixture": float(mixed_maps[:, test].mean())}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--state", default="coords", help="coords, onehot or a gridworld run directory")
    parser.add_argument("--decoder-state", choices=("coords", "onehot"),
                        help="what the decoder reads (default: --state)")
    parser.add_argument("--decoder-input", choices=("transition", "next"), default="transition",
                        help="the decoder reads (s, a, s') as srl's does, or s' alone as LDM's gridworld decoder")
    parser.add_argument("--size", type=int, default=5)
    parser.add_argument("--steps", type=int, default=3000)
    parser.add_argument("--mixtures", type=int, default=300)
    parser.add_argument("--beta", type=float, default=1.0)
    parser.add_argument("--kl", type=float, default=0.01, help="weight of KL(q || N(0, I)), per cell")
    parser.add_argument("--p-drop", type=float, default=0.7, help="decoder input dropout (LDM's 0.7)")
    parser.add_argument("--dim", type=int, default=5, help="belief dims (srl's gru: 5; LDM's gridworld: 32)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    if Path(args.state).is_dir():
        states, size = run_latents(Path(args.state))
    else:
        try:
            states, size = cell_states(args.state, args.size), args.size
        except ValueError as e:
            sys.exit(str(e))
    decoder_states = cell_states(args.decoder_state, size) if args.decoder_state else None
    summary = probe(states, size, args.steps, args.mixtures, args.beta, args.kl, args.p_drop, args.seed,
                    dim=args.dim, decoder_states=decoder_states, decoder_input=args.decoder_input)
    print(json.dumps({"state": args.state, "decoder_state": args.decoder_state or args.state, **summary}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
