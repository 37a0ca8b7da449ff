"""srl.visualize: pair selection against brute force, the saliency gradient, PCA, and `eval.py viz=true` end to end."""
from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from srl.config import AgentConfig, RenderConfig, ReplayConfig, TaskConfig, TrainConfig
from srl.envs import make_env
from srl.envs.gridworld import GridWorld
from srl.envs.registry import task_preset
from srl.losses.base import AuxConfig
from srl.trainer import Trainer, make_agent
from srl.visualize import (closest_pairs, collect_rollouts, discounted_return_to_go, first_occurrences,
                           mean_pair_distance, pca_2d, saliency, value_gradient, visualize)

ROOT = Path(__file__).resolve().parents[1]
IMAGE = 36  # gridworld drawn small: the encoder and its updates cost a fraction of 84 px on a CPU




def tiny_config(frames: int = 80) -> TrainConfig:
    return TrainConfig(agent=AgentConfig(batch_size=16, hidden_dim=64, num_seed_frames=40, num_expl_steps=40),
                       aux=AuxConfig(), task=TaskConfig(**{**task_preset("gridworld/5"), "image_size": IMAGE}),
                       device="cpu", num_train_frames=frames, num_eval_episodes=0, save_video=False,
                       replay=ReplayConfig(capacity=1000, save=False))


def brute_force(latents: np.ndarray, times: np.ndarray, min_gap: int, k: int) -> list[tuple[int, int, float]]:
    eligible = [(float(np.linalg.norm(latents[i] - latents[j])), i, j)
                for i, j in itertools.permutations(range(len(latents)), 2) if times[j] - times[i] >= min_gap]
    return [(i, j, d) for d, i, j in sorted(eligible)[:k]]


@pytest.mark.parametrize("n, min_gap, k, block", [(57, 5, 7, 1024), (57, 5, 7, 8), (40, 1, 30, 3), (12, 9, 50, 5)])
def test_closest_pairs_match_brute_force(n, min_gap, k, block):
    rng = np.random.default_rng(n + min_gap + k)
    latents = rng.normal(size=(n, 6)).astype(np.float32)
    # Rows on one time line with unequal steps, as when identical observations are left out.
    times = np.cumsum(rng.integers(1, 3, size=n))
    for t in (None, times):
        got = closest_pairs(torch.from_numpy(latents), min_gap, k, None if t is None else torch.from_numpy(t),
                            block=block)
        want = brute_force(latents, np.arange(n) if t is None else t, min_gap, k)
        assert [(p.i, p.j) for p in got] == [(i, j) for i, j, _ in want]
        assert [p.distance for p in got] == pytest.approx([d for _, _, d in want], rel=1e-5)


def test_closest_pairs_with_no_eligible_pair_and_zero_gap():
    latents = torch.randn(5, 3)
    assert closest_pairs(latents, min_gap=5, k=3) == []
    with pytest.raises(ValueError, match="min_gap"):
        closest_pairs(latents, min_gap=0, k=3)


def test_mean_pair_distance_matches_brute_force():
    latents = torch.randn(30, 4)
    dists = [float((latents[i] - latents[j]).norm()) for i in range(30) for j in range(i + 4, 30)]
    assert mean_pair_distance(latents, 4, block=7) == pytest.approx(np.mean(dists), rel=1e-5)


def test_return_to_go_and_first_occurrences():
    assert discounted_return_to_go(np.array([0.0, 0.0, 1.0]), 0.5) == pytest.approx([0.25, 0.5, 1.0])
    obs = np.zeros((5, 3, 2, 2), np.uint8)
    obs[[1, 3], 0, 0, 0] = 7
    obs[4] = 9
    assert first_occurrences(obs).tolist() == [0, 1, 4]


def test_pca_recovers_the_dominant_axes():
    rng = np.random.default_rng(0)
    basis = np.linalg.qr(rng.normal(size=(8, 8)))[0]
    coords = rng.normal(size=(500, 8)) * np.array([5.0, 2.0, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1])
    latents = torch.from_numpy(coords @ basis.T + 3.0)
    points, ratio = pca_2d(latents)
    eig = np.sort(np.linalg.eigvalsh(np.cov(latents.numpy().T)))[::-1]
    assert ratio == pytest.approx(eig[:2] / eig.sum(), rel=1e-4)
    # The projection equals the coordinates on the two planted axes, up to each axis's sign.
    for c in range(2):
        assert abs(np.corrcoef(points[:, c], coords[:, c])[0, 1]) > 0.999


def test_saliency_is_the_gradient_of_the_agent_function():
    torch.manual_seed(0)
    agent = make_agent(tiny_config(), (3, IMAGE, IMAGE), 2)
    obs = np.random.default_rng(0).integers(0, 256, (2, 3, IMAGE, IMAGE), dtype=np.uint8)
    x = torch.from_numpy(obs)
    # The float copy runs the same folded-normalisation path as the agent's uint8 input.
    torch.testing.assert_close(agent.encoder(x.float()), agent.encoder(x))

    def value(inp: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            action = agent.actor(agent.encoder(x), 1.0).mean  # held fixed, as value_gradient does
            return torch.min(*agent.critic(agent.encoder(inp), action)).sum()

    grad = value_gradient(agent, obs)
    # Along the gradient itself the change is largest, so fp32 round-off in the network stays far below it.
    direction = grad / grad.norm() * grad.numel() ** 0.5
    eps = 1e-2  # in 0–255 pixel units: a step that crosses almost no ReLU kink
    numeric = (value(x.float() + eps * direction) - value(x.float() - eps * direction)) / (2 * eps)
    assert float((grad * direction).sum()) == pytest.approx(float(numeric), rel=1e-2)

    maps = saliency(agent, obs)
    assert maps.shape == (2, IMAGE, IMAGE) and maps.min() >= 0
    assert maps.reshape(2, -1).max(axis=1) == pytest.approx([1.0, 1.0])


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory) -> Path:
    """A run directory with checkpoint.pt, trained for 80 frames in this process (no subprocess start-up)."""
    run_dir = tmp_path_factory.mktemp("run")
    cfg = tiny_config()
    text = OmegaConf.to_yaml(OmegaConf.structured(cfg))
    (run_dir / "config.yaml").write_text(text)
    Trainer(cfg, run_dir, text).train()
    return run_dir


def test_eval_viz_writes_the_figures_and_json(tiny_run):
    ckpt = tiny_run / "checkpoint.pt"
    proc = subprocess.run([sys.executable, "eval.py", f"checkpoint={ckpt}", "episodes=1", "viz=true",
                           "viz_episodes=2", "viz_min_gap=1", "viz_pairs=3", "viz_saliency=4"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    viz = tiny_run / "viz"
    for name in ("closest_pairs.png", "saliency.png", "latent_pca.png"):
        assert (viz / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    summary = json.loads((viz / "viz.json").read_text())
    assert summary["task"] == "gridworld/5" and summary["states"] >= 2 and summary["min_gap"] == 1
    pairs = summary["pairs"]
    assert 1 <= len(pairs) <= 3
    assert [p["distance"] for p in pairs] == sorted(p["distance"] for p in pairs)
    assert all(p["j"] - p["i"] >= 1 for p in pairs)
    assert len(summary["saliency_states"]) <= 4
    assert json.loads((tiny_run / "eval.json").read_text())["viz"] == str(viz)


def test_collect_rollouts_keeps_the_states_acted_in_with_the_policy_mean():
    seen = []

    class Recorder:
        def act(self, obs, step, eval_mode, context=None, sample=False):
            seen.append((obs.copy(), eval_mode))
            return np.array([1.0, 0.0], np.float32)

    env = GridWorld(3, episode_steps=4, image_size=16, terminate_on_goal=False)  # every episode runs 4 steps
    out = collect_rollouts(env, Recorder(), episodes=2, step=0, discount=0.9)
    assert len(out.obs) == 8 and all(mode for _, mode in seen)
    np.testing.assert_array_equal(out.obs, np.stack([o for o, _ in seen]))
    assert out.step.tolist() == [0, 1, 2, 3] * 2 and out.episode.tolist() == [0] * 4 + [1] * 4


def test_visualize_spreads_the_saliency_states_over_the_rollouts(tmp_path):
    cfg = tiny_config()
    env = make_env(cfg.task, RenderConfig(), 0)
    agent = make_agent(cfg, env.observation_space.shape, env.action_space.shape[0])
    summary = visualize(env, agent, tmp_path, 0, 0.95, episodes=1, pairs=2, min_gap=1, saliency_states=3, header={})
    n = summary["states"]
    assert summary["saliency_states"] == sorted({0, round((n - 1) / 2), n - 1})
