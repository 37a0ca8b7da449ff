"""Belief heads, decoder, imaginary tasks and the belief normaliser (SPEC §6)."""
import math
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from srl.belief import (IMAGINERS, REGISTRY, BeliefConfig, BeliefHead, GMMConfig, GRUConfig, LDMConfig, RunningNorm,
                        Transitions, make_belief, make_imaginer)
from srl.belief.base import at_prefix, rsample
from srl.belief.gmm import kl_to_uniform, occupancy_coefficients
from srl.belief.imagine import ImagineConfig
import srl.belief.ldm as ldm_module
from srl.belief.ldm import ldm_weights
from srl.belief.sdvt import sdvt_compositions
from srl.config import register_configs

D, A = 6, 2
CFG_DIR = Path(__file__).resolve().parents[1] / "cfgs"


HEADS = [name for name, (_, head) in REGISTRY.items() if head is not None]  # a new head gets every contract test
SMALL = {"gmm": {"n_subtasks": 4}, "set": {"decoder": True}}  # set: the ELBO tests need its decoder


def heads(**overrides):
    return {name: make_belief(REGISTRY[name][0](name=name, **{**SMALL.get(name, {}), **overrides}), D, A, "dmc")
            for name in HEADS}


def transitions(B: int, L: int, dtype=torch.float32) -> Transitions:
    return Transitions(torch.randn(B, L, D, dtype=dtype), torch.rand(B, L, A, dtype=dtype) * 2 - 1,
                       torch.rand(B, L, 1, dtype=dtype), torch.randn(B, L, D, dtype=dtype))


def stepwise(head, seq: Transitions, mask: torch.Tensor):
    """Beliefs (B, L+1, d) from init + one step per transition, for comparison with forward."""
    state = head.init(mask.shape[0])
    prior = head.step(state, *(x[:, 0] for x in (seq.z, seq.action, seq.reward, seq.z_next)),
                      mask=torch.zeros(mask.shape[0]))[1]
    mus, logvars = [prior[0]], [prior[1]]
    for t in range(mask.shape[1]):
        state, (mu, logvar) = head.step(state, seq.z[:, t], seq.action[:, t], seq.reward[:, t], seq.z_next[:, t],
                                        mask[:, t])
        mus.append(mu)
        logvars.append(logvar)
    return torch.stack(mus, 1), torch.stack(logvars, 1)


def record_elbo_terms(monkeypatch, head):
    """The (states, prefix, output) of every elbo_terms call loss() makes, for tests that rebuild the loss by hand."""
    calls, elbo_terms = [], head.elbo_terms

    def recorded(states, prefix):
        calls.append((states, prefix, elbo_terms(states, prefix)))
        return calls[-1][2]

    monkeypatch.setattr(head, "elbo_terms", recorded)
    return calls


# --- product of Gaussians (set) ---------------------------------------------------------------------------

def test_set_belief_is_the_precision_weighted_product_with_the_prior():
    torch.manual_seed(0)
    head = heads()["set"].double()
    seq, mask = transitions(3, 7, torch.float64), torch.ones(3, 7, dtype=torch.float64)
    mu, logvar = head(seq, mask)
    f_mu, f_var = head.factors(seq.z, seq.action, seq.reward, seq.z_next)  # (3, 7, d)
    var = 1 / (1 + (1 / f_var).sum(1))  # σ² = 1/(1/σ₀² + Σ 1/σ_i²), σ₀ = 1
    torch.testing.assert_close(logvar[:, -1], var.log(), rtol=0, atol=1e-6)
    torch.testing.assert_close(mu[:, -1], var * (f_mu / f_var).sum(1), rtol=0, atol=1e-6)  # μ₀ = 0
    # Sequential single updates give every prefix.
    step_mu, step_logvar = stepwise(head, seq, mask)
    torch.testing.assert_close(step_mu, mu, rtol=0, atol=1e-6)
    torch.testing.assert_close(step_logvar, logvar, rtol=0, atol=1e-6)


def test_set_belief_is_permutation_invariant():
    torch.manual_seed(1)
    head = heads()["set"].double()
    seq, mask = transitions(4, 9, torch.float64), torch.ones(4, 9, dtype=torch.float64)
    perm = torch.randperm(9)
    shuffled = Transitions(*(x[:, perm] for x in (seq.z, seq.action, seq.reward, seq.z_next)))
    for a, b in zip(head(seq, mask), head(shuffled, mask)):
        torch.testing.assert_close(a[:, -1], b[:, -1], rtol=0, atol=1e-6)


def test_set_belief_with_an_empty_context_is_the_prior():
    head = heads()["set"]
    mu, logvar = head(transitions(2, 5), torch.zeros(2, 5))
    assert torch.equal(mu, torch.zeros_like(mu)) and torch.equal(logvar, torch.zeros_like(logvar))
    # One factor N(m, v) times N(0, 1): variance v/(1+v), mean m/(1+v).
    seq = transitions(2, 1)
    f_mu, f_var = head.factors(seq.z, seq.action, seq.reward, seq.z_next)
    mu, logvar = head(seq, torch.ones(2, 1))
    torch.testing.assert_close(mu[:, 1], (f_mu / (1 + f_var))[:, 0])
    torch.testing.assert_close(logvar[:, 1].exp(), (f_var / (1 + f_var))[:, 0])


def test_set_regulariser_is_kl_weight_times_kl_from_q_to_the_standard_normal():
    # PEARL: kl_lambda · KL(q ‖ N(0, I)) = 0.3 · ½Σ(σ² + μ² − 1 − log σ²); KL(N(0, I) ‖ q) differs once σ² < 1.
    torch.manual_seed(11)
    head = heads(kl_weight=0.3)["set"].double()
    seq, mask = transitions(2, 5, torch.float64), torch.ones(2, 5, dtype=torch.float64)
    prefix = torch.tensor([[0, 2, 5], [1, 4, 4]])
    _, reg, metrics = head.elbo_terms(head.states(seq, mask), prefix)
    mu, logvar = head(seq, mask)
    kl = torch.stack([torch.stack([0.5 * (logvar[b, t].exp() + mu[b, t] ** 2 - 1 - logvar[b, t]).sum()
                                   for t in prefix[b].tolist()]) for b in range(2)])
    assert kl[:, 1:].min() > 0.1  # the prefixes past the prior are informative: the check is not 0 = 0
    torch.testing.assert_close(reg, 0.3 * kl, rtol=0, atol=1e-10)
    torch.testing.assert_close(metrics["belief_kl"], kl.mean(), rtol=0, atol=1e-10)  # logged unweighted


# --- forward vs step, masks, loss ------------------------------------------------------------------------

@pytest.mark.parametrize("name", HEADS)
def test_forward_equals_step_on_every_prefix_and_padding_holds_the_belief(name):
    torch.manual_seed(2)
    head = heads(dim=3)[name]
    B, L = 4, 8
    seq = transitions(B, L)
    lengths = torch.tensor([8, 5, 1, 0])
    mask = (torch.arange(L) < lengths[:, None]).float()  # right padding
    mu, logvar = head(seq, mask)
    assert mu.shape == logvar.shape == (B, L + 1, 3)
    step_mu, step_logvar = stepwise(head, seq, mask)
    torch.testing.assert_close(step_mu, mu, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(step_logvar, logvar, rtol=1e-5, atol=1e-5)
    for b, n in enumerate(lengths.tolist()):
        assert torch.equal(mu[b, n:], mu[b, n:n + 1].expand(L + 1 - n, -1))
    # Index 0 is the prior: the same for every row, whatever the sequence.
    assert torch.allclose(mu[:, 0], mu[:1, 0].expand(B, -1))
    # Padded steps do not leak: changing them changes nothing.
    noisy = Transitions(*(x + (1 - mask).unsqueeze(-1) * 5 for x in (seq.z, seq.action, seq.reward, seq.z_next)))
    torch.testing.assert_close(head(noisy, mask)[0], mu)


@pytest.mark.parametrize("name", HEADS)
@pytest.mark.parametrize("decoder", [True, False])
def test_loss_is_finite_and_trains_head_and_decoder(name, decoder):
    torch.manual_seed(3)
    head = heads(decoder=decoder, n_prefixes=4)[name]
    seq, mask = transitions(3, 6), torch.ones(3, 6)
    mask[2, 4:] = 0
    loss, metrics = head.loss(seq, mask)
    loss.backward()
    assert loss.ndim == 0 and torch.isfinite(loss) and "belief_kl" in metrics
    assert ("reward_rec" in metrics) == decoder and (head.decoder is not None) == decoder
    grads = [p.grad for p in head.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    if decoder:
        assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in head.decoder.parameters())
        # The reconstruction alone (no regulariser) must reach the head through the belief samples.
        torch.manual_seed(3)
        quiet = {"cat_coef": 0.0, "occ_coef": 0.0} if name == "gmm" else {}
        head = make_belief(REGISTRY[name][0](name=name, **{**SMALL.get(name, {}), **quiet, "decoder": True},
                                             n_prefixes=4, kl_weight=0.0), D, A, "dmc")
        head.loss(seq, mask)[0].backward()
        decoder_params = {id(p) for p in head.decoder.parameters()}
        own = [p.grad for p in head.parameters() if id(p) not in decoder_params and p.grad is not None]
        assert own and sum(g.abs().sum() for g in own) > 0


@pytest.mark.parametrize("name", HEADS)
def test_loss_from_given_states_equals_loss_from_the_sequence(name):
    # The learner passes the states it read the policy's beliefs from, so the head runs once per update.
    head = heads(n_prefixes=4)[name].eval()  # eval: gmm's running composition stays put between the two
    seq, mask = transitions(3, 6), torch.ones(3, 6)
    mask[1, 2:] = 0
    torch.manual_seed(6)
    expected, _ = head.loss(seq, mask)
    states = head.states(seq, mask)
    torch.manual_seed(6)
    got, _ = head.loss(seq, mask, states)
    torch.testing.assert_close(got, expected)
    torch.testing.assert_close(head.belief(states), head(seq, mask))


def test_rsample_scales_the_noise_by_the_standard_deviation(monkeypatch):
    # μ + e^{logvar/2}·ε: with ε = 1 and logvar = log 4 the sample is μ + 2 (the variance would give μ + 4).
    monkeypatch.setattr(torch, "randn_like", torch.ones_like)
    mu = torch.tensor([[0.5, -1.0, 3.0]])
    torch.testing.assert_close(rsample(mu, torch.full_like(mu, math.log(4.0))), mu + 2)


@pytest.mark.parametrize("name", HEADS)
def test_loss_draws_prefixes_from_the_prior_to_the_full_length(monkeypatch, name):
    # t ∈ 0..len: rand → 1⁻ gives t = len (the whole meta-episode, not L for a padded row), rand = 0 the prior.
    head = heads(n_prefixes=2)[name]
    seq, mask = transitions(3, 6), torch.ones(3, 6)
    mask[1, 4:] = 0
    mask[2] = 0
    calls = record_elbo_terms(monkeypatch, head)
    for u, lengths in [(1 - 1e-7, [6, 4, 0]), (0.0, [0, 0, 0])]:
        monkeypatch.setattr(torch, "rand", lambda *shape, u=u, **kw: torch.full(shape, u, **kw))
        head.loss(seq, mask)
        assert calls[-1][1].tolist() == [[n, n] for n in lengths]


@pytest.mark.parametrize("name", HEADS)
def test_loss_ignores_the_rewards_of_padded_steps(name):
    head = heads(n_prefixes=4)[name].eval()
    seq, mask = transitions(3, 6), torch.ones(3, 6)
    mask[1, 3:] = 0
    mask[2, 5:] = 0
    torch.manual_seed(13)  # the same prefixes, samples and dropout masks in both losses
    expected, _ = head.loss(seq, mask)
    padded = Transitions(seq.z, seq.action, torch.where(mask.unsqueeze(-1) > 0, seq.reward, 1e3), seq.z_next)
    torch.manual_seed(13)
    got, _ = head.loss(padded, mask)
    torch.testing.assert_close(got, expected)


@pytest.mark.parametrize("state_coef", [0.0, 2.5])
@pytest.mark.parametrize("name", HEADS)
def test_loss_sums_the_squared_errors_over_the_meta_episode(monkeypatch, name, state_coef):
    # Per prefix Σ_j (r̂(b_t, z_j, a_j, z_{j+1}) − r_j)² over the real steps (a sum, not a mean over them), plus
    # state_coef · Σ_j ‖ẑ_{j+1}(b_t, z_j, a_j) − z_{j+1}‖² when it is on, then the mean over rows and prefixes, plus
    # the mean regulariser; p_drop = 0 makes the reward decoder deterministic (the state decoder has no dropout).
    torch.manual_seed(14)
    head = heads(n_prefixes=3, p_drop=0.0, state_coef=state_coef)[name].eval()
    assert (head.state_decoder is None) == (state_coef == 0)  # the default 0 adds no parameters: old checkpoints load
    seq, mask = transitions(2, 4), torch.ones(2, 4)
    mask[1, 2:] = 0
    calls = record_elbo_terms(monkeypatch, head)
    loss, metrics = head.loss(seq, mask)
    samples, reg, _ = calls[0][2]
    rec, rec_state = torch.zeros(2, 3), torch.zeros(2, 3)
    with torch.no_grad():
        for b in range(2):
            for p in range(3):
                for j in range(int(mask[b].sum())):
                    r_hat = head.decoder(samples[b, p], seq.z[b, j], seq.action[b, j], seq.z_next[b, j])
                    rec[b, p] += (r_hat - seq.reward[b, j]).pow(2).sum()
                    if state_coef:
                        z_hat = head.state_decoder(samples[b, p], seq.z[b, j], seq.action[b, j])
                        rec_state[b, p] += (z_hat - seq.z_next[b, j]).pow(2).sum()
    torch.testing.assert_close(metrics["reward_rec"].detach(), rec.mean())
    assert ("state_rec" in metrics) == bool(state_coef)
    if state_coef:
        torch.testing.assert_close(metrics["state_rec"].detach(), rec_state.mean())
    torch.testing.assert_close(loss.detach(), reg.mean().detach() + rec.mean() + state_coef * rec_state.mean())


def test_the_state_decoder_lets_the_belief_infer_a_task_from_its_dynamics():
    # Two tasks with equal (zero) rewards that move z by ±0.5 along its first axis: only the next-state term tells
    # them apart. After training, the belief after one transition predicts the move, where the prior can do no
    # better than the task-blind 0.25 per step, and the two tasks' beliefs lie apart.
    torch.manual_seed(16)
    head = heads(state_coef=1.0, kl_weight=0.01, n_prefixes=4)["gru"]
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)

    def batch(B=32, L=4):
        task = torch.randint(0, 2, (B, 1, 1)).float() * 2 - 1
        z = 0.1 * torch.randn(B, L, D)
        return Transitions(z, torch.zeros(B, L, A), torch.zeros(B, L, 1), z + 0.5 * task * torch.eye(D)[0]), task

    for _ in range(300):
        loss, _ = head.loss(batch()[0], torch.ones(32, 4))
        opt.zero_grad()
        loss.backward()
        opt.step()
    seq, task = batch(B=256)
    with torch.no_grad():
        mu, _ = head(seq, torch.ones(256, 4))
        error = [(head.state_decoder(mu[:, t], seq.z[:, 1], seq.action[:, 1]) - seq.z_next[:, 1]).pow(2).sum(-1).mean()
                 for t in (0, 1)]  # the prior's prediction, then the belief's after one transition
    assert error[0] > 0.2 and error[1] < 0.02
    plus, minus = mu[task[:, 0, 0] > 0, 1], mu[task[:, 0, 0] < 0, 1]
    assert (plus.mean(0) - minus.mean(0)).norm() > 3 * (plus.std(0).norm() + minus.std(0).norm()) / 2


def test_policy_input_is_detached_only_when_the_elbo_trains_the_head():
    seq, mask = transitions(2, 3), torch.ones(2, 3)
    with_decoder, critic_trained = heads()["gru"], heads(decoder=False)["gru"]
    assert not with_decoder.policy_input(with_decoder(seq, mask)).requires_grad
    x = critic_trained.policy_input(critic_trained(seq, mask))
    assert x.requires_grad and x.shape == (2, 4, critic_trained.out_dim)


def test_rl2_gru_has_no_elbo_loss():
    head = heads(decoder=False, kl_weight=1.0)["gru"]  # trained by the critic only
    loss, metrics = head.loss(transitions(2, 5), torch.ones(2, 5))
    assert loss.item() == 0.0 and metrics["belief_kl"] > 0


def test_gru_kl_regulariser_is_between_consecutive_prefixes():
    torch.manual_seed(4)
    head = heads(kl_weight=1.0)["gru"]
    seq, mask = transitions(2, 5), torch.ones(2, 5)
    mu, logvar = head(seq, mask)
    prefix = torch.tensor([[0, 3], [5, 1]])
    _, reg, _ = head.elbo_terms(head.states(seq, mask), prefix)
    var = logvar.exp()
    for b, t in [(0, 0), (0, 3), (1, 5), (1, 1)]:
        # q_{-1} = N(0, I)
        pm, pv = (mu[b, t - 1], var[b, t - 1]) if t > 0 else (torch.zeros(5), torch.ones(5))
        kl = 0.5 * (pv.log() - logvar[b, t] + (var[b, t] + (mu[b, t] - pm) ** 2) / pv - 1).sum()
        col = prefix[b].tolist().index(t)
        torch.testing.assert_close(reg[b, col], kl)


def test_gru_kl_regulariser_trains_the_previous_belief_too():
    # VariBAD's KL(q_t ‖ q_{t−1}) is an ELBO term of one encoder: the gradient reaches q_{t−1} too (a stop-gradient
    # on it drops half of the KL's gradient). Reference: autograd of the KL formula on the same states.
    torch.manual_seed(12)
    head = heads(kl_weight=1.0)["gru"]
    seq, mask = transitions(2, 5), torch.ones(2, 5)
    states = head.states(seq, mask).detach().requires_grad_()
    head.elbo_terms(states, torch.tensor([[3], [1]]))[1].sum().backward()
    ref = states.detach().clone().requires_grad_()
    mu, logvar = head.head(ref).chunk(2, -1)
    kl = sum(0.5 * (logvar[b, t - 1] - logvar[b, t] + (logvar[b, t].exp() + (mu[b, t] - mu[b, t - 1]) ** 2)
                    / logvar[b, t - 1].exp() - 1).sum() for b, t in [(0, 3), (1, 1)])
    kl.backward()
    assert states.grad[0, 2].abs().sum() > 0 and states.grad[1, 0].abs().sum() > 0  # h_{t−1} gets gradient
    torch.testing.assert_close(states.grad, ref.grad)


# --- gmm -------------------------------------------------------------------------------------------------

def test_occupancy_coefficients_by_hand():
    # c_k = log K · e^{k−K}: K = 3 -> log 3 · (e^-2, e^-1, 1)
    expected = torch.tensor([math.log(3) * math.exp(-2), math.log(3) * math.exp(-1), math.log(3)],
                            dtype=torch.float64)
    torch.testing.assert_close(occupancy_coefficients(3), expected)
    assert occupancy_coefficients(2)[1].item() == pytest.approx(math.log(2))


def test_kl_to_uniform_by_hand():
    # q = (1/2, 1/4, 1/4): KL(q ‖ U_3) = Σ q log(3q) = 1/2 log(3/2) + 2 · 1/4 log(3/4)
    logits = torch.tensor([[math.log(2.0), 0.0, 0.0]])
    expected = 0.5 * math.log(1.5) + 0.5 * math.log(0.75)
    assert kl_to_uniform(logits).item() == pytest.approx(expected, abs=1e-6)
    assert kl_to_uniform(torch.zeros(1, 5)).item() == pytest.approx(0.0, abs=1e-6)


def test_gmm_regulariser_adds_the_categorical_and_occupancy_terms():
    torch.manual_seed(5)
    head = make_belief(GMMConfig(n_subtasks=3, kl_weight=0.0, cat_coef=2.0, occ_coef=3.0), D, A, "dmc")
    seq, mask, prefix = transitions(2, 4), torch.ones(2, 4), torch.tensor([[0, 2], [4, 4]])
    _, reg, _ = head.elbo_terms(head.states(seq, mask), prefix)
    h = head.rnn(seq, mask).gather(1, prefix.unsqueeze(-1).expand(-1, -1, head.cfg.hidden_dim))
    q = head.y_logits(h).softmax(-1)
    expected = 2.0 * (q * (3 * q).log()).sum(-1) + 3.0 * (q * occupancy_coefficients(3).float()).sum(-1)
    torch.testing.assert_close(reg, expected)


@pytest.mark.parametrize("tau", [0.01, 1.0])
def test_gmm_draws_compositions_on_the_simplex_at_its_temperature(monkeypatch, tau):
    torch.manual_seed(0)
    head = make_belief(GMMConfig(n_subtasks=4, gumbel_tau=tau), D, A, "dmc")
    seq, mask = transitions(32, 4), torch.ones(32, 4)
    drawn = []
    z_of = head._z
    monkeypatch.setattr(head, "_z", lambda h, y: drawn.append(y) or z_of(h, y))
    head.elbo_terms(head.states(seq, mask), torch.randint(0, 5, (32, 3)))
    y = drawn[0]  # (B, P, K)
    torch.testing.assert_close(y.sum(-1), torch.ones(32, 3))
    assert (y >= 0).all()
    top = y.max(-1).values
    share_one_hot = (top > 0.99).float().mean()
    assert share_one_hot > 0.9 if tau == 0.01 else share_one_hot < 0.5  # near one-hot when cold


def test_gmm_tracks_the_running_mean_composition_in_training_only():
    head = heads()["gmm"]
    seq, mask = transitions(3, 4), torch.ones(3, 4)
    start = head.y_mean.clone()
    head.eval()
    head.loss(seq, mask)
    assert torch.equal(head.y_mean, start)
    head.train()
    head.loss(seq, mask)
    assert not torch.equal(head.y_mean, start)
    assert head.y_mean.sum().item() == pytest.approx(1.0, abs=1e-6)


def test_gmm_kl_is_from_q_of_z_to_the_prior_of_the_drawn_composition(monkeypatch):
    # KL(q(z|h,y) ‖ p(z|y)) at the Gumbel-softmax sample y (not at ω = q(y|h)), q first; the other terms off.
    torch.manual_seed(15)
    head = make_belief(GMMConfig(n_subtasks=3, kl_weight=1.0, cat_coef=0.0, occ_coef=0.0), D, A, "dmc")
    seq, mask, prefix = transitions(2, 4), torch.ones(2, 4), torch.tensor([[0, 2], [4, 3]])
    y = torch.tensor([[[0.9, 0.05, 0.05], [0.1, 0.2, 0.7]], [[0.0, 1.0, 0.0], [0.3, 0.3, 0.4]]])
    monkeypatch.setattr(torch.nn.functional, "gumbel_softmax", lambda logits, **kw: y)
    states = head.states(seq, mask)
    _, reg, _ = head.elbo_terms(states, prefix)
    with torch.no_grad():
        h = states.gather(1, prefix.unsqueeze(-1).expand(-1, -1, head.cfg.hidden_dim))
        q_mu, q_logvar = head.z_head(torch.cat([h, y], -1)).chunk(2, -1)
        p_mu, p_logvar = (y @ head.prior.weight.T).chunk(2, -1)  # the prior is linear in y, without a bias
        kl = 0.5 * (p_logvar - q_logvar + (q_logvar.exp() + (q_mu - p_mu) ** 2) / p_logvar.exp() - 1).sum(-1)
    torch.testing.assert_close(reg.detach(), kl)


def test_gmm_running_composition_moves_toward_the_batch_mean_at_its_momentum(monkeypatch):
    # One training ELBO: ȳ ← (1 − m)·ȳ + m·mean(ω), ω = q(y|h) at the drawn prefixes; ȳ starts uniform.
    torch.manual_seed(16)
    head = make_belief(GMMConfig(n_subtasks=4, y_mean_momentum=0.2), D, A, "dmc").train()
    assert torch.equal(head.y_mean, torch.full((4,), 0.25))
    start = torch.tensor([0.7, 0.1, 0.1, 0.1])  # far from mean(ω), so a swapped momentum shows plainly
    head.y_mean.copy_(start)
    calls = record_elbo_terms(monkeypatch, head)
    head.loss(transitions(3, 4), torch.ones(3, 4))
    states, prefix, _ = calls[0]
    with torch.no_grad():
        omega = head.y_logits(at_prefix(states, prefix)).softmax(-1).mean((0, 1))
    torch.testing.assert_close(head.y_mean, 0.8 * start + 0.2 * omega)


# --- decoder ---------------------------------------------------------------------------------------------

def test_decoder_drops_every_input_but_the_belief_even_in_eval_mode():
    torch.manual_seed(6)
    head = make_belief(GRUConfig(dim=4, p_drop=0.7), D, A, "dmc")
    seen = {}
    head.decoder.transition_in.register_forward_hook(lambda m, inp, out: seen.update(t=inp[0]))
    head.decoder.belief_in.register_forward_hook(lambda m, inp, out: seen.update(b=inp[0]))
    head.eval()
    b, z, a, z2 = torch.randn(2000, 4), torch.randn(2000, D), torch.randn(2000, A), torch.randn(2000, D)
    head.decoder(b, z, a, z2)
    assert torch.equal(seen["b"], b)
    zeros = (seen["t"] == 0).float().mean().item()
    assert zeros == pytest.approx(0.7, abs=0.02)
    kept = seen["t"] != 0
    torch.testing.assert_close(seen["t"][kept], torch.cat([z, a, z2], -1)[kept] / 0.3)
    first = head.decoder(b, z, a, z2, dropout=False)
    torch.testing.assert_close(head.decoder(b, z, a, z2, dropout=False), first)


def test_decoder_drops_each_transition_input_on_its_own():
    # One mask per input feature: a row keeps or drops all n = 2D + A of them w.p. 0.3ⁿ + 0.7ⁿ ≈ 0.007 (not 1, as
    # with one mask per row).
    torch.manual_seed(20)
    head = make_belief(GRUConfig(dim=4, p_drop=0.7), D, A, "dmc")
    seen = {}
    head.decoder.transition_in.register_forward_hook(lambda m, inp, out: seen.update(t=inp[0]))
    head.decoder(torch.randn(4000, 4), torch.randn(4000, D), torch.randn(4000, A), torch.randn(4000, D))
    dropped = seen["t"] == 0
    n = 2 * D + A
    whole = (dropped.all(-1) | (~dropped).all(-1)).float().mean().item()
    assert whole == pytest.approx(0.3 ** n + 0.7 ** n, abs=0.01)


def test_decoder_dropout_defaults_by_suite():
    gridworld = make_belief(GRUConfig(), D, A, "gridworld")
    assert gridworld.decoder.p_drop == 0.7
    assert make_belief(GRUConfig(), D, A, "metaworld").decoder.p_drop == 0.5
    assert make_belief(GRUConfig(p_drop=0.2), D, A, "gridworld").decoder.p_drop == 0.2


# --- imaginary tasks -------------------------------------------------------------------------------------

@pytest.mark.parametrize("beta,n", [(1.0, 2), (1.0, 5), (2.0, 3), (4.0, 4)])
def test_ldm_weights_sum_to_one_within_bounds(beta, n):
    torch.manual_seed(7)
    alpha = ldm_weights(20_000, n, beta)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(20_000))
    low, high = -(beta - 1) / n, beta - (beta - 1) / n
    assert alpha.min() >= low - 1e-6 and alpha.max() <= high + 1e-6
    # The bounds are reached, not just respected; the mean is 1/n.
    assert alpha.min() < low + 0.05 * beta and alpha.max() > high - 0.3 * beta
    torch.testing.assert_close(alpha.mean(0), torch.full((n,), 1 / n), rtol=0, atol=0.02)
    if beta == 1.0:
        assert (alpha >= 0).all() and (alpha <= 1).all()
    else:
        assert (alpha < 0).any()


def test_ldm_rewards_decode_the_mixture_of_source_beliefs(monkeypatch):
    torch.manual_seed(8)
    head = heads(p_drop=0.0)["gru"]
    imaginer = make_imaginer(LDMConfig(n_mix=2, beta=1.0), head)
    B, n, L = 3, 2, 5
    seq, mask = transitions(B, L), torch.ones(B, L)
    mask[1, 3:] = 0
    flat = transitions(B * n, L)
    sources = Transitions(*(x.unflatten(0, (B, n)) for x in (flat.z, flat.action, flat.reward, flat.z_next)))
    reward = imaginer(seq, mask, sources, torch.ones(B, n, L))
    assert reward.shape == (B, L, 1) and not reward.requires_grad
    assert torch.equal(reward[1, 3:], torch.zeros(2, 1))
    # The value: with α fixed and the belief samples at their means, b̃_t = Σ_i α_i μ_t^(i) decodes to r̃.
    alpha = torch.tensor([[0.3, 0.7], [1.2, -0.2], [0.5, 0.5]])
    monkeypatch.setattr(ldm_module, "ldm_weights", lambda *args: alpha)
    monkeypatch.setattr(ldm_module, "rsample", lambda mu, logvar: mu)
    with torch.no_grad():
        flat_sources = Transitions(*(x.flatten(0, 1) for x in (sources.z, sources.action, sources.reward,
                                                                sources.z_next)))
        mu = head(flat_sources, torch.ones(B * n, L))[0].unflatten(0, (B, n))
        mixed = alpha[:, 0, None, None] * mu[:, 0] + alpha[:, 1, None, None] * mu[:, 1]  # (B, L+1, d)
        want = head.decoder(mixed[:, :L], seq.z, seq.action, seq.z_next) * mask.unsqueeze(-1)
    torch.testing.assert_close(imaginer(seq, mask, sources, torch.ones(B, n, L)), want)
    with pytest.raises(ValueError, match="needs source"):
        imaginer(seq, mask)
    with pytest.raises(ValueError, match="expected n = 2"):
        imaginer(seq, mask, Transitions(*(x[:, :1] for x in (sources.z, sources.action, sources.reward,
                                                              sources.z_next))), torch.ones(B, 1, L))


@pytest.mark.parametrize("beta,n", [(2.0, 2), (4.0, 3)])
def test_ldm_weights_spread_as_a_scaled_flat_dirichlet(beta, n):
    # α = β·u − (β−1)/n, u ~ Dir(1_n): Var(α_i) = β²·Var(u_i) = β²(n−1)/(n²(n+1)), 1/3 for β = 2, n = 2; a
    # Dirichlet(β·1_n) has the same mean 1/n but a smaller spread.
    torch.manual_seed(17)
    alpha = ldm_weights(40_000, n, beta)
    want = beta ** 2 * (n - 1) / (n ** 2 * (n + 1))
    torch.testing.assert_close(alpha.var(0), torch.full((n,), want), rtol=0.05, atol=0)


def test_ldm_mixes_samples_of_the_source_beliefs_not_their_means(monkeypatch):
    # b̃_t = Σ_i α_i b_t^(i), b^(i) ~ q_i: with the sample pinned at μ + σ (ε = 1) the σ must show in the mixture.
    torch.manual_seed(18)
    head = heads(p_drop=0.0)["gru"]
    imaginer = make_imaginer(LDMConfig(n_mix=2, beta=1.0), head)
    B, n, L = 2, 2, 4
    seq, mask, flat = transitions(B, L), torch.ones(B, L), transitions(B * n, L)
    sources = flat.map(lambda x: x.unflatten(0, (B, n)))
    alpha = torch.tensor([[0.3, 0.7], [1.2, -0.2]])
    monkeypatch.setattr(ldm_module, "ldm_weights", lambda *args: alpha)
    monkeypatch.setattr(ldm_module, "rsample", lambda mu, logvar: mu + (0.5 * logvar).exp())
    with torch.no_grad():
        mu, logvar = head(flat, torch.ones(B * n, L))
        sample = (mu + (0.5 * logvar).exp()).unflatten(0, (B, n))  # (B, n, L+1, d)
        mixed = alpha[:, 0, None, None] * sample[:, 0] + alpha[:, 1, None, None] * sample[:, 1]
        want = head.decoder(mixed[:, :L], seq.z, seq.action, seq.z_next)
    torch.testing.assert_close(imaginer.mixed_beliefs(sources, torch.ones(B, n, L)), mixed)
    torch.testing.assert_close(imaginer(seq, mask, sources, torch.ones(B, n, L)), want)


def test_ldm_collection_task_pays_the_relabelling_rewards_step_by_step():
    """Online (one transition at a time, as the trainer collects) and relabelled rewards of one mixture agree."""
    head = heads(p_drop=0.0)["gru"]
    imaginer = make_imaginer(LDMConfig(n_mix=3, beta=2.0), head)
    n, L = 3, 6
    flat, seq, mask = transitions(n, L), transitions(1, L), torch.ones(1, L)
    sources = Transitions(*(x.unsqueeze(0) for x in (flat.z, flat.action, flat.reward, flat.z_next)))
    torch.manual_seed(3)
    relabelled = imaginer(seq, mask, sources, torch.ones(1, n, L))[0, :, 0]  # (L,)
    torch.manual_seed(3)
    task = imaginer.task(sources, torch.ones(1, n, L))
    online = [task.reward(seq.z[:, t], seq.action[:, t], seq.z_next[:, t]) for t in range(L)]
    torch.testing.assert_close(torch.tensor(online), relabelled)
    # Past the sources' length the mixture holds its last belief.
    extra = task.reward(seq.z[:, 0], seq.action[:, 0], seq.z_next[:, 0])
    expected = head.decoder(task.beliefs[L:], seq.z[:, 0], seq.action[:, 0], seq.z_next[:, 0]).detach()
    assert extra == pytest.approx(expected.item())


def test_sdvt_collection_task_is_the_relabelling_recursion_step_by_step():
    head = heads()["gmm"]  # dropout on: both paths draw the same masks in the same order
    imaginer = make_imaginer(ImagineConfig(name="sdvt"), head)
    head.y_mean.copy_(torch.tensor([0.4, 0.3, 0.2, 0.1]))
    seq, mask = transitions(1, 5), torch.ones(1, 5)
    torch.manual_seed(4)
    relabelled = imaginer(seq, mask)[0, :, 0]
    torch.manual_seed(4)
    task = imaginer.task()
    online = [task.reward(seq.z[:, t], seq.action[:, t], seq.z_next[:, t]) for t in range(5)]
    torch.testing.assert_close(torch.tensor(online), relabelled)
    assert len(set(online)) == 5  # the recursion moves: each step's belief differs


def test_sdvt_compositions_and_rewards():
    torch.manual_seed(9)
    y = sdvt_compositions(torch.tensor([0.5, 0.3, 0.2, 0.0]), 5000)
    torch.testing.assert_close(y.sum(-1), torch.ones(5000))
    torch.testing.assert_close(y.mean(0), torch.tensor([0.5, 0.3, 0.2, 0.0]), rtol=0, atol=0.03)
    head = heads()["gmm"]
    imaginer = make_imaginer(ImagineConfig(name="sdvt"), head)
    seq, mask = transitions(2, 4), torch.ones(2, 4)
    mask[0, 2:] = 0
    reward = imaginer(seq, mask)
    assert reward.shape == (2, 4, 1) and torch.equal(reward[0, 2:], torch.zeros(2, 1))


@pytest.mark.parametrize("y_mean", [[0.5, 0.5], [0.6, 0.3, 0.1]])
def test_sdvt_compositions_spread_as_dirichlet_of_the_running_mean(y_mean):
    # ỹ ~ Dir(ȳ): Var(ỹ_k) = ȳ_k(1 − ȳ_k)/(Σȳ + 1), 0.125 for ȳ = (½, ½); Dir(K·ȳ) has the same mean, Var 1/12.
    torch.manual_seed(19)
    y_mean = torch.tensor(y_mean)
    y = sdvt_compositions(y_mean, 40_000)
    # rtol: the small ȳ_k's heavy tail; Dir(K·ȳ) is off by a factor (Σȳ + 1)/(K·Σȳ + 1) ≤ 2/3.
    torch.testing.assert_close(y.var(0), y_mean * (1 - y_mean) / (y_mean.sum() + 1), rtol=0.1, atol=0)


def test_imaginers_check_their_head():
    with pytest.raises(ValueError, match="decoder"):
        make_imaginer(LDMConfig(), heads(decoder=False)["gru"])
    with pytest.raises(ValueError, match="belief=gmm"):
        make_imaginer(ImagineConfig(name="sdvt"), heads()["gru"])
    with pytest.raises(ValueError, match="needs a belief head"):
        make_imaginer(LDMConfig(), None)
    assert make_imaginer(ImagineConfig(), None) is None


# --- normaliser, registry, configs -----------------------------------------------------------------------

def test_running_norm_matches_the_statistics_of_all_batches():
    torch.manual_seed(10)
    norm = RunningNorm(3)
    data = torch.randn(1000, 3) * torch.tensor([1.0, 5.0, 0.1]) + torch.tensor([2.0, -1.0, 0.0])
    for chunk in data.split(137):
        norm.update(chunk)
    torch.testing.assert_close(norm.mean, data.mean(0))
    torch.testing.assert_close(norm.var, data.var(0, unbiased=False))
    out = norm(data)
    torch.testing.assert_close(out.mean(0), torch.zeros(3), rtol=0, atol=1e-4)
    assert norm(torch.full((1, 3), 1e6)).max().item() == 5.0
    restored = RunningNorm(3)
    restored.load_state_dict(norm.state_dict())
    torch.testing.assert_close(restored(data), out)


def test_config_validation_and_unknown_names():
    with pytest.raises(ValueError, match="belief.p_drop"):
        GRUConfig(p_drop=1.0)
    with pytest.raises(ValueError, match="imagine.beta"):
        LDMConfig(beta=0.5)
    with pytest.raises(ValueError, match="belief.state_coef"):
        GRUConfig(state_coef=-1.0)
    with pytest.raises(ValueError, match="belief.state_coef=1.0 .* set belief.decoder=true"):
        BeliefConfig(name="set", decoder=False, state_coef=1.0)
    with pytest.raises(ValueError, match="unknown belief"):
        make_belief({"name": "lstm"}, D, A, "dmc")
    assert make_belief({"name": "none"}, D, A, "dmc") is None


@pytest.fixture(scope="module")
def hydra_group():
    register_configs()
    with initialize_config_dir(config_dir=str(CFG_DIR), version_base="1.3"):
        yield lambda group, *overrides: compose(config_name=None, overrides=list(overrides))[group]


@pytest.mark.parametrize("group,registry", [("belief", REGISTRY), ("imagine", IMAGINERS)])
def test_every_yaml_composes_and_builds(hydra_group, group, registry):
    assert {p.stem for p in (CFG_DIR / group).glob("*.yaml")} == set(registry)
    for name, (config_cls, built_cls) in registry.items():
        cfg = hydra_group(group, f"+{group}={name}")
        assert cfg.name == name and OmegaConf.get_type(cfg) is config_cls  # typed by its registered schema
        built = make_belief(cfg, D, A, "dmc") if group == "belief" else make_imaginer(cfg, heads()["gmm"])
        assert (built is None) if built_cls is None else (type(built) is built_cls)
    with pytest.raises(ConfigCompositionException):
        hydra_group(group, f"+{group}={name}", f"{group}.typo=1")


def test_a_head_without_its_elbo_terms_is_refused_when_built():
    class NoElbo(BeliefHead):
        def init(self, batch, device="cpu"):
            return torch.zeros(batch, 2)

        def belief(self, state):
            return state, state

        def step(self, state, z, action, reward, z_next, mask=None):
            return state, (state, state)

        def states(self, seq, mask):
            return torch.zeros(*mask.shape[:1], mask.shape[1] + 1, 2)

    with pytest.raises(TypeError, match="elbo_terms"):
        NoElbo(BeliefConfig(), D, A, 0.5)


class NoPrior(REGISTRY["gru"][1]):
    def states(self, seq, mask):
        return super().states(seq, mask)[:, 1:]  # L prefixes: the prior dropped


class StepIgnoresMask(REGISTRY["gru"][1]):
    def step(self, state, z, action, reward, z_next, mask=None):
        return super().step(state, z, action, reward, z_next)


@pytest.mark.parametrize("head_cls,message", [(NoPrior, r"forward\(\) gives mu \(2, 3, 5\).*\(2, 4, 5\)"),
                                              (StepIgnoresMask, r"step\(\) after 3 transitions")])
def test_a_head_breaking_its_contract_is_named_when_built(monkeypatch, head_cls, message):
    monkeypatch.setitem(REGISTRY, "broken", (GRUConfig, head_cls))
    with pytest.raises(ValueError, match=f"belief head {head_cls.__name__}: {message}"):
        make_belief(GRUConfig(name="broken"), D, A, "dmc")


def zeroed_share(decoder, generate) -> float:
    """The share of the decoder's transition inputs that are exactly 0 while `generate()` runs."""
    seen = []
    hook = decoder.transition_in.register_forward_hook(lambda module, args, out: seen.append(args[0]))
    generate()
    hook.remove()
    return (torch.cat([x.flatten() for x in seen]) == 0).float().mean().item()


@pytest.mark.parametrize("imagine", ["ldm relabelling", "ldm collection", "sdvt relabelling"])
def test_decoder_dropout_stays_on_while_imaginary_rewards_are_generated(imagine):
    torch.manual_seed(2)  # SPEC §6: the dropout is also active when generating imaginary rewards, in eval mode too
    name = imagine.split()[0]
    head = heads(p_drop=0.5)["gru" if name == "ldm" else "gmm"].eval()
    imaginer = make_imaginer(LDMConfig(n_mix=2) if name == "ldm" else ImagineConfig(name="sdvt"), head)
    B, n, L = 32, 2, 8
    seq, mask = transitions(B, L), torch.ones(B, L)
    sources = transitions(B * n, L).map(lambda x: x.unflatten(0, (B, n)))
    if imagine == "ldm collection":
        task = imaginer.task(sources.map(lambda x: x[:1]), torch.ones(1, n, L))
        share = zeroed_share(head.decoder, lambda: [task.reward(seq.z[:1, t], seq.action[:1, t], seq.z_next[:1, t])
                                                    for t in range(L) for _ in range(20)])
    elif name == "ldm":
        share = zeroed_share(head.decoder, lambda: imaginer(seq, mask, sources, torch.ones(B, n, L)))
    else:
        share = zeroed_share(head.decoder, lambda: imaginer(seq, mask))
    assert share == pytest.approx(0.5, abs=0.05)


def test_sdvt_imaginary_rewards_follow_the_recursion_by_hand(monkeypatch):
    # r̃_t = r̂(z̃_t, z_t, a_t, z_{t+1}), z̃_t ~ q(z | h̃_t, ỹ), h̃_{t+1} = GRU(h̃_t; a_t, z_{t+1}, r̃_t), h̃_0 = 0
    import srl.belief.gmm as gmm_module

    monkeypatch.setattr(gmm_module, "rsample", lambda mu, logvar: mu + (0.5 * logvar).exp())  # ε = 1
    torch.manual_seed(1)
    head = make_belief(GMMConfig(n_subtasks=3, p_drop=0.0), D, A, "dmc")
    seq, mask, y = transitions(1, 4), torch.ones(1, 4), torch.tensor([[0.2, 0.5, 0.3]])
    got = head.imaginary_rewards(seq, mask, y)[0, :, 0]
    rnn, h, want = head.rnn, torch.zeros(1, head.cfg.hidden_dim), []
    with torch.no_grad():
        for t in range(4):
            mu, logvar = head.z_head(torch.cat([h, y], -1)).chunk(2, -1)
            r = head.decoder(mu + (0.5 * logvar).exp(), seq.z[:, t], seq.action[:, t], seq.z_next[:, t])
            want.append(r[0, 0])
            x = torch.cat([rnn.embed_action(seq.action[:, t]), rnn.embed_latent(seq.z_next[:, t]),
                           rnn.embed_reward(r)], -1)
            h = rnn.gru(x[:, None], h[None])[1][0]
    torch.testing.assert_close(got, torch.stack(want))


def test_gmm_policy_belief_is_q_of_z_at_the_softmax_composition():
    torch.manual_seed(0)  # the mean composition ω = softmax(logits(h)), not the logits nor a draw
    head = make_belief(GMMConfig(n_subtasks=4), D, A, "dmc")
    seq, mask = transitions(2, 5), torch.ones(2, 5)
    mu, logvar = head(seq, mask)
    with torch.no_grad():
        h = head.rnn(seq, mask)
        omega = torch.softmax(head.y_logits(h), -1)
        want_mu, want_logvar = head.z_head(torch.cat([h, omega], -1)).chunk(2, -1)
    torch.testing.assert_close(mu, want_mu)
    torch.testing.assert_close(logvar, want_logvar)
