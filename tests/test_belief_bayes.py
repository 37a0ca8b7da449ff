"""A trained gru belief against the exact Bayes posterior on a 3×3 gridworld with a hidden goal (SPEC §6).

Goal g uniform over the 8 cells other than the start; reward 1 exactly when s' = g; moves deterministic. Then
p(g | τ_:t) ∝ Π_k 1[r_k = 1[s'_k = g]]: uniform over the goals not yet visited until the goal is hit, then a
point mass. The latents are one-hot cells (no pixels), the policy a uniform random walk over the 5 moves, and a
meta-episode N = 2 rollouts of H = 6 steps (the position resets, the belief does not).
"""
import numpy as np
import torch
from torch import nn

from srl.belief import GRUConfig, Transitions, make_belief
from srl.envs.gridworld import MOVES

SIZE, N_ROLLOUTS, HORIZON = 3, 2, 6
L = N_ROLLOUTS * HORIZON
CELLS = SIZE * SIZE
GOALS = np.arange(1, CELLS)  # cell index r·SIZE + c; the start (0, 0) is never the goal
STEPS = np.array(list(MOVES.values()))  # (5, 2); index 0 is stay
TRAIN_STEPS = 800
DECAY = 0.3  # the last 30% of the steps decay every learning rate linearly to 5%
TASK_TV, DECODER_TV = 0.08, 0.15  # seed 0 reaches 0.04 and 0.09 (seeds 1–5: ≤ 0.047, ≤ 0.110); uniform 0.369
# The GRU learns from the ELBO and the task head's cross-entropy together, as the issue sets the check up. From
# the ELBO alone (the task head reading the detached belief) the same 800 steps reach 0.11–0.17 and 0.13–0.19
# (seeds 0–5): the decoder's sparse signal makes a slower teacher than the goal label.


def meta_episodes(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """n random-walk meta-episodes: cell indices before/after each step, moves, rewards, goals."""
    goal = rng.choice(GOALS, n)
    move = rng.integers(len(STEPS), size=(n, L))
    cell, after = np.zeros((n, L), int), np.zeros((n, L), int)
    pos = np.zeros((n, 2), int)
    for t in range(L):
        if t % HORIZON == 0:
            pos[:] = 0
        cell[:, t] = pos[:, 0] * SIZE + pos[:, 1]
        pos = np.clip(pos + STEPS[move[:, t]], 0, SIZE - 1)
        after[:, t] = pos[:, 0] * SIZE + pos[:, 1]
    return {"cell": cell, "move": move, "after": after, "reward": (after == goal[:, None]).astype(np.float32),
            "goal": goal}


def exact_posterior(ep: dict[str, np.ndarray]) -> np.ndarray:
    """p(g | τ_:t) (n, L+1, 8) by the indicator product: eliminate visited non-goals, a hit leaves one goal."""
    n = len(ep["goal"])
    alive = np.ones((n, L + 1, len(GOALS)), bool)
    for t in range(L):
        s = ep["after"][:, t, None]
        consistent = np.where(ep["reward"][:, t, None] > 0, GOALS[None] == s, GOALS[None] != s)
        alive[:, t + 1] = alive[:, t] & consistent
    return alive / alive.sum(-1, keepdims=True)


def as_transitions(ep: dict[str, np.ndarray]) -> Transitions:
    eye_cell, eye_move = torch.eye(CELLS), torch.eye(len(STEPS))
    return Transitions(eye_cell[ep["cell"]], eye_move[ep["move"]], torch.from_numpy(ep["reward"]).unsqueeze(-1),
                       eye_cell[ep["after"]])


def tv(p: torch.Tensor, q: torch.Tensor) -> float:
    return 0.5 * (p - q).abs().sum(-1).mean().item()


def decoder_posterior(decoder, mu: torch.Tensor) -> torch.Tensor:
    """p(g | b) ∝ r̂(b, s' = g) over the 8 goals, r̂ read under the dropout mask that keeps only z_{t+1}.

    Trained by MSE under inverted dropout, the decoder predicts E[r | b, the kept inputs]. The mask that keeps
    z_{t+1} = g (scaled by 1/(1 − p_drop), as dropout scales what it keeps) and drops z_t and a_t (zeros) is
    the one every training transition into g can take, whatever its z_t and a_t; since r = 1[s' = g*] and the
    walk does not depend on the goal, E[r | b, s' = g] = P(g* = g | b). Keeping a made-up (z_t, a_t) too (say
    g, stay) would read a mask (p/(1 − p))² ≈ 5× rarer in training, and learnt from that one transition only.
    """
    keep = torch.eye(CELLS) / (1 - decoder.p_drop)
    lead = mu.shape[:2]
    z, a = torch.zeros(*lead, CELLS), torch.zeros(*lead, len(STEPS))
    r_hat = torch.stack([decoder(mu, z, a, keep[g].expand(*lead, -1), dropout=False).squeeze(-1) for g in GOALS],
                        -1).clamp(min=1e-6)  # (n, L+1, 8)
    return r_hat / r_hat.sum(-1, keepdim=True)


def test_trained_gru_belief_approaches_the_bayes_posterior():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    cfg = GRUConfig(dim=8, hidden_dim=64, embed_dim=16, kl_weight=0.0, n_prefixes=8)
    head = make_belief(cfg, CELLS, len(STEPS), "gridworld")  # p_drop 0.7, the gridworld default
    task_head = nn.Sequential(nn.Linear(head.out_dim, 64), nn.ReLU(), nn.Linear(64, len(GOALS)))
    decoder = list(head.decoder.parameters())
    rest = [p for p in head.parameters() if all(p is not q for q in decoder)] + list(task_head.parameters())
    # The decoder's signal is sparse (one visited cell per step, 30% of them kept): give it a larger step.
    opt = torch.optim.Adam([{"params": rest}, {"params": decoder, "lr": 1.5e-2}], lr=5e-3)
    # The decoder regresses Bernoulli rewards at a large step; decaying it at the end averages out that noise
    # (the posterior it implies swung by ±0.03 TV from one hundred steps to the next at a constant rate).
    hold = (1 - DECAY) * TRAIN_STEPS
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 1 - 0.95 * max(0.0, i - hold) / (TRAIN_STEPS - hold))
    mask = torch.ones(128, L)
    for _ in range(TRAIN_STEPS):
        ep = meta_episodes(128, rng)
        seq = as_transitions(ep)
        # The task head reads the policy's view of the belief; its cross-entropy shapes the GRU too.
        logits = task_head(torch.cat(head(seq, mask), -1))  # (B, L+1, 8)
        label = torch.from_numpy(ep["goal"] - 1).repeat_interleave(L + 1)
        ce = nn.functional.cross_entropy(logits.flatten(0, 1), label)
        elbo, _ = head.loss(seq, mask)
        opt.zero_grad()
        (ce + elbo).backward()
        opt.step()
        sched.step()

    ep = meta_episodes(1000, np.random.default_rng(1))
    exact = torch.from_numpy(exact_posterior(ep)).float()
    with torch.no_grad():
        mu, logvar = head(as_transitions(ep), torch.ones(1000, L))
        implied = task_head(torch.cat([mu, logvar], -1)).softmax(-1)
        decoded = decoder_posterior(head.decoder, mu)
    uniform = torch.full_like(exact, 1 / len(GOALS))
    print(f"TV task head {tv(implied, exact):.4f}, decoder {tv(decoded, exact):.4f}, "
          f"uniform {tv(uniform, exact):.4f}")
    assert tv(implied, exact) < TASK_TV
    assert tv(decoded, exact) < DECODER_TV
