"""Where do a gridworld run's imaginary tasks put their goal? Reward maps of LDM belief mixtures (LDM's Fig. 18).

    python scripts/imaginary_reward_maps.py RUN_DIR [--mixtures 300] [--draws 64] [--n-mix N] [--beta B] [--seed 0]

For each training goal the saved policy acts one meta-episode (σ draws, as it collected); the belief mean μ after
it is that task's belief. A reward map is the decoder's expected reward, over its dropout draws (it pays with
dropout on), for staying on each cell: r̂(b, z_c, 0, z_c), z_c the latent of the agent on cell c. Printed and
written to RUN_DIR/reward_maps.json: how often the real beliefs' maps peak on their own goal, and for LDM
mixtures b̃ = Σ α_i μ_i of n distinct training goals (α = β·Dir(1_n) − (β−1)/n, the run's imagine.n_mix and beta
unless given) the ring of each map's peak, the share of peaks on test rings and at a source goal, and the mean
peak reward. An imaginary task can only teach the out-of-distribution split if its goal lies there.
RUN_DIR/reward_maps.png shows the first real and mixture maps (o the goals, x the peak). Any belief head with a
decoder works, whatever its imagine.
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # srl, also when it is not installed
from srl.atomic import atomic_write, atomic_write_text  # noqa: E402
from srl.belief.learner import RunningBelief, env_state  # noqa: E402

MOVE = {(1, 0): (0.0, -1.0), (0, 1): (1.0, 0.0), (0, 0): (0.0, 0.0)}  # (drow, dcol) -> action (gridworld.py)


def reward_maps(decoder, beliefs: torch.Tensor, z_cells: torch.Tensor, action_dim: int, draws: int) -> np.ndarray:
    """beliefs (K, d), z_cells (C, D) -> (K, C) expected reward of staying (action 0) on each cell over `draws`
    dropout draws (the decoder's deterministic output for draws=0)."""
    K, C = len(beliefs), len(z_cells)
    b, z = beliefs[:, None].expand(K, C, -1), z_cells[None].expand(K, C, -1)
    a = z.new_zeros(K, C, action_dim)
    with torch.no_grad():
        if draws == 0:
            return decoder(b, z, a, z, dropout=False)[..., 0].numpy()
        shape = (draws, K, C, -1)
        out = decoder(b.expand(shape), z.expand(shape), a.expand(shape), z.expand(shape), dropout=True)
        return out[..., 0].mean(0).numpy()


def summarize(real: np.ndarray, goal_cell: np.ndarray, mixed: np.ndarray, sources: np.ndarray, ring: np.ndarray,
              test_rings: set[int]) -> dict:
    """real (G, C) maps of the goals' beliefs, goal_cell (G,) their cells; mixed (K, C) maps of mixtures of the
    goals `sources` (K, n) (indices into the G goals); ring (C,) each cell's ring."""
    peak = mixed.argmax(1)  # (K,)
    peak_ring = ring[peak]
    return {"real_peak_on_goal": float((real.argmax(1) == goal_cell).mean()),
            "real_peak_reward": float(real.max(1).mean()),
            "mixtures": len(mixed),
            "mixture_peak_rings": {int(k): int((peak_ring == k).sum()) for k in np.unique(ring)},
            "mixture_peak_on_test_rings": float(np.isin(peak_ring, sorted(test_rings)).mean()),
            "mixture_peak_at_a_source": float((goal_cell[sources] == peak[:, None]).any(1).mean()),
            "mixture_peak_reward": float(mixed.max(1).mean())}


def cell_latents(env, agent, size: int, frame_stack: int) -> torch.Tensor:
    """What the belief reads (size², D) of the agent standing on each cell, row-major (z, or the env state with
    belief.input=state): walk there from (0, 0), then stay a frame stack."""
    latents = []
    for row, col in itertools.product(range(size), range(size)):
        obs, _ = env.reset()
        for move in [(1, 0)] * row + [(0, 1)] * col + [(0, 0)] * frame_stack:
            obs, *_ = env.step(np.array(MOVE[move], np.float32))
        if env.unwrapped.pos != (row, col):
            raise RuntimeError(f"walking to cell {(row, col)} ended on {env.unwrapped.pos}")
        latents.append(agent.belief_input(obs, env_state(agent, env)))
    return torch.cat(latents)


@torch.no_grad()
def final_belief(env, agent, task, rollouts: int, step: int) -> torch.Tensor:
    """μ (d,) of the decoder's (ELBO) head after one meta-episode the policy acts with draws at the step's σ."""
    env.unwrapped.set_task(task.params)
    belief, head = RunningBelief(agent), agent.belief.head
    state = head.init(1)  # the policy may read another head (belief.policy_encoder): step this one apart
    for _ in range(rollouts):
        obs, _ = env.reset()
        belief.start_rollout(obs, env)
        z, done = agent.belief_input(obs, env_state(agent, env)), False
        while not done:
            action = agent.act(obs, step, eval_mode=True, context=belief.context, sample=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            belief.observe(action, reward, obs, env)
            z_next = agent.belief_input(obs, env_state(agent, env))
            state, _ = head.step(state, z, torch.as_tensor(action).unsqueeze(0), torch.full((1, 1), float(reward)),
                                 z_next)
            z, done = z_next, terminated or truncated
    return head.belief(state)[0][0]


def load_run(run_dir: Path, refuse: Callable[[Any], str | None], seed: int = 0) -> tuple[dict, Any, Any, Any]:
    """(checkpoint payload, config, env, agent) of RUN_DIR/checkpoint.pt on the CPU. Exits with the checkpoint's
    problem when it is missing or corrupt, or with refuse(config) when that names one (before building anything)."""
    from srl.checkpoint import CheckpointError, check_payload, load_checkpoint
    from srl.config import config_from_yaml
    from srl.envs import make_env
    from srl.trainer import agent_from_checkpoint

    path = run_dir / "checkpoint.pt"
    try:
        payload = load_checkpoint(path)
        check_payload(payload, path)
        cfg = config_from_yaml(payload["config"])
    except (CheckpointError, ValueError) as e:
        sys.exit(str(e))
    problem = refuse(cfg)
    if problem:
        sys.exit(f"{path}: {problem}")
    cfg.device = "cpu"
    env = make_env(cfg.task, cfg.render, seed)
    return payload, cfg, env, agent_from_checkpoint(payload, cfg, env, path)


def plot(path: Path, real: np.ndarray, mixed: np.ndarray, goals: list[np.ndarray], size: int,
         columns: int = 8) -> None:
    """The first `columns` real maps (top) and mixture maps (bottom) on one colour scale; o: the (source) goals,
    x: the map's peak."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(1.6 * columns, 3.6))
    low, high = min(real.min(), mixed.min()), max(real.max(), mixed.max())  # one colour scale for all maps
    for r, (maps, title) in enumerate(((real, "real belief"), (mixed, "mixture"))):
        for c in range(min(columns, len(maps))):
            ax = fig.add_subplot(2, columns, r * columns + c + 1)
            grid = maps[c].reshape(size, size)
            ax.imshow(grid, cmap="viridis", vmin=low, vmax=high)
            rows, cols = np.divmod(goals[r][c], size)
            ax.plot(cols, rows, "wo", fillstyle="none", markersize=10)
            ax.plot(*np.unravel_index(grid.argmax(), grid.shape)[::-1], "rx")
            ax.set_title(f"{title} {c}: peak {grid.max():.2f}", fontsize=7)
            ax.set_xticks([])
            ax.set_yticks([])
    atomic_write(path, lambda f: fig.savefig(f, dpi=100, bbox_inches="tight", format="png"))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", type=Path)
    parser.add_argument("--mixtures", type=int, default=300)
    parser.add_argument("--draws", type=int, default=64, help="dropout draws per map (0: dropout off)")
    parser.add_argument("--n-mix", type=int, default=None, help="default: the run's imagine.n_mix, else 2")
    parser.add_argument("--beta", type=float, default=None, help="default: the run's imagine.beta, else 1")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from srl.belief.ldm import ldm_weights
    from srl.tasks import chebyshev_ring, make_family

    def refuse(cfg) -> str | None:
        if cfg.task.name.startswith("gridworld/") and cfg.is_meta and cfg.belief.name != "none" and cfg.belief.decoder:
            return None
        return (f"reward maps need a gridworld meta-RL run with a belief decoder, this one is task={cfg.task.name} "
                f"belief={cfg.belief.name} decoder={getattr(cfg.belief, 'decoder', None)}")

    torch.manual_seed(args.seed)
    path = args.run_dir / "checkpoint.pt"
    payload, cfg, env, agent = load_run(args.run_dir, refuse, args.seed)
    family, size = make_family(cfg.task.name, cfg.seed), int(cfg.task.name.split("/")[1])

    z_cells = cell_latents(env, agent, size, cfg.task.frame_stack)  # (C, D)
    tasks = family.tasks("train")
    beliefs = torch.stack([final_belief(env, agent, t, cfg.meta.rollouts, payload["step"]) for t in tasks])
    goal_cell = np.array([t.params["goal"][0] * size + t.params["goal"][1] for t in tasks])
    n = args.n_mix or getattr(cfg.imagine, "n_mix", 2)
    beta = args.beta or getattr(cfg.imagine, "beta", 1.0)
    rng = np.random.default_rng(args.seed)
    sources = np.stack([rng.choice(len(tasks), n, replace=False) for _ in range(args.mixtures)])  # (K, n)
    alpha = ldm_weights(args.mixtures, n, beta)  # (K, n)
    mixed_beliefs = torch.einsum("kn,knd->kd", alpha, beliefs[torch.as_tensor(sources)])

    decoder, action_dim = agent.belief.head.decoder, env.action_space.shape[0]
    real, mixed = (reward_maps(decoder, b, z_cells, action_dim, args.draws) for b in (beliefs, mixed_beliefs))
    ring = np.array([chebyshev_ring(c) for c in itertools.product(range(size), range(size))])
    summary = {"checkpoint": str(path), "frame": payload["frame"], "n_mix": n, "beta": beta,
               "train_rings": sorted(family.rings["train"]), "test_rings": sorted(family.rings["test"]),
               **summarize(real, goal_cell, mixed, sources, ring, family.rings["test"])}
    text = json.dumps(summary, indent=2)
    print(text)
    atomic_write_text(args.run_dir / "reward_maps.json", text + "\n")
    plot(args.run_dir / "reward_maps.png", real, mixed, [goal_cell[:, None], goal_cell[sources]], size)
    env.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
