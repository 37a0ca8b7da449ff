"""scripts/imaginary_reward_maps.py: decoder reward maps of real and LDM-mixed beliefs on the gridworld."""
import json
import sys
from pathlib import Path

import numpy as np
import torch

from srl.belief.decoder import RewardDecoder

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "scripts"))
import imaginary_reward_maps as maps  # noqa: E402
import ldm_mixture_probe as probe  # noqa: E402

from test_meta import run  # noqa: E402


def test_reward_maps_are_the_decoder_on_each_belief_and_cell():
    torch.manual_seed(0)
    decoder = RewardDecoder(belief_dim=3, latent_dim=4, action_dim=2, hidden_dim=8, p_drop=0.5)
    beliefs, z = torch.randn(3, 3), torch.randn(5, 4)
    out = maps.reward_maps(decoder, beliefs, z, action_dim=2, draws=0)
    with torch.no_grad():
        loop = [[float(decoder(beliefs[k:k + 1], z[c:c + 1], torch.zeros(1, 2), z[c:c + 1], dropout=False))
                 for c in range(5)] for k in range(3)]
    np.testing.assert_allclose(out, loop, rtol=1e-6)
    # Without dropout every draw is that output, so the mean over draws is too (the mean is over draws only).
    decoder.p_drop = 0.0
    np.testing.assert_allclose(maps.reward_maps(decoder, beliefs, z, 2, draws=7), out, rtol=1e-6)


def test_summary_counts_peaks_by_ring_source_and_split():
    # 2x2 grid: cells 0..3, ring 0 for cell 0 and ring 1 for the rest; goals on cells 0 and 3.
    ring, goal_cell = np.array([0, 1, 1, 1]), np.array([0, 3])
    real = np.array([[0.9, 0.1, 0.0, 0.0],  # peaks on its goal
                     [0.0, 0.0, 0.8, 0.3]])  # peaks on cell 2, not its goal 3
    mixed = np.array([[0.0, 0.0, 0.1, 0.5],  # cell 3: ring 1, a source
                      [0.0, 0.7, 0.1, 0.0],  # cell 1: ring 1, no source
                      [0.4, 0.0, 0.1, 0.0]])  # cell 0: ring 0, a source
    sources = np.array([[0, 1], [0, 1], [1, 0]])
    s = maps.summarize(real, goal_cell, mixed, sources, ring, test_rings={1})
    assert s["real_peak_on_goal"] == 0.5
    np.testing.assert_allclose(s["real_peak_reward"], 0.85)
    assert s["mixtures"] == 3 and s["mixture_peak_rings"] == {0: 1, 1: 2}
    np.testing.assert_allclose([s["mixture_peak_on_test_rings"], s["mixture_peak_at_a_source"]], [2 / 3, 2 / 3])
    np.testing.assert_allclose(s["mixture_peak_reward"], (0.5 + 0.7 + 0.4) / 3)


def test_script_reports_a_trained_run_and_refuses_one_without_a_decoder_or_checkpoint(tmp_path, head_run):
    ldm, rl2 = head_run("gru-ldm"), head_run("rl2")  # n_mix 3; no decoder
    script = str(ROOT / "scripts" / "imaginary_reward_maps.py")
    result = run(script, str(ldm), "--mixtures", "20", "--draws", "4", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads((ldm / "reward_maps.json").read_text())
    assert summary == json.loads(result.stdout)
    assert summary["n_mix"] == 3 and summary["train_rings"] == [2, 4] and summary["test_rings"] == [3]
    assert summary["mixtures"] == 20 and sum(summary["mixture_peak_rings"].values()) == 20
    on_test = summary["mixture_peak_rings"]["3"] / 20
    np.testing.assert_allclose(summary["mixture_peak_on_test_rings"], on_test)
    assert (ldm / "reward_maps.png").stat().st_size > 0
    result = run(script, str(rl2), cwd=tmp_path)
    assert result.returncode != 0 and "need a gridworld meta-RL run with a belief decoder" in result.stderr
    assert not (rl2 / "reward_maps.json").exists()
    result = run(script, str(tmp_path / "elsewhere"), cwd=tmp_path)
    assert result.returncode != 0 and "elsewhere/checkpoint.pt does not exist" in result.stderr

    # The probe reads any gridworld run's cell latents (TINY's feature_dim 8) and takes its grid size.
    script = str(ROOT / "scripts" / "ldm_mixture_probe.py")
    result = run(script, "--state", str(rl2), "--size", "7", "--steps", "20", "--mixtures", "10", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["size"] == 5 and summary["mixtures"] == 10 and sum(summary["mixture_peak_rings"].values()) == 10
    assert summary["decoder_state"] == str(rl2)
    # The run's latents for the head, the grid position for the decoder, on the run's grid.
    result = run(script, "--state", str(rl2), "--decoder-state", "coords", "--steps", "20", "--mixtures", "10",
                 cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["decoder_state"] == "coords" and summary["size"] == 5
    result = run(script, "--decoder-input", "next", "--dim", "3", "--steps", "20", "--mixtures", "10", cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-2000:]
    summary = json.loads(result.stdout)
    assert summary["decoder_input"] == "next" and summary["dim"] == 3
    result = run(script, "--state", "pixels", cwd=tmp_path)
    assert result.returncode != 0 and "unknown state 'pixels': expected coords, onehot or a run directory" \
        in result.stderr


def test_probe_mixtures_reach_the_test_ring_with_coordinates_and_never_with_one_hot_states():
    # LDM's mechanism in isolation: beliefs that are a smooth function of the goal's coordinates mix into goals
    # between the sources; one-hot cells have no "between", so every mixture peaks on a training ring.
    coords, onehot = (probe.probe(probe.cell_states(kind, 5), 5, steps=1500, mixtures=100, beta=1.0, kl=0.01,
                                  p_drop=0.7, seed=0) for kind in ("coords", "onehot"))
    assert coords["real_peak_on_goal"] >= 0.9 and onehot["real_peak_on_goal"] >= 0.9  # both fit the real goals
    assert coords["mixture_peak_on_test_rings"] >= 0.1
    assert onehot["mixture_peak_on_test_rings"] <= 0.02
    assert coords["test_ring_mean_reward_mixture"] > coords["test_ring_mean_reward_real"]
    # A decoder that reads other states than the beliefs' source (the same seed, so only that input differs).
    hybrid = probe.probe(probe.cell_states("onehot", 5), 5, steps=1500, mixtures=100, beta=1.0, kl=0.01, p_drop=0.7,
                         seed=0, decoder_states=probe.cell_states("coords", 5))
    assert hybrid["real_peak_on_goal"] >= 0.9 and hybrid["mixture_peak_rings"] != onehot["mixture_peak_rings"]


def test_the_maps_read_the_decoders_head_when_the_policy_reads_its_own(head_run):
    from srl.tasks import make_family

    payload, cfg, env, agent = maps.load_run(head_run("gru-ldm-policy"), lambda c: None)
    head = agent.belief.head
    assert agent.belief.policy_head is not None
    with torch.no_grad():
        head.head.weight.zero_()  # the ELBO head's belief is now its bias, whatever the meta-episode
    task = make_family(cfg.task.name, cfg.seed).tasks("train")[0]
    mu = maps.final_belief(env, agent, task, cfg.meta.rollouts, payload["step"])
    torch.testing.assert_close(mu, head.head.bias[:head.dim].detach())
    env.close()


def test_probe_next_state_decoder_reads_the_next_state_alone():
    # LDM's gridworld decoder r̂(b, s'): what z_t and a_t hold must not move it; s' and b must.
    torch.manual_seed(0)
    inner = RewardDecoder(5, 2, 2, 16, p_drop=0.0)
    decoder = probe.NextStateOnly(inner)
    b, z, a, z_next = (torch.randn(4, k) for k in (5, 2, 2, 2))
    out = decoder(b, z, a, z_next, dropout=False)
    assert torch.equal(out, decoder(b, torch.randn(4, 2), torch.randn(4, 2), z_next, dropout=False))
    assert torch.equal(out, inner(b, torch.zeros(4, 2), torch.zeros(4, 2), z_next, dropout=False))
    assert not torch.allclose(out, decoder(b, z, a, torch.randn(4, 2), dropout=False))
    assert not torch.allclose(out, decoder(torch.randn(4, 5), z, a, z_next, dropout=False))
