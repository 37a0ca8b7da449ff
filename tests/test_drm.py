import copy
import csv
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch import nn

import srl.agent as agent_module
import srl.drm as drm_module
from srl.agent import DrQV2Agent
from srl.config import DrMConfig, DynamicsConfig, TaskConfig
from srl.drm import DrMAgent, dormant_ratio, expectile_loss, fresh_linear_init, perturb_
from srl.losses import REGISTRY

ROOT = Path(__file__).resolve().parents[1]




def tiny_agent(aux: str = "none", **overrides) -> DrMAgent:
    torch.manual_seed(0)
    cfg = DrMConfig(feature_dim=4, hidden_dim=8, batch_size=8, num_expl_steps=0, **overrides)
    # The task's σ decay (100k) differs from DrM's post-awaken decay (awaken_stddev_duration, 500k).
    task = TaskConfig(name="dmc/test", stddev_init=1.0, stddev_final=0.1, stddev_duration=100_000, discount=0.9)
    return DrMAgent((9, 16, 16), 2, cfg, REGISTRY[aux][0](), task, DynamicsConfig(), torch.device("cpu"))


def tiny_batch(b: int = 8) -> dict:
    g = torch.Generator().manual_seed(1)
    return {"obs": torch.randint(0, 256, (b, 9, 16, 16), generator=g, dtype=torch.uint8),
            "next_obs": torch.randint(0, 256, (b, 9, 16, 16), generator=g, dtype=torch.uint8),
            "action": torch.rand(b, 2, generator=g) * 2 - 1,
            "reward": torch.rand(b, 1, generator=g),
            "discount": torch.full((b, 1), 0.81)}


def test_dormant_ratio_counts_known_dead_units():
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(5, 6), nn.ReLU(inplace=True), nn.Linear(6, 3))
    with torch.no_grad():
        net[0].weight[:2] = 0.0  # units 0, 1 of layer 1 output exactly 0
        net[0].bias[:2] = 0.0
        net[0].weight[2] = 0.0
        net[0].bias[2] = -1.0  # its Linear output is −1, after the ReLU 0: a unit that never fires is dormant
        net[0].bias[3:] = 1.0
        net[2].weight[0] = 0.0
        net[2].bias[0] = 0.0
        net[2].bias[1:] = 5.0  # keeps the live output units far from the threshold
    x = torch.randn(64, 5)
    assert dormant_ratio(net, x, threshold=0.025) == pytest.approx(4 / 9)  # (3 + 1) of 6 + 3 units
    assert all(not m._forward_hooks for m in net.modules())
    with torch.no_grad():
        net[2].weight.zero_()
        net[2].bias.zero_()
    assert dormant_ratio(net, x, threshold=0.025) == pytest.approx(6 / 9)  # an all-zero layer is fully dormant


def constant_layer(in_dim: int, outputs: list[float]) -> nn.Linear:
    """A Linear whose output is `outputs` for any input (zero weight)."""
    layer = nn.Linear(in_dim, len(outputs))
    with torch.no_grad():
        layer.weight.zero_()
        layer.bias.copy_(torch.tensor(outputs))
    return layer


def test_dormant_threshold_is_relative_to_each_layers_own_mean():
    # Layer A: scores [0.1, 13.3 ×3], mean 10, threshold 0.25: 0.1 is dormant (not under an absolute 0.025).
    # Layer B: scores [0.02 ×2, 0.98 ×2], mean 0.5, threshold 0.0125: none is dormant (both are under an absolute
    # 0.025, and under 0.025 × the mean over all layers, 5.25 → 0.131, which would also count A's unit: 3/8).
    net = nn.Sequential(constant_layer(3, [0.1, 13.3, 13.3, 13.3]), nn.ReLU(inplace=True),
                        constant_layer(4, [0.02, 0.02, 0.98, 0.98]), nn.ReLU(inplace=True))
    assert dormant_ratio(net, torch.randn(16, 3), threshold=0.025) == pytest.approx(1 / 8)


def test_dormant_score_is_mean_absolute_activation():
    # No ReLU after this Linear: unit 0 outputs ±1 (mean 0, mean |·| 1), unit 1 a constant 1. Both score 1, so
    # neither is dormant; scored by |mean| unit 0 would be 0 and dormant.
    net = nn.Linear(1, 2)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([[1.0], [0.0]]))
        net.bias.copy_(torch.tensor([0.0, 1.0]))
    x = torch.tensor([[1.0], [-1.0]]).repeat(8, 1)
    assert dormant_ratio(net, x, threshold=0.025) == 0.0
    # A batch of 3D inputs (B, T, ·) averages over every leading dimension.
    assert dormant_ratio(net, x.reshape(4, 4, 1), threshold=0.025) == 0.0


def test_dormant_ratio_of_the_actor_uses_every_linear():
    agent = tiny_agent()
    h = agent.encoder(tiny_batch()["obs"])
    with torch.no_grad():
        agent.actor.policy[0].weight[:3] = 0.0  # 3 of 8 hidden units dead, none elsewhere by construction
        agent.actor.policy[0].bias[:3] = 0.0
        agent.actor.policy[0].bias[3:] = 1.0
        agent.actor.policy[2].bias += 1.0
        agent.actor.policy[2].bias[0] = -20.0  # never fires: dormant after its ReLU
        agent.actor.policy[4].bias += 1.0
    # The trunk's Linear feeds a LayerNorm, not a ReLU: its units are its outputs, none near zero here.
    assert dormant_ratio(agent.actor, h, 1.0, threshold=0.025) == pytest.approx(4 / (4 + 8 + 8 + 2))
    agent.after_update(h.detach(), tiny_batch()["action"], step=0, metrics=None)  # the agent's β is the actor's
    assert agent.dormant == pytest.approx(4 / (4 + 8 + 8 + 2))


def test_a_fresh_agent_counts_as_fully_dormant():
    agent = tiny_agent()  # β = 1 until measured (DrM): the largest σ, and almost no V in the target
    assert agent.stddev(0) == pytest.approx(1 / (1 + math.exp(-10 * (1.0 - 0.2))))
    assert agent.target_mix() == pytest.approx(0.6 / (1 + math.exp(50 * (1.0 - 0.2))))
    assert agent.perturb_factor() == pytest.approx(0.2)


def test_fresh_init_and_perturbation_interpolate():
    net = nn.Sequential(nn.Linear(6, 4), nn.LayerNorm(4), nn.Linear(4, 3))
    with torch.no_grad():
        for p in net.parameters():
            p.normal_()
    old = copy.deepcopy(net.state_dict())
    fresh = fresh_linear_init(net)
    assert set(fresh) == {"0.weight", "0.bias", "2.weight", "2.bias"}
    torch.testing.assert_close(fresh["0.weight"] @ fresh["0.weight"].T, torch.eye(4))  # orthogonal rows
    assert not fresh["2.bias"].any()
    perturb_(net, fresh, 0.3)
    for name, value in net.state_dict().items():
        want = 0.3 * old[name] + 0.7 * fresh[name] if name in fresh else old[name]
        torch.testing.assert_close(value, want)


def test_agent_perturbation_and_optimizer_reset():
    agent = tiny_agent()
    agent.update(tiny_batch(), step=0)
    assert agent.actor_opt.state and agent.critic_opt.state and agent.value_opt.state
    nets = {"actor": agent.actor, "critic": agent.critic, "critic_target": agent.critic_target, "value": agent.value}
    old = {k: copy.deepcopy(m.state_dict()) for k, m in nets.items()}
    encoder_before = copy.deepcopy(agent.encoder.state_dict())
    torch.manual_seed(7)
    fresh = {k: fresh_linear_init(nets[k]) for k in ("actor", "critic", "value")}  # perturb()'s draw order
    fresh["critic_target"] = fresh["critic"]
    torch.manual_seed(7)
    agent.perturb(0.4)
    for key, net in nets.items():
        for name, value in net.state_dict().items():
            want = 0.4 * old[key][name] + 0.6 * fresh[key][name] if name in fresh[key] else old[key][name]
            torch.testing.assert_close(value, want, msg=f"{key}.{name}")
    assert not agent.actor_opt.state and not agent.critic_opt.state and not agent.value_opt.state
    assert not agent.encoder_opt.state  # reset too (DrM's code), though its convolutions are kept
    for name, value in agent.encoder.state_dict().items():
        assert torch.equal(value, encoder_before[name])


def test_perturbation_fires_once_per_interval():
    agent = tiny_agent(perturb_every=10)
    batch = tiny_batch()
    agent.update(batch, step=8)
    assert agent.perturbs == 0 and agent.actor_opt.state
    agent.update(batch, step=10)
    assert agent.perturbs == 1 and not agent.actor_opt.state
    agent.update(batch, step=12)
    assert agent.perturbs == 1 and agent.actor_opt.state


def test_dormant_ratio_cadence(monkeypatch):
    calls = []
    monkeypatch.setattr(drm_module, "dormant_ratio", lambda *a, **k: calls.append(1) or 0.5)
    agent = tiny_agent(dormant_every=3)
    batch = tiny_batch()
    for i in range(7):
        agent.update(batch, step=i)
    assert len(calls) == 3  # updates 0, 3, 6
    assert agent.dormant == 0.5


def test_stddev_lambda_and_perturb_factor_schedules():
    agent = tiny_agent()
    agent.cfg.num_expl_steps = 100
    agent.set_dormant_ratio(0.3, step=10)
    assert agent.stddev(10) == pytest.approx(1 / (1 + math.exp(-1.0)))  # sigmoid(10 · 0.1) = 0.7311
    assert agent.target_mix() == pytest.approx(0.6 / (1 + math.exp(5.0)))  # 0.004016
    assert agent.perturb_factor() == pytest.approx(0.4)
    agent.set_dormant_ratio(0.1, step=50)  # below β̂ but still in the uniform-exploration phase
    assert agent.awaken_step is None
    assert agent.stddev(50) == pytest.approx(1 / (1 + math.exp(1.0)))  # 0.2689
    assert agent.target_mix() == pytest.approx(0.6 / (1 + math.exp(-5.0)))  # 0.5960
    assert agent.perturb_factor() == pytest.approx(0.8)
    agent.set_dormant_ratio(0.1, step=200)
    assert agent.awaken_step == 200
    assert agent.stddev(200) == pytest.approx(1.0)  # a linear decay over 500k steps starts at the awaken step
    assert agent.stddev(200 + 250_000) == pytest.approx(0.55)  # max(0.2689, linear(1 → 0.1) halfway)
    agent.set_dormant_ratio(0.3, step=300)
    assert agent.awaken_step == 200  # awakened once for good
    assert agent.stddev(200 + 250_000) == pytest.approx(0.7311, abs=1e-4)
    agent.set_dormant_ratio(0.0, step=400)
    assert agent.perturb_factor() == pytest.approx(0.9)
    agent.set_dormant_ratio(0.9, step=400)
    assert agent.perturb_factor() == pytest.approx(0.2)
    constant = tiny_agent(lambda_mode="constant", target_lambda=0.5)
    constant.set_dormant_ratio(0.9, step=0)
    assert constant.target_mix() == 0.5


def test_expectile_loss_by_hand():
    pred, target = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([2.0, 2.0, 0.0])
    # errors +1 (under-estimate, weight 0.9), 0, −3 (over-estimate, weight 0.1): (0.9 + 0 + 0.9) / 3
    assert expectile_loss(pred, target, 0.9).item() == pytest.approx(0.6)


def test_next_value_mixes_v_and_target_q():
    agent = tiny_agent()
    agent.set_dormant_ratio(0.21, step=0)
    lam = agent.target_mix()
    h = agent.encoder(tiny_batch()["next_obs"]).detach()
    with torch.no_grad():
        torch.manual_seed(3)
        mixed = agent.next_value(h, 0.5)
        torch.manual_seed(3)
        q = DrQV2Agent.next_value(agent, h, 0.5)
        v = agent.value(h)
    assert 0.0 < lam < 0.6
    torch.testing.assert_close(mixed, lam * v + (1 - lam) * q)


def test_value_network_regresses_on_online_critic():
    agent = tiny_agent()
    batch = tiny_batch()
    h = agent.encoder(batch["obs"]).detach()
    with torch.no_grad():
        for p in agent.critic_target.parameters():  # so that a target-critic regression would differ
            p.add_(0.5)
        target = torch.min(*agent.critic(h, batch["action"]))
        want = expectile_loss(agent.value(h), target, 0.9)
    before = copy.deepcopy(agent.value.state_dict())
    metrics = {}
    agent.after_update(h, batch["action"], step=0, metrics=metrics)
    assert metrics["drm/value_loss"] == pytest.approx(want.item(), rel=1e-6)
    assert {"drm/dormant_ratio", "drm/perturb_factor", "drm/lambda", "drm/awaken_step"} <= set(metrics)
    assert any(not torch.equal(v, before[k]) for k, v in agent.value.state_dict().items())


def test_state_dict_round_trip_as_plain_data(tmp_path):
    a, b = tiny_agent(), tiny_agent()
    a.update(tiny_batch(), step=0)
    a.set_dormant_ratio(0.1, step=5)
    a.perturbs = 3
    torch.save(a.state_dict(), tmp_path / "a.pt")
    b.load_state_dict(torch.load(tmp_path / "a.pt", weights_only=True))
    assert (b.dormant, b.awaken_step, b.updates, b.perturbs) == (0.1, 5, 1, 3)
    for k, v in a.value.state_dict().items():
        assert torch.equal(v, b.value.state_dict()[k])
    assert b.value_opt.state_dict()["state"].keys() == a.value_opt.state_dict()["state"].keys()
    with pytest.raises(ValueError):
        agent_module.DrQV2Agent.load_state_dict(tiny_agent(), {**a.state_dict(), "modules": {}})


def test_config_range_checks():
    for bad, key in (({"max_perturb_factor": 0.1}, "max_perturb_factor"), ({"lambda_mode": "fixed"}, "lambda_mode"),
                     ({"expectile": 1.0}, "expectile"), ({"dormant_every": 0}, "dormant_every")):
        with pytest.raises(ValueError, match=f"agent[.][a-z_/]*{key}="):
            DrMConfig(**bad)


def test_train_drm_with_srl_subprocess(tmp_path):
    run_dir = tmp_path / "run"
    cmd = [sys.executable, str(ROOT / "train.py"), "agent=drm", "aux=srl", "task=gridworld/5",
           "num_train_frames=600", "agent.num_seed_frames=200", "agent.num_expl_steps=100", "agent.batch_size=16",
           "num_eval_episodes=1", "eval_every_frames=300", "save_video=false", f"hydra.run.dir={run_dir}",
           # Small images and networks keep it inside the test budget; perturb once and measure β often.
           "task.image_size=32", "agent.hidden_dim=32", "agent.feature_dim=8", "agent.perturb_every=300",
           "agent.dormant_every=5", "replay.save=false"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env=env)
    assert result.returncode == 0, result.stderr[-3000:]
    for name in ("train.csv", "eval.csv", "checkpoint.pt"):
        assert (run_dir / name).is_file(), name
    with open(run_dir / "update.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {"drm/dormant_ratio", "drm/lambda", "drm/perturb_factor", "aux/loss"} <= set(rows[0])
    assert float(rows[-1]["drm/perturbs"]) == 1.0
