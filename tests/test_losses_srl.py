"""The SRL weak-bisimulation loss against a plain per-pair formulation, its rollout, routing and EMA target."""
import math

import pytest
import torch
from torch import nn

from srl.config import DynamicsConfig
from srl.dynamics import LatentDynamics
from srl.losses import AuxContext, make_aux
from srl.losses.srl import SRLConfig

B, D, A = 4, 3, 2
GAMMA = 0.9


class TinyOnline(nn.Module):
    """Stand-in for encoder + critic trunk: uint8 (N, 9, 9, 9) -> (N, D)."""

    def __init__(self, dim: int = D) -> None:
        super().__init__()
        self.conv = nn.Conv2d(9, 4, 3, stride=2)
        self.trunk = nn.Sequential(nn.Linear(4 * 4 * 4, dim), nn.LayerNorm(dim), nn.Tanh())

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.trunk(torch.relu(self.conv(obs.float() / 255 - 0.5)).flatten(1))


class RecordingDynamics(nn.Module):
    """Deterministic stand-in for P̂ that records every (z, a) it is queried with."""

    def __init__(self) -> None:
        super().__init__()
        g = torch.Generator().manual_seed(3)
        self.w_mu = nn.Parameter(torch.randn(D + A, D, generator=g))
        self.w_sigma = nn.Parameter(torch.randn(D + A, D, generator=g))
        self.calls: list[tuple[torch.Tensor, torch.Tensor]] = []

    def forward(self, z: torch.Tensor, a: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        self.calls.append((z.clone(), a.clone()))
        x = torch.cat([z, a], -1)
        return torch.tanh(x @ self.w_mu), 0.1 + torch.sigmoid(x @ self.w_sigma)


def one_step(dyn: RecordingDynamics, z_row: list[float], a_row: list[float]) -> tuple[list[float], list[float]]:
    """P̂ of one sample, written out coordinate by coordinate."""
    x = z_row + a_row
    w_mu, w_sigma = dyn.w_mu.tolist(), dyn.w_sigma.tolist()
    mu = [math.tanh(sum(x[k] * w_mu[k][d] for k in range(len(x)))) for d in range(D)]
    sigma = [0.1 + 1 / (1 + math.exp(-sum(x[k] * w_sigma[k][d] for k in range(len(x))))) for d in range(D)]
    return mu, sigma


def f_var_reference(loss: nn.Module, zi: list[float], zj: list[float], mu_c: float) -> float:
    w1, b1 = loss.f_var[0].weight.tolist(), loss.f_var[0].bias.tolist()
    w2, b2 = loss.f_var[2].weight.tolist()[0], loss.f_var[2].bias.item()
    feats = [abs(a - b) for a, b in zip(zi, zj)] + [a * b for a, b in zip(zi, zj)]
    hidden = [max(0.0, sum(w * f for w, f in zip(row, feats)) + b) for row, b in zip(w1, b1)]
    out = sum(w * h for w, h in zip(w2, hidden)) + b2
    return min(max(math.log1p(math.exp(out)), 1e-4), mu_c)


def srl_targets(loss, dyn, z_bar, actions, mask, perm, sigma1, horizon, mu_c, data=None) -> list[float]:
    """T_ij = ε̃_ij + Σ_t γ^t m m W2 of each pair (i, perm[i]), with explicit loops over pairs and steps."""
    z_bar, actions, mask = z_bar.tolist(), actions.tolist(), mask.tolist()
    targets = []
    for i in range(B):
        j = perm[i]
        eps = mu_c + sigma1[i] * f_var_reference(loss, z_bar[i], z_bar[j], mu_c)
        li, lj, trans = z_bar[i], z_bar[j], 0.0
        for t in range(1, horizon + 1):
            if data is not None and t >= 2:
                li, lj = data[i][t - 2], data[j][t - 2]
            mi, si = one_step(dyn, li, actions[i][t - 1])
            mj, sj = one_step(dyn, lj, actions[j][t - 1])
            w2 = math.sqrt(sum((a - b) ** 2 for a, b in zip(mi, mj)) + sum((a - b) ** 2 for a, b in zip(si, sj)))
            trans += GAMMA**t * mask[i][t - 1] * mask[j][t - 1] * w2
            li, lj = mi, mj
        targets.append(eps + trans)
    return targets


def srl_reference(loss, dyn, z, z_bar, actions, mask, perm, sigma1, horizon, mu_c, data=None) -> float:
    """mean_i (‖z_i − z_j‖ − T_ij)²."""
    targets = srl_targets(loss, dyn, z_bar, actions, mask, perm, sigma1, horizon, mu_c, data)
    z = z.tolist()
    total = 0.0
    for i in range(B):
        dist = math.sqrt(sum((a - b) ** 2 for a, b in zip(z[i], z[perm[i]])))
        total += (dist - targets[i]) ** 2
    return total / B


def make_ctx(z, dynamics, horizon, encode=None, seq_next_obs=None, mask=None, obs=None) -> AuxContext:
    g = torch.Generator().manual_seed(1)
    return AuxContext(
        z=z, z_bar=z.detach(), obs=obs if obs is not None else torch.zeros(z.shape[0], 9, 9, 9, dtype=torch.uint8),
        action=torch.rand(z.shape[0], A, generator=g) * 2 - 1, reward=torch.zeros(z.shape[0], 1),
        seq_action=torch.rand(z.shape[0], horizon, A, generator=g) * 2 - 1, seq_reward=torch.zeros(z.shape[0], horizon),
        seq_mask=mask if mask is not None else torch.ones(z.shape[0], horizon), seq_next_obs=seq_next_obs,
        encode=encode or (lambda o: o), dynamics=dynamics, gamma=GAMMA)


@pytest.fixture
def fixed_draws(monkeypatch):
    """Replace randperm and randn by fixed draws and record how they were requested."""
    perm, sigma1, requests = torch.tensor([2, 0, 1, 3]), torch.tensor([0.5, -1.2, 2.0, 0.1]), []
    real_randn = torch.randn

    def randperm(n, **kwargs):
        requests.append(("randperm", n))
        return perm.clone()

    def randn(*shape, **kwargs):
        if "generator" in kwargs:  # the test's own seeded draws
            return real_randn(*shape, **kwargs)
        requests.append(("randn", tuple(shape)))
        return sigma1.clone()

    monkeypatch.setattr(torch, "randperm", randperm)
    monkeypatch.setattr(torch, "randn", randn)
    return perm.tolist(), sigma1.tolist(), requests


@pytest.mark.parametrize("horizon", [1, 2, 3])
def test_srl_matches_per_pair_reference(fixed_draws, horizon):
    perm, sigma1, requests = fixed_draws
    torch.manual_seed(0)
    loss = make_aux(SRLConfig(horizon=horizon, mu_c=0.5), D, A, TinyOnline())
    z = (torch.rand(B, D) * 2 - 1).requires_grad_()
    mask = torch.ones(B, horizon)
    mask[1, horizon - 1] = 0.0  # sample 1 leaves its episode before the last step
    dyn = RecordingDynamics()
    ctx = make_ctx(z, dyn, horizon, mask=mask)
    value, metrics = loss(ctx)
    expected = srl_reference(loss, dyn, z.detach(), z.detach(), ctx.seq_action, mask, perm, sigma1, horizon, 0.5)
    assert value.item() == pytest.approx(expected, rel=1e-5)
    assert metrics["loss"] == pytest.approx(expected, rel=1e-5)
    assert ("randperm", B) in requests and ("randn", (B,)) in requests  # one partner and one σ₁ per pair
    # perm has a fixed point (3 -> 3): ‖z_3 − z_3‖ = 0 must not produce NaN gradients.
    value.backward()
    assert torch.isfinite(z.grad).all()


def test_srl_gradient_reaches_z_only_through_the_distance(fixed_draws):
    """ε̃ (f_var) and the transition term read sg(z): ∂L/∂z is that of mean((‖z_i − z_j‖ − T_ij)²), T fixed."""
    perm, sigma1, _ = fixed_draws
    torch.manual_seed(0)
    loss = make_aux(SRLConfig(horizon=2), D, A, TinyOnline())
    z = (torch.rand(B, D) * 2 - 1).requires_grad_()
    dyn = RecordingDynamics()
    ctx = make_ctx(z, dyn, 2)
    loss(ctx)[0].backward()
    targets = torch.tensor(srl_targets(loss, dyn, z.detach(), ctx.seq_action, ctx.seq_mask, perm, sigma1, 2, 0.5))
    z_ref = z.detach().clone().requires_grad_()
    dist = torch.stack([(z_ref[i] - z_ref[perm[i]]).norm() if perm[i] != i else z_ref.new_zeros(())
                        for i in range(B)])
    ((dist - targets) ** 2).mean().backward()
    torch.testing.assert_close(z.grad, z_ref.grad, rtol=1e-5, atol=1e-6)


def test_srl_data_rollout_matches_reference(fixed_draws):
    perm, sigma1, _ = fixed_draws
    torch.manual_seed(0)
    horizon = 3
    loss = make_aux(SRLConfig(horizon=horizon, rollout="data"), D, A, TinyOnline())
    assert (loss.seq_len, loss.seq_obs) == (3, 2)
    z = torch.rand(B, D) * 2 - 1
    future = torch.rand(B, horizon - 1, D)  # stands for the encoded obs_{t+1}, obs_{t+2}
    dyn = RecordingDynamics()
    ctx = make_ctx(z, dyn, horizon, encode=lambda o: o * 1.0, seq_next_obs=future)
    value, _ = loss(ctx)
    expected = srl_reference(loss, dyn, z, z, ctx.seq_action, ctx.seq_mask, perm, sigma1, horizon, 0.5,
                             data=future.tolist())
    assert value.item() == pytest.approx(expected, rel=1e-5)


@pytest.mark.parametrize("rollout", ["model", "data"])
def test_rollout_feeds_each_step_its_own_action(rollout):
    horizon = 3
    loss = make_aux(SRLConfig(horizon=horizon, rollout=rollout), D, A, TinyOnline())
    z = torch.rand(B, D)
    future = torch.rand(B, horizon - 1, D)
    dyn = RecordingDynamics()
    ctx = make_ctx(z, dyn, horizon, encode=lambda o: o * 1.0, seq_next_obs=future)
    loss(ctx)
    assert len(dyn.calls) == horizon  # one batched model call per step
    for t, (z_in, a_in) in enumerate(dyn.calls, start=1):
        torch.testing.assert_close(a_in, ctx.seq_action[:, t - 1])
        if t == 1:
            expected_z = z
        elif rollout == "model":
            expected_z = torch.tanh(torch.cat(dyn.calls[t - 2], -1) @ dyn.w_mu)  # mean of the previous step
        else:
            expected_z = future[:, t - 2]
        torch.testing.assert_close(z_in, expected_z)


def test_horizon_zero_adds_nothing():
    loss = make_aux({"name": "srl", "horizon": 0}, D, A, TinyOnline())
    assert (loss.seq_len, loss.seq_obs, loss.uses_dynamics) == (0, 0, False)
    z = torch.rand(B, D, requires_grad=True)
    ctx = AuxContext(z=z, z_bar=z.detach(), obs=torch.zeros(B, 9, 9, 9, dtype=torch.uint8), action=torch.zeros(B, A),
                     reward=torch.zeros(B, 1), seq_action=None, seq_reward=None, seq_mask=None, seq_next_obs=None,
                     encode=lambda o: o, dynamics=None, gamma=GAMMA)
    value, metrics = loss(ctx)
    assert value.item() == 0.0 and value.dtype == torch.float32 and metrics == {}


def test_f_var_is_symmetric_bounded_and_starts_off_the_clamp():
    torch.manual_seed(0)
    loss = make_aux(SRLConfig(mu_c=0.5), 50, A, TinyOnline(50))
    zi, zj = torch.rand(64, 50) * 2 - 1, torch.rand(64, 50) * 2 - 1
    f_ij, f_ji = loss._f_var(zi, zj), loss._f_var(zj, zi)
    torch.testing.assert_close(f_ij, f_ji)
    assert ((f_ij > 1e-4) & (f_ij < 0.5)).all()  # neither clamp active at init, so θ gets a gradient
    with torch.no_grad():
        weight = loss.f_var[-1].weight.clone()
        loss.f_var[-1].weight.zero_()
    torch.testing.assert_close(loss._f_var(zi, zj), torch.full((64,), 0.25))  # its bias starts at softplus⁻¹(μ_c/2)
    with torch.no_grad():
        loss.f_var[-1].weight.copy_(weight)
        loss.f_var[-1].bias.fill_(20.0)
    assert (loss._f_var(zi, zj) == 0.5).all()  # softplus ≈ 20, clamped to μ_c
    with torch.no_grad():
        loss.f_var[-1].bias.fill_(-40.0)
    assert (loss._f_var(zi, zj) == 1e-4).all()  # softplus ≈ 0, clamped to the floor


def srl_setup(target: str):
    torch.manual_seed(0)
    online = TinyOnline()
    dyn = LatentDynamics(D, A, DynamicsConfig(hidden_dim=16, ensemble=2))
    loss = make_aux(SRLConfig(target=target), D, A, online)
    obs = torch.randint(0, 256, (8, 9, 9, 9), dtype=torch.uint8)
    z = online(obs)
    ctx = make_ctx(z, dyn, 2, obs=obs, mask=torch.ones(8, 2))
    return online, dyn, loss, ctx


@pytest.mark.parametrize("target", ["detach", "ema"])
def test_srl_gradient_reaches_encoder_trunk_and_f_var_never_dynamics(target):
    online, dyn, loss, ctx = srl_setup(target)
    value, _ = loss(ctx)
    value.backward()
    for module in (online.conv, online.trunk[0], loss.f_var[0], loss.f_var[2]):
        assert module.weight.grad is not None and module.weight.grad.abs().sum() > 0
    assert all(p.grad is None for p in dyn.parameters())
    if target == "ema":
        assert all(p.grad is None and not p.requires_grad for p in loss.ema.parameters())


def test_ema_target_is_a_frozen_copy_moved_by_polyak():
    online, _, loss, _ = srl_setup("ema")
    online_ids = {id(p) for p in online.parameters()}
    assert not online_ids & {id(p) for p in loss.parameters()}  # online is not registered as a submodule
    before = [p.clone() for p in loss.ema.parameters()]
    with torch.no_grad():
        for p in online.parameters():
            p.add_(1.0)
    loss.after_update()
    for old, new, src in zip(before, loss.ema.parameters(), online.parameters()):
        torch.testing.assert_close(new, (1 - 0.05) * old + 0.05 * src)


def test_ema_target_feeds_the_model_ema_latents():
    torch.manual_seed(0)
    online = TinyOnline()
    loss = make_aux(SRLConfig(target="ema"), D, A, online)
    with torch.no_grad():
        for p in online.parameters():  # the online network moves on; the EMA copy has not followed yet
            p.add_(0.3)
    obs = torch.randint(0, 256, (B, 9, 9, 9), dtype=torch.uint8)
    dyn = RecordingDynamics()
    loss(make_ctx(online(obs), dyn, 2, obs=obs))
    with torch.no_grad():
        ema_z = loss.ema(obs)
    assert not torch.allclose(ema_z, online(obs))
    torch.testing.assert_close(dyn.calls[0][0], ema_z)  # the rollout starts from the EMA latents
